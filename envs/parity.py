"""Parity suite: our Fetch envs against the real gymnasium-robotics ``Fetch*-v4`` envs.

``python -m envs.parity FetchPush`` (or ``all``) prints, per task:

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

gymnasium is never re-implemented here: its side is always ``gym.make(...)`` stepped through its
public API, and its ``MjData`` is only read. Our side goes through :class:`envs.base.FetchEnv`
and the physics backends; the only simulation code written here is the scan that replays an
action sequence through a backend's ``step``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy import stats

import envs
from envs.base import FetchEnv
from envs.model import (
    _named,
    _puck_prism_vertices,
    build_spec,
    env_setup_snapshot,
    model_index,
    reset_mocap_welds,
)
from envs.physics import MjxPhysics, MujocoPhysics, Sensors, host_sensors
from envs.scripted import GymnasiumController, rollout, scripted_policy
from envs.tasks import TASKS, TaskSpec

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def log(msg: str) -> None:
    """Progress line on stderr (the report itself goes to stdout)."""
    print(f"[parity {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# gymnasium side
# --------------------------------------------------------------------------------------------


def make_gym(task: str):
    """The real gymnasium-robotics env (``gym.make``, all default wrappers)."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(TASKS[task].gym_id)


def get_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The float64 integration state (qpos, qvel, warmstart, mocap, ctrl, time, ...)."""
    out = np.empty(mujoco.mj_stateSize(model, _STATE))
    mujoco.mj_getState(model, data, out, _STATE)
    return out


@dataclasses.dataclass
class GymEpisode:
    """One gymnasium episode: its start, the actions taken and what gymnasium reported."""

    state0: np.ndarray  # integration state right after reset
    goal: np.ndarray  # [3]
    actions: np.ndarray  # [T, 4]
    qpos: np.ndarray  # [T, nq] after each step
    qvel: np.ndarray  # [T, nv]
    success: np.ndarray  # [T] info["is_success"]
    contacts: list[list[tuple[str, str]]]  # per step: geom pairs in contact
    obs_pairs: list[tuple[np.ndarray, tuple[np.ndarray, ...], dict[str, np.ndarray], float, float]]


def geom_label(model: mujoco.MjModel, g: int) -> str:
    """Geom name, or ``<body>`` for unnamed geoms (the Fetch tables are unnamed in some XMLs)."""
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    return name or f"<{mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g])}>"


def contact_pairs(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[str, str]]:
    """Distinct geom pairs with an active contact in ``data`` (sorted labels)."""
    pairs = set()
    for i in range(data.ncon):
        c = data.contact[i]
        pairs.add(tuple(sorted((geom_label(model, c.geom1), geom_label(model, c.geom2)))))
    return sorted(pairs)


def run_gym_episode(
    gym_env,
    task: TaskSpec,
    seed: int,
    policy: Callable[[dict[str, np.ndarray]], np.ndarray],
    reset_policy: Callable[[dict[str, np.ndarray]], None] | None = None,
    record_obs: bool = False,
) -> GymEpisode:
    """Reset gymnasium with ``seed`` and step it 50 times with ``policy(obs)``.

    With ``record_obs`` every visited state's gymnasium obs/reward/success is kept together with
    our :class:`Sensors` readings of the same ``MjData`` (for the obs section).
    """
    u = gym_env.unwrapped
    model, data = u.model, u.data
    index = model_index(model, task)
    obs, _ = gym_env.reset(seed=seed)
    if reset_policy is not None:
        reset_policy(obs)
    state0 = get_state(model, data)
    goal = u.goal.copy()
    actions, qpos, qvel, success, contacts, obs_pairs = [], [], [], [], [], []

    def record(o, reward, is_success):
        if record_obs:
            sensors = host_sensors(model, index, task.has_object, data)
            obs_pairs.append(
                (u.goal.copy(), sensors, {k: v.copy() for k, v in o.items()}, reward, is_success)
            )

    record(
        obs,
        float(u.compute_reward(obs["achieved_goal"], u.goal, {})),
        float(u._is_success(obs["achieved_goal"], u.goal)),
    )
    for _ in range(task.max_episode_steps):
        action = np.asarray(policy(obs), dtype=np.float32)
        obs, reward, _, _, info = gym_env.step(action)
        actions.append(action)
        qpos.append(data.qpos.copy())
        qvel.append(data.qvel.copy())
        success.append(float(info["is_success"]))
        contacts.append(contact_pairs(model, data))
        record(obs, float(reward), float(info["is_success"]))
    return GymEpisode(
        state0,
        goal,
        np.array(actions),
        np.array(qpos),
        np.array(qvel),
        np.array(success),
        contacts,
        obs_pairs,
    )


def random_policy(seed: int) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """Uniform actions in float32, the dtype of gymnasium's Fetch action space (and of ours)."""
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, size=4).astype(np.float32)


# --------------------------------------------------------------------------------------------
# our side: envs, model variants, replay
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variant:
    """A physics backend to compare against gymnasium, with a label."""

    label: str
    physics: Any  # MujocoPhysics or MjxPhysics
    model: mujoco.MjModel
    description: str


def _variant_from_spec(task: TaskSpec, label: str, spec: mujoco.MjSpec, description: str) -> Variant:
    """A C-MuJoCo backend on an edited spec, built exactly as envs.model builds its models."""
    model = spec.compile()
    reset_mocap_welds(model)
    physics = MujocoPhysics(model, task, model_index(model, task), env_setup_snapshot(model, task))
    return Variant(label, physics, model, description)


def trimming_variants(task: TaskSpec) -> list[Variant]:
    """Models between the original and the trimmed one, to measure what each edit costs.

    * ``original-no-base-contact``: the original model with only the base mesh's collisions off
      (what dropping the base-floor contact alone does);
    * ``trimmed-no-base-box``: edit 1 alone (robot meshes visual-only, no base-floor contact);
    * ``trimmed-box-margin0``: the trimmed model with the base box's margin 0 instead of the base
      mesh's 1 mm (as envs/model.py built it before the fix: such a box touches the floor only
      once the base has sunk into it);
    * Slide ``trimmed-cylinder``: edits 1+2 only (the original cylinder puck, 1 mm finger margins);
    * Slide ``trimmed-finger-margin``: the prism, but the fingers keep their 1 mm margin (C MuJoCo
      only: MJX has no margin for box-mesh pairs), to split edit 3's cost into its two parts;
    * Slide ``trimmed-prism64``: edit 3 with a 64-sided prism instead of 16 sides.
    """
    fingers = ("robot0:r_gripper_finger_link", "robot0:l_gripper_finger_link")

    def variant(
        label: str, description: str, collision: str, edit: Callable[[mujoco.MjSpec], None]
    ) -> Variant:
        spec = build_spec(task, collision)
        edit(spec)
        return _variant_from_spec(task, f"mujoco-{label}", spec, description)

    def set_attrs(*names: str, **attrs: Any) -> Callable[[mujoco.MjSpec], None]:
        def edit(spec: mujoco.MjSpec) -> None:
            for name in names:
                for k, v in attrs.items():
                    setattr(_named(spec.geoms, name), k, v)

        return edit

    out = [
        variant(
            "original-no-base-contact",
            "original, base mesh not colliding",
            "original",
            set_attrs("robot0:base_link", contype=0, conaffinity=0),
        ),
        variant(
            "trimmed-no-base-box",
            "edit 1 only: no base-floor contact",
            "trimmed",
            set_attrs("robot0:base_floor_box", contype=0),
        ),
        variant(
            "trimmed-box-margin0",
            "trimmed, base box margin 0",
            "trimmed",
            set_attrs("robot0:base_floor_box", margin=0.0),
        ),
    ]
    if task.name == "FetchSlide":

        def cylinder(spec: mujoco.MjSpec) -> None:
            set_attrs("object0", contype=1, conaffinity=1)(spec)
            set_attrs("object0_collision", contype=0, conaffinity=0)(spec)
            set_attrs(*fingers, margin=0.001)(spec)

        def prism64(spec: mujoco.MjSpec) -> None:
            puck = _named(spec.geoms, "object0")
            verts = _puck_prism_vertices(float(puck.size[0]), float(puck.size[1]), 64)
            _named(spec.meshes, "object0_prism").uservert = verts.ravel().tolist()

        out += [
            variant("trimmed-cylinder", "edits 1+2: puck stays a cylinder", "trimmed", cylinder),
            variant(
                "trimmed-finger-margin",
                "trimmed, 1 mm finger margins",
                "trimmed",
                set_attrs(*fingers, margin=0.001),
            ),
            variant("trimmed-prism64", "edit 3 with a 64-sided prism", "trimmed", prism64),
        ]
    return out


def transfer(physics: Any, model: mujoco.MjModel, state: np.ndarray) -> Any:
    """A backend physics value holding gymnasium's integration ``state`` (taken right after a
    reset, where gymnasium's data has just had a forward pass, so ours gets one too)."""
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state, _STATE)
    mujoco.mj_forward(model, data)
    return physics.from_mjdata(data)


class Replayer:
    """Open-loop replay of action sequences through a backend's ``step``, batched and jitted.

    Returns per-step qpos/qvel (float64 on the host): positions are then computed from them by
    the same forward kinematics on both sides, so identical states give exactly zero error.
    """

    def __init__(self, variant: Variant):
        self.variant = variant
        phys = variant.physics
        is_mjx = isinstance(phys, MjxPhysics)

        def one(p0, actions):
            def body(p, a):
                p, _ = phys.step(p, a)
                return p, ((p.qpos, p.qvel) if is_mjx else p)

            return jax.lax.scan(body, p0, actions)[1]

        self._run = jax.jit(jax.vmap(one))
        self._is_mjx = is_mjx

    def __call__(self, states: Sequence[np.ndarray], actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = self.variant
        p0 = [transfer(v.physics, v.model, s) for s in states]
        p0 = jax.tree.map(lambda *xs: jnp.stack(xs), *p0)
        out = self._run(p0, jnp.asarray(actions, jnp.float32))
        if self._is_mjx:
            qpos, qvel = (np.asarray(x, np.float64) for x in out)
            return qpos, qvel
        bits = np.asarray(out)
        full = bits.reshape(-1, bits.shape[-1]).view(np.float64)
        data = mujoco.MjData(v.model)
        qpos, qvel = [], []
        for row in full:
            mujoco.mj_setState(v.model, data, row[: v.physics.state_size], _STATE)
            qpos.append(data.qpos.copy())
            qvel.append(data.qvel.copy())
        lead = bits.shape[:-1]
        return np.array(qpos).reshape(*lead, -1), np.array(qvel).reshape(*lead, -1)


def positions(model: mujoco.MjModel, task: TaskSpec, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grip-site and object-site positions [..., 3] of qpos [..., nq] by forward kinematics."""
    idx = model_index(model, task)
    data = mujoco.MjData(model)
    flat = qpos.reshape(-1, qpos.shape[-1])
    grip, obj = np.empty((len(flat), 3)), np.zeros((len(flat), 3))
    for i, q in enumerate(flat):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        grip[i] = data.site_xpos[idx.grip_site]
        if task.has_object:
            obj[i] = data.site_xpos[idx.object_site]
    return grip.reshape(*qpos.shape[:-1], 3), obj.reshape(*qpos.shape[:-1], 3)


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95% interval of a binomial proportion (sane at 0 and n successes)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def fisher_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact test of equal success proportions."""
    return float(stats.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]]).pvalue)


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Exact McNemar test on the discordant pairs of a paired comparison."""
    n = only_a + only_b
    return 1.0 if n == 0 else float(stats.binomtest(only_a, n, 0.5).pvalue)


def summarize(err: np.ndarray) -> dict[str, float]:
    """Median / 95th percentile / max of an error array and the mean of its last step."""
    return {
        "median": float(np.median(err)),
        "p95": float(np.percentile(err, 95)),
        "max": float(np.max(err)),
        "final_mean": float(np.mean(err[:, -1])),
    }


# --------------------------------------------------------------------------------------------
# the sections
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# printing
# --------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    if x == 0:
        return "0"
    return f"{x:.2e}" if abs(x) < 1e-3 or abs(x) >= 1e4 else f"{x:.4f}"


def _mm(x: float) -> str:
    return f"{x * 1000:.3f}" if x >= 1e-6 or x == 0 else f"{x * 1000:.1e}"


def format_report(r: dict[str, Any], markdown: bool = False) -> str:
    """Human-readable report (plain text or markdown tables)."""
    lines: list[str] = []
    h = (lambda s: f"### {s}") if markdown else (lambda s: f"== {s} ==")

    def table(header: list[str], rows: list[list[str]]) -> None:
        if markdown:
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "---|" * len(header))
            lines.extend("| " + " | ".join(row) + " |" for row in rows)
        else:
            widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
            for row in [header, *rows]:
                lines.append("  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)))
        lines.append("")

    lines.append(("## " if markdown else "#### ") + f"{r['task']}  ({r['seconds']:.0f} s)")
    lines.append("")
    if "constants" in r:
        c = r["constants"]
        lines.append(h("constants"))
        lines.append(f"TaskSpec fields that differ from gymnasium: {c['mismatched_fields'] or 'none'}")
        lines.append(
            "env-setup snapshot vs gymnasium, max |diff|: original "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in c["snapshot_original_max_abs_diff"].items())
            + "; trimmed "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in c["snapshot_trimmed_max_abs_diff"].items())
        )
        lines.append("")
    if "obs" in r:
        o = r["obs"]
        lines.append(h("observation"))
        lines.append(
            f"{o['states']} states: max |ours - gym| "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in o["max_abs_error"].items())
            + f" (worst entry {o['worst_observation_entry']}); reward mismatches {o['reward_mismatches']}, "
            f"is_success mismatches {o['success_mismatches']}"
        )
        lines.append("")
    if "reset" in r:
        s = r["reset"]
        lines.append(h("reset distribution"))
        table(["coordinate", "KS p"], [[k, _fmt(v)] for k, v in s["ks_p"].items()])
        lines.append(
            f"power check, our {s['power_probe']} shifted: "
            + ", ".join(f"by {k} -> KS p = {_fmt(p)}" for k, p in s["shifted_ks_p"].items())
        )
        if "goal_table_z_max_abs_diff" in s:
            lines.append(
                f"goal z on the table: max |z - height_offset| {_fmt(s['goal_table_z_max_abs_diff'])}"
            )
        if "in_the_air" in s:
            a = s["in_the_air"]
            lines.append(
                f"in-the-air goals: gym {a['gym']:.3f} [{a['gym_ci'][0]:.3f}, {a['gym_ci'][1]:.3f}], "
                f"ours {a['ours']:.3f} [{a['ours_ci'][0]:.3f}, {a['ours_ci'][1]:.3f}], Fisher p = {_fmt(a['fisher_p'])}"
            )
        lines.append(
            f"reset state for gymnasium's object xy: max |diff| {_fmt(s['reset_state_max_abs_diff'])} "
            f"(object xy float32 rounding {_fmt(s['reset_object_xy_float32_rounding'])})"
        )
        lines.append("")
    if "dynamics" in r:
        lines.append(h("dynamics vs gymnasium (per-step position error, mm)"))
        rows = []
        for label, d in r["dynamics"].items():
            for kind in ("random", "scripted"):
                e = d[kind]
                row = [label, kind, str(e["episodes"])]
                for part in ("grip", "object"):
                    if part in e:
                        row += [_mm(e[part]["median"]), _mm(e[part]["max"]), _mm(e[part]["final_mean"])]
                    else:
                        row += ["-", "-", "-"]
                row.append(_fmt(e["state_max_abs_diff"]))
                rows.append(row)
        table(
            [
                "backend",
                "actions",
                "eps",
                "grip median",
                "grip max",
                "grip final mean",
                "object median",
                "object max",
                "object final mean",
                "max abs qpos,qvel diff",
            ],
            rows,
        )
    if "contacts" in r:
        lines.append(h("contact census (gymnasium original model, fraction of steps)"))
        for kind, c in r["contacts"].items():
            lines.append(
                f"{kind}: {c['steps']} steps, {c['contact_steps']} pair-steps, dropped by trimming: "
                f"{c['dropped_frac_of_contact_steps']:.3f}"
            )
            table(
                ["pair", "steps frac", "in trimmed"],
                [[" / ".join(p["pair"]), f"{p['steps_frac']:.3f}", p["fate"]] for p in c["pairs"][:12]],
            )
    if "scripted" in r:
        lines.append(h("scripted controller success (final step)"))
        rows = []
        for label, s in r["scripted"].items():
            pr = s["paired"]
            rows.append(
                [
                    label,
                    f"{s['gym']:.3f} [{s['gym_ci'][0]:.3f}, {s['gym_ci'][1]:.3f}] n={s['gym_n']}",
                    f"{s['ours']:.3f} [{s['ours_ci'][0]:.3f}, {s['ours_ci'][1]:.3f}] n={s['ours_n']}",
                    _fmt(s["fisher_p"]),
                    "yes" if s["equal_within_cis"] else "NO",
                    f"{pr['ours_success']:.3f} (both {pr['both']}, only gym {pr['only_gym']}, "
                    f"only ours {pr['only_ours']}; McNemar p {_fmt(pr['mcnemar_p'])})",
                ]
            )
        table(["backend", "gym", "ours", "Fisher p", "equal", "paired (gym's initial states)"], rows)
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs.parity", description=__doc__.split("\n\n")[0])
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
