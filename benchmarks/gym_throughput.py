"""What the gymnasium front door costs: env-steps/s of our VectorEnv against raw jitted stepping
and against gymnasium-robotics' own env in a SyncVectorEnv, over batch sizes.

    python benchmarks/gym_throughput.py --task FetchPush --batches 1,16,128 --seconds 2

Rows (all driven from Python one vector step at a time, random actions, autoreset included
where the API has it; compile time excluded):

* ``raw_jit``: ``jax.jit(jax.vmap(env.step))`` called per step, State kept on device, nothing
  copied back: the floor of any Python-driven loop.
* ``raw_scan``: the same steps inside one ``lax.scan`` (how the trainer runs): no Python per step.
* ``ours_vector``: ``gymnasium.make_vec("mjx_vcf/FetchPush-v4", N)``: numpy actions in, numpy
  float64 obs/rewards/flags/infos out, NEXT_STEP autoreset; one dispatch + one transfer per step.
* ``ours_sync``: gymnasium's ``SyncVectorEnv`` of ``N`` of our single envs (one dispatch per env).
* ``gymnasium_sync``: gymnasium's ``SyncVectorEnv`` of ``N`` gymnasium-robotics ``FetchPush-v4``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import gymnasium as gym
import jax
import numpy as np

import envs
from benchmarks.common import block, write_result

Stepper = Callable[[int], object]


def rate(step: Stepper, batch: int, seconds: float) -> float:
    """env-steps/s of ``step(t)`` (one vector step of ``batch`` envs), timed for ~``seconds``."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step(n)
        n += 1
    return n * batch / (time.perf_counter() - t0)


def raw_jit(task: str, backend: str, batch: int) -> Stepper:
    env = envs.make(task, backend=backend)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    step = jax.jit(jax.vmap(env.step))
    actions = jax.random.uniform(jax.random.key(1), (64, batch, 4), minval=-1, maxval=1)
    box = [states]

    def one(t: int) -> None:
        box[0] = block(step(box[0], actions[t % 64]))

    return one


def raw_scan(task: str, backend: str, batch: int, length: int = 50) -> Stepper:
    """One call = ``length`` steps; ``rate`` is given ``batch * length`` for it."""
    env = envs.make(task, backend=backend)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    actions = jax.random.uniform(jax.random.key(1), (length, batch, 4), minval=-1, maxval=1)

    @jax.jit
    def run(s, a):
        return jax.lax.scan(lambda c, x: (jax.vmap(env.step)(c, x), None), s, a)[0]

    box = [states]

    def one(t: int) -> None:
        box[0] = block(run(box[0], actions))

    return one


def gym_vector(env: gym.vector.VectorEnv, batch: int) -> Stepper:
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (64, batch, 4)).astype(np.float32)
    return lambda t: env.step(actions[t % 64])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FetchPush")
    p.add_argument("--backend", default="mujoco", choices=["mujoco", "mjx"])
    p.add_argument("--batches", default="1,16,128")
    p.add_argument("--seconds", type=float, default=1.0, help="timing window per row and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--skip-gymnasium", action="store_true")
    p.add_argument("--out", default="benchmarks/results")
    args = p.parse_args()
    gym_id = envs.gym_registration.gym_id(args.task)
    if not args.skip_gymnasium:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    rows = []
    for batch in [int(b) for b in args.batches.split(",")]:
        steppers: dict[str, tuple[Stepper, int]] = {
            "raw_scan": (raw_scan(args.task, args.backend, batch), batch * 50),
            "raw_jit": (raw_jit(args.task, args.backend, batch), batch),
            "ours_vector": (
                gym_vector(gym.make_vec(gym_id, num_envs=batch, backend=args.backend), batch),
                batch,
            ),
            "ours_sync": (
                gym_vector(
                    gym.make_vec(gym_id, num_envs=batch, vectorization_mode="sync", backend=args.backend),
                    batch,
                ),
                batch,
            ),
        }
        if not args.skip_gymnasium:
            theirs = gym.make_vec(f"{args.task}-v4", num_envs=batch, vectorization_mode="sync")
            steppers["gymnasium_sync"] = (gym_vector(theirs, batch), batch)
        for step, _ in steppers.values():  # compile and warm up
            for t in range(2):
                step(t)
        # Rounds interleave the rows, so load from other processes hits them alike; the best
        # round is the least disturbed one.
        samples: dict[str, list[float]] = {k: [] for k in steppers}
        for _ in range(args.rounds):
            for name, (step, per_call) in steppers.items():
                samples[name].append(rate(step, per_call, args.seconds))
        row: dict[str, Any] = {"batch": batch}
        row.update({k: max(v) for k, v in samples.items()})
        row["samples"] = samples
        rows.append(row)
        print(
            "  ".join(f"{k}={row[k]:,.0f}" for k in steppers),
            f"(batch {batch}, best of {args.rounds})",
            flush=True,
        )
    payload = {
        "command": " ".join(sys.argv),
        "unit": "env-steps/s",
        "task": args.task,
        "backend": args.backend,
        "load_average": os.getloadavg(),
        "statistic": "best of the rounds (each row's samples are kept)",
        "rows": rows,
    }
    write_result(args.out, f"gym_throughput_{args.task.lower()}", payload)


if __name__ == "__main__":
    main()
