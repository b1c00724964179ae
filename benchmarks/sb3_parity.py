"""Parity through a third-party learner: sb3-contrib TQC + SB3 HerReplayBuffer with rl-zoo's
hyperparameters, trained on gymnasium-robotics' ``Fetch*-v4`` ("gym") and on ours
(``mjx_vcf/Fetch*-v4``: C-MuJoCo backend, trimmed collision model; "ours") with the same seeds
and budget. Writes one result file per (env, seed), resumable, then a summary and an overlay plot.

    # the full run (zoo FetchPush: ~1.2 s per step on a 2-core CPU, so days there; use real cores):
    python benchmarks/sb3_parity.py --task FetchPush --steps 200000 --seeds 0,1,2 --envs gym,ours
    # short-horizon runs that fit a shared 2-core CPU (see docs/gymnasium.md):
    nice -n 10 python benchmarks/sb3_parity.py --task FetchReach --steps 5000 --seeds 0,1,2 --eval-every 500
    nice -n 10 python benchmarks/sb3_parity.py --task FetchPush --steps 6000 --seeds 0 \
        --batch-size 256 --net-arch 256,256 --eval-every 1000
    # the report again from stored results (same --task/--steps/--seeds):
    python benchmarks/sb3_parity.py --task FetchReach --steps 5000 --seeds 0,1,2 --report-only

Needs the ``sb3`` extra (``pip install torch==2.13.0`` then ``pip install -e '.[sb3]'``).

Hyperparameters: rl-baselines3-zoo ``hyperparams/tqc.yml``. FetchPush: the ``FetchPush-v1``
entry (``&her-defaults``; the zoo has no separate v4 entry): MultiInputPolicy, batch 2048, gamma
0.95, lr 1e-3, tau 0.05, HerReplayBuffer(future, n_sampled_goal=4), net_arch [512, 512, 512],
n_critics 2, the rest TQC's defaults (learning_starts 100, train_freq 1, gradient_steps 1,
ent_coef auto, top_quantiles_to_drop_per_net 2). FetchReach: ``FetchReach-v1`` (batch 256, gamma
0.95, lr 1e-3, learning_starts 1000, net_arch [64, 64], n_critics 1) without its
``normalize: True``: VecNormalize would also have to be applied, with frozen statistics, to the
evaluation env, and it is the same for both envs either way. ``buffer_size`` is the zoo's 1e6
capped at the run's length: a buffer that never fills behaves identically and costs less memory.
``--batch-size``/``--net-arch`` override the zoo (recorded as ``zoo_hyperparameters: false``).

Evaluation: every ``--eval-every`` steps (and at the end), ``--eval-episodes`` deterministic
episodes on a separate env of the same kind, seeded 10_000 + k for episode k; success is
``info["is_success"]`` at the last step (gymnasium-robotics' convention). A run's final success is
the mean over its last ``--final-evals`` evaluations. The summary reports ours - gym with two 95%
intervals. The one to quote for learner parity is across training seeds (Welch t). It needs >= 2
seeds per env and some spread, and is None otherwise. The other is a bootstrap over the
evaluation initial states: every training seed is evaluated on the same ``--eval-episodes``
states, so those are the independent samples, not seeds x evals x episodes. It is conditional on
the trained policies and says how much the finite eval set alone leaves open.

Resuming: a finished (env, seed) file is skipped when its config matches. An unfinished run
restarts from its last checkpoint (model + replay buffer, every ``--checkpoint-every`` steps,
under ``--ckpt-dir``); that continuation starts a fresh episode, so it is not bit-identical to an
uninterrupted run.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np

KINDS = ("gym", "ours")
ENV_KWARGS: dict[str, dict[str, Any]] = {"gym": {}, "ours": {"backend": "mujoco", "collision": "trimmed"}}
EVAL_SEED0 = 10_000

_HER = {"goal_selection_strategy": "future", "n_sampled_goal": 4}
# rl-baselines3-zoo hyperparams/tqc.yml: FetchPush-v1 (&her-defaults) and FetchReach-v1.
ZOO_TQC: dict[str, dict[str, Any]] = {
    "FetchPush": {
        "buffer_size": 1_000_000,
        "batch_size": 2048,
        "gamma": 0.95,
        "learning_rate": 1e-3,
        "tau": 0.05,
        "replay_buffer_kwargs": _HER,
        "policy_kwargs": {"net_arch": [512, 512, 512], "n_critics": 2},
    },
    # The zoo entry also sets normalize: True (VecNormalize); left out here, see the docstring.
    "FetchReach": {
        "buffer_size": 1_000_000,
        "ent_coef": "auto",
        "batch_size": 256,
        "gamma": 0.95,
        "learning_rate": 1e-3,
        "learning_starts": 1000,
        "replay_buffer_kwargs": _HER,
        "policy_kwargs": {"net_arch": [64, 64], "n_critics": 1},
    },
}


# What of the zoo entry is not applied (said in the plot's title and the summary).
ZOO_OMITTED = {"FetchReach": "no VecNormalize"}


def env_id(kind: str, task: str) -> str:
    return f"{task}-v4" if kind == "gym" else f"mjx_vcf/{task}-v4"


def env_label(kind: str, task: str) -> str:
    if kind == "gym":
        return f"gymnasium-robotics {task}-v4"
    return f"mjx_vcf/{task}-v4 (mujoco backend, trimmed model)"


def make_env(kind: str, task: str):
    """A fresh single env of ``kind`` ("gym" or "ours"), built through gymnasium.make as any user
    would (TimeLimit(50) and gymnasium's wrappers included)."""
    import gymnasium as gym

    if kind == "gym":
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    else:
        import envs

        gym.register_envs(envs)
    return gym.make(env_id(kind, task), **ENV_KWARGS[kind])


def run_config(args: argparse.Namespace) -> dict[str, Any]:
    """Everything that must match for a stored result to count as this run."""
    hp = json.loads(json.dumps(ZOO_TQC[args.task]))
    hp["buffer_size"] = min(hp["buffer_size"], args.steps)
    if args.batch_size:
        hp["batch_size"] = args.batch_size
    if args.net_arch:
        hp["policy_kwargs"]["net_arch"] = [int(x) for x in args.net_arch.split(",")]
    return {
        "task": args.task,
        "steps": args.steps,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "hyperparameters": hp,
        "zoo_hyperparameters": args.batch_size is None and args.net_arch is None,
    }


def evaluate(model, env, episodes: int) -> tuple[float, float, list[int]]:
    """Deterministic-policy success rate and mean return over seeded episodes."""
    successes, returns = [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED0 + k)
        done, ret, info = False, 0.0, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += float(reward)
            done = terminated or truncated
        successes.append(int(info["is_success"]))
        returns.append(ret)
    return float(np.mean(successes)), float(np.mean(returns)), successes


def run_name(args: argparse.Namespace) -> str:
    return f"sb3_tqc_{args.task.lower()}_{args.steps}"


def result_path(args: argparse.Namespace, kind: str, seed: int) -> str:
    return os.path.join(args.out, f"{run_name(args)}_{kind}_seed{seed}.json")


def stored_result(args: argparse.Namespace, kind: str, seed: int) -> dict[str, Any] | None:
    """The (env, seed) result file of this budget, finished or not; None when there is none."""
    path = result_path(args, kind, seed)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def train_one(args: argparse.Namespace, kind: str, seed: int) -> dict[str, Any]:
    """Train (or resume) one (env, seed) and write its result file; returns the result."""
    import torch
    from sb3_contrib import TQC
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(args.threads)
    config = run_config(args)
    path = result_path(args, kind, seed)
    ckpt = os.path.join(args.ckpt_dir, f"{run_name(args)}_{kind}_seed{seed}")
    hp = config["hyperparameters"]
    env, eval_env = make_env(kind, args.task), make_env(kind, args.task)

    result: dict[str, Any] = {
        "command": " ".join(sys.argv),
        "env": kind,
        "env_id": env_id(kind, args.task),
        "env_kwargs": ENV_KWARGS[kind],
        "seed": seed,
        "config": config,
        "curve": [],
        "train_episodes": [],
        "wall_s": 0.0,
        "finished": False,
    }
    model = None
    stored = stored_result(args, kind, seed) if os.path.exists(ckpt + ".zip") else None
    if stored is not None and stored["config"] == config:
        result = stored
        model = TQC.load(ckpt + ".zip", env=env, device="cpu")
        model.load_replay_buffer(ckpt + "_buffer.pkl")
        at = model.num_timesteps
        # Drop what was logged after the checkpoint: those steps are trained again.
        result["curve"] = [c for c in result["curve"] if c["step"] <= at]
        result["train_episodes"] = [e for e in result["train_episodes"] if e[0] <= at]
        print(f"[{kind} seed {seed}] resuming at step {at}", flush=True)
    if model is None:
        model = TQC(
            "MultiInputPolicy",
            env,
            replay_buffer_class=HerReplayBuffer,
            seed=seed,
            device="cpu",
            verbose=0,
            **copy.deepcopy(hp),  # SB3 adds keys to policy_kwargs in place
        )

    def save(finished: bool) -> None:
        result["finished"] = finished
        os.makedirs(args.out, exist_ok=True)
        with open(path + ".tmp", "w") as f:
            json.dump(result, f, indent=1)
        os.replace(path + ".tmp", path)

    class Progress(BaseCallback):
        """Training-episode successes, periodic evaluation, checkpoints."""

        def __init__(self) -> None:
            super().__init__()
            self.t0 = time.perf_counter()
            self.wall0 = result["wall_s"]

        def _on_step(self) -> bool:
            step = self.num_timesteps
            for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
                if done:
                    result["train_episodes"].append([step, int(info["is_success"])])
            if step % args.eval_every == 0 or step == args.steps:
                success, ret, outcomes = evaluate(self.model, eval_env, args.eval_episodes)
                result["wall_s"] = self.wall0 + time.perf_counter() - self.t0
                result["curve"].append(
                    {"step": step, "success": success, "return": ret, "episodes": outcomes}
                )
                recent = [s for _, s in result["train_episodes"][-100:]]
                print(
                    f"[{kind} seed {seed}] step {step:>7}  eval success {success:.2f}  return {ret:6.1f}  "
                    f"train success(100) {np.mean(recent) if recent else 0:.2f}  "
                    f"{result['wall_s'] / 60:.1f} min",
                    flush=True,
                )
                save(finished=False)
            if args.checkpoint_every and step % args.checkpoint_every == 0 and step < args.steps:
                os.makedirs(args.ckpt_dir, exist_ok=True)
                self.model.save(ckpt + ".zip")
                self.model.save_replay_buffer(ckpt + "_buffer.pkl")
            return True

    remaining = args.steps - model.num_timesteps
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=Progress(), reset_num_timesteps=False)
    save(finished=True)
    for suffix in (".zip", "_buffer.pkl"):
        if os.path.exists(ckpt + suffix):
            os.remove(ckpt + suffix)
    env.close()
    eval_env.close()
    return result


# -- report ------------------------------------------------------------------------------------


def welch_interval(a: list[float], b: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """CI of mean(a) - mean(b) by Welch's t. None with fewer than 2 values on either side, or with
    no spread at all (then there is nothing to scale an interval by, and [d, d] would mislead)."""
    from scipy import stats

    if len(a) < 2 or len(b) < 2:
        return None
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    if va + vb == 0.0:
        return None
    diff = float(np.mean(a) - np.mean(b))
    se = float(np.sqrt(va + vb))
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    half = float(stats.t.ppf(0.5 + level / 2, dof)) * se
    return diff - half, diff + half


def bootstrap_interval(
    a: np.ndarray, b: np.ndarray, level: float = 0.95, n: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap CI of mean(a) - mean(b), resampling each side independently."""
    rng = np.random.default_rng(seed)
    da = rng.choice(a, (n, a.size)).mean(1)
    db = rng.choice(b, (n, b.size)).mean(1)
    lo, hi = np.quantile(da - db, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def per_state_success(runs: list[dict[str, Any]], final_evals: int) -> np.ndarray:
    """Success of each evaluation initial state (eval seed k), averaged over a kind's training seeds
    and final evaluations: every training seed is evaluated on the same ``eval_episodes`` states,
    so those, not seeds x evals x episodes, are the independent samples of the eval set."""
    outcomes = np.array([[c["episodes"] for c in r["curve"][-final_evals:]] for r in runs], float)
    return outcomes.mean(axis=(0, 1))


def report(args: argparse.Namespace, kinds: list[str], seeds: list[int]) -> dict[str, Any]:
    """Summary JSON + overlay plot from whatever (env, seed) results exist for this budget."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in kinds}
    for kind in kinds:
        for seed in seeds:
            r = stored_result(args, kind, seed)
            if r is not None and r["finished"]:
                runs[kind].append(r)
    summary: dict[str, Any] = {
        "command": " ".join(sys.argv),
        "task": args.task,
        "zoo_omitted": ZOO_OMITTED.get(args.task),
        "steps": args.steps,
        "final_evals": args.final_evals,
        "envs": {},
    }
    finals: dict[str, list[float]] = {}
    states: dict[str, np.ndarray] = {}
    for kind, rs in runs.items():
        finals[kind] = [float(np.mean([c["success"] for c in r["curve"][-args.final_evals :]])) for r in rs]
        states[kind] = per_state_success(rs, args.final_evals) if rs else np.zeros(0)
        summary["envs"][kind] = {
            "label": env_label(kind, args.task),
            "seeds": [r["seed"] for r in rs],
            "final_success_per_seed": finals[kind],
            "final_success_mean": float(np.mean(finals[kind])) if rs else None,
            "eval_states": int(states[kind].size),
            "eval_states_ever_solved": int(np.count_nonzero(states[kind])),
            "wall_s_per_seed": [r["wall_s"] for r in rs],
            "config": rs[0]["config"] if rs else None,
        }
    if runs.get("gym") and runs.get("ours"):
        summary["difference_ours_minus_gym"] = {
            "final_success": float(np.mean(finals["ours"]) - np.mean(finals["gym"])),
            # The one to quote for learner parity; None below 2 seeds per env or with no spread.
            "ci95_across_seeds_welch": welch_interval(finals["ours"], finals["gym"]),
            # Conditional on the trained policies: what the finite eval set alone leaves open.
            "ci95_over_eval_states_bootstrap": bootstrap_interval(states["ours"], states["gym"]),
        }

    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = {"gym": "tab:blue", "ours": "tab:orange"}
    for kind, rs in runs.items():
        if not rs:
            continue
        steps = np.array([c["step"] for c in rs[0]["curve"]])
        curves = np.array([[c["success"] for c in r["curve"]][: len(steps)] for r in rs])
        for c in curves:
            ax.plot(steps, c, color=colours[kind], alpha=0.25, linewidth=0.8)
        label = f"{env_label(kind, args.task)} (n={len(rs)})"
        ax.plot(steps, curves.mean(0), color=colours[kind], linewidth=2, label=label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"eval success ({args.eval_episodes} deterministic episodes)")
    configs = [e["config"] for e in summary["envs"].values() if e["config"]]
    zoo = "rl-zoo" if configs and all(c["zoo_hyperparameters"] for c in configs) else "modified rl-zoo"
    omitted = f", {ZOO_OMITTED[args.task]}" if args.task in ZOO_OMITTED else ""
    title = f"TQC+HER on {args.task} ({zoo} hyperparameters{omitted}), {args.steps:,} steps"
    if "difference_ours_minus_gym" in summary:
        d = summary["difference_ours_minus_gym"]
        ci = d["ci95_across_seeds_welch"] or d["ci95_over_eval_states_bootstrap"]
        which = "across seeds" if d["ci95_across_seeds_welch"] else "over eval states"
        title += f"\nfinal ours-gym {d['final_success']:+.2f}, 95% CI [{ci[0]:+.2f}, {ci[1]:+.2f}] ({which})"
    ax.set_title(title, fontsize=10)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    png = os.path.join(args.out, f"{run_name(args)}.png")
    os.makedirs(args.out, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)
    summary["plot"] = png
    out = os.path.join(args.out, f"{run_name(args)}_summary.json")
    with open(out, "w") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps(summary, indent=2), flush=True)
    return summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FetchPush", choices=sorted(ZOO_TQC))
    p.add_argument("--steps", type=int, default=200_000, help="env steps per (env, seed)")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--envs", default="gym,ours", help="comma list of: gym, ours")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument(
        "--final-evals", type=int, default=3, help="evaluations averaged into a run's final success"
    )
    p.add_argument("--checkpoint-every", type=int, default=20_000, help="0 disables mid-run checkpoints")
    p.add_argument("--batch-size", type=int, default=None, help="override the zoo's 2048 (not zoo parity)")
    p.add_argument("--net-arch", default=None, help="override the zoo's 512,512,512 (not zoo parity)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--out", default="benchmarks/results/sb3_parity")
    p.add_argument("--ckpt-dir", default="runs/sb3_parity")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args()
    kinds = [k for k in args.envs.split(",") if k]
    unknown = set(kinds) - set(KINDS)
    if unknown:
        p.error(f"unknown --envs {sorted(unknown)}; valid: {', '.join(KINDS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    if not args.report_only:
        config = run_config(args)
        # Interleave envs per seed, so a run cut short still has matched pairs.
        for seed in seeds:
            for kind in kinds:
                stored = stored_result(args, kind, seed)
                if stored is not None and stored["finished"] and stored["config"] == config:
                    print(f"[{kind} seed {seed}] done already: {result_path(args, kind, seed)}", flush=True)
                    continue
                train_one(args, kind, seed)
    report(args, kinds, seeds)


if __name__ == "__main__":
    main()
