"""What packing buys: one env's methods as separate programs vs one packed Program.

    python benchmarks/pack_bench.py --env FetchPush --methods her,per,oracle-cf --num-envs 64 --backend mjx

For each method alone, then for all of them packed (mjx_vcf.program.program.Program of several configs:
one physics batch for every method's envs and one vmapped learner for their seeds; the lone runs'
numbers bit for bit on CPU, tests/program/test_pack_equality.py), it compiles the
training and evaluation programs (timed) and times warm-up and learning rounds (train_bench's
``time_rounds``). It prints the compile time and round time of the set run method by method vs
packed. On the GPU, compiles dominate a short grid and small batches leave the device idle:
packing pays both once.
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
from benchmarks.train_bench import time_rounds
from envs.tasks import TASKS
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.program.program import Program


def hlo_size(config: TrainConfig | list[TrainConfig]) -> dict:
    """Trace (not compile) one round of the training program; the size of its HLO text is a
    machine-independent proxy for what XLA has to compile."""
    program = Program(config if isinstance(config, list) else [config])
    states, progress = jax.eval_shape(lambda: program.init_states(program.seed_keys()))
    t0 = time.perf_counter()
    text = program.run_rounds.lower(states, progress, 1).as_text()
    return {"hlo_mb": len(text) / 1e6, "trace_s": time.perf_counter() - t0}


def _describe(t: dict) -> str:
    text = f"compile {t['compile_s']:.1f} s + eval compile {t['eval_compile_s']:.1f} s"
    if "learning_round_s" in t:
        text += f"; warm-up round {t['physics_round_s']:.2f} s, learning round {t['learning_round_s']:.2f} s"
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="FetchPush")
    ap.add_argument("--methods", default="uniform,per,her,her+per,semantic-per,vlm-rb,oracle-cf,geometric-cf")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=2, help="learning rounds timed (after 2 warm-up rounds)")
    ap.add_argument("--seeds", default="42,123,999")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--skip-single", action="store_true", help="time only the packed program")
    ap.add_argument("--compile-only", action="store_true", help="time the compiles only (MJX on a CPU)")
    ap.add_argument(
        "--trace-only",
        action="store_true",
        help="only trace the training programs and report their HLO size (no compile; seconds per program)",
    )
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    overrides = dict(item.split("=", 1) for item in args.set)
    n = args.num_envs
    configs = [
        dataclasses.replace(
            TrainConfig.for_method(
                m, env=args.env, num_envs=n, seeds=args.seeds, backend=args.backend, tensorboard=False,
                progress=False, **overrides,
            ),
            warmup_steps=2 * n * TASKS[args.env].max_episode_steps,  # rounds 0-1 warm up, the rest learn (time_rounds)
        ).validate()
        for m in args.methods.split(",")
    ]  # fmt: skip
    if args.trace_only:
        sizes = {c.method: hlo_size(c) for c in ([] if args.skip_single else configs)}
        for m, t in sizes.items():
            print(
                f"[pack-bench] {m:<14} alone: {t['hlo_mb']:.1f} MB of HLO text (traced in {t['trace_s']:.0f} s)",
                flush=True,
            )
        packed = hlo_size(configs)
        print(
            f"[pack-bench] packed x{len(configs)}: {packed['hlo_mb']:.1f} MB (traced in {packed['trace_s']:.0f} s)",
            flush=True,
        )
        if sizes:
            print(
                f"[pack-bench] one by one: {sum(t['hlo_mb'] for t in sizes.values()):.1f} MB in all",
                flush=True,
            )
        write_result(
            args.out,
            f"pack_hlo_{args.env}",
            {
                "command": " ".join(sys.argv),
                "env": args.env,
                "num_envs": n,
                "single": sizes,
                "packed": packed,
            },
        )
        return
    single = {}
    if not args.skip_single:
        for c in configs:
            t = time_rounds(c, args.rounds, args.compile_only)
            single[c.method] = t
            print(f"[pack-bench] {c.method:<14} alone: {_describe(t)}", flush=True)
    packed = time_rounds(configs, args.rounds, args.compile_only)
    print(f"[pack-bench] packed x{len(configs)}: {_describe(packed)}", flush=True)
    result = {
        "command": " ".join(sys.argv),
        "device": str(jax.devices()[0]),
        "env": args.env,
        "num_envs": n,
        "seeds": len(configs[0].seeds),
        "single": single,
        "packed": packed,
    }
    if single:
        keys = ("compile_s", "eval_compile_s", "physics_round_s", "learning_round_s")
        total = {k: sum(t[k] for t in single.values()) for k in keys if k in packed}
        result["single_total"] = total
        print(f"[pack-bench] {len(configs)} methods one by one: {_describe(total)}", flush=True)
    write_result(args.out, f"pack_{args.env}", result)


if __name__ == "__main__":
    main()
