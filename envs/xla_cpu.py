"""XLA:CPU settings for MJX and the learners, applied before JAX starts its CPU backend.

XLA's CPU fusion emitters (on by default in jaxlib 0.10, which this project pins) compile MJX's
step into code that is both slow to build and slow to run. A jitted, vmapped MJX step, emitters
on -> off (``benchmarks/xla_cpu_bench.py``, 2-core AMD EPYC, 2026-12-18,
``benchmarks/results/xla_cpu_fusion_emitters_cpu.json``): FetchReach at batch 16 17.3 s -> 70 ms
per call (248x), FetchPush at batch 2 1.8 s -> 34 ms (53x), compiles 54-69 s -> 31-40 s; a SAC
update (batch 256) 8.9 -> 7.8 ms. So the package turns them off unless
``XLA_FLAGS`` already says otherwise.

XLA:CPU also hands large reductions to the YNNPACK library (``__ynn_fusion``), and whether a
reduction goes there depends on the size of the axes it keeps: the same member's sum of a
``[M, 256, 4]`` array is computed by another kernel, in another order, at M = 4 than at M = 3
(``benchmarks/reduction_width_bench.py``). A pack is one vmapped learner whose member axis is as wide
as the pack, so with YNN reductions a pack member rounds differently from its single run and
prioritised draws carry the last-bit difference into other samples. With them off every reduction
is XLA's own loop, whose per-element order does not depend on the kept axes at XLA's default
LLVM level (at -O1 a reduction over a non-minor axis still does): pack members are bit-equal to
their single runs on CPU (``tests/program/test_pack_equality.py``).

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

FLAGS = {
    "xla_cpu_use_fusion_emitters": "false",
    "xla_cpu_experimental_ynn_fusion_type": "",
}
"""Option -> value this package sets on XLA:CPU unless ``XLA_FLAGS`` names the option already
(an empty YNN fusion list: no library fusions)."""
FLAG = " ".join(f"--{k}={v}" for k, v in FLAGS.items())
"""The flags as ``XLA_FLAGS`` holds them when none was set by the user."""

MEASURED_JAXLIB = ("0.10.",)
"""jaxlib version prefixes whose XLA knows :data:`FLAGS` (and where they were measured)."""


def jaxlib_version() -> str | None:
    try:
        return importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return None


def use_cpu_defaults(environ: MutableMapping[str, str] = os.environ, jaxlib: str | None = None) -> bool:
    """Add each of :data:`FLAGS` to ``XLA_FLAGS`` whose option the user did not set, unless the
    installed jaxlib (``jaxlib``: its version, default the installed one) is not one they were
    measured on; True if any was added."""
    flags = environ.get("XLA_FLAGS", "")
    version = jaxlib if jaxlib is not None else jaxlib_version()
    if not (version or "").startswith(MEASURED_JAXLIB):
        return False
    added = [f"--{k}={v}" for k, v in FLAGS.items() if k not in flags]
    if not added:
        return False
    environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return True
