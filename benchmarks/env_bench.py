"""Env throughput: env-steps/s of the vmapped Fetch envs over batch sizes, compile time apart.

    python benchmarks/env_bench.py --tasks FetchPush --backend mjx --batches 1,256,4096,16384
    python benchmarks/env_bench.py --solver-sweep 100/50,10/10,4/8,2/4 --sweep-batch 4096

The solver sweep reports, per (iterations / line-search iterations) setting, throughput and what
it costs in parity: gripper and object position error against the XML's own solver (Newton
100/50) on identical resets and identical action sequences that push the object (the scripted
controller's actions from the reference run), plus the scripted controller's success rate.
Gymnasium's single-env speed is measured in the same run when gymnasium-robotics is installed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks.common import block, write_result


def throughput(env, batch: int, steps: int) -> dict[str, float]:
    keys = jax.random.split(jax.random.key(0), batch)
    reset = jax.jit(jax.vmap(env.reset))

    @jax.jit
    def run(states, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.reward

        return jax.lax.scan(body, states, actions)

    actions = jax.random.uniform(jax.random.key(1), (steps, batch, 4), minval=-1.0, maxval=1.0)
    t0 = time.perf_counter()
    states = block(reset(keys))
    t_reset = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = block(run(states, actions))
    t_first = time.perf_counter() - t0
    times = []
    c0 = time.process_time()
    for _ in range(3):
        t0 = time.perf_counter()
        out = block(run(out[0], actions))
        times.append(time.perf_counter() - t0)
    cpu_s = time.process_time() - c0  # all of this process's threads: how many cores it really got
    t = float(np.median(times))
    overflow = getattr(env.physics, "overflowed", None)  # warp: contact/constraint buffers overflowed
    return {
        "overflowed_envs": None if overflow is None else int(np.asarray(overflow(out[0].physics)).sum()),
        "batch": batch,
        "steps": steps,
        "reset_compile_s": t_reset,
        "compile_plus_first_s": t_first,
        "compile_s": max(0.0, t_first - t),
        "seconds": t,
        "env_steps_per_s": batch * steps / t,
        "ms_per_vector_step": 1e3 * t / steps,
        "cpu_per_wall": cpu_s / sum(times),
    }


def gymnasium_single_env(task: str, steps: int = 2000) -> float | None:
    try:
        import gymnasium as gym
        import gymnasium_robotics
    except ImportError:
        return None
    gym.register_envs(gymnasium_robotics)
    env = gym.make(f"{task}-v4")
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def _scripted_rollouts(env, states, task: str):
    """Closed-loop scripted-controller rollouts of a batch: (actions [T, B, 4], success [B])."""
    from envs import scripted

    policy = scripted.scripted_policy(task)

    def one(s):
        actions, _, success = scripted.rollout(env, s, policy, env.max_episode_steps)
        return actions, success[-1]

    actions, success = jax.jit(jax.vmap(one))(states)
    return jnp.swapaxes(actions, 0, 1), success


def _replay(env, states, actions):
    """Replay fixed actions [T, B, 4]: per-step grip position, achieved goal, success."""

    def body(st, a):
        st = jax.vmap(env.step)(st, a)
        return st, (st.obs["observation"][:, :3], st.obs["achieved_goal"], st.info["is_success"])

    return jax.jit(lambda s, acts: jax.lax.scan(body, s, acts)[1])(states, actions)


def solver_sweep(
    task: str, settings: list[tuple[int, int]], batch: int, backend: str, closed_loop: bool = False
) -> list[dict]:
    """Throughput and parity cost of solver settings (reference: the first setting).

    Every setting replays the *same* actions (the reference setting's scripted-controller
    actions, which push the object) from the same resets, so the position errors are the
    solver's doing. With ``closed_loop`` the scripted controller also runs closed-loop under each
    setting (one more compile per setting; on a GPU each costs tens of seconds).
    """
    results = []
    ref_traj = None
    ref_actions = None
    keys = jax.random.split(jax.random.key(42), batch)
    for iters, ls in settings:
        env = envs.make(task, backend=backend, solver_iterations=iters, ls_iterations=ls, max_worlds=batch)
        states = block(jax.jit(jax.vmap(env.reset))(keys))
        closed_loop_success = None
        if ref_actions is None or closed_loop:
            actions, closed_loop_success = _scripted_rollouts(env, states, task)
            if ref_actions is None:
                ref_actions = block(actions)
        t0 = time.perf_counter()
        traj = block(_replay(env, states, ref_actions))
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        block(_replay(env, states, ref_actions))
        t = time.perf_counter() - t0
        grip, obj, succ = (np.asarray(x) for x in traj)
        row = {
            "solver_iterations": iters,
            "ls_iterations": ls,
            "batch": batch,
            "env_steps_per_s": batch * env.max_episode_steps / t,
            "compile_s": max(0.0, t_first - t),
            "final_success_replayed_actions": float(succ[-1].mean()),
            "scripted_success_closed_loop": None
            if closed_loop_success is None
            else float(np.asarray(closed_loop_success).mean()),
        }
        if ref_traj is None:
            ref_traj = (grip, obj)
        else:
            eg = np.linalg.norm(grip - ref_traj[0], axis=-1)
            eo = np.linalg.norm(obj - ref_traj[1], axis=-1)
            row.update(
                grip_err_median_m=float(np.median(eg)),
                grip_err_max_m=float(eg.max()),
                obj_err_median_m=float(np.median(eo)),
                obj_err_p95_m=float(np.percentile(eo, 95)),
                obj_err_max_m=float(eo.max()),
            )
        results.append(row)
        print(f"[sweep] {task} {iters}/{ls}: {row}", flush=True)
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="FetchReach,FetchPush,FetchPickAndPlace,FetchSlide")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--batches", default="1,16,256,1024,4096,16384")
    ap.add_argument("--steps", type=int, default=20, help="vector steps timed per batch size")
    ap.add_argument("--solver-sweep", default="", help="e.g. 100/50,10/10,4/8,2/4 (first = reference)")
    ap.add_argument("--sweep-batch", type=int, default=4096)
    ap.add_argument("--sweep-tasks", default="FetchPush,FetchSlide")
    ap.add_argument(
        "--sweep-closed-loop", action="store_true", help="closed-loop scripted success under every setting"
    )
    ap.add_argument(
        "--warp-graph-mode", default="warp", help="warp backend: CUDA graph capture mode(s), comma list"
    )
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    tasks = [t for t in args.tasks.split(",") if t]
    batches = [int(b) for b in args.batches.split(",") if b]
    payload: dict = {"command": " ".join(sys.argv), "throughput": {}, "gymnasium_single_env_steps_per_s": {}}
    graph_modes = [m for m in args.warp_graph_mode.split(",") if m]
    for task in tasks:
        rows = []
        for mode in graph_modes:
            # max_worlds: the warp backend's shared contact buffer must hold the largest batch's contacts
            env = envs.make(task, backend=args.backend, max_worlds=max(batches), warp_graph_mode=mode)
            payload["backend"] = env.config.backend
            warp = env.config.backend == "warp"
            for b in batches:
                row = throughput(env, b, args.steps)
                row["warp_graph_mode"] = mode if warp else None
                rows.append(row)
                print(
                    f"[throughput] {task} {env.config.backend}{f' ({mode})' if warp else ''} batch {b:>6}: "
                    f"{row['env_steps_per_s']:>10,.0f} env-steps/s ({row['ms_per_vector_step']:.2f} ms/vector "
                    f"step, compile {row['compile_s']:.1f}s)",
                    flush=True,
                )
                # Written after every point, so a run cut by its time limit keeps what it measured.
                payload["throughput"][task] = rows
                write_result(args.out, "env_throughput", payload)
            if not warp:
                break  # the graph mode means nothing to the other backends
        payload["throughput"][task] = rows
        g = gymnasium_single_env(task)
        payload["gymnasium_single_env_steps_per_s"][task] = g
        if g:
            print(
                f"[gymnasium] {task}: {g:,.0f} env-steps/s (single env, C MuJoCo, original XML)", flush=True
            )
    if args.solver_sweep:
        settings = [tuple(int(x) for x in s.split("/")) for s in args.solver_sweep.split(",")]
        payload["solver_sweep"] = {
            t: solver_sweep(t, settings, args.sweep_batch, args.backend, args.sweep_closed_loop)
            for t in args.sweep_tasks.split(",")
            if t
        }
    write_result(args.out, "env_throughput", payload)


if __name__ == "__main__":
    main()
