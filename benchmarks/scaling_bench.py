"""Scaling efficiency of training and verifier throughput from 1 to all devices (mjx_vcf.program.distributed).

    python benchmarks/scaling_bench.py --out benchmarks/results                 # every visible GPU
    python benchmarks/scaling_bench.py --devices 1,2,4,8 --seeds-per-device 3  # weak scaling (default)
    python benchmarks/scaling_bench.py --seeds 8                               # strong scaling

For each device count d it builds the sharded training program (the seed axis split over the first
d devices, :class:`mjx_vcf.program.program.Program` with a mesh) and the sharded verifier
(:class:`mjx_vcf.program.distributed.ShardedVerifier`), compiles them, then times whole calls:

* training: ``run_rounds`` chunks with learning on (UTD from the config), env steps of the *real*
  seeds per second (dummy padding seeds are not counted);
* verifier: E forks x P candidates x 50-step rollouts per call, proposals per second.

Weak scaling (default) keeps the work per device fixed (``--seeds-per-device``,
``--forks-per-device``); strong scaling (``--seeds``, ``--forks``) fixes the total. Efficiency is
``throughput(d) / (d * throughput(1))`` in both cases. Several hosts: start one process per host
with ``MJX_VCF_COORDINATOR``/``MJX_VCF_NUM_PROCESSES``/``MJX_VCF_PROCESS_ID`` set
(docs/distributed.md); process 0 prints and writes the file.

On CPU with ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` the "devices" share the same
cores, so the run is a functional check only: the JSON says so (``forced_host_devices``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax

import envs
from benchmarks.common import block, write_result
from envs import backends
from mjx_vcf.channels import verifier
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.program import distributed
from mjx_vcf.program.program import Program


def forced_host_devices() -> int:
    """The forced CPU device count (0 when the devices are real)."""
    if jax.default_backend() != "cpu":
        return 0
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if flag.startswith("--xla_force_host_platform_device_count="):
            return int(flag.split("=", 1)[1])
    return 0


def _median_time(call: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """(compile + first call seconds, median seconds of ``repeats`` further calls)."""
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def time_training(config: TrainConfig, devices: int, rounds: int, repeats: int) -> dict[str, float]:
    """Env steps/s of ``rounds``-round chunks of the training program on ``devices`` devices."""
    program = Program((config,), distributed.make_mesh(devices))
    carry = list(program.init_states(program.seed_keys()))
    block(carry)
    carry[0], carry[1], _ = program.run_rounds(carry[0], carry[1], 1)  # round 0: warm-up, no updates

    def chunk() -> None:
        carry[0], carry[1], metrics = program.run_rounds(carry[0], carry[1], rounds)
        block((carry[0], metrics))

    first, t = _median_time(chunk, repeats)
    steps = rounds * program.steps_per_round * len(config.seeds)
    return {
        "seeds": len(config.seeds),
        "padded_seeds": program.groups[0].layout.size,
        "seconds": t,
        "compile_plus_first_s": first,
        "env_steps_per_s": steps / t,
        "updates_per_s": rounds * program.horizon * program.updates_per_step * len(config.seeds) / t,
    }


def time_verifier(
    env: Any, devices: int, forks: int, candidates: int, split: str, repeats: int
) -> dict[str, float]:
    """Proposals/s of the sharded verifier on ``forks`` x ``candidates`` random 50-step proposals."""
    states = block(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), forks)))
    fork_points = verifier.forks_of(env, states)
    proposals = jax.random.uniform(jax.random.key(1), (forks, candidates, 50, 4), minval=-1, maxval=1)
    run = distributed.ShardedVerifier(env, distributed.make_mesh(devices), split=split)
    first, t = _median_time(lambda: block(run(fork_points, proposals)), repeats)
    return {
        "forks": forks,
        "candidates": candidates,
        "seconds": t,
        "compile_plus_first_s": first,
        "proposals_per_s": forks * candidates / t,
        "env_steps_per_s": forks * candidates * 50 / t,
    }


def with_efficiency(rows: list[dict[str, Any]], key: str) -> list[dict[str, Any]]:
    """Add ``efficiency = throughput(d) / (d * throughput(1))`` (needs the d == 1 row)."""
    base = next((r for r in rows if r["devices"] == 1), None)
    for r in rows:
        r["speedup"] = r[key] / base[key] if base else None
        r["efficiency"] = r[key] / (r["devices"] * base[key]) if base else None
    return rows


def _counts(spec: str | None) -> list[int]:
    total = jax.device_count()
    if spec:
        return [int(x) for x in spec.split(",")]
    counts = [d for d in (1, 2, 4, 8, 16, 32, 64) if d < total]
    return [*counts, total]


def _print(kind: str, rows: list[dict[str, Any]], key: str, unit: str) -> None:
    for r in rows:
        eff = (
            ""
            if r["efficiency"] is None
            else f"  speedup {r['speedup']:.2f}x  efficiency {r['efficiency']:.0%}"
        )
        print(f"[{kind}] {r['devices']:>3} device(s): {r[key]:>12,.0f} {unit}{eff}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", help="device counts, e.g. 1,2,4,8 (default: powers of 2 up to all)")
    ap.add_argument("--env", default="FetchPush")
    ap.add_argument("--method", default="her")
    ap.add_argument("--backend", default="auto", help=backends.help_text())
    ap.add_argument("--num-envs", type=int, default=16, help="parallel envs per seed")
    ap.add_argument("--seeds-per-device", type=int, default=3, help="weak scaling (default)")
    ap.add_argument("--seeds", type=int, help="strong scaling: this many seeds at every device count")
    ap.add_argument("--rounds", type=int, default=2, help="episode rounds per timed training chunk")
    ap.add_argument("--forks-per-device", type=int, default=64, help="weak scaling of the verifier")
    ap.add_argument("--forks", type=int, help="strong scaling: this many forks at every device count")
    ap.add_argument("--candidates", type=int, default=8, help="proposals per fork")
    ap.add_argument("--split", default="forks", choices=distributed.SPLITS)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-verify", action="store_true")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="training config override"
    )
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    distributed.initialize()  # before any JAX backend exists; a no-op without MJX_VCF_* variables
    counts = _counts(args.devices)
    forced = forced_host_devices()
    primary = jax.process_index() == 0
    if forced and primary:
        print(
            f"[scaling] {forced} forced host devices on one CPU: a functional check, not scaling", flush=True
        )
    overrides = dict(item.split("=", 1) for item in args.set)

    train_rows: list[dict[str, Any]] = []
    if not args.skip_train:
        for d in counts:
            n_seeds = args.seeds or args.seeds_per_device * d
            cfg = TrainConfig.for_method(
                args.method,
                env=args.env,
                backend=args.backend,
                num_envs=args.num_envs,
                seeds=tuple(range(n_seeds)),
                warmup_steps=0,
                tensorboard=False,
                progress=False,
                **overrides,
            ).validate()
            train_rows.append({"devices": d, **time_training(cfg, d, args.rounds, args.repeats)})
        with_efficiency(train_rows, "env_steps_per_s")
        if primary:
            _print("train", train_rows, "env_steps_per_s", "env steps/s")

    verify_rows: list[dict[str, Any]] = []
    if not args.skip_verify:
        env = envs.make(args.env, backend=args.backend)
        for d in counts:
            forks = args.forks or args.forks_per_device * d
            row = time_verifier(env, d, forks, args.candidates, args.split, args.repeats)
            verify_rows.append({"devices": d, **row})
        with_efficiency(verify_rows, "proposals_per_s")
        if primary:
            _print("verify", verify_rows, "proposals_per_s", "proposals/s")

    if primary:
        payload = {
            "benchmark": "scaling",
            "mode": "strong" if (args.seeds or args.forks) else "weak",
            "forced_host_devices": forced,
            "note": (
                "forced host devices share one CPU: functional check only, not a scaling measurement"
                if forced
                else "real devices"
            ),
            "processes": jax.process_count(),
            "args": vars(args),
            "train": train_rows,
            "verify": verify_rows,
        }
        write_result(args.out, "scaling_forced_host" if forced else "scaling", payload)


if __name__ == "__main__":
    main()
