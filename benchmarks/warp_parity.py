"""Parity of the device physics (MJX's Warp and JAX implementations) against C MuJoCo, per task.

All three backends simulate the same model: the trimmed Fetch model with every geom margin zeroed
(the warp backend needs that, :func:`envs.model.zero_contact_margins`), so what is measured is the
implementation, not the model edit. C MuJoCo (float64) is the reference.

* closed loop: the scripted controller (``envs.scripted``) runs ``--episodes`` episodes per
  backend from the same reset keys; success at the last step with a Wilson 95% interval;
* open loop: the C runs' action sequences replayed in each device backend from the same resets;
  per-step gripper and object position error against C (median / 95th percentile / max, mm);
* buffer sizing: the most contacts and constraint rows any C state had (what MuJoCo Warp's
  per-world ``nconmax`` / ``njmax`` must hold), and whether a warp step overflowed;
* the margin edit itself: C MuJoCo on the zero-margin model against C on the trimmed model
  (open loop, same actions), i.e. what zeroing the 1 mm margins costs.

``--solvers 100/50,10/10`` repeats the device backends at each Newton iterations/line-search
setting. Writes ``warp_parity_<device>.json`` into ``--out`` after every task.

    python benchmarks/warp_parity.py --tasks all --episodes 200 --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import numpy as np

import envs
from benchmarks.common import machine, machine_tag
from envs.scripted import rollout, scripted_policy
from mjx_vcf.experiments.report.stats import wilson_interval as wilson


def closed_loop(env, keys: jax.Array, horizon: int):
    policy = scripted_policy(env.name)

    def one(key):
        s0 = env.reset(key)
        actions, final, success = rollout(env, s0, policy, horizon)
        return actions, final.physics, success

    t0 = time.perf_counter()
    out = jax.block_until_ready(jax.jit(jax.vmap(one))(keys))
    return out, time.perf_counter() - t0


def replay(env, keys: jax.Array, actions: jax.Array):
    """Open-loop replay of ``actions [E, T, 4]`` from ``env.reset(keys)``: grip and object
    positions [E, T, 3] after every step, and the final physics."""

    def one(key, acts):
        def body(s, a):
            s = env.step(s, a)
            return s, (s.sensors.grip_pos, s.sensors.object_pos)

        final, traj = jax.lax.scan(body, env.reset(key), acts)
        return traj, final.physics

    return jax.block_until_ready(jax.jit(jax.vmap(one))(keys, actions))


def errors_mm(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    e = np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).ravel() * 1000.0
    return {
        "median": float(np.median(e)),
        "p95": float(np.percentile(e, 95)),
        "max": float(e.max()),
    }


def buffer_needs(env, physics_per_step: np.ndarray) -> dict[str, int]:
    """Most contacts / constraint rows over C states ``[E, T, bits]``."""
    ncon = nefc = 0
    for bits in np.asarray(physics_per_step).reshape(-1, physics_per_step.shape[-1]):
        data = env.physics.to_mjdata(bits)
        ncon, nefc = max(ncon, int(data.ncon)), max(nefc, int(data.nefc))
    return {"max_ncon": ncon, "max_nefc": nefc}


def c_states_per_step(env, keys: jax.Array, actions: jax.Array) -> np.ndarray:
    def one(key, acts):
        def body(s, a):
            s = env.step(s, a)
            return s, s.physics

        return jax.lax.scan(body, env.reset(key), acts)[1]

    return np.asarray(jax.jit(jax.vmap(one))(keys, actions))


def run_task(task: str, args, device: str) -> dict:
    horizon = envs.make(task, backend="mujoco").max_episode_steps
    keys = jax.random.split(jax.random.key(args.seed), args.episodes)
    n_open = min(args.open_loop_episodes, args.episodes)
    row: dict = {"task": task, "episodes": args.episodes, "open_loop_episodes": n_open, "device": device}

    ref = envs.make(task, backend="mujoco", zero_margins=True)
    (c_actions, _, c_success), c_s = closed_loop(ref, keys, horizon)
    c_final = np.asarray(c_success)[:, -1] > 0
    row["mujoco"] = {
        "closed_loop_success": float(c_final.mean()),
        "wilson95": wilson(int(c_final.sum()), args.episodes),
        "seconds": c_s,
    }
    acts = c_actions[:n_open]
    (c_grip, c_obj), _ = replay(ref, keys[:n_open], acts)
    row["buffers_c"] = buffer_needs(
        ref, c_states_per_step(ref, keys[: args.buffer_episodes], acts[: args.buffer_episodes])
    )

    trimmed = envs.make(task, backend="mujoco")
    (t_grip, t_obj), _ = replay(trimmed, keys[:n_open], acts)
    row["margin_edit_c"] = {"grip_mm": errors_mm(t_grip, c_grip), "object_mm": errors_mm(t_obj, c_obj)}
    print(
        f"[{task}] C: success {row['mujoco']['closed_loop_success']:.3f}, buffers {row['buffers_c']}",
        flush=True,
    )

    for backend in args.backends:
        for solver in args.solvers:
            iters, ls = (int(x) for x in solver.split("/"))
            t0 = time.perf_counter()
            env = envs.make(
                task,
                backend=backend,
                zero_margins=True,
                solver_iterations=iters,
                ls_iterations=ls,
                max_worlds=args.episodes,
            )
            (_, phys, success), seconds = closed_loop(env, keys, horizon)
            final = np.asarray(success)[:, -1] > 0
            (grip, obj), phys_open = replay(env, keys[:n_open], acts)
            cell = {
                "closed_loop_success": float(final.mean()),
                "wilson95": wilson(int(final.sum()), args.episodes),
                "closed_loop_seconds_incl_compile": seconds,
                "open_loop_grip_mm": errors_mm(grip, c_grip),
                "open_loop_object_mm": errors_mm(obj, c_obj) if env.task.has_object else None,
                "seconds_total": time.perf_counter() - t0,
            }
            if backend == "warp":
                cell["overflowed_envs"] = int(np.asarray(env.physics.overflowed(phys)).sum()) + int(
                    np.asarray(env.physics.overflowed(phys_open)).sum()
                )
            row[f"{backend}_{iters}_{ls}"] = cell
            print(
                f"[{task}] {backend} {solver}: success {cell['closed_loop_success']:.3f}, "
                f"grip {cell['open_loop_grip_mm']}, object {cell['open_loop_object_mm']}",
                flush=True,
            )
    return row


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="all", help="comma list of tasks, or 'all'")
    p.add_argument("--backends", default="warp,mjx", help="device backends to compare with C MuJoCo")
    p.add_argument("--solvers", default="100/50", help="Newton iterations/line-search settings, comma list")
    p.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per backend")
    p.add_argument("--open-loop-episodes", type=int, default=32)
    p.add_argument("--buffer-episodes", type=int, default=8, help="C episodes scanned for contact counts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results")
    args = p.parse_args(argv)
    args.backends = [b for b in args.backends.split(",") if b]
    args.solvers = [s for s in args.solvers.split(",") if s]
    tasks = envs.names() if args.tasks == "all" else args.tasks.split(",")
    info = machine()
    device = machine_tag(info)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"warp_parity_{device}.json")
    rows = []
    for task in tasks:
        rows.append(run_task(task, args, device))
        with open(path, "w") as f:
            json.dump({"machine": info, "date": time.strftime("%Y-%m-%d"), "rows": rows}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
