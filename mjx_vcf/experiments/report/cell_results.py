"""A grid's cells as stored: each cell's status, learning curve, final per-seed success,
statistics and where it ran, read from what ``mjx-vcf grid`` and the trainer left on disk.

Nothing is trained or evaluated here; every number is a logged one.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mjx_vcf.experiments.grid.layout import NOT_RUN_VLM, cell_status, load_grid, read_runs
from mjx_vcf.experiments.grid.spec import format_steps
from mjx_vcf.experiments.report.log_check import log_problems
from mjx_vcf.experiments.report.stats import SeedStats, seed_stats
from mjx_vcf.host.runlog import metrics_rows, read_evals, read_summary


@dataclasses.dataclass
class CellResult:
    """One cell as stored: status, curve, final per-seed success, statistics, where it ran."""

    cell: dict[str, Any]
    status: str
    detail: str
    run_dir: str
    steps: np.ndarray
    success: np.ndarray
    seeds: list[int]
    stats: SeedStats | None = None
    """Final success statistics; only for finished cells."""
    wall_s: float | None = None
    packed_with: list[str] | None = None
    """Methods that trained in one packed program with this cell (their wall-clock is shared)."""
    compile_s: float | None = None
    backend: str | None = None
    device: str | None = None
    machine: str = ""
    resumes: int = 0
    vlm_warning: str | None = None
    """The run's VLM-channel warning (failed calls by kind, or no answer at all), from its summary."""

    @property
    def done(self) -> bool:
        return self.status == "done"

    @property
    def final_steps(self) -> int | None:
        return int(self.steps[-1]) if len(self.steps) else None

    @property
    def final(self) -> list[float]:
        return [float(v) for v in self.success[-1]] if len(self.steps) else []

    @property
    def label(self) -> str:
        return self.cell["label"]

    def success_at(self, env_steps: int) -> list[float] | None:
        """Each seed's evaluation at exactly ``env_steps`` (None if the curve has none there).

        A run's evaluation at step k is what a run of horizon k logs at its end (k a whole number of
        evaluation chunks): no schedule of the device program depends on ``total_steps`` (PER's
        beta anneals over its own ``beta_steps``) and evaluation episodes depend only on the seed
        and the evaluation's index (tests/host/test_trainer.py: a 400-step pack's evaluations are the
        600-step run's)."""
        hit = np.flatnonzero(self.steps == env_steps)
        return [float(v) for v in self.success[hit[0]]] if len(hit) else None

    @property
    def horizon_stamp(self) -> str:
        steps = self.final_steps if self.done and self.final_steps else self.cell["horizon"]
        return format_steps(int(steps))

    def short_status(self) -> str:
        """The status without its explanation (tables); :meth:`status_text` has the whole reason."""
        return NOT_RUN_VLM if self.status == "not-run-needs-VLM" else self.status

    def status_text(self) -> str:
        if self.status == "not-run-needs-VLM":
            return self.detail
        if self.status == "partial":
            if not self.final_steps:
                return "partial (interrupted before its first evaluation; rerun the grid to resume)"
            # The newest evaluation is worth seeing (how far it got, where it was heading), but it is
            # not the cell's result: it never enters the tables, averages or Figure 1.
            latest = seed_stats(self.final)
            seeds = " / ".join(f"{v:.2f}" for v in self.final)
            return (
                f"partial (interrupted; latest evaluation at {self.final_steps:,} env steps/seed: "
                f"{latest.fmt()}, seeds {seeds}; not a final result; rerun the grid to resume)"
            )
        return f"{self.status}: {self.detail}" if self.detail else self.status


def _events(run_dir: str) -> tuple[dict[str, Any] | None, int]:
    """(the first 'start' event, number of 'resume' events) of a run's metrics.jsonl."""
    start, resumes = None, 0
    for r in metrics_rows(run_dir):
        if r.get("kind") == "event" and r.get("event") == "start" and start is None:
            start = r
        elif r.get("kind") == "event" and r.get("event") == "resume":
            resumes += 1
    return start, resumes


def _machine(run_dir: str, start: Mapping[str, Any] | None) -> str:
    """'cuda:0 (mjx) · NVIDIA H100 80GB HBM3' — the trainer's start event plus the grid's run records."""
    parts = []
    if start:
        parts.append(f"{start.get('device', '?')} ({start.get('backend', '?')})")
    runs = read_runs(run_dir)
    if runs:  # run_cell writes the file with its first record, so absent == empty
        kinds = []
        for r in runs:
            k = f"{r.get('device_kind', '?')}" + (
                f", {r['cpu_count']} CPUs" if r.get("platform") == "cpu" else ""
            )
            if k not in kinds:
                kinds.append(k)
        parts.append(" + ".join(kinds))
    return " · ".join(parts)


def load_cell(out_dir: str, cell: Mapping[str, Any]) -> CellResult:
    run_dir = os.path.join(out_dir, cell["dir"])
    st = cell_status(run_dir, cell["config_hash"], cell.get("reason", ""))
    res = CellResult(
        dict(cell),
        st.status,
        st.detail,
        run_dir,
        np.zeros(0),
        np.zeros((0, len(cell["seeds"]))),
        list(cell["seeds"]),
    )
    if st.status in ("not-run-needs-VLM", "pending", "changed", "damaged") or not os.path.exists(
        os.path.join(run_dir, "metrics.jsonl")
    ):
        return res
    summary = read_summary(run_dir) if st.status == "done" else None
    problems = log_problems(run_dir, summary, res.seeds)
    if problems:  # no number of a damaged log is shown: it could be any of them
        res.status = "damaged"
        more = f" (and {len(problems) - 2} more)" if len(problems) > 2 else ""
        res.detail = "; ".join(problems[:2]) + more + "; not reported (rerun the cell with --overwrite)"
        return res
    steps, success, seeds = read_evals(run_dir)
    if len(steps):
        res.steps, res.success, res.seeds = steps, success, list(seeds) or res.seeds
    start, res.resumes = _events(run_dir)
    res.machine = _machine(run_dir, start)
    res.backend = start.get("backend") if start else None
    res.device = start.get("device") if start else None
    if summary is not None:  # cell_status validated it; None only if it changed since
        res.wall_s = summary.get("wall_s")
        res.packed_with = summary.get("packed_with")
        # Older runs stored their first chunk's time including compilation under another name.
        res.compile_s = summary.get("compile_s", summary.get("first_chunk_s_incl_compile"))
        vlm = summary.get("vlm")
        res.vlm_warning = vlm.get("warning") if isinstance(vlm, dict) else None
        if len(steps):
            res.stats = seed_stats(res.final)
    return res


def load_results(out_dir: str) -> tuple[dict[str, Any], list[CellResult]]:
    """A grid's plan (grid.json) and every cell of it as stored."""
    grid = load_grid(out_dir)
    return grid, [load_cell(out_dir, c) for c in grid["cells"]]


def methods_in_order(grid: Mapping[str, Any], results: Sequence[CellResult]) -> list[str]:
    """Legend order: the grid's method order, one entry per label (a provider makes its own label)."""
    labels: list[str] = []
    for m in grid["methods"]:
        for r in results:
            if r.cell["method"] == m and r.label not in labels:
                labels.append(r.label)
    return labels
