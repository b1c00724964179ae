"""Verifier throughput: verified proposals/s against the paper's serial baseline.

    python benchmarks/verifier_bench.py --task FetchPush --totals 1,16,256,1024,4096,16384

Batched: ``verifier.verify`` rolls E forks x P candidates x 50 steps out in one jitted program
(``--backend mjx`` on a GPU). Serial baseline, as the paper describes it (17.6 ms per call on its
machine): copy the C-MuJoCo state, roll the 50-step proposal, restore. It is measured twice where
possible: through gymnasium-robotics' own ``FetchPush-v4`` (``env.step`` per action), and through
raw C MuJoCo with the same control arithmetic (no Python env overhead: a stricter baseline).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import mujoco
import numpy as np

import envs
from benchmarks.common import block, write_result
from envs.physics import fetch_control
from mjx_vcf.channels import verifier

HORIZON = 50


def serial_raw_mujoco(task: str, calls: int, rng: np.random.Generator) -> float:
    """ms per call: save state, roll 50 steps with gymnasium's control logic in C MuJoCo, restore."""
    env = envs.make(task, backend="mujoco", collision="original")
    m, idx = env.model, env.index
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.time = env.setup.qpos, env.setup.qvel, env.setup.time
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    saved = np.empty(mujoco.mj_stateSize(m, spec))
    fingers = list(idx.finger_qpos_adr)
    actuated = list(idx.actuator_qpos_adr)
    t0 = time.perf_counter()
    for _ in range(calls):
        mujoco.mj_getState(m, d, saved, spec)
        xpos, xquat = d.xpos[idx.gripper_body].copy(), d.xquat[idx.gripper_body].copy()
        actions = rng.uniform(-1, 1, (HORIZON, 4)).astype(np.float32)
        for a in actions:
            mocap_pos, mocap_quat, ctrl = fetch_control(
                np,
                a,
                d.xpos[idx.gripper_body].copy(),
                d.xquat[idx.gripper_body].copy(),
                d.qpos[actuated].copy(),
                env.task.block_gripper,
            )
            if m.nu:
                d.ctrl[:] = ctrl
            d.mocap_pos[idx.mocap_id], d.mocap_quat[idx.mocap_id] = mocap_pos, mocap_quat
            mujoco.mj_step(m, d, nstep=env.task.n_substeps)
            if env.task.block_gripper:
                d.qpos[fingers] = 0.0
                mujoco.mj_forward(m, d)
        mujoco.mj_setState(m, d, saved, spec)
        mujoco.mj_forward(m, d)
        del xpos, xquat
    return 1e3 * (time.perf_counter() - t0) / calls


def serial_gymnasium(task: str, calls: int, rng: np.random.Generator) -> float | None:
    """ms per call through gymnasium-robotics' env.step (None when not installed)."""
    try:
        import gymnasium as gym
        import gymnasium_robotics
    except ImportError:
        return None
    gym.register_envs(gymnasium_robotics)
    env = gym.make(f"{task}-v4").unwrapped
    env.reset(seed=0)
    m, d = env.model, env.data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    saved = np.empty(mujoco.mj_stateSize(m, spec))
    t0 = time.perf_counter()
    for _ in range(calls):
        mujoco.mj_getState(m, d, saved, spec)
        goal = env.goal.copy()
        for a in rng.uniform(-1, 1, (HORIZON, 4)).astype(np.float32):
            env.step(a)
        mujoco.mj_setState(m, d, saved, spec)
        mujoco.mj_forward(m, d)
        env.goal = goal
    return 1e3 * (time.perf_counter() - t0) / calls


def batched(env, total: int, forks_per_call: int, repeats: int = 3) -> dict[str, float]:
    e = max(1, min(forks_per_call, total))
    p = max(1, total // e)
    keys = jax.random.split(jax.random.key(0), e)
    states = block(jax.jit(jax.vmap(env.reset))(keys))
    forks = verifier.forks_of(env, states)
    proposals = jax.random.uniform(jax.random.key(1), (e, p, HORIZON, 4), minval=-1, maxval=1)
    run = jax.jit(lambda f, q: verifier.verify(env, f, q))
    t0 = time.perf_counter()
    block(run(forks, proposals))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = block(run(forks, proposals))
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    return {
        "candidates": e * p,
        "forks": e,
        "per_fork": p,
        "seconds": t,
        "timed_calls": repeats,
        "compile_s": max(0.0, first - t),
        "proposals_per_s": e * p / t,
        "accepted_fraction": float(np.asarray(out.accepted).mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="FetchPush")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--totals", default="1,16,256,1024,4096,16384")
    ap.add_argument("--forks", type=int, default=256, help="forks per call (candidates split over them)")
    ap.add_argument("--serial-calls", type=int, default=50)
    ap.add_argument("--solver-iterations", type=int, default=None, help="override Fetch's Newton 100")
    ap.add_argument("--ls-iterations", type=int, default=None, help="override Fetch's line search 50")
    ap.add_argument(
        "--repeats", type=int, default=3, help="timed calls per point after the compiling one (median)"
    )
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    rng = np.random.default_rng(0)
    raw_ms = serial_raw_mujoco(args.task, args.serial_calls, rng)
    gym_ms = serial_gymnasium(args.task, args.serial_calls, rng)
    print(f"[serial] raw C MuJoCo: {raw_ms:.2f} ms/call ({1e3 / raw_ms:,.1f} proposals/s)", flush=True)
    if gym_ms is not None:
        print(
            f"[serial] gymnasium env.step: {gym_ms:.2f} ms/call ({1e3 / gym_ms:,.1f} proposals/s)", flush=True
        )
    totals = [int(x) for x in args.totals.split(",")]
    env = envs.make(
        args.task,
        backend=args.backend,
        solver_iterations=args.solver_iterations,
        ls_iterations=args.ls_iterations,
        max_worlds=max(totals),  # warp: its shared contact buffer holds the largest call's contacts
    )
    rows: list[dict] = []

    def save() -> None:  # after every point: a run cut by a time limit keeps what it measured
        write_result(
            args.out,
            f"verifier_{args.task}",
            {
                "command": " ".join(sys.argv),
                "backend": env.config.backend,
                "solver": [env.model.opt.iterations, env.model.opt.ls_iterations],
                "serial_ms_per_call_raw_mujoco": raw_ms,
                "serial_ms_per_call_gymnasium": gym_ms,
                "paper_serial_ms_per_call": 17.6,
                "batched": rows,
            },
        )

    for total in totals:
        row = batched(env, total, args.forks, args.repeats)
        row["speedup_vs_raw_serial"] = row["proposals_per_s"] / (1e3 / raw_ms)
        if gym_ms is not None:
            row["speedup_vs_gymnasium_serial"] = row["proposals_per_s"] / (1e3 / gym_ms)
        rows.append(row)
        print(
            f"[batched] {env.config.backend} {row['candidates']:>6} candidates ({row['forks']} forks): "
            f"{row['proposals_per_s']:>10,.0f} proposals/s, x{row['speedup_vs_raw_serial']:,.1f} vs raw serial "
            f"(compile {row['compile_s']:.1f}s)",
            flush=True,
        )
        save()


if __name__ == "__main__":
    main()
