"""Grid units as Ray tasks (``mjx-vcf grid --launcher ray``): every unit the local pool would give
a worker process (a cell, or a pack with ``--pack``) becomes one Ray task, placed by Ray on a node
with the CPUs and GPUs it asks for.

A task runs the local pool's worker command (:func:`workers.worker_command`) on its node, so a
unit resumes, hashes its config and writes its files exactly as a local worker does; this module
adds only what a cluster needs:

* storage: where the node sees the results folder (shared storage; checked with a token file the
  driver writes) the worker trains in it directly and resumes from the newest complete checkpoint.
  Where it does not, the worker trains in a node-local scratch folder from scratch, and the task
  returns the unit's run files (never its checkpoints), which the driver writes atomically;
* faults: a unit whose worker, Ray worker or node died is submitted again (up to ``retries``
  times); the final table says how many retries each unit needed;
* stopping: Ctrl-C or SIGTERM of the driver cancels every task; a cancelled task stops its worker
  (SIGTERM, then SIGKILL), and a worker whose Ray worker process dies dies with it
  (:func:`workers.die_with_parent`, as under the local pool), so no orphan keeps writing into a
  run directory a relaunch resumes.

Ray is imported at the top: the runner imports this module only for ``--launcher ray``, after
:func:`cluster.require_ray` has checked that Ray is there.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from mjx_vcf.errors import UserError
from mjx_vcf.experiments.grid.cells import Cell, status_line
from mjx_vcf.experiments.grid.cluster import RaySettings
from mjx_vcf.experiments.grid.layout import ERROR_FILE, RUNS_FILE, STOPPED, CellStatus, is_failure, read_runs
from mjx_vcf.experiments.grid.workers import (
    LAUNCH_CUTOFF,
    WORKER_LOG,
    sigterm_raises,
    stop_workers,
    worker_command,
    worker_env,
    worker_outcome,
)
from mjx_vcf.host import runlock
from mjx_vcf.host.runlog import TB_DIR, atomic_path, format_seconds, write_json_atomic

TOKEN_FILE = ".grid_storage_token"
"""Written into the results folder by the driver; a node that reads the same token sees the
driver's folder (shared storage), not a same-named local one."""
CANCEL_GRACE_S = 30.0
"""How long cancelled tasks get to stop their workers before they are killed outright."""
PROBE_TIMEOUT_S = 60.0
"""Bound on the start-up check of which nodes see the results folder."""


@dataclasses.dataclass
class UnitRun:
    """One unit's submissions: the task now running it and what it reported."""

    unit: list[Cell]
    attempts: int = 0
    started: dict[str, Any] | None = None
    t0: float = 0.0
    retries_why: list[str] = dataclasses.field(default_factory=list)
    """Why each retry was needed (the error of the attempt before it)."""
    before: list[int] = dataclasses.field(default_factory=list)
    """Each cell's grid_runs.json records when this attempt was submitted."""
    outcomes: list[str] = dataclasses.field(default_factory=list)
    """One per cell once the unit is over (as in its grid_runs.json)."""


# -- on the node ------------------------------------------------------------------------------------


def _node_info(storage: str) -> dict[str, Any]:
    """Where a task runs, for the driver's progress lines."""
    return {
        "event": "start",
        "node": ray.util.get_node_ip_address(),
        "host": platform.node(),
        "pid": os.getpid(),
        "gpus": [str(g) for g in ray.get_gpu_ids()],
        "storage": storage,
    }


def sees_token(out_dir: str, token: str) -> bool:
    """Whether this process sees the driver's results folder (the token the driver wrote there)."""
    try:
        with open(os.path.join(out_dir, TOKEN_FILE)) as f:
            return f.read().strip() == token
    except OSError:
        return False


def _spec_on_node(root: str, spec_path: str, spec_text: str) -> str:
    """The driver's grid spec on this node: its own path where the node sees the same file (so the
    worker's grid.json names it as a local worker's would), else a copy under ``root``."""
    try:
        with open(spec_path) as f:
            if f.read() == spec_text:
                return spec_path
    except OSError:
        pass
    folder = os.path.join(root, "specs", hashlib.sha256(spec_text.encode()).hexdigest()[:12])
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, os.path.basename(spec_path))
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(spec_text)
    return path


def collect_run_files(root: str, unit: Sequence[Cell]) -> dict[str, bytes]:
    """A unit's run files under ``root``, keyed by their path relative to it: every file of each
    cell's directory and of its TensorBoard folder; checkpoints and any other folder stay behind."""
    files: dict[str, bytes] = {}
    for c in unit:
        cell_dir = os.path.join(root, c.dir)
        for base, dirs, names in os.walk(cell_dir):
            rel = os.path.relpath(base, cell_dir)
            if rel == ".":
                dirs[:] = [d for d in dirs if d == TB_DIR]
                # The lock is the results folder's own: replacing its file would break a holder's flock.
                names = [n for n in names if n != runlock.LOCK_FILE]
            for name in names:
                with open(os.path.join(base, name), "rb") as f:
                    files[os.path.normpath(os.path.join(c.dir, rel, name))] = f.read()
    return files


def _run_worker(cmd: Sequence[str], log_path: str, gpu_fraction: float) -> int:
    """The worker command on this node, its output appended to ``log_path``; returns its exit
    status. A cancelled task (KeyboardInterrupt here) stops the worker before it returns."""
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    env = worker_env(os.environ, gpu_fraction)
    with open(log_path, "a") as log:
        proc = subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            while True:  # short waits: Ray's cancellation is raised between Python bytecodes
                try:
                    return proc.wait(timeout=0.5)
                except subprocess.TimeoutExpired:
                    continue
        finally:
            stop_workers([proc])


def unit_task(
    unit: Sequence[Cell],
    worker_args: Sequence[str],
    spec_text: str,
    out_dir: str,
    token: str,
    settings: RaySettings,
    pack: bool,
    gpu_fraction: float,
) -> Iterator[dict[str, Any]]:
    """One unit on its node, as a streaming Ray task: yields where it runs as soon as it starts,
    then the worker's exit status and, when it trained in scratch, its run files."""
    shared = sees_token(out_dir, token)
    if settings.storage == "shared" and not shared:
        raise UserError(f"{platform.node()} does not see {out_dir} (--storage shared); use --storage auto")
    direct = shared and settings.storage != "copy"
    root = os.path.join(settings.scratch or os.path.join(tempfile.gettempdir(), "mjx-vcf-grid"), token)
    work = out_dir if direct else os.path.join(root, "units", unit[0].dir.replace(os.sep, "_"))
    if not direct:  # no checkpoint of an earlier attempt is trusted here: restart cleanly
        shutil.rmtree(work, ignore_errors=True)
    spec_path = _spec_on_node(root, worker_args[0], spec_text)
    yield _node_info("shared" if direct else "copy")
    cmd = worker_command(unit, work, [spec_path, *worker_args[1:]], pack)
    code = _run_worker(cmd, os.path.join(work, unit[0].dir, WORKER_LOG), gpu_fraction)
    files = {} if direct else collect_run_files(work, unit)
    if not direct:
        shutil.rmtree(work, ignore_errors=True)
    yield {"event": "end", "returncode": code, "files": files, "work": work}


def _probe(out_dir: str, token: str) -> dict[str, Any]:
    return {"host": platform.node(), "sees": sees_token(out_dir, token)}


# -- on the driver ----------------------------------------------------------------------------------


RECORDS_RUN_DIR = ("config.json", "summary.json")
"""Run files that name their run directory (out_dir, the learning curve's path)."""


def write_returned_files(
    out_dir: str, unit: Sequence[Cell], files: Mapping[str, bytes], work: str | None = None
) -> None:
    """Write a unit's returned run files into ``out_dir``, each whole or not at all; a cell's
    ``summary.json`` (what makes it done) last, its ``grid_runs.json`` records appended to the
    ones already there (the scratch run holds only this invocation's). ``work``: the scratch
    folder the unit trained in, renamed to ``out_dir`` where a run file names it."""
    for c in unit:
        cell_dir = os.path.join(out_dir, c.dir)
        own = {rel: data for rel, data in files.items() if rel.startswith(c.dir + os.sep)}
        names = {os.path.relpath(rel, c.dir) for rel in own}
        if ERROR_FILE not in names and os.path.exists(os.path.join(cell_dir, ERROR_FILE)):
            os.remove(os.path.join(cell_dir, ERROR_FILE))
        last = sorted(own, key=lambda rel: (rel.endswith(os.sep + "summary.json"), rel))
        for rel in last:
            path = os.path.join(out_dir, rel)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            if os.path.basename(rel) == RUNS_FILE and os.path.dirname(rel) == c.dir:
                write_json_atomic(path, [*read_runs(cell_dir), *json.loads(own[rel])])
                continue
            data = own[rel]
            if work and os.path.basename(rel) in RECORDS_RUN_DIR:
                data = data.replace(work.encode(), out_dir.encode())
            with atomic_path(path) as tmp, open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())


def _connect(address: str | None) -> bool:
    """Join the cluster (or start one on this machine); True when this process started Ray and so
    shuts it down at the end."""
    if ray.is_initialized():  # the caller's own ray.init()
        return False
    # A cluster started here (no --address) serves this process alone, so it listens on the
    # loopback interface only; a lab cluster is started with `ray start --head` (docs/cluster.md).
    local = {"_node_ip_address": "127.0.0.1"} if address is None else {}
    try:
        ray.init(address=address, log_to_driver=False, **local)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise UserError(f"cannot reach the Ray cluster at {address}: {e}") from None
    return True


def _gpus_per_unit(settings: RaySettings) -> float:
    """GPUs a unit asks for: as set, else one where the cluster has GPUs and none where it has none
    (a task asking for a GPU that no node has would wait forever)."""
    have = ray.cluster_resources().get("GPU", 0.0)
    if settings.gpus_per_unit is None:
        return 1.0 if have else 0.0
    if settings.gpus_per_unit > have:
        raise UserError(f"--gpus-per-unit {settings.gpus_per_unit:g}: the Ray cluster has {have:g} GPU(s)")
    return settings.gpus_per_unit


def _storage_line(out_dir: str, token: str, settings: RaySettings) -> str:
    """Which storage mode is on, from a probe of every live node (bounded)."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    probe = ray.remote(num_cpus=0)(_probe)
    refs = [
        probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote(
            out_dir, token
        )
        for n in nodes
    ]
    ready, _ = ray.wait(refs, num_returns=len(refs), timeout=PROBE_TIMEOUT_S)
    seen = [ray.get(r) for r in ready]
    blind = sorted({s["host"] for s in seen if not s["sees"]})
    counted = f"{sum(s['sees'] for s in seen)} of {len(nodes)} node(s) see {out_dir}"
    if len(seen) < len(nodes):
        counted += f" ({len(nodes) - len(seen)} did not answer in {PROBE_TIMEOUT_S:.0f} s)"
    if settings.storage == "shared" and blind:
        raise UserError(f"--storage shared: {', '.join(blind)} do(es) not see {out_dir}")
    scratch = settings.scratch or "<tmp>/mjx-vcf-grid"
    copy = f"tasks return their run files (no checkpoints) and the driver writes them; scratch {scratch}"
    if settings.storage == "copy":
        return f"storage: copy (forced; {counted}): {copy}"
    if not blind:
        return f"storage: shared ({counted}): units train in it and resume from its checkpoints"
    return f"storage: auto ({counted}): units on {', '.join(blind)} train in scratch and {copy}"


def run_ray(
    units: Sequence[Sequence[Cell]],
    chosen: Sequence[Cell],
    statuses: Mapping[int, CellStatus],
    out_dir: str,
    worker_args: Sequence[str],
    launch_until: float | None,
    pack: bool,
    settings: RaySettings,
) -> int:
    """Train ``units`` as Ray tasks; returns how many cells failed. ``worker_args`` are the local
    pool's (the spec path first)."""
    worker_args = [os.path.abspath(worker_args[0]), *worker_args[1:]]
    with open(worker_args[0]) as f:
        spec_text = f.read()
    out_dir = os.path.abspath(out_dir)  # the tasks' working directory is not the driver's
    owns = _connect(settings.address)
    live: dict[Any, UnitRun] = {}
    try:
        gpus = _gpus_per_unit(settings)
        token = uuid.uuid4().hex
        with atomic_path(os.path.join(out_dir, TOKEN_FILE)) as tmp, open(tmp, "w") as f:
            f.write(token)
        _print_startup(out_dir, token, settings, gpus)
        task = ray.remote(unit_task).options(
            num_returns="streaming", num_cpus=1, num_gpus=gpus, max_retries=0
        )
        args = (
            worker_args,
            spec_text,
            out_dir,
            token,
            settings,
            pack,
            gpus,
        )
        submit = functools.partial(_submit, live, task, args)
        runs = [UnitRun(list(unit)) for unit in units]
        for run in runs:
            submit(run)
        with sigterm_raises():
            _drive(live, submit, chosen, statuses, out_dir, launch_until, settings.retries)
        _status_table(runs)
        return sum(is_failure(o) for run in runs for o in run.outcomes)
    finally:
        _cancel(live)
        if owns:
            ray.shutdown()


def _print_startup(out_dir: str, token: str, settings: RaySettings, gpus: float) -> None:
    res = ray.cluster_resources()
    nodes = sum(bool(n.get("Alive")) for n in ray.nodes())
    print(
        f"[grid] launcher: ray, {nodes} node(s), {res.get('CPU', 0):g} CPU(s), {res.get('GPU', 0):g} GPU(s); "
        f"each unit asks for 1 CPU and {gpus:g} GPU(s); up to {settings.retries} retries per unit",
        flush=True,
    )
    print(f"[grid] {_storage_line(out_dir, token, settings)}", flush=True)


def _submit(live: dict[Any, UnitRun], task: Any, args: tuple[Any, ...], run: UnitRun) -> None:
    """Start (or start again) ``run``'s unit as a task."""
    out_dir = args[2]
    run.before = [len(read_runs(os.path.join(out_dir, c.dir))) for c in run.unit]
    run.attempts += 1
    run.started, run.t0 = None, time.time()
    live[task.remote(run.unit, *args)] = run


def _retry_or_fail(run: UnitRun, why: str, submit: Callable[[UnitRun], None], retries: int) -> None:
    """A unit's worker or node died under it: submit it again, or give up after ``retries``."""
    where = f" on {run.started['host']}" if run.started else ""
    if run.attempts <= retries:
        run.retries_why.append(why)
        print(f"[grid] {run.unit[0].id}: {why}{where}; retry {run.attempts}/{retries}", flush=True)
        submit(run)
        return
    run.outcomes = [f"failed: {why}{where} (after {retries} retries)"] * len(run.unit)
    print(f"[grid] {run.unit[0].id}: {run.outcomes[0]}", flush=True)


def _drive(
    live: dict[Any, UnitRun],
    submit: Callable[[UnitRun], None],
    chosen: Sequence[Cell],
    statuses: Mapping[int, CellStatus],
    out_dir: str,
    launch_until: float | None,
    retries: int,
) -> None:
    """Follow every task to its end (``live`` shrinks to empty): print each unit's start and
    finish, resubmit units whose worker or node died, and once the launch cutoff passed cancel the
    units not yet started."""
    position = {c.index: i for i, c in enumerate(chosen, 1)}
    t_start = time.time()
    while live:
        if launch_until is not None and time.time() >= launch_until:
            _cancel_waiting(live)
        ready, _ = ray.wait(list(live), num_returns=1, timeout=1.0)
        for gen in ready:
            run = live.pop(gen)
            try:
                msg = ray.get(next(gen))
            except StopIteration:
                continue
            except ray.exceptions.RayTaskError as e:  # this module failed on the node: no fault to retry
                run.outcomes = [f"failed: {e.cause or e}".splitlines()[0]] * len(run.unit)
                print(f"[grid] {run.unit[0].id}: {run.outcomes[0]}", flush=True)
                continue
            except ray.exceptions.RayError as e:  # its Ray worker or its node died
                _retry_or_fail(run, type(e).__name__, submit, retries)
                continue
            if msg["event"] == "start":
                run.started = msg
                live[gen] = run
                _print_start(run, position, len(chosen), statuses, t_start)
            elif msg["returncode"] < 0:  # the worker itself was killed (the OOM killer, a signal)
                _retry_or_fail(run, f"worker killed by signal {-msg['returncode']}", submit, retries)
            else:
                _finish_unit(run, msg, out_dir)


def _cancel_waiting(live: dict[Any, UnitRun]) -> None:
    """The launch cutoff passed: cancel the units no node has started (they stay pending)."""
    waiting = [g for g, run in live.items() if run.started is None]
    if not waiting:
        return
    names = ", ".join(c.id for g in waiting for c in live[g].unit)
    print(f"[grid] {LAUNCH_CUTOFF}: not starting {names}", flush=True)
    for g in waiting:
        ray.cancel(g)
        run = live.pop(g)
        run.outcomes = [f"{STOPPED}: not started ({LAUNCH_CUTOFF})"] * len(run.unit)


def _print_start(
    run: UnitRun,
    position: Mapping[int, int],
    n_chosen: int,
    statuses: Mapping[int, CellStatus],
    t_start: float,
) -> None:
    s = run.started or {}
    for c in run.unit:
        print(
            f"[grid] {status_line(position[c.index], n_chosen, c, statuses[c.index])} -> ray task on "
            f"{s['host']} ({s['node']}), GPU {','.join(s['gpus']) or 'none'}, pid {s['pid']}, attempt "
            f"{run.attempts}, storage {s['storage']} | elapsed {format_seconds(time.time() - t_start)}",
            flush=True,
        )


def _finish_unit(run: UnitRun, msg: Mapping[str, Any], out_dir: str) -> None:
    """A unit's worker exited: its returned files written (non-shared storage), each cell's
    outcome read back as the local pool reads it."""
    if msg["files"]:
        write_returned_files(out_dir, run.unit, msg["files"], msg["work"])
    run.outcomes = [
        worker_outcome(read_runs(os.path.join(out_dir, c.dir))[n:], msg["returncode"])
        for c, n in zip(run.unit, run.before, strict=True)
    ]
    host = run.started["host"] if run.started else "?"
    for c, outcome in zip(run.unit, run.outcomes, strict=True):
        print(
            f"[grid] {c.id}: {outcome} ({format_seconds(time.time() - run.t0)}, {host}, attempt "
            f"{run.attempts}; log {os.path.join(out_dir, run.unit[0].dir, WORKER_LOG)})",
            flush=True,
        )


def _status_table(runs: Sequence[UnitRun]) -> None:
    """Every unit's cells: outcome, the node that finished it, how many retries it needed and why."""
    print("[grid] status (ray): cell | outcome | node | retries", flush=True)
    for run in runs:
        host = run.started["host"] if run.started else "-"
        why = f" ({', '.join(run.retries_why)})" if run.retries_why else ""
        for c, outcome in zip(run.unit, run.outcomes or ["not finished"] * len(run.unit), strict=True):
            print(
                f"[grid]   {c.id:<28} | {outcome[:60]:<60} | {host} | {len(run.retries_why)}{why}", flush=True
            )


def _cancel(live: dict[Any, UnitRun]) -> None:
    """Cancel every task still in ``live`` (the driver was interrupted): each stops its worker, and
    the cells stay resumable; tasks that have not stopped after CANCEL_GRACE_S are killed."""
    if not live:
        return
    pending = list(live)
    for gen in pending:
        ray.cancel(gen)
    deadline = time.time() + CANCEL_GRACE_S
    while pending and time.time() < deadline:
        ready, pending = ray.wait(pending, num_returns=len(pending), timeout=max(0.1, deadline - time.time()))
        for gen in ready:
            try:
                ray.get(next(gen))
                pending.append(gen)  # its start message: the cancellation is still on its way
            except (StopIteration, ray.exceptions.RayError):
                pass
    for gen in pending:
        ray.cancel(gen, force=True)
    print(
        f"[grid] cancelled {len(live)} unit(s); run the same command again to resume them",
        flush=True,
    )
    live.clear()
