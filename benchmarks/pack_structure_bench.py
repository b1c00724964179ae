"""How a packed program's size grows with its methods: while loops and HLO size of one traced round.

    python benchmarks/pack_structure_bench.py --methods uniform,per,her,her+per,semantic-per,vlm-rb

Traces ``run_rounds`` for one round of a pack of the first 1 and of all the given methods, with
the mujoco backend at a tiny size, and counts the ``stablehlo.while`` loops and the HLO text
(``--compile``: and times its compile). It uses only the Program API every version has, so the same script measures a tree
before and after a change (run it with PYTHONPATH naming that tree).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax

from mjx_vcf.config.train import TrainConfig


def tiny(method: str, env: str) -> TrainConfig:
    return TrainConfig.for_method(
        method, env=env, backend="mujoco", num_envs=2, replay_capacity=2000, seeds=(1, 2),
        tensorboard=False, progress=False,
        **{"sac.hidden": (32, 32), "sac.batch_size": 32, "cf.forks_per_round": 2},  # 2 envs: 2 forks at most
    ).validate()  # fmt: skip


def measure(methods: list[str], env: str, compile_: bool) -> dict:
    from mjx_vcf.program.program import Program

    program = Program([tiny(m, env) for m in methods])
    states, progress = jax.eval_shape(lambda: program.init_states(program.seed_keys()))
    t0 = time.perf_counter()
    text = program.run_rounds.lower(states, progress, 1).as_text()
    row = {
        "methods": len(methods),
        "while_loops": len(re.findall(r"stablehlo\.while", text)),
        "hlo_mb": round(len(text) / 1e6, 3),
        "trace_s": round(time.perf_counter() - t0, 1),
    }
    if compile_:
        t0 = time.perf_counter()
        program.run_rounds.lower(states, progress, 1).compile()
        row["compile_s"] = round(time.perf_counter() - t0, 1)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="her+per,uniform,per,her,semantic-per,vlm-rb")
    ap.add_argument("--env", default="FetchReach")
    ap.add_argument("--compile", action="store_true", help="also compile each program (timed)")
    args = ap.parse_args()
    methods = args.methods.split(",")
    for row in (measure(methods[:1], args.env, args.compile), measure(methods, args.env, args.compile)):
        print(row, flush=True)


if __name__ == "__main__":
    main()
