"""Shared test setup: CPU JAX with a persistent compilation cache, and session-scoped envs so each
compiled function is built once per test session."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
# The tests' programs are tiny and compile-bound: LLVM at -O1 instead of XLA's default -O3 builds
# them faster (the tiny training run's setup 19.9 s -> 11.8 s, 2026-12-18) and they run long
# enough either way. Test processes only (and the training subprocesses they start); a user's runs
# keep XLA's default. Under -O1 a reduction over a non-minor axis rounds differently with the width of
# a vmapped axis (benchmarks/reduction_width_bench.py), so a pack member is only close to its single run
# here; tests/program/test_pack_equality.py trains under XLA's default to show bit-equality. A level set in XLA_FLAGS wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=1".strip()

import jax
import pytest

import envs  # imported first: it turns XLA:CPU's fusion emitters off before JAX's CPU backend starts

# One cache directory per pytest-xdist worker: two processes writing one entry at once could leave
# a torn file for the other to read.
_CACHE = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    ".jax_cache",
    os.environ.get("PYTEST_XDIST_WORKER", "main"),
)
os.makedirs(_CACHE, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def make_env():
    """Cached env factory: ``make_env("FetchPush", backend="mujoco")`` returns one shared env."""
    cache: dict[tuple, object] = {}

    def _make(name: str, **config):
        key = (name, tuple(sorted(config.items())))
        if key not in cache:
            cache[key] = envs.make(name, **config)
        return cache[key]

    return _make


def pytest_xdist_auto_num_workers(config) -> int:
    """Workers for ``-n auto``: one per usable core, at most 4 (each worker holds its own JAX and
    compiled programs, a few GB at most; past 4 the longest file bounds the suite anyway)."""
    return max(1, min(len(os.sched_getaffinity(0)), 4))


SPREAD_MODULES = frozenset({"tests/envs/test_envs.py"})
"""Files whose tests xdist may spread over workers one by one: their fixtures are cheap to build
twice, and their tests are long (one MJX compile per task), so keeping them on one worker would
leave the other idle at the end."""


SLOW_MODULES = frozenset(
    {
        "tests/host/test_trainer.py",
        "tests/host/test_trainer_fetch.py",
        "tests/host/test_vlm_channel.py",
        "tests/experiments/grid/test_grid.py",
        "tests/experiments/grid/test_sweep.py",
        "tests/program/test_distributed.py",
        "tests/program/test_pack_equality.py",
        "tests/program/test_pack_faults.py",
        "tests/reliability/test_foreign_checkpoints.py",
        "tests/reliability/test_kill_resume.py",
        "tests/reliability/test_one_writer.py",
        "tests/reliability/test_report_damaged_logs.py",
        "tests/reliability/test_vlm_faults.py",
    }
)
"""Files whose tests train whole runs or grids, in this process or in subprocesses: marked
``slow``, with every MJX test (marked ``mjx``), so that ``pytest -m "not slow"`` is the inner loop
(CONTRIBUTING.md). The full suite runs them all."""

SLOW_TESTS = frozenset(
    {
        "tests/reliability/test_error_lines.py::test_sigterm_to_a_parallel_grid_ends_cleanly_and_stays_resumable",
        "tests/reliability/test_error_lines.py::test_a_full_disk_then_a_read_only_folder_are_one_line_and_the_run_survives",
        "tests/reliability/test_nonfinite.py::test_nonfinite_reward_or_loss_stops_at_its_step",
        "tests/reliability/test_vlm_auth.py::test_failed_calls_are_summarised_loudly",
        "tests/reliability/test_vlm_outcomes.py::test_calls_in_flight_at_the_end_are_counted_abandoned",
        "tests/reliability/test_vlm_outcomes.py::test_calls_that_time_out_at_the_end_are_counted_as_timeouts",
        "tests/reliability/test_vlm_outcomes.py::test_a_spent_budget_is_its_own_outcome_in_the_run_summary",
        "tests/reliability/test_run_dir.py::test_overwrite_replaces_the_old_run_entirely",
        "tests/reliability/test_cli_without_jax.py::test_a_run_without_a_vlm_trains_without_the_vlm_sdk",
    }
)
"""Whole-run tests in files whose other tests are quick (node ids without parameters)."""


LONGEST_FIRST = (
    "tests/program/test_pack_equality.py",
    "tests/experiments/grid/test_ray_launcher.py",
    "tests/envs/test_envs.py",
    "tests/program/test_distributed.py",
    "tests/host/test_trainer_fetch.py",
    "tests/experiments/grid/test_grid.py",
    "tests/reliability/test_kill_resume.py",
    "tests/reliability/test_vlm_faults.py",
)
"""The longest files (2-core CPU, CONTRIBUTING.md "Times"), in the order they are handed out. xdist
gives files to workers in collection order (with ``--no-loadscope-reorder``, pyproject's addopts;
its default order, most tests first, handed these few-test files out last), and a long file that
starts last sets how long the other worker idles at the end: the longest first leaves only short
files for the end."""


def pytest_collection_modifyitems(config, items) -> None:
    """Every file but SPREAD_MODULES is one xdist group (``--dist loadgroup``): its module and
    session fixtures, e.g. the trained runs the equality tests share, are built once, on one
    worker. LONGEST_FIRST's files are collected first. SLOW_MODULES' and SLOW_TESTS' tests and MJX
    tests are marked slow."""
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    items[:] = sorted(items, key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))
    for item in items:
        path = item.nodeid.split("::", 1)[0]
        if path not in SPREAD_MODULES:
            item.add_marker(pytest.mark.xdist_group(path))
        test = item.nodeid.split("[", 1)[0]
        if path in SLOW_MODULES or test in SLOW_TESTS or item.get_closest_marker("mjx") is not None:
            item.add_marker(pytest.mark.slow)
