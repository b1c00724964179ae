"""XLA:CPU settings for MJX and the learners, applied before JAX starts its CPU backend.

XLA's CPU fusion emitters (on by default in jaxlib 0.10, which this project pins) compile MJX's
step into code that is both slow to build and slow to run. A jitted, vmapped MJX step, emitters
on -> off (``benchmarks/xla_cpu_bench.py``, 2-core AMD EPYC, 2026-12-18,
``benchmarks/results/xla_cpu_fusion_emitters_cpu.json``): FetchReach at batch 16 17.3 s -> 70 ms
per call (248x), FetchPush at batch 2 1.8 s -> 34 ms (53x), compiles 54-69 s -> 31-40 s; a SAC
update (batch 256) 8.9 -> 7.8 ms. So the package turns them off unless
``XLA_FLAGS`` already says otherwise.

The flag is read when JAX creates its CPU backend, i.e. at the first computation: importing
``envs`` (or ``mjx_vcf``) first is enough; a process that ran JAX code before keeps what it had.
GPU backends ignore it. It is only added for the jaxlib versions it was measured on
(:data:`MEASURED_JAXLIB`): XLA aborts on a flag it does not know, and flags come and go between
releases.
"""

from __future__ import annotations

import importlib.metadata
import os
from collections.abc import MutableMapping

FLAG = "--xla_cpu_use_fusion_emitters=false"

MEASURED_JAXLIB = ("0.10.",)
"""jaxlib version prefixes whose XLA knows :data:`FLAG` (and where it was measured)."""


def jaxlib_version() -> str | None:
    try:
        return importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return None


def use_cpu_defaults(environ: MutableMapping[str, str] = os.environ, jaxlib: str | None = None) -> bool:
    """Add :data:`FLAG` to ``XLA_FLAGS`` unless the user set that option or the installed jaxlib
    (``jaxlib``: its version, default the installed one) is not one it was measured on; True if
    it was added."""
    flags = environ.get("XLA_FLAGS", "")
    version = jaxlib if jaxlib is not None else jaxlib_version()
    if "xla_cpu_use_fusion_emitters" in flags or not (version or "").startswith(MEASURED_JAXLIB):
        return False
    environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True
