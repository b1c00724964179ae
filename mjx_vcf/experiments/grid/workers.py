"""Parallel grid cells: up to ``--jobs`` worker processes (``mjx-vcf grid --only ...``) trained at
once, watched until they exit, and stopped (SIGTERM, then SIGKILL) when the grid itself is stopped.

Each worker resumes and records exactly as a sequential run does; this module only launches them,
reads back the outcome each one recorded in its cells' ``grid_runs.json``, and makes sure none is
orphaned: a grid that is stopped stops its workers, and one that is killed (SIGKILL, which it
cannot catch) takes them with it (:func:`die_with_parent`, in each worker).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from mjx_vcf.errors import Terminated
from mjx_vcf.experiments.grid.cells import Cell, status_line
from mjx_vcf.experiments.grid.layout import BUSY, CellStatus, is_failure, read_runs
from mjx_vcf.host import runlock
from mjx_vcf.host.runlog import format_seconds

WORKER_LOG = "grid_worker.log"
"""A worker's stdout and stderr, in the directory of the first cell it trains."""
LAUNCH_CUTOFF = "--stop-after / --time-limit reached"
"""Why no further cell is started (sequential runs and workers alike)."""
PARENT_ENV = "MJX_VCF_GRID_PARENT"
"""Set in a worker's environment to the pid of the grid that launched it."""
PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal the kernel sends this process when its parent dies."""


def die_with_parent() -> None:
    """In a grid worker (``PARENT_ENV`` set): end this process when the grid that launched it
    dies, SIGKILL included, which the grid cannot pass on. Otherwise an orphaned worker keeps
    training and races the next grid for its cells. On Linux the kernel does it
    (``PR_SET_PDEATHSIG``: SIGKILL, as the grid's own death was; checkpoints survive kills);
    elsewhere a thread watches the parent pid. A grid that died before this call is caught by the
    parent pid check after it."""
    parent = os.environ.pop(PARENT_ENV, None)
    if parent is None or not parent.isdigit():
        return
    watched = False
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        watched = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    if not watched:
        threading.Thread(target=_watch_parent, args=(int(parent),), daemon=True).start()
    if os.getppid() != int(parent):
        os._exit(128 + signal.SIGKILL)


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(128 + signal.SIGKILL)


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
    env = worker_env(os.environ)
    position = {c.index: i for i, c in enumerate(chosen, 1)}
    queue = [list(u) for u in units]
    running: dict[int, tuple[list[Cell], Any, Any, float, list[int]]] = {}
    # A SIGTERM (a job's `timeout`, a scheduler) must not orphan the workers: orphans keep training
    # and would race a relaunched grid for the same run directories. It raises, so the `finally`
    # below stops them; each resumes from its last checkpoint on the next launch.
    try:
        with sigterm_raises():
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
        stop_workers([proc for _, proc, _, _, _ in running.values()])
    return failed


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(signum, "rerun the same grid command to resume its cells from their checkpoints")


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """Inside the block, SIGTERM raises :class:`Terminated`, so that the caller's cleanup
    (stopping workers, cancelling tasks) runs before the grid exits. Signal handlers can only be
    installed from the main thread; elsewhere the block runs unchanged."""
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        yield
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def stop_workers(procs: Sequence[Any], grace_s: float = 10.0) -> None:
    """SIGTERM every still-running worker, wait up to ``grace_s`` for all, then SIGKILL the rest.

    Reaps with ``os.waitpid`` rather than ``Popen.wait``: this runs after a SIGTERM raised
    :class:`Terminated` at an arbitrary point of the worker loop, possibly inside ``Popen.poll``
    between taking and guarding its internal lock, and a ``Popen.wait`` would then block on that
    lock forever (a grid that never exits after SIGTERM)."""
    live = [p for p in procs if p.returncode is None and not _reap(p)]
    for p in live:
        _signal(p, signal.SIGTERM)
    deadline = time.time() + grace_s
    for p in live:
        while not _reap(p) and time.time() < deadline:
            time.sleep(0.05)
        if p.returncode is None:  # it ignored SIGTERM
            _signal(p, signal.SIGKILL)
            while not _reap(p):
                time.sleep(0.05)
    if live:
        print(f"[grid] stopped {len(live)} running worker(s); they resume from their checkpoints", flush=True)


def _signal(proc: Any, signum: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(proc.pid, signum)


def _reap(proc: Any) -> bool:
    """True once ``proc`` has exited (its status reaped into ``proc.returncode``); never blocks."""
    if proc.returncode is not None:
        return True
    try:
        pid, status = os.waitpid(proc.pid, os.WNOHANG)
    except ChildProcessError:  # reaped already (by Popen itself)
        if proc.returncode is None:
            proc.returncode = -1
        return True
    if pid == 0:
        return False
    proc.returncode = os.waitstatus_to_exitcode(status)
    return True


def _drive_workers(
    queue: list[list[Cell]],
    running: dict[int, tuple[list[Cell], Any, Any, float, list[int]]],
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
            holders = [runlock.holder(os.path.join(out_dir, c.dir)) for c in unit]
            if any(pid is not None for pid in holders):  # taken since the grid was planned
                pid = next(p for p in holders if p is not None)
                print(f"[grid] {', '.join(c.id for c in unit)}: {BUSY} process {pid}", flush=True)
                continue
            for c in unit:
                os.makedirs(os.path.join(out_dir, c.dir), exist_ok=True)
            before = [len(read_runs(os.path.join(out_dir, c.dir))) for c in unit]
            log_path = os.path.join(out_dir, unit[0].dir, WORKER_LOG)
            log = open(log_path, "a")  # noqa: SIM115 (closed when the worker exits)
            cmd = worker_command(unit, out_dir, worker_args, pack)
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            running[proc.pid] = (unit, proc, log, time.time(), before)
            for c in unit:
                print(
                    f"[grid] {status_line(position[c.index], n_chosen, c, statuses[c.index])} -> worker "
                    f"{proc.pid} ({len(running)}/{jobs} running, {len(queue)} queued) | elapsed "
                    f"{format_seconds(time.time() - t_start)}",
                    flush=True,
                )
        time.sleep(0.5)
        for pid, (unit, proc, log, t0, before) in list(running.items()):
            code = proc.poll()
            if code is None:
                continue
            log.close()
            del running[pid]
            for c, n_before in zip(unit, before, strict=True):
                records = read_runs(os.path.join(out_dir, c.dir))
                outcome = worker_outcome(records[n_before:], code)
                if is_failure(outcome):
                    failed += 1
                print(
                    f"[grid] {c.id}: {outcome} ({format_seconds(time.time() - t0)}, worker {pid}; log "
                    f"{os.path.join(out_dir, unit[0].dir, WORKER_LOG)})",
                    flush=True,
                )
    return failed


def worker_command(unit: Sequence[Cell], out_dir: str, worker_args: Sequence[str], pack: bool) -> list[str]:
    """The command line of the worker that trains ``unit`` (one cell, or a pack of one env's cells)
    into ``out_dir``: ``mjx-vcf grid SPEC ... --only id=ENV/LABEL,...``, which resumes and records
    exactly as a sequential run does. ``worker_args`` starts with the spec path. Cells are named by
    id, not method and env: the cells of a sweep share both."""
    only = ",".join(f"id={c.id}" for c in unit)
    return [
        sys.executable, "-m", "mjx_vcf.cli", "grid", *worker_args, "--out", out_dir,
        "--only", only, "--no-report", "--quiet", *(["--pack"] if pack else []),
    ]  # fmt: skip


def worker_env(base: Mapping[str, str], gpu_fraction: float | None = None) -> dict[str, str]:
    """The environment of a worker this process launches: ``base``, this process as the parent the
    worker dies with (:func:`die_with_parent`), and a GPU memory policy. Workers that share a GPU
    must not each preallocate most of it (XLA's default), so they allocate on demand -- or, with
    ``gpu_fraction`` (the share of one GPU a unit was given), take at most that share. A policy
    the caller set (XLA_PYTHON_CLIENT_MEM_FRACTION) wins."""
    env = {**base, PARENT_ENV: str(os.getpid())}
    if "XLA_PYTHON_CLIENT_MEM_FRACTION" in env:
        return env
    if gpu_fraction is not None and 0 < gpu_fraction < 1:
        # Headroom for the CUDA context and the allocator of the other unit on the card.
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.9 * gpu_fraction:.3f}"
    else:
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    return env


def worker_outcome(new_records: list[dict[str, Any]], code: int) -> str:
    """A cell's outcome from the records its worker added (none: it never trained the cell)."""
    if not new_records:
        if code == 0:  # the worker found the cell locked by another live process
            return f"{BUSY} another process (see the worker's log)"
        return f"failed: worker exited {code} before training"
    outcome = new_records[-1]["outcome"]
    return f"failed: worker exited {code}" if code != 0 and outcome == "done" else outcome
