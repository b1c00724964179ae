"""Where a training step's time goes: physics alone vs physics + SAC updates, per env count.

    python benchmarks/train_bench.py --env FetchPush --num-envs 16,64,256 --rounds 4

For each ``num_envs`` (per seed; all seeds vmapped in one program) it compiles the training
program once (timed apart) and times whole episode rounds (50 vector steps): one in the
uniform-random warm-up (physics + acting + replay insertion, no updates) and ``--rounds`` with
learning on at UTD 1 (``num_envs`` updates per vector step). The difference is the learner's
share. It prints env-steps/s and the projected wall-clock of 500k steps per seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from typing import Any

import jax
import numpy as np

from benchmarks.common import write_result
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.program.program import Program


def time_rounds(
    config: TrainConfig | list[TrainConfig], rounds: int, compile_only: bool = False
) -> dict[str, Any]:
    """Compile one chunk of one round ahead of time, then run it: round 0 fills the buffer, round 1
    is still in the uniform-random warm-up (physics + acting + insertion, no updates), rounds
    2..rounds+1 learn at the config's UTD. One executable serves all of them: the warm-up/learning
    switch is a traced ``lax.cond``, so the learning rounds cost no extra compile. A list of
    configs is timed as one packed Program (mjx_vcf.program.program.Program); the evaluation program's
    compile is timed too (``eval_compile_s``). ``compile_only``: return after compiling."""
    configs = config if isinstance(config, list) else [config]
    program = Program(configs)
    states, progress = program.init_states(program.seed_keys())
    t0 = time.perf_counter()
    run = program.run_rounds.lower(states, progress, 1).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    program.evaluate.lower(states, program.eval_keys(0), configs[0].eval_episodes).compile()
    eval_compile_s = time.perf_counter() - t0
    if compile_only:
        return {"compile_s": compile_s, "eval_compile_s": eval_compile_s}
    times, learning = [], []
    for _ in range(rounds + 2):
        t0 = time.perf_counter()
        states, progress, outs = run(states, progress)
        jax.block_until_ready(states)
        times.append(time.perf_counter() - t0)
        learning.append(float(np.asarray(outs[0].metrics["learning"]).mean()))
    if learning[1] != 0.0 or min(learning[2:]) != 1.0:
        raise RuntimeError(f"unexpected warm-up/learning pattern over rounds: {learning}")
    phys, learn = times[1], float(np.mean(times[2:]))
    per_round = program.steps_per_round
    n_seeds = sum(len(c.seeds) for c in configs)
    return {
        "compile_s": compile_s,
        "eval_compile_s": eval_compile_s,
        "first_round_s": times[0],
        "physics_round_s": phys,
        "learning_round_s": learn,
        "learning_rounds_s": times[2:],
        "physics_env_steps_per_s_all_seeds": per_round * n_seeds / phys,
        "env_steps_per_s_per_seed": per_round / learn,
        "env_steps_per_s_all_seeds": per_round * n_seeds / learn,
        "updates_per_s_per_seed": program.horizon * program.updates_per_step / learn,
        "ms_per_vector_step_physics": 1e3 * phys / program.horizon,
        "ms_per_vector_step_learning": 1e3 * learn / program.horizon,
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
        )
        # Rounds 0 and 1 are warm-up (no updates), the rest learn: see time_rounds.
        cfg = dataclasses.replace(cfg, warmup_steps=2 * n * cfg.horizon).validate()
        t = time_rounds(cfg, args.rounds)
        row = {
            "num_envs": n,
            "seeds": len(cfg.seeds),
            **t,
            "learner_share": max(0.0, 1.0 - t["physics_round_s"] / t["learning_round_s"]),
            "projected_500k_steps_s": 500_000 / t["env_steps_per_s_per_seed"],
        }
        rows.append(row)
        print(
            f"[train-bench] {args.env} N={n:>4} x {len(cfg.seeds)} seeds: compile {t['compile_s']:.0f} s; "
            f"physics+acting {t['ms_per_vector_step_physics']:.1f} ms/vector step, with learning "
            f"{t['ms_per_vector_step_learning']:.1f} ms ({t['env_steps_per_s_all_seeds']:,.0f} env-steps/s all seeds, "
            f"{t['updates_per_s_per_seed']:,.0f} updates/s/seed); learner share {row['learner_share']:.0%}; "
            f"500k steps/seed in {row['projected_500k_steps_s'] / 60:.1f} min",
            flush=True,
        )
    write_result(
        args.out,
        f"train_throughput_{args.env}",
        {"command": " ".join(sys.argv), "device": str(jax.devices()[0]), "rows": rows},
    )


if __name__ == "__main__":
    main()
