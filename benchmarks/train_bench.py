"""Where a training step's time goes: physics alone vs physics + SAC updates, per env count.

    python benchmarks/train_bench.py --env FetchPush --num-envs 16,64,256 --rounds 4

For each ``num_envs`` (per seed; all seeds vmapped in one program) it times whole episode rounds
(50 vector steps) twice: with uniform-random actions and no updates (physics + acting + replay
insertion) and with learning on at UTD 1 (``num_envs`` updates per vector step). The difference is
the learner's share. It prints env-steps/s and the projected wall-clock of 500k steps per seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax

from benchmarks.common import write_result
from mjx_vcf.config import TrainConfig
from mjx_vcf.train import Program


def time_rounds(config: TrainConfig, rounds: int, learn: bool) -> dict[str, float]:
    cfg = dataclasses.replace(config, warmup_steps=0 if learn else 10**9)
    program = Program(cfg)
    states, progress = program.init_states(program.seed_keys())
    t0 = time.perf_counter()
    states, progress, _ = program.run_rounds(states, progress, 1)  # fills the buffer; compiles
    jax.block_until_ready(states)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    states, progress, metrics = program.run_rounds(states, progress, rounds)
    jax.block_until_ready(states)
    second = time.perf_counter() - t0  # includes compiling this chunk length
    t0 = time.perf_counter()
    states, progress, metrics = program.run_rounds(states, progress, rounds)
    jax.block_until_ready(states)
    t = time.perf_counter() - t0
    steps_per_seed = rounds * program.steps_per_round
    return {
        "seconds": t,
        "first_round_incl_compile_s": first,
        "chunk_compile_plus_run_s": second,
        "env_steps_per_s_per_seed": steps_per_seed / t,
        "env_steps_per_s_all_seeds": steps_per_seed * len(cfg.seeds) / t,
        "updates_per_s_per_seed": (rounds * 50 * program.updates_per_step / t) if learn else 0.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="FetchPush")
    ap.add_argument("--method", default="her")
    ap.add_argument("--num-envs", default="16,64,256")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--seeds", default="42,123,999")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    overrides = dict(item.split("=", 1) for item in args.set)
    rows = []
    for n in [int(x) for x in args.num_envs.split(",")]:
        cfg = TrainConfig.for_method(
            args.method,
            env=args.env,
            num_envs=n,
            seeds=args.seeds,
            backend=args.backend,
            tensorboard=False,
            progress=False,
            **overrides,
        ).validate()
        physics = time_rounds(cfg, args.rounds, learn=False)
        learning = time_rounds(cfg, args.rounds, learn=True)
        per_step_phys = 1.0 / physics["env_steps_per_s_per_seed"]
        per_step_all = 1.0 / learning["env_steps_per_s_per_seed"]
        row = {
            "num_envs": n,
            "seeds": len(cfg.seeds),
            "physics_only": physics,
            "with_learning": learning,
            "learner_share": max(0.0, 1.0 - per_step_phys / per_step_all),
            "projected_500k_steps_s": 500_000 * per_step_all,
        }
        rows.append(row)
        print(
            f"[train-bench] {args.env} N={n:>4} x {len(cfg.seeds)} seeds: physics-only "
            f"{physics['env_steps_per_s_per_seed']:,.0f} steps/s/seed, with learning "
            f"{learning['env_steps_per_s_per_seed']:,.0f} steps/s/seed ({learning['updates_per_s_per_seed']:,.0f} updates/s/seed); "
            f"learner share {row['learner_share']:.0%}; 500k steps/seed in {row['projected_500k_steps_s'] / 60:.1f} min",
            flush=True,
        )
    write_result(args.out, f"train_throughput_{args.env}", {"command": " ".join(sys.argv), "rows": rows})


if __name__ == "__main__":
    main()
