"""Parallel grid cells: up to ``--jobs`` worker processes (``mjx-vcf grid --only ...``) trained at
once, watched until they exit, and stopped (SIGTERM, then SIGKILL) when the grid itself is stopped.

Each worker resumes and records exactly as a sequential run does; this module only launches them,
reads back the outcome each one recorded in its cells' ``grid_runs.json``, and makes sure none is
orphaned.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

from mjx_vcf.experiments.grid.cells import Cell, status_line
from mjx_vcf.experiments.grid.layout import CellStatus, is_failure, read_runs
from mjx_vcf.host.runlog import format_seconds

WORKER_LOG = "grid_worker.log"
"""A worker's stdout and stderr, in the directory of the first cell it trains."""
LAUNCH_CUTOFF = "--stop-after / --time-limit reached"
"""Why no further cell is started (sequential runs and workers alike)."""


def run_parallel(
    units: Sequence[Sequence[Cell]],
    chosen: Sequence[Cell],
    statuses: Mapping[int, CellStatus],
    out_dir: str,
    jobs: int,
    worker_args: Sequence[str],
    launch_until: float | None,
    pack: bool,
) -> int:
    """Train ``units`` (cells, or packs of cells) in up to ``jobs`` concurrent worker processes;
    returns how many cells failed.

    Why processes on one accelerator: a cell's program is compiled on one CPU core for minutes and
    then runs launch-bound (small kernels, host round trips of XLA's loops), leaving the GPU idle
    most of the time; concurrent cells overlap their compiles and fill each other's gaps. Measured
    limit: 24 workers on a 16-core host spent over 5 minutes just compiling
    (benchmarks/results/h100_2026-12-14/grid_jobs24_attempt.md),
    so keep ``jobs`` at most the core count and prefer ``--pack``, which compiles each env's
    physics once. (Several accelerators are a different matter: mjx_vcf.program.distributed splits seeds
    over a device mesh.) Each worker is ``mjx-vcf grid SPEC --only method=M,...,env=E [--pack]``
    and resumes / records exactly as a sequential run does; its output goes to
    ``<first cell>/grid_worker.log``. Workers do not preallocate GPU memory
    (XLA_PYTHON_CLIENT_PREALLOCATE=false unless the caller set a memory policy)."""
    env = dict(os.environ)
    if "XLA_PYTHON_CLIENT_MEM_FRACTION" not in env:
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    position = {c.index: i for i, c in enumerate(chosen, 1)}
    queue = [list(u) for u in units]
    running: dict[int, tuple[list[Cell], Any, Any, float]] = {}
    # A SIGTERM (a job's `timeout`, a scheduler) must not orphan the workers: orphans keep training
    # and would race a relaunched grid for the same run directories. Turn it into an exception so
    # the `finally` below stops them; each resumes from its last checkpoint on the next launch.
    # (Signal handlers can only be installed from the main thread.)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        failed = _drive_workers(
            queue,
            running,
            position,
            len(chosen),
            statuses,
            out_dir,
            jobs,
            worker_args,
            launch_until,
            env,
            pack,
        )
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        stop_workers([proc for _, proc, _, _ in running.values()])
    return failed


class GridTerminated(Exception):
    """The grid process received SIGTERM."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise GridTerminated(f"signal {signum}")


def stop_workers(procs: Sequence[Any], grace_s: float = 10.0) -> None:
    """SIGTERM every still-running worker, wait up to ``grace_s`` for all, then SIGKILL the rest."""
    live = [p for p in procs if p.poll() is None]
    for p in live:
        p.terminate()
    deadline = time.time() + grace_s
    for p in live:
        try:
            p.wait(timeout=max(0.0, deadline - time.time()))
        except subprocess.TimeoutExpired:  # it ignored SIGTERM
            p.kill()
            p.wait()
    if live:
        print(f"[grid] stopped {len(live)} running worker(s); they resume from their checkpoints", flush=True)


def _drive_workers(
    queue: list[list[Cell]],
    running: dict[int, tuple[list[Cell], Any, Any, float]],
    position: Mapping[int, int],
    n_chosen: int,
    statuses: Mapping[int, CellStatus],
    out_dir: str,
    jobs: int,
    worker_args: Sequence[str],
    launch_until: float | None,
    env: dict[str, str],
    pack: bool,
) -> int:
    """The worker loop of :func:`run_parallel`; ``running`` is shared so the caller can stop
    whatever is still running when this loop is interrupted."""
    t_start, failed = time.time(), 0
    while queue or running:
        while queue and len(running) < jobs:
            if launch_until is not None and time.time() >= launch_until:
                print(
                    f"[grid] {LAUNCH_CUTOFF}: not starting {', '.join(c.id for unit in queue for c in unit)}",
                    flush=True,
                )
                queue.clear()
                break
            unit = queue.pop(0)
            for c in unit:
                os.makedirs(os.path.join(out_dir, c.dir), exist_ok=True)
            log_path = os.path.join(out_dir, unit[0].dir, WORKER_LOG)
            log = open(log_path, "a")  # noqa: SIM115 (closed when the worker exits)
            only = ",".join([*(f"method={c.method}" for c in unit), f"env={unit[0].env}"])
            cmd = [
                sys.executable, "-m", "mjx_vcf.cli", "grid", *worker_args, "--out", out_dir,
                "--only", only, "--no-report", "--quiet", *(["--pack"] if pack else []),
            ]  # fmt: skip
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            running[proc.pid] = (unit, proc, log, time.time())
            for c in unit:
                print(
                    f"[grid] {status_line(position[c.index], n_chosen, c, statuses[c.index])} -> worker "
                    f"{proc.pid} ({len(running)}/{jobs} running, {len(queue)} queued) | elapsed "
                    f"{format_seconds(time.time() - t_start)}",
                    flush=True,
                )
        time.sleep(0.5)
        for pid, (unit, proc, log, t0) in list(running.items()):
            code = proc.poll()
            if code is None:
                continue
            log.close()
            del running[pid]
            for c in unit:
                records = read_runs(os.path.join(out_dir, c.dir))
                outcome = (
                    records[-1]["outcome"] if records else f"failed: worker exited {code} before training"
                )
                if code != 0 and outcome == "done":
                    outcome = f"failed: worker exited {code}"
                if is_failure(outcome):
                    failed += 1
                print(
                    f"[grid] {c.id}: {outcome} ({format_seconds(time.time() - t0)}, worker {pid}; log "
                    f"{os.path.join(out_dir, unit[0].dir, WORKER_LOG)})",
                    flush=True,
                )
    return failed
