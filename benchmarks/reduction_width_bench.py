"""Does one member's result depend on how many members are vmapped beside it?

    python benchmarks/reduction_width_bench.py --out benchmarks/results            # CPU: both settings
    python benchmarks/reduction_width_bench.py --settings current --out "$OUT"     # a GPU host

A pack is one vmapped learner whose member axis is as wide as the pack, so a pack member equals its
single run bit for bit only if every op gives member 0 the same bits at every member count. This
script checks the ops a SAC update is made of (batched matmuls, reductions over the batch and the
action axis, elementwise maps) and one whole SAC-sized critic loss and gradient, at member counts
1 to 24, and records which count first changes member 0's bits and by how much.

On CPU each XLA setting runs in a fresh child process (XLA reads its flags when the backend
starts): ``package`` is what importing ``envs`` sets (``envs/xla_cpu.py``: YNN reductions off),
``ynn_on`` the same with XLA's YNNPACK reductions left on. ``current`` runs in this process with
whatever ``XLA_FLAGS`` holds (on a GPU host: the GPU backend).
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

MEMBERS = (1, 2, 3, 4, 6, 8, 16, 24)
SETTINGS = {
    "package": None,  # envs/xla_cpu.py's defaults
    "ynn_on": "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type=reduce",
    # the test processes' setting (tests/conftest.py): LLVM at -O1
    "llvm_o1": "--xla_cpu_use_fusion_emitters=false --xla_cpu_experimental_ynn_fusion_type= "
    "--xla_backend_optimization_level=1",
}


def _ops() -> dict[str, tuple[Any, tuple[tuple[int, ...], ...]]]:
    """name -> (per-member function, per-member argument shapes)."""
    import jax
    import jax.numpy as jnp

    def critic_grad(w1, w2, w3, x, y):
        def loss(ws):
            a, b, c = ws
            h = jax.nn.relu(x @ a)
            h = jax.nn.relu(h @ b)
            return jnp.mean(((h @ c)[:, 0] - y) ** 2)

        value, grads = jax.value_and_grad(loss)((w1, w2, w3))
        return value, grads

    return {
        "matmul [256,256]x[256,256]": (lambda x, w: x @ w, ((256, 256), (256, 256))),
        "mean over the batch [256,256]": (lambda x: jnp.mean(x, axis=0), ((256, 256),)),
        "mean of a per-sample loss [256]": (lambda x: jnp.mean(x), ((256,),)),
        "sum over actions [256,4]": (lambda x: jnp.sum(x, axis=-1), ((256, 4),)),
        "tanh [256,256]": (jnp.tanh, ((256, 256),)),
        "exp, log1p, softplus [32,4]": (
            lambda x: jnp.exp(x) + jnp.log1p(jnp.abs(x)) + jax.nn.softplus(x),
            ((32, 4),),
        ),
        "matmul [32,32]x[32,32]": (lambda x, w: x @ w, ((32, 32), (32, 32))),
        "mean of a per-sample loss [32]": (lambda x: jnp.mean(x), ((32,),)),
        "critic loss and gradient (31->256->256->1, batch 256)": (
            critic_grad,
            ((31, 256), (256, 256), (256, 1), (256, 31), (256,)),
        ),
        "critic loss and gradient (13->32->32->1, batch 32)": (
            critic_grad,
            ((13, 32), (32, 32), (32, 1), (32, 13), (32,)),
        ),
    }


def measure() -> dict[str, Any]:
    """For each op: member 0's bits at every member count against its bits alone."""
    import jax
    import numpy as np

    import envs  # noqa: F401  (the package's XLA:CPU defaults, before the backend starts)

    rng = np.random.default_rng(0)
    rows = []
    for name, (fn, shapes) in _ops().items():
        widest = [rng.normal(size=(max(MEMBERS), *s)).astype(np.float32) * 0.1 for s in shapes]
        batched = jax.jit(jax.vmap(fn))
        alone = None
        per_count = []
        for m in MEMBERS:
            out = batched(*[a[:m] for a in widest])
            first = [np.asarray(leaf[0]) for leaf in jax.tree.leaves(out)]
            if alone is None:
                alone = first
            diff = max(float(np.max(np.abs(a - b))) for a, b in zip(first, alone, strict=True))
            per_count.append({"members": m, "bit_equal": diff == 0.0, "max_abs_difference": diff})
        first_change = next((r["members"] for r in per_count if not r["bit_equal"]), None)
        rows.append({"op": name, "first_member_count_that_changes_bits": first_change, "counts": per_count})
        print(
            f"[width] {name}: {'bit-equal at every count' if first_change is None else f'changes at {first_change} members'}"
        )
    return {
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "rows": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--settings", default="package,ynn_on,llvm_o1", help="comma list of package, ynn_on, llvm_o1, current"
    )
    parser.add_argument("--out", default=None, help="folder for reduction_width_<backend>.json")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print("JSON " + json.dumps(measure()))
        return
    results: dict[str, Any] = {}
    for setting in args.settings.split(","):
        if setting == "current":
            results[setting] = measure()
            continue
        env = dict(os.environ)
        env.pop("XLA_FLAGS", None)
        if SETTINGS[setting] is not None:
            env["XLA_FLAGS"] = SETTINGS[setting]
        env["JAX_PLATFORMS"] = "cpu"
        print(
            f"[width] setting {setting}: XLA_FLAGS={env.get('XLA_FLAGS', '(package defaults)')}", flush=True
        )
        proc = subprocess.run(
            [sys.executable, os.path.abspath(__file__), "--child"],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        print("\n".join(line for line in proc.stdout.splitlines() if line.startswith("[width]")))
        results[setting] = json.loads(
            next(line[5:] for line in proc.stdout.splitlines() if line.startswith("JSON "))
        )
    record = {"date": time.strftime("%Y-%m-%d"), "members": list(MEMBERS), "results": results}
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        backend = next(iter(results.values()))["backend"]
        path = os.path.join(args.out, f"reduction_width_{backend}.json")
        with open(path, "w") as f:
            json.dump(record, f, indent=2)
        print(f"[width] wrote {path}")


if __name__ == "__main__":
    main()
