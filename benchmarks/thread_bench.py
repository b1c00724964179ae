"""Thread scaling of the C-MuJoCo (``mujoco``) backend: env-steps/s over batch sizes and thread counts.

    python benchmarks/thread_bench.py --batches 64,1536,4096 --threads 1,2,4,8,16 --steps 10
    python benchmarks/thread_bench.py --mjx          # MJX at the same batches, same process

Each point is ``env_bench.throughput`` (a jitted ``lax.scan`` of ``steps`` vmapped random-action
steps, median of 3 timed calls after a warm one) on a fresh env built with ``threads=N``. Thread
counts above the cores this process may use are dropped (the count is capped, then deduplicated),
and every row records the threads the batch was actually split over (``threads_used``: fewer than
``threads`` where the batch is below ``MujocoPhysics.min_chunk`` envs per thread). FetchPush and
FetchSlide run on both collision models: the original meshes cost more per step, so they scale
differently. ``cpu_per_wall`` (process CPU time over wall time of the timed calls) says how many
cores the point really got: on a shared machine it is the first thing to read. ``--mjx`` adds MJX rows (trimmed model only; it cannot run the original meshes) for a
side-by-side on the same machine.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import envs
from benchmarks.common import write_result
from benchmarks.env_bench import throughput
from envs.physics import available_cores


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def thread_counts(requested: list[int], cores: int) -> list[int]:
    """``requested`` capped at ``cores``, deduplicated, in order (e.g. 1,2,4,8,16 on 6 cores: 1,2,4,6)."""
    out: list[int] = []
    for n in requested:
        n = max(1, min(n, cores))
        if n not in out:
            out.append(n)
    return out


def bench_mujoco(task: str, collision: str, batches: list[int], threads: list[int], steps: int) -> list[dict]:
    rows = []
    for n in threads:
        env = envs.make(task, backend="mujoco", collision=collision, threads=n)
        for b in batches:
            row = throughput(env, b, steps)
            row.update(
                task=task,
                collision=collision,
                backend="mujoco",
                threads=n,
                threads_used=len(env.physics.chunks(b)),
            )
            rows.append(row)
            print(
                f"[threads] {task:<10} {collision:<8} batch {b:>6} threads {n:>3} "
                f"(used {row['threads_used']:>3}): {row['env_steps_per_s']:>10,.0f} env-steps/s "
                f"({row['ms_per_vector_step']:.1f} ms/vector step, {row['cpu_per_wall']:.2f} cores busy)",
                flush=True,
            )
    return rows


def bench_mjx(task: str, batches: list[int], steps: int) -> list[dict]:
    env = envs.make(task, backend="mjx", max_worlds=max(batches))
    rows = []
    for b in batches:
        row = throughput(env, b, steps)
        row.update(task=task, collision="trimmed", backend="mjx", threads=None, threads_used=None)
        rows.append(row)
        print(
            f"[mjx]     {task:<10} trimmed  batch {b:>6}: {row['env_steps_per_s']:>10,.0f} env-steps/s "
            f"(compile {row['compile_s']:.1f}s)",
            flush=True,
        )
    return rows


def speedups(rows: list[dict]) -> None:
    """Add ``speedup_vs_1_thread`` to each mujoco row: its rate over the 1-thread rate of the same
    task, collision model and batch (absent when 1 thread was not measured)."""
    base = {
        (r["task"], r["collision"], r["batch"]): r["env_steps_per_s"]
        for r in rows
        if r["backend"] == "mujoco" and r["threads"] == 1
    }
    for r in rows:
        key = (r["task"], r["collision"], r["batch"])
        if r["backend"] == "mujoco" and key in base:
            r["speedup_vs_1_thread"] = r["env_steps_per_s"] / base[key]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="FetchPush,FetchSlide")
    ap.add_argument("--collisions", default="trimmed,original")
    ap.add_argument("--batches", default="64,1536,4096")
    ap.add_argument("--threads", default="1,2,4,8,16", help="capped at the cores this process may use")
    ap.add_argument("--steps", type=int, default=10, help="vector steps per timed call")
    ap.add_argument("--mjx", action="store_true", help="also time the MJX backend at the same batches")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    tasks = [t for t in args.tasks.split(",") if t]
    collisions = [c for c in args.collisions.split(",") if c]
    batches = _ints(args.batches)
    cores = available_cores()
    threads = thread_counts(_ints(args.threads), cores)
    rows: list[dict] = []
    for task in tasks:
        for collision in collisions:
            rows += bench_mujoco(task, collision, batches, threads, args.steps)
        if args.mjx:
            rows += bench_mjx(task, batches, args.steps)
    speedups(rows)
    payload = {
        "command": " ".join(sys.argv),
        "cores_available": cores,
        "threads_requested": _ints(args.threads),
        "threads_measured": threads,
        "steps": args.steps,
        "rows": rows,
    }
    write_result(args.out, "thread_bench", payload)


if __name__ == "__main__":
    main()
