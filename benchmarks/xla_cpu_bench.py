"""XLA:CPU settings on and off: compile time and call time of the CPU programs we run.

    python benchmarks/xla_cpu_bench.py --tasks FetchReach,FetchPush --batches 2,64 --out benchmarks/results
    python benchmarks/xla_cpu_bench.py --compare ynn --tasks FetchReach,FetchPush --batches 2,16

``--compare emitters`` (the default) times XLA:CPU's fusion emitters on against off; ``--compare
ynn`` its YNNPACK library reductions on against off (the emitters off in both), what the package's
bit-equal packs cost (``envs/xla_cpu.py``).

The option ``--xla_cpu_use_fusion_emitters`` is read when JAX starts its CPU backend, so each
setting runs in a fresh child process (this script with ``--child``). Per task and batch it times
a jitted, vmapped MJX env step (compile, then the median of ``--repeats`` calls); then one SAC
update at the paper's sizes (batch 256, two 256-unit layers) as the learner's counterpart. The
package turns the emitters off by default (``envs/xla_cpu.py``); this script is the measurement
behind that choice.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

SETTINGS = {
    "emitters_on": "--xla_cpu_use_fusion_emitters=true --xla_cpu_experimental_ynn_fusion_type=",
    "emitters_off": "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type=",
    "ynn_on": "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type=reduce",
    "ynn_off": "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type=",
}
COMPARISONS = {
    "emitters": ("emitters_on", "emitters_off", "xla_cpu_fusion_emitters"),
    "ynn": ("ynn_on", "ynn_off", "xla_cpu_ynn_reductions"),
}
"""--compare name -> (setting A, setting B, result file stem): each row says how much faster B is."""


def _timed_calls(fn: Any, args: tuple, repeats: int) -> tuple[float, float]:
    """(compile seconds, median seconds per call) of the jitted ``fn`` on ``args``."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # the first call allocates
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, sorted(times)[len(times) // 2]


def child(tasks: list[str], batches: list[int], repeats: int) -> dict[str, Any]:
    """The measurements under this process's XLA_FLAGS."""
    import jax
    import jax.numpy as jnp

    import envs
    from mjx_vcf.config.train import SACConfig
    from mjx_vcf.learner import sac

    jax.config.update("jax_enable_compilation_cache", False)  # every compile is timed cold
    rows = []
    for task in tasks:
        env = envs.make(task, backend="mjx")
        for b in batches:
            state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), b))
            actions = jnp.zeros((b, env.action_size), jnp.float32)
            compile_s, call_s = _timed_calls(jax.vmap(env.step), (state, actions), repeats)
            rows.append(
                {
                    "what": "mjx_step",
                    "task": task,
                    "batch": b,
                    "compile_s": compile_s,
                    "call_ms": call_s * 1e3,
                }
            )
            print(
                f"[xla-cpu] {task} batch {b}: compile {compile_s:.1f}s, {call_s * 1e3:.1f} ms/step",
                flush=True,
            )
    cfg = SACConfig()
    nets = sac.make_nets(cfg, 4)
    obs_goal, n = 28, cfg.batch_size
    state = sac.init(nets, jax.random.key(0), obs_goal, 4, cfg)
    k = jax.random.split(jax.random.key(1), 4)
    batch = sac.Batch(
        x=jax.random.normal(k[0], (n, obs_goal)),
        action=jax.random.uniform(k[1], (n, 4), minval=-1, maxval=1),
        reward=-jnp.ones(n),
        next_x=jax.random.normal(k[2], (n, obs_goal)),
        weight=jnp.ones(n),
    )
    compile_s, call_s = _timed_calls(
        lambda s, bt, r: sac.update(nets, s, bt, r, cfg), (state, batch, k[3]), repeats
    )
    rows.append(
        {
            "what": "sac_update",
            "batch": n,
            "hidden": list(cfg.hidden),
            "compile_s": compile_s,
            "call_ms": call_s * 1e3,
        }
    )
    print(f"[xla-cpu] SAC update (batch {n}): compile {compile_s:.1f}s, {call_s * 1e3:.2f} ms", flush=True)
    return {"xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="FetchReach,FetchPush")
    ap.add_argument("--batches", default="2,64")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--compare", choices=sorted(COMPARISONS), default="emitters")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    tasks, batches = args.tasks.split(","), [int(b) for b in args.batches.split(",")]
    if args.child:
        print("RESULT " + json.dumps(child(tasks, batches, args.repeats)), flush=True)
        return
    results = {}
    name_a, name_b, stem = COMPARISONS[args.compare]
    for name in (name_a, name_b):
        flag = SETTINGS[name]
        print(f"[xla-cpu] {name}: XLA_FLAGS={flag}", flush=True)
        env = {**os.environ, "XLA_FLAGS": flag, "JAX_PLATFORMS": "cpu"}
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            "--child",
            "--tasks",
            args.tasks,
            "--batches",
            args.batches,
        ]
        out = subprocess.run([*cmd, "--repeats", str(args.repeats)], env=env, capture_output=True, text=True)
        sys.stdout.write(
            "".join(line + "\n" for line in out.stdout.splitlines() if not line.startswith("RESULT "))
        )
        if out.returncode != 0:
            raise SystemExit(f"{name} failed:\n{out.stderr[-3000:]}")
        results[name] = json.loads(
            next(line for line in out.stdout.splitlines() if line.startswith("RESULT "))[7:]
        )
    rows_a, rows_b = results[name_a]["rows"], results[name_b]["rows"]
    ratios = [
        {
            **{k: v for k, v in a.items() if k not in ("compile_s", "call_ms")},
            f"call_ms_{name_a}": a["call_ms"],
            f"call_ms_{name_b}": b["call_ms"],
            f"call_speedup_{name_b}": a["call_ms"] / b["call_ms"],
            f"compile_s_{name_a}": a["compile_s"],
            f"compile_s_{name_b}": b["compile_s"],
        }
        for a, b in zip(rows_a, rows_b, strict=True)
    ]
    for r in ratios:
        print(f"[xla-cpu] {r['what']} {r.get('task', '')} {r['batch']}: {name_b} is {r[f'call_speedup_{name_b}']:.2f}x "
              f"as fast per call as {name_a}, compile {r[f'compile_s_{name_a}']:.0f}s -> {r[f'compile_s_{name_b}']:.0f}s", flush=True)  # fmt: skip
    from benchmarks.common import write_result

    write_result(
        args.out,
        stem,
        {
            "date": time.strftime("%Y-%m-%d"),
            "settings": {n: SETTINGS[n] for n in (name_a, name_b)},
            "results": results,
            "comparison": ratios,
        },
    )


if __name__ == "__main__":
    main()
