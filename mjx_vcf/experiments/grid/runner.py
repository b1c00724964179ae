"""Running a grid: every planned cell that is not done, trained (or resumed) by one
``Trainer`` run per cell -- or per pack of cells sharing one program -- with a record per
invocation.

The seeds of a cell train together in one program (vmap), so a cell is one ``Trainer.run``. Each
cell owns a run directory whose ``config.json`` hash says exactly what it trained, so
``mjx-vcf grid SPEC --out DIR`` can simply be repeated (or split into time-limited calls, or
sharded over machines) until the grid is complete:

* a cell with ``summary.json`` and a matching config hash is done and skipped;
* a cell with a matching ``config.json`` but no summary was interrupted and resumes from its newest
  complete checkpoint (or restarts cleanly when none was written);
* a cell whose stored config differs from the spec is refused, before anything trains, with the
  differing fields named: results are never silently mixed across configurations;
* a cell that needs a VLM runs only when a usable provider is configured; otherwise it is recorded
  as "not run: needs a VLM provider" (:mod:`mjx_vcf.experiments.grid.cells`).

Statistics, figures and RESULTS.md come from :mod:`mjx_vcf.experiments.report.report`, from stored
numbers only; both read the grid directory through :mod:`mjx_vcf.experiments.grid.layout`.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import time
import traceback
from collections.abc import Mapping, Sequence
from typing import Any

import jax

from mjx_vcf.errors import UserError
from mjx_vcf.experiments.grid.cells import Cell, plan, select, shard, status_line, write_plan
from mjx_vcf.experiments.grid.cluster import RaySettings
from mjx_vcf.experiments.grid.layout import (
    BUSY,
    ERROR_FILE,
    RUNS_FILE,
    STOPPED,
    CellStatus,
    cell_status,
    config_diff,
    is_failure,
    read_json,
    read_runs,
)
from mjx_vcf.experiments.grid.spec import GridSpec
from mjx_vcf.experiments.grid.workers import LAUNCH_CUTOFF, run_parallel
from mjx_vcf.host import checkpoint, runlock
from mjx_vcf.host.runlog import clear_logs, format_seconds, write_json_atomic, write_text_atomic
from mjx_vcf.host.trainer import Trainer
from mjx_vcf.program.packing import pack_key


def has_complete_checkpoint(run_dir: str) -> bool:
    """Whether a cell's run directory holds a complete checkpoint to resume from."""
    root = os.path.join(run_dir, checkpoint.CHECKPOINT_DIR)
    return any(checkpoint.is_complete(os.path.join(root, str(s))) for s in checkpoint.steps(run_dir))


def _clear_logs(run_dir: str) -> None:
    """Start a cell afresh: drop logs of an attempt that never reached a checkpoint (appending to
    them would duplicate evaluation steps). Only files the trainer (or the grid) writes are removed."""
    clear_logs(run_dir)
    if os.path.exists(os.path.join(run_dir, ERROR_FILE)):
        os.remove(os.path.join(run_dir, ERROR_FILE))


def _machine() -> dict[str, Any]:
    dev = jax.devices()[0]
    return {
        "host": platform.node(),
        "platform": dev.platform,
        "device_kind": getattr(dev, "device_kind", str(dev)),
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
    }


def run_cell(cell: Cell, out_dir: str, *, quiet: bool = False) -> dict[str, Any]:
    """Train (or resume) one cell; returns the invocation record appended to its grid_runs.json."""
    return run_pack([cell], out_dir, quiet=quiet)[0]


def make_packs(cells: Sequence[Cell], statuses: Mapping[int, CellStatus]) -> list[list[Cell]]:
    """Group ``cells`` into packs that can share one Program (packing.pack_key: same env, physics,
    env count and schedule), in grid order. Cells that need the host VLM channel, and cells whose
    last attempt failed (a deterministic failure must only block itself), run alone."""
    packs: dict[str, list[Cell]] = {}
    alone: list[list[Cell]] = []
    for c in cells:
        if c.config.needs_vlm or statuses[c.index].status == "failed":
            alone.append([c])
        else:
            packs.setdefault(pack_key(c.config), []).append(c)
    return sorted([*packs.values(), *alone], key=lambda p: p[0].index)


def run_pack(
    cells: Sequence[Cell], out_dir: str, *, quiet: bool = False, deadline: float | None = None
) -> list[dict[str, Any]]:
    """Train (or resume) ``cells`` -- one cell, or a pack (:func:`make_packs`) as one packed
    Program; one invocation record per cell, appended to each cell's grid_runs.json.
    ``deadline``: see ``Trainer.run`` (the cells then stay partial, outcome ``stopped ...``).
    The cells' run directories are locked first (mjx_vcf.host.runlock): when another live process
    holds one, nothing is written and the records say so (outcome ``skipped: being written ...``)."""
    run_dirs = [os.path.join(out_dir, c.dir) for c in cells]
    try:
        with runlock.holding(run_dirs, "cell"):
            return _run_locked(cells, run_dirs, quiet, deadline)
    except runlock.RunBusy as e:
        outcome = f"{BUSY} {f'process {e.pid}' if e.pid else 'another process'} ({e.run_dir})"
        print(f"[grid] {', '.join(c.id for c in cells)}: {outcome}", flush=True)
        return [{"outcome": outcome, "action": "skipped", "wall_s": 0.0} for _ in cells]


def _run_locked(
    cells: Sequence[Cell], run_dirs: Sequence[str], quiet: bool, deadline: float | None
) -> list[dict[str, Any]]:
    """:func:`run_pack`'s body, with the cells' run directories locked."""
    statuses = [cell_status(d, c.config_hash, c.reason) for c, d in zip(cells, run_dirs, strict=True)]
    # A pack resumes from the newest round every member has; members without a checkpoint make
    # the whole pack start afresh (the trainer then drops their logs itself).
    resume = any(
        s.status in ("partial", "failed") and has_complete_checkpoint(d)
        for s, d in zip(statuses, run_dirs, strict=True)
    )
    for d in run_dirs:
        if not resume:
            _clear_logs(d)
        os.makedirs(d, exist_ok=True)
    configs = [
        dataclasses.replace(c.config, out_dir=d, progress=c.config.progress and not quiet)
        for c, d in zip(cells, run_dirs, strict=True)
    ]
    base: dict[str, Any] = {
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "action": "resume" if resume else "fresh",
        **({"packed_with": [c.id for c in cells]} if len(cells) > 1 else {}),
        **_machine(),
    }
    t0 = time.time()
    outcome, error = "done", None
    try:
        trainer = Trainer(configs[0], run_dirs[0]) if len(cells) == 1 else Trainer.packed(configs, run_dirs)
        result = trainer.run(resume=resume, deadline=deadline)
        if trainer.stopped_at_deadline:
            steps = (result[0] if isinstance(result, list) else result)["env_steps_per_seed"]
            outcome = f"{STOPPED}: time limit reached at {steps:,} env steps/seed (checkpointed)"
    except Exception as e:  # one broken cell must not cost the rest of a many-hour grid
        outcome = f"failed: {type(e).__name__}: {e}"
        error = f"{type(e).__name__}: {e}\n\n{traceback.format_exc()}"
    record = {**base, "outcome": outcome, "wall_s": time.time() - t0}
    for d in run_dirs:
        if error is None and os.path.exists(os.path.join(d, ERROR_FILE)):
            os.remove(os.path.join(d, ERROR_FILE))
        elif error is not None:
            write_text_atomic(os.path.join(d, ERROR_FILE), error)
        write_json_atomic(os.path.join(d, RUNS_FILE), [*read_runs(d), record])
    return [dict(record) for _ in run_dirs]


def busy_cells(cells: Sequence[Cell], out_dir: str) -> dict[int, int]:
    """``{cell index: pid}`` of the cells whose run directory another live process is writing
    (a second grid on the same folder, or workers of one whose parent was killed): they are left
    to it, never trained beside it."""
    pids = {c.index: runlock.holder(os.path.join(out_dir, c.dir)) for c in cells}
    return {i: pid for i, pid in pids.items() if pid is not None}


def run_grid(
    spec: GridSpec,
    out_dir: str,
    *,
    only: Sequence[str] = (),
    dry_run: bool = False,
    shard_spec: str | None = None,
    stop_after: float | None = None,
    quiet: bool = False,
    jobs: int = 1,
    worker_args: Sequence[str] = (),
    pack: bool = False,
    deadline: float | None = None,
    ray_settings: RaySettings | None = None,
) -> int:
    """Run every selected cell that is not done; returns the exit status (1 if any cell failed).

    ``pack`` trains the cells that can share a Program (:func:`make_packs`) as one packed run:
    each env's physics is compiled once for all its methods and stepped as one batch.
    ``jobs > 1`` trains up to that many cells (or packs) at once, each in its own
    ``mjx-vcf grid --only`` worker process (``worker_args``: the spec path and the options every
    worker repeats). ``deadline`` (a ``time.time()`` value): running programs checkpoint and stop
    before it (``Trainer.run``), and no cell starts after it. ``ray_settings``: each unit is a
    Ray task on a cluster instead (:mod:`mjx_vcf.experiments.grid.ray_pool`), with the same
    worker command as ``jobs > 1``."""
    cells = plan(spec)
    chosen = select(cells, only)
    if shard_spec:
        idx, sep, cnt = shard_spec.partition("/")
        if not sep or not idx.isdigit() or not cnt.isdigit() or not 0 <= int(idx) < int(cnt):
            raise UserError(f"--shard expects I/N with 0 <= I < N, got {shard_spec!r}")
        chosen = shard(chosen, int(idx), int(cnt))
    statuses = {c.index: cell_status(os.path.join(out_dir, c.dir), c.config_hash, c.reason) for c in chosen}
    if dry_run:
        print(f"[grid] {spec.name}: {len(chosen)} of {len(cells)} cells -> {out_dir}")
        for i, c in enumerate(chosen, 1):
            print(status_line(i, len(chosen), c, statuses[c.index]))
        counts: dict[str, int] = {}
        for s in statuses.values():
            counts[s.status] = counts.get(s.status, 0) + 1
        print("[grid] " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
        return 0
    damaged = [c for c in chosen if statuses[c.index].status == "damaged"]
    if damaged:
        raise UserError(
            ", ".join(f"{os.path.join(out_dir, c.dir)}: {statuses[c.index].detail}" for c in damaged)
            + ". Restore the file, or delete the cell's directory to rerun it."
        )
    changed = [c for c in chosen if statuses[c.index].status == "changed"]
    if changed:
        lines = []
        for c in changed:
            run_dir = os.path.join(out_dir, c.dir)
            diff = config_diff(
                read_json(os.path.join(run_dir, "config.json")), json.loads(c.config.to_json())
            )
            lines.append(f"{run_dir} ({'; '.join(diff[:4]) or 'hash differs'})")
        raise UserError(
            f"{len(changed)} cell(s) were run with a different config than the spec now gives: "
            + ", ".join(lines)
            + ". Delete those directories to rerun them, or use another --out."
        )
    write_plan(spec, cells, out_dir)
    busy = busy_cells([c for c in chosen if c.runnable and statuses[c.index].status != "done"], out_dir)
    todo = [c for c in chosen if c.runnable and statuses[c.index].status != "done" and c.index not in busy]
    print(
        f"[grid] {spec.name}: {len(chosen)} cells selected, {len(todo)} to train, "
        f"{sum(statuses[c.index].status == 'done' for c in chosen)} done, "
        f"{sum(not c.runnable for c in chosen)} not run (need a VLM provider) -> {out_dir}",
        flush=True,
    )
    t_start = time.time()
    for i, c in enumerate(chosen, 1):
        if not c.runnable or statuses[c.index].status == "done":
            print(f"[grid] {status_line(i, len(chosen), c, statuses[c.index])} -> skipped", flush=True)
        elif c.index in busy:
            line = status_line(i, len(chosen), c, statuses[c.index])
            print(f"[grid] {line} -> {BUSY} process {busy[c.index]}", flush=True)
    # Units of work: one cell each, or with --pack the cells that share one Program.
    units = make_packs(todo, statuses) if pack else [[c] for c in todo]
    # No cell starts after --stop-after or the --time-limit deadline (an absolute time for both
    # paths; parallel workers get the deadline itself through worker_args).
    cutoffs = [t for t in (None if stop_after is None else t_start + stop_after, deadline) if t is not None]
    launch_until = min(cutoffs) if cutoffs else None
    if ray_settings is not None:
        # Only here: Ray is an optional extra (the CLI checked that it is installed).
        from mjx_vcf.experiments.grid.ray_pool import run_ray

        failed = run_ray(units, chosen, statuses, out_dir, worker_args, launch_until, pack, ray_settings)
        # A worker on a node that saw only a copy of the spec wrote a plan naming that copy.
        write_plan(spec, cells, out_dir)
        return _finish(t_start, failed)
    if jobs > 1:
        failed = run_parallel(units, chosen, statuses, out_dir, jobs, worker_args, launch_until, pack)
        return _finish(t_start, failed)
    position = {c.index: i for i, c in enumerate(chosen, 1)}
    spent_s, spent_work, failed = 0.0, 0, 0
    remaining = sum(c.horizon * len(c.seeds) for c in todo)
    for unit in units:
        elapsed = time.time() - t_start
        if launch_until is not None and time.time() >= launch_until:
            print(f"[grid] {LAUNCH_CUTOFF}: not starting {unit[0].id} and later cells", flush=True)
            break
        eta = (
            f"{format_seconds(spent_s / spent_work * remaining)}"
            if spent_work
            else "? (after the first cell)"
        )
        for c in unit:
            verb = f"training, packed with {len(unit) - 1} more" if len(unit) > 1 else "training"
            print(
                f"[grid] {status_line(position[c.index], len(chosen), c, statuses[c.index])} -> {verb} | "
                f"elapsed {format_seconds(elapsed)} | eta {eta}",
                flush=True,
            )
        records = run_pack(unit, out_dir, quiet=quiet, deadline=deadline)
        work = sum(c.horizon * len(c.seeds) for c in unit)
        spent_s, spent_work, remaining = spent_s + records[0]["wall_s"], spent_work + work, remaining - work
        for c, record in zip(unit, records, strict=True):
            if is_failure(record["outcome"]):
                failed += 1
            print(
                f"[grid] {c.id}: {record['outcome']} ({format_seconds(record['wall_s'])}, {record['action']})",
                flush=True,
            )
    return _finish(t_start, failed)


def _finish(t_start: float, failed: int) -> int:
    print(f"[grid] finished in {format_seconds(time.time() - t_start)}; {failed} cell(s) failed", flush=True)
    return 1 if failed else 0
