"""Parity suite: our Fetch envs against the real gymnasium-robotics ``Fetch*-v4`` envs.

``python -m mjx_vcf.experiments.parity.suite FetchPush`` (or ``all``) prints, per task:

* **constants**: every :class:`~envs.tasks.TaskSpec` number against the gymnasium env's
  attributes, and our env-setup snapshot against gymnasium's post-setup state;
* **obs**: our observation function on gymnasium's own ``MjData`` (states of random rollouts)
  against gymnasium's ``_get_obs``, plus reward and ``is_success``;
* **reset**: the reset distribution (KS test per coordinate of object xy and goal xyz, the
  in-the-air goal fraction for PickAndPlace, a shifted sample as a power check) and the reset
  state for a given object xy;
* **dynamics**: per-step gripper/object position error of our backends against gymnasium from
  identical states under identical action sequences (random and scripted), for the original
  model (should be exactly 0), the trimmed model, each trimming edit undone in turn (MjSpec
  variants), and MJX with ``--backends mujoco,mjx``;
* **contacts**: which geom pairs touch how often in gymnasium's original model, and what share
  of contact-steps involve pairs the trimmed model dropped;
* **scripted**: success of the :mod:`envs.scripted` controllers in gymnasium vs ours, with Wilson
  95% intervals, Fisher's exact test (independent resets) and McNemar's exact test (the same
  initial states).

gymnasium is never re-implemented here: its side (:mod:`mjx_vcf.experiments.parity.gym`) is always
``gym.make(...)`` stepped through its public API, and its ``MjData`` is only read. Our side
(:mod:`mjx_vcf.experiments.parity.replay`) goes through :class:`envs.base.FetchEnv` and the physics
backends; the only simulation code of the suite is the scan that replays an action sequence
through a backend's ``step``. This module runs the sections and the command line; the report is
printed by :mod:`mjx_vcf.experiments.parity.text`, its statistics are
:mod:`mjx_vcf.experiments.report.stats`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy import stats

import envs
from envs.base import FetchEnv
from envs.physics import Sensors
from envs.scripted import GymnasiumController, rollout, scripted_policy
from envs.tasks import TASKS, TaskSpec
from mjx_vcf.experiments.parity.gym import (
    GymEpisode,
    geom_label,
    get_state,
    make_gym,
    random_policy,
    run_gym_episode,
)
from mjx_vcf.experiments.parity.replay import Replayer, Variant, positions, transfer, trimming_variants
from mjx_vcf.experiments.parity.text import format_report
from mjx_vcf.experiments.report.stats import fisher_p, mcnemar_p, summarize, wilson_interval


def log(msg: str) -> None:
    """Progress line on stderr (the report itself goes to stdout)."""
    print(f"[parity {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


@dataclasses.dataclass
class Config:
    episodes: int = 100
    resets: int = 1000
    obs_states: int = 300
    dyn_episodes: int = 10
    mjx_episodes: int = 2
    backends: tuple[str, ...] = ("mujoco",)
    seed: int = 0
    sections: tuple[str, ...] = ("constants", "obs", "reset", "dynamics", "contacts", "scripted")


def section_constants(task: TaskSpec, gym_env) -> dict[str, Any]:
    """TaskSpec vs the gymnasium env's attributes; our snapshot vs its post-setup state."""
    u = gym_env.unwrapped
    fields = {}
    for name in (
        "gripper_extra_height",
        "block_gripper",
        "has_object",
        "target_in_the_air",
        "obj_range",
        "target_range",
        "distance_threshold",
        "n_substeps",
    ):
        fields[name] = (getattr(task, name), getattr(u, name))
    fields["target_offset"] = (
        task.target_offset,
        np.broadcast_to(np.asarray(u.target_offset), (3,)).tolist(),
    )
    fields["max_episode_steps"] = (task.max_episode_steps, gym_env.spec.max_episode_steps)
    fields["xml_file"] = (task.xml_file, u.fullpath.rsplit("/", 1)[-1])
    mismatched = [
        k
        for k, (ours, theirs) in fields.items()
        if (
            ours != theirs
            if isinstance(ours, str)
            else not np.array_equal(np.asarray(ours), np.asarray(theirs))
        )
    ]
    snap = envs.make(task.name, backend="mujoco", collision="original").setup
    snap_diff = {
        "time": abs(snap.time - u.initial_time),
        "qpos": float(np.max(np.abs(snap.qpos - u.initial_qpos))),
        "qvel": float(np.max(np.abs(snap.qvel - u.initial_qvel))),
        "initial_gripper_xpos": float(np.max(np.abs(snap.initial_gripper_xpos - u.initial_gripper_xpos))),
        "height_offset": abs(snap.height_offset - (u.height_offset if task.has_object else 0.0)),
    }
    trimmed = envs.make(task.name, backend="mujoco", collision="trimmed").setup
    trimmed_diff = {
        "qpos": float(np.max(np.abs(trimmed.qpos - u.initial_qpos))),
        "initial_gripper_xpos": float(np.max(np.abs(trimmed.initial_gripper_xpos - u.initial_gripper_xpos))),
        "height_offset": abs(trimmed.height_offset - (u.height_offset if task.has_object else 0.0)),
    }
    return {
        "mismatched_fields": mismatched,
        "snapshot_original_max_abs_diff": snap_diff,
        "snapshot_trimmed_max_abs_diff": trimmed_diff,
    }


def section_obs(task: TaskSpec, gym_env, cfg: Config) -> dict[str, Any]:
    """Our obs function on gymnasium's MjData vs gymnasium's ``_get_obs``, reward, is_success."""
    env = envs.make(task.name, backend="mujoco", collision="original")
    records = []
    ep = 0
    while len(records) < cfg.obs_states:
        seed = cfg.seed + 10_000 + ep
        records += run_gym_episode(gym_env, task, seed, random_policy(seed), record_obs=True).obs_pairs
        ep += 1
    records = records[: cfg.obs_states]
    goals = jnp.asarray(np.stack([r[0] for r in records]), jnp.float32)
    sensors = Sensors(*[jnp.asarray(np.stack([r[1][i] for r in records]), jnp.float32) for i in range(8)])
    ours = jax.jit(jax.vmap(env.observe))(sensors, goals)
    rewards = np.asarray(env.compute_reward(ours["achieved_goal"], ours["desired_goal"]))
    success = np.asarray(env.is_success(ours["achieved_goal"], ours["desired_goal"]))
    theirs = {
        k: np.stack([r[2][k] for r in records]) for k in ("observation", "achieved_goal", "desired_goal")
    }
    err = {k: float(np.max(np.abs(np.asarray(ours[k], np.float64) - theirs[k]))) for k in theirs}
    per_entry = np.max(np.abs(np.asarray(ours["observation"], np.float64) - theirs["observation"]), axis=0)
    return {
        "states": len(records),
        "max_abs_error": err,
        "worst_observation_entry": int(np.argmax(per_entry)),
        "reward_mismatches": int(np.sum(rewards != np.array([r[3] for r in records]))),
        "success_mismatches": int(np.sum(success != np.array([r[4] for r in records]))),
    }


def _reset_samples_gym(task: TaskSpec, gym_env, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    obj, goal = [], []
    gym_env.reset(seed=seed)
    for _ in range(n):
        obs, _ = gym_env.reset()
        obj.append(obs["achieved_goal"][:2].copy())
        goal.append(obs["desired_goal"].copy())
    return np.array(obj), np.array(goal)


def section_reset(task: TaskSpec, gym_env, cfg: Config) -> dict[str, Any]:
    """KS tests of the reset distribution, PickAndPlace's in-the-air share, reset-state check."""
    env = envs.make(task.name, backend="mujoco", collision="original")
    g_obj, g_goal = _reset_samples_gym(task, gym_env, cfg.resets, cfg.seed + 20_000)
    keys = jax.random.split(jax.random.key(cfg.seed + 20_000), cfg.resets)
    states = jax.jit(jax.vmap(env.reset))(keys)
    o_obj = np.asarray(states.obs["achieved_goal"][:, :2], np.float64)
    o_goal = np.asarray(states.obs["desired_goal"], np.float64)
    ks: dict[str, float] = {}
    if task.has_object:
        for i, c in enumerate("xy"):
            ks[f"object_{c}"] = float(stats.ks_2samp(g_obj[:, i], o_obj[:, i]).pvalue)
    for i, c in enumerate("xy" if task.has_object else "xyz"):
        ks[f"goal_{c}"] = float(stats.ks_2samp(g_goal[:, i], o_goal[:, i]).pvalue)
    h = env.setup.height_offset
    if task.has_object:
        # Goal z is the table height (an atom: float64 in gymnasium, float32 here, so a KS test
        # over it would only see the rounding) plus, in PickAndPlace, a lift for half the goals.
        g_air, o_air = g_goal[:, 2] > h + 1e-6, o_goal[:, 2] > np.float32(h) + 1e-6
        if task.target_in_the_air:  # PickAndPlace
            ks["goal_lift"] = float(stats.ks_2samp(g_goal[g_air, 2] - h, o_goal[o_air, 2] - h).pvalue)
        table_z = np.concatenate([g_goal[~g_air, 2], o_goal[~o_air, 2]])
    else:
        g_air = o_air = np.ones(cfg.resets, bool)
    # Power check: the same test on our sample shifted by 1 and 3 cm (must reject the latter).
    probe, col = ("object_x", o_obj[:, 0]) if task.has_object else ("goal_x", o_goal[:, 0])
    ref = g_obj[:, 0] if task.has_object else g_goal[:, 0]
    out: dict[str, Any] = {
        "n": cfg.resets,
        "ks_p": ks,
        "min_ks_p": min(ks.values()),
        "power_probe": probe,
        "shifted_ks_p": {
            f"{d * 100:.0f}cm": float(stats.ks_2samp(ref, col + d).pvalue) for d in (0.01, 0.03)
        },
    }
    if task.has_object:
        out["goal_table_z_max_abs_diff"] = float(np.max(np.abs(table_z - h)))
    if task.has_object and task.target_in_the_air:
        k_g, k_o = int(g_air.sum()), int(o_air.sum())
        out["in_the_air"] = {
            "gym": k_g / cfg.resets,
            "ours": k_o / cfg.resets,
            "gym_ci": wilson_interval(k_g, cfg.resets),
            "ours_ci": wilson_interval(k_o, cfg.resets),
            "fisher_p": fisher_p(k_g, cfg.resets, k_o, cfg.resets),
        }
    # Reset state for a given object xy: gymnasium's state vs our backend's reset of the same xy
    # (the xy itself goes through float32, as our sampler produces it).
    u = gym_env.unwrapped
    diffs, xy_err = [], []
    adr = env.index.object_qpos_adr
    for i in range(5):
        gym_env.reset(seed=cfg.seed + 30_000 + i)
        theirs = get_state(u.model, u.data)
        xy = u.data.qpos[adr : adr + 2].copy() if task.has_object else np.zeros(2)
        physics, _ = env.physics.reset(jnp.asarray(xy, jnp.float32))
        ours = np.asarray(physics).view(np.float64)[: env.physics.state_size]
        mask = np.ones_like(ours, bool)
        if task.has_object:
            mask[1 + adr : 1 + adr + 2] = False  # state layout: time, qpos, ...
            xy_err.append(float(np.max(np.abs(ours[1 + adr : 1 + adr + 2] - theirs[1 + adr : 1 + adr + 2]))))
        diffs.append(float(np.max(np.abs(ours[mask] - theirs[mask]))))
    out["reset_state_max_abs_diff"] = max(diffs)
    out["reset_object_xy_float32_rounding"] = max(xy_err) if xy_err else 0.0
    return out


def _gym_dynamics_episodes(task: TaskSpec, gym_env, cfg: Config) -> dict[str, list[GymEpisode]]:
    random_eps = [
        run_gym_episode(gym_env, task, cfg.seed + 40_000 + i, random_policy(cfg.seed + 40_000 + i))
        for i in range(cfg.dyn_episodes)
    ]
    controller = GymnasiumController(task.name)
    scripted_eps = [
        run_gym_episode(gym_env, task, cfg.seed + 50_000 + i, controller, controller.reset)
        for i in range(cfg.dyn_episodes)
    ]
    return {"random": random_eps, "scripted": scripted_eps}


def _our_variants(task: TaskSpec, cfg: Config) -> list[Variant]:
    out = []
    for collision in ("original", "trimmed"):
        env = envs.make(task.name, backend="mujoco", collision=collision)
        out.append(Variant(f"mujoco-{collision}", env.physics, env.model, f"C MuJoCo, {collision} model"))
    out += trimming_variants(task)
    if "mjx" in cfg.backends:
        env = envs.make(task.name, backend="mjx", collision="trimmed")
        out.append(Variant("mjx-trimmed", env.physics, env.model, "MJX, trimmed model"))
    return out


def section_dynamics(task: TaskSpec, episodes: dict[str, list[GymEpisode]], cfg: Config) -> dict[str, Any]:
    """Per-step position error of each backend vs gymnasium under gymnasium's action sequences."""
    model_orig = envs.make(task.name, backend="mujoco", collision="original").model
    result: dict[str, Any] = {}
    for variant in _our_variants(task, cfg):
        log(f"{task.name}: dynamics replay on {variant.label}")
        replay = Replayer(variant)
        per_kind = {}
        for kind, eps in episodes.items():
            if variant.label.startswith("mjx"):
                eps = eps[: cfg.mjx_episodes]
            qpos, qvel = replay([e.state0 for e in eps], np.stack([e.actions for e in eps]))
            g_qpos = np.stack([e.qpos for e in eps])
            g_qvel = np.stack([e.qvel for e in eps])
            grip_o, obj_o = positions(model_orig, task, qpos)
            grip_g, obj_g = positions(model_orig, task, g_qpos)
            entry = {
                "episodes": len(eps),
                "grip": summarize(np.linalg.norm(grip_o - grip_g, axis=-1)),
                "state_max_abs_diff": float(
                    max(np.max(np.abs(qpos - g_qpos)), np.max(np.abs(qvel - g_qvel)))
                ),
            }
            if task.has_object:
                entry["object"] = summarize(np.linalg.norm(obj_o - obj_g, axis=-1))
            per_kind[kind] = entry
        result[variant.label] = {"description": variant.description, **per_kind}
    return result


def _stand_in(label: str) -> str | None:
    """Geoms the trimmed model replaces rather than drops (see envs/model.py edits 2 and 3)."""
    return {"robot0:base_link": "robot0:base_floor_box", "object0": "object0_collision"}.get(label)


def classify_pair(trimmed: mujoco.MjModel, pair: tuple[str, str]) -> str:
    """``kept``: both geoms still collide with each other in the trimmed model; ``replaced``:
    they do through a stand-in geom (base box, puck prism); ``dropped`` otherwise."""
    labels = {geom_label(trimmed, g): g for g in range(trimmed.ngeom)}

    def collide(a: str, b: str) -> bool:
        if a not in labels or b not in labels:
            return False
        ga, gb = labels[a], labels[b]
        ct, ca = trimmed.geom_contype, trimmed.geom_conaffinity
        return bool((ct[ga] & ca[gb]) or (ct[gb] & ca[ga]))

    a, b = pair
    if collide(a, b):
        return "kept"
    for a2, b2 in ((_stand_in(a) or a, b), (a, _stand_in(b) or b), (_stand_in(a) or a, _stand_in(b) or b)):
        if (a2, b2) != (a, b) and collide(a2, b2):
            return "replaced"
    return "dropped"


def section_contacts(task: TaskSpec, episodes: dict[str, list[GymEpisode]]) -> dict[str, Any]:
    """Contact census of gymnasium's original model, one sample per env step (the contacts of
    its last substep), with each pair's fate in the trimmed model."""
    trimmed = envs.make(task.name, backend="mujoco", collision="trimmed").model
    out: dict[str, Any] = {}
    for kind, eps in episodes.items():
        steps = sum(len(e.contacts) for e in eps)
        counts = Counter(p for e in eps for step in e.contacts for p in step)
        total = sum(counts.values())
        pairs = []
        for pair, n in counts.most_common():
            pairs.append({"pair": list(pair), "steps_frac": n / steps, "fate": classify_pair(trimmed, pair)})
        dropped = sum(counts[tuple(p["pair"])] for p in pairs if p["fate"] == "dropped")
        out[kind] = {
            "steps": steps,
            "contact_steps": total,
            "pairs": pairs,
            "dropped_frac_of_contact_steps": dropped / total if total else 0.0,
        }
    return out


def _success_stats(k_g: int, n_g: int, k_o: int, n_o: int) -> dict[str, Any]:
    ci_g, ci_o = wilson_interval(k_g, n_g), wilson_interval(k_o, n_o)
    p = fisher_p(k_g, n_g, k_o, n_o)
    return {
        "gym": k_g / n_g,
        "gym_ci": ci_g,
        "gym_n": n_g,
        "ours": k_o / n_o,
        "ours_ci": ci_o,
        "ours_n": n_o,
        "fisher_p": p,
        "equal_within_cis": bool(ci_g[0] <= ci_o[1] and ci_o[0] <= ci_g[1] and p >= 0.05),
    }


def section_scripted(task: TaskSpec, gym_env, cfg: Config) -> dict[str, Any]:
    """Scripted-controller success (final step) in gymnasium vs ours, independent and paired."""
    controller = GymnasiumController(task.name)
    log(f"{task.name}: scripted controller, {cfg.episodes} gymnasium episodes")
    gym_eps = [
        run_gym_episode(gym_env, task, cfg.seed + 60_000 + i, controller, controller.reset)
        for i in range(cfg.episodes)
    ]
    gym_success = np.array([e.success[-1] for e in gym_eps])
    policy = scripted_policy(task.name)
    out: dict[str, Any] = {}
    for backend in cfg.backends:
        env = envs.make(task.name, backend=backend, collision="trimmed")
        n = cfg.episodes if backend == "mujoco" else min(cfg.episodes, cfg.mjx_episodes)
        label = f"{backend}-trimmed"
        log(f"{task.name}: scripted controller, {n} episodes on {label}")
        run = jax.jit(jax.vmap(lambda s, env=env: _rollout_success(env, s, policy)))
        keys = jax.random.split(jax.random.key(cfg.seed + 60_000), n)
        ours = np.asarray(run(jax.jit(jax.vmap(env.reset))(keys)))
        # Paired: ours from gymnasium's own initial states (dynamics alone decide the outcome).
        starts = [env.reset_to(transfer(env.physics, env.model, e.state0), e.goal) for e in gym_eps[:n]]
        paired = np.asarray(run(jax.tree.map(lambda *xs: jnp.stack(xs), *starts)))
        g = gym_success[:n]
        entry = _success_stats(int(gym_success.sum()), len(gym_success), int(ours.sum()), n)
        entry["paired"] = {
            "n": n,
            "both": int(np.sum((g > 0) & (paired > 0))),
            "only_gym": int(np.sum((g > 0) & (paired == 0))),
            "only_ours": int(np.sum((g == 0) & (paired > 0))),
            "ours_success": float(paired.mean()),
        }
        entry["paired"]["mcnemar_p"] = mcnemar_p(entry["paired"]["only_gym"], entry["paired"]["only_ours"])
        out[label] = entry
    return out


def _rollout_success(env: FetchEnv, state: Any, policy: Any) -> jax.Array:
    """Final-step success of one scripted episode (for vmap)."""
    _, _, success = rollout(env, state, policy, env.max_episode_steps)
    return success[-1]


def run_task(task_name: str, cfg: Config) -> dict[str, Any]:
    """All requested sections for one task."""
    task = TASKS[task_name]
    gym_env = make_gym(task_name)
    report: dict[str, Any] = {"task": task_name}
    t0 = time.time()
    if "constants" in cfg.sections:
        log(f"{task_name}: constants")
        report["constants"] = section_constants(task, gym_env)
    if "obs" in cfg.sections:
        log(f"{task_name}: obs parity on {cfg.obs_states} states")
        report["obs"] = section_obs(task, gym_env, cfg)
    if "reset" in cfg.sections:
        log(f"{task_name}: reset distribution, {cfg.resets} resets per side")
        report["reset"] = section_reset(task, gym_env, cfg)
    if "dynamics" in cfg.sections or "contacts" in cfg.sections:
        log(f"{task_name}: {cfg.dyn_episodes} random + {cfg.dyn_episodes} scripted gymnasium episodes")
        episodes = _gym_dynamics_episodes(task, gym_env, cfg)
        if "dynamics" in cfg.sections:
            report["dynamics"] = section_dynamics(task, episodes, cfg)
        if "contacts" in cfg.sections:
            report["contacts"] = section_contacts(task, episodes)
    if "scripted" in cfg.sections:
        report["scripted"] = section_scripted(task, gym_env, cfg)
    report["seconds"] = time.time() - t0
    gym_env.close()
    return report


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mjx_vcf.experiments.parity.suite", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("task", help="task name (FetchPush, ...), a comma list of them, or 'all'")
    parser.add_argument("--episodes", type=int, default=Config.episodes, help="scripted episodes per side")
    parser.add_argument("--resets", type=int, default=Config.resets, help="resets per side")
    parser.add_argument("--obs-states", type=int, default=Config.obs_states)
    parser.add_argument(
        "--dyn-episodes", type=int, default=Config.dyn_episodes, help="dynamics episodes per action kind"
    )
    parser.add_argument("--backends", default="mujoco", help="comma list of 'mujoco', 'mjx'")
    parser.add_argument(
        "--mjx-episodes",
        type=int,
        default=None,
        help="episode cap for MJX (default: 2 on CPU, --episodes on GPU)",
    )
    parser.add_argument("--sections", default=",".join(Config.sections), help="comma list of sections")
    parser.add_argument(
        "--contacts", action="store_true", help="only the contact census (= --sections contacts)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the full report as JSON here")
    parser.add_argument("--markdown", action="store_true", help="print markdown tables")
    args = parser.parse_args(argv)

    names = list(TASKS) if args.task == "all" else args.task.split(",")
    tasks = [t[:-3] if t.endswith("-v4") else t for t in names]
    for t in tasks:
        if t not in TASKS:
            parser.error(f"unknown task {t!r}; valid: all, {', '.join(TASKS)}")
    backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    for b in backends:
        if b not in ("mujoco", "mjx"):
            parser.error(f"unknown backend {b!r}")
    mjx_episodes = args.mjx_episodes
    if mjx_episodes is None:
        mjx_episodes = args.episodes if jax.default_backend() != "cpu" else 2
    cfg = Config(
        episodes=args.episodes,
        resets=args.resets,
        obs_states=args.obs_states,
        dyn_episodes=args.dyn_episodes,
        mjx_episodes=mjx_episodes,
        backends=backends,
        seed=args.seed,
        sections=("contacts",) if args.contacts else tuple(s.strip() for s in args.sections.split(",")),
    )
    log(f"JAX backend {jax.default_backend()}; tasks {', '.join(tasks)}; {cfg}")
    reports = []
    for t in tasks:
        r = run_task(t, cfg)
        reports.append(r)
        print(format_report(r, markdown=args.markdown), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"config": dataclasses.asdict(cfg), "device": jax.default_backend(), "reports": reports},
                f,
                indent=1,
            )
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
