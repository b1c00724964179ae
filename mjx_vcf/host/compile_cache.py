"""The persistent XLA compilation cache of training runs, on by default.

A restarted, resumed or repeated run on the same machine then loads its compiled programs (the
training program and the evaluation program, per env, batch and config) from disk instead of
compiling them again. JAX keys each entry by the program, the JAX version, the backend and the
device kind, so a changed program or another GPU simply misses; stale entries are never used.
Resumed and fresh runs hit the same entries because both commit their states the same way
(:func:`mjx_vcf.program.program.committed`).

Where: ``--compile-cache DIR`` (``none`` turns it off), else ``$MJX_VCF_COMPILE_CACHE``, else JAX's
own ``$JAX_COMPILATION_CACHE_DIR``, else ``~/.cache/mjx-vcf/xla`` (under ``$XDG_CACHE_HOME`` when
set). A cache directory already configured in the process (a test session, a host script) is kept
unless a flag names another.

JAX writes no entry for a program that calls back into Python, which is what the C-MuJoCo
backend's physics step does; so the cache serves the ``mjx`` and ``warp`` backends (the GPU path),
and a ``mujoco``-backend run compiles each time (it compiles in seconds).
"""

from __future__ import annotations

import os
import sys

ENV_VAR = "MJX_VCF_COMPILE_CACHE"
OFF = frozenset({"none", "off", "0", "false"})
MIN_COMPILE_S = 1.0
"""Programs that compile faster than this are not written (JAX's small helper jits: their files
would cost more to read than to rebuild)."""


def default_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mjx-vcf", "xla")


def choose(flag: str | None) -> str | None:
    """The cache directory a run uses, or None for none (see the module docstring)."""
    value = flag if flag is not None else (
        os.environ.get(ENV_VAR) or os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_dir()
    )  # fmt: skip
    return None if value.strip().lower() in OFF or not value.strip() else value


def enable(flag: str | None = None) -> str | None:
    """Turn the persistent cache on for this process before anything compiles; returns the
    directory in use (None: off). A directory that cannot be created leaves the run uncached with
    one warning line rather than failing it."""
    import jax  # only once a run is being built: the CLI's help and error paths stay JAX-free

    current = jax.config.jax_compilation_cache_dir
    if flag is None and current:
        return current
    path = choose(flag)
    if path is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        print(
            f"[train] warning: no compilation cache ({path}: {e.strerror}); every start compiles",
            file=sys.stderr,
        )
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    if current and os.path.abspath(current) != os.path.abspath(path):
        # JAX opens its cache once per process; a different directory needs it reopened.
        from jax._src import compilation_cache

        compilation_cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return path
