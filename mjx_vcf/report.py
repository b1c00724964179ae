"""A grid's statistics, Figure 1, learning curves, Table 1 and RESULTS.md, from stored numbers only.

``mjx-vcf report results/fig1`` reads what ``mjx-vcf grid`` and the trainer left on disk (the
plan in ``grid.json``; per cell ``config.json``, ``metrics.jsonl``, ``summary.json``,
``grid_runs.json``; VLM probe outputs) and rebuilds every table, figure and the markdown report.
Nothing is trained or evaluated here, so a report can be regenerated anywhere, any time, and its
numbers are exactly the logged ones.

Statistics follow the paper (Appendix D): a cell's final success is each seed's last evaluation
(``eval_episodes`` fresh episodes, 20 by default), reported as mean ± SE over seeds with
SE = s / sqrt(n) and a 95% CI from the t distribution at n - 1 degrees of freedom.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import yaml

from mjx_vcf.errors import UserError
from mjx_vcf.grid import NOT_RUN_VLM, cell_status, format_steps, load_grid, read_runs
from mjx_vcf.runlog import (
    atomic_path,
    metrics_rows,
    read_evals,
    read_summary,
    read_train,
    write_json_atomic,
    write_text_atomic,
)

CONFIDENCE = 0.95
PROBE_VARIANT_ORDER = ("NARRATIVE", "ACTION", "ACHIEVED_GOAL", "ALL")
"""Table 1's row order."""


# ------------------------------------------------------------------------------------------------
# Statistics
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SeedStats:
    """Mean ± SE over independent replicates with a t-based confidence interval."""

    n: int
    mean: float
    sd: float
    se: float
    dof: int
    t_crit: float
    ci_low: float
    ci_high: float

    def to_json(self) -> dict[str, Any]:
        return {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in dataclasses.asdict(self).items()
        }

    def fmt(self, digits: int = 2) -> str:
        if self.n == 0:
            return "n/a"
        if math.isnan(self.se):
            return f"{self.mean:.{digits}f} (n={self.n})"
        return f"{self.mean:.{digits}f} ± {self.se:.{digits}f}"

    def fmt_ci(self, digits: int = 2) -> str:
        return "n/a" if math.isnan(self.ci_low) else f"[{self.ci_low:.{digits}f}, {self.ci_high:.{digits}f}]"


def t_interval(mean: float, se: float, dof: int, n: int, sd: float = math.nan) -> SeedStats:
    """The CI mean ± t(1 - (1 - CONFIDENCE) / 2, dof) · se (NaN when dof < 1)."""
    from scipy import stats

    if dof < 1 or math.isnan(se):
        return SeedStats(n, mean, sd, math.nan, dof, math.nan, math.nan, math.nan)
    t = float(stats.t.ppf(0.5 + CONFIDENCE / 2, dof))
    return SeedStats(n, mean, sd, se, dof, t, mean - t * se, mean + t * se)


def seed_stats(values: Sequence[float]) -> SeedStats:
    """Mean ± SE over seeds, 95% CI at n - 1 d.f. (the paper's protocol)."""
    a = np.asarray(values, np.float64)
    n = int(a.size)
    if n == 0:
        return SeedStats(0, math.nan, math.nan, math.nan, 0, math.nan, math.nan, math.nan)
    mean = float(a.mean())
    if n < 2:
        return SeedStats(n, mean, math.nan, math.nan, 0, math.nan, math.nan, math.nan)
    sd = float(a.std(ddof=1))
    return t_interval(mean, sd / math.sqrt(n), n - 1, n, sd)


def average_stats(parts: Sequence[SeedStats]) -> SeedStats:
    """The mean of independent cell means (e.g. a method's three-env average): SE = sqrt(Σ SE²) / k,
    CI at Σ(n - 1) d.f. (a pooled-variance approximation; exact when the SEs are equal)."""
    k = len(parts)
    mean = float(np.mean([p.mean for p in parts]))
    se = math.sqrt(sum(p.se**2 for p in parts)) / k
    return t_interval(mean, se, sum(p.n - 1 for p in parts), sum(p.n for p in parts))


def se_over_seeds(success: np.ndarray) -> np.ndarray:
    """Per-evaluation SE across seeds ([K, S] -> [K]); NaN with a single seed."""
    if success.shape[1] < 2:
        return np.full(success.shape[0], np.nan)
    return success.std(axis=1, ddof=1) / math.sqrt(success.shape[1])


# ------------------------------------------------------------------------------------------------
# Cells
# ------------------------------------------------------------------------------------------------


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
    if st.status in ("not-run-needs-VLM", "pending", "changed") or not os.path.exists(
        os.path.join(run_dir, "metrics.jsonl")
    ):
        return res
    try:
        steps, success, seeds = read_evals(run_dir)
    except json.JSONDecodeError:  # a torn last line of a run killed mid-write (partial cells only)
        res.detail = "metrics.jsonl has a half-written line; rerun the grid to resume and repair it"
        return res
    if len(steps):
        res.steps, res.success, res.seeds = steps, success, list(seeds) or res.seeds
    start, res.resumes = _events(run_dir)
    res.machine = _machine(run_dir, start)
    res.backend = start.get("backend") if start else None
    res.device = start.get("device") if start else None
    summary = read_summary(run_dir) if st.status == "done" else None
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
    grid = load_grid(out_dir)
    return grid, [load_cell(out_dir, c) for c in grid["cells"]]


def _methods_in_order(grid: Mapping[str, Any], results: Sequence[CellResult]) -> list[str]:
    """Legend order: the grid's method order, one entry per label (a provider makes its own label)."""
    labels: list[str] = []
    for m in grid["methods"]:
        for r in results:
            if r.cell["method"] == m and r.label not in labels:
                labels.append(r.label)
    return labels


# ------------------------------------------------------------------------------------------------
# Tables: cells.csv, summary.json
# ------------------------------------------------------------------------------------------------


def _fmt_wall(seconds: float | None) -> str:
    if seconds is None:
        return "—"
    from mjx_vcf.runlog import format_seconds

    return format_seconds(seconds)


def cell_row(r: CellResult, seeds: Sequence[int]) -> dict[str, Any]:
    c, s = r.cell, r.stats
    row: dict[str, Any] = {
        "env": c["env"],
        "method": c["method"],
        "label": c["label"],
        "provider": c.get("provider") or "",
        "stand_in": bool(c.get("stand_in")),
        "horizon": c["horizon"],
        "final_env_steps": r.final_steps if r.done else None,
        "status": r.status,
        "status_text": r.status_text(),
        "n_seeds": s.n if s else 0,
        "mean": s.mean if s else None,
        "se": s.se if s else None,
        "ci95_low": s.ci_low if s else None,
        "ci95_high": s.ci_high if s else None,
        "t_crit": s.t_crit if s else None,
        "dof": s.dof if s else None,
    }
    finals = dict(zip(r.seeds, r.final, strict=True)) if r.done else {}
    for seed in seeds:
        row[f"success_seed_{seed}"] = finals.get(seed)
    row.update(
        {
            "eval_episodes_per_seed": c.get("eval_episodes"),
            "wall_s": r.wall_s,
            "packed_with": " ".join(r.packed_with) if r.packed_with else None,
            "compile_s": r.compile_s,
            "backend": r.backend,
            "device": r.device,
            "machine": r.machine,
            "resumes": r.resumes,
            "config_hash": c["config_hash"],
            "dir": c["dir"],
        }
    )
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}


def write_cells_csv(path: str, rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["env"])
    w.writeheader()
    for row in rows:
        w.writerow({k: "" if v is None else v for k, v in row.items()})
    write_text_atomic(path, buf.getvalue(), newline="")
    return path


def env_averages(
    results: Sequence[CellResult], label: str, envs: Sequence[str]
) -> tuple[SeedStats | None, list[str]]:
    """A label's average over ``envs`` (None, with the missing cells named, unless all are done)."""
    parts, missing = [], []
    for env in envs:
        r = next((r for r in results if r.label == label and r.cell["env"] == env), None)
        if r is None or not r.done or r.stats is None:
            missing.append(f"{env} ({'not in this grid' if r is None else r.short_status()})")
        else:
            parts.append(r.stats)
    return (average_stats(parts) if parts and not missing else None), missing


# ------------------------------------------------------------------------------------------------
# Paper comparison
# ------------------------------------------------------------------------------------------------


def _find(results: Sequence[CellResult], method: str, env: str) -> list[CellResult]:
    return [r for r in results if r.cell["method"] == method and r.cell["env"] == env]


def compare_reference(ref: Mapping[str, Any], results: Sequence[CellResult]) -> dict[str, Any]:
    """Ours beside one of the paper's numbers, with a plain statement of how they relate."""
    method, value = ref["method"], float(ref["success"])
    envs = ref.get("envs") or [ref["env"]]
    cells = [c for env in envs for c in _find(results, method, env)]
    out: dict[str, Any] = {**ref, "ours": None, "ours_text": "—"}
    if len(cells) < len(envs):
        out["statement"] = "not in this grid"
        return out
    not_done = [c for c in cells if not c.done]
    if not_done:
        out["statement"] = "no final result here: " + ", ".join(
            f"{c.cell['env']} ({c.short_status()})" for c in not_done
        )
        return out
    stand_in = [c for c in cells if c.cell.get("stand_in")]
    stats = cells[0].stats if len(cells) == 1 else average_stats([c.stats for c in cells if c.stats])
    assert stats is not None
    horizons = sorted({int(c.final_steps or c.cell["horizon"]) for c in cells})
    out["ours"] = stats.to_json()
    out["ours_text"] = f"{stats.fmt()} (n={stats.n}{'' if len(cells) == 1 else f' over {len(cells)} envs'})"
    out["ours_horizons"] = horizons
    notes = []
    if stand_in:
        p = stand_in[0].cell["provider"]
        out["statement"] = (
            f"ours ran with provider={p} (hand-written rules in the VLM slot), not a VLM: not comparable to "
            "the paper's VLM number"
        )
        return out
    if horizons != [int(ref["horizon"])]:
        ours_h = "/".join(format_steps(h) for h in horizons)
        notes.append(
            f"different horizon (ours {ours_h}, paper {format_steps(int(ref['horizon']))}): not a within-horizon comparison"
        )
    diff = stats.mean - value
    if math.isnan(stats.ci_low):
        rel = f"ours is {'higher' if diff > 0 else 'lower'} by {abs(diff):.2f}; no CI at n={stats.n}"
    elif stats.ci_low <= value <= stats.ci_high:
        rel = f"the paper's {value:g} lies inside our 95% CI {stats.fmt_ci()}: no detectable difference at n={stats.n}"
    else:
        rel = (
            f"ours differ: {'higher' if diff > 0 else 'lower'} by {abs(diff):.2f}, the paper's {value:g} lies outside "
            f"our 95% CI {stats.fmt_ci()}"
        )
    out["statement"] = "; ".join([*notes, rel])
    return out


def load_reference(path: str | None, fallback: Mapping[str, Any] | None) -> dict[str, Any] | None:
    if path and os.path.exists(path):
        with open(path) as f:
            return yaml.safe_load(f)
    return dict(fallback) if fallback else None


# ------------------------------------------------------------------------------------------------
# Table 1 (VLM probe runs)
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ProbeRun:
    """One ``python -m mjx_vcf.experiments.vlm_probe`` output directory (summary.json row + results.jsonl)."""

    path: str
    row: dict[str, Any]
    episodes: list[dict[str, Any]]


def find_probe_runs(dirs: Sequence[str]) -> tuple[list[ProbeRun], list[str]]:
    """Probe runs under ``dirs`` (recursively), and notes on any skipped directory."""
    runs, notes = [], []
    for root in dirs:
        if not os.path.isdir(root):
            continue
        for dirpath, _dirnames, filenames in sorted(os.walk(root)):
            if "summary.json" not in filenames:
                continue
            try:
                with open(os.path.join(dirpath, "summary.json")) as f:
                    data = json.load(f)
            except (OSError, ValueError) as e:
                notes.append(f"{dirpath}: summary.json is unreadable ({e}; skipped)")
                continue
            row = data.get("row") if isinstance(data, dict) else None
            if not isinstance(row, dict) or "variant" not in row:
                continue  # some other summary.json (e.g. a training run's)
            if "results.jsonl" not in filenames:
                notes.append(
                    f"{dirpath}: no results.jsonl beside summary.json (skipped: episodes cannot be pooled)"
                )
                continue
            with open(os.path.join(dirpath, "results.jsonl")) as f:
                episodes = [json.loads(line) for line in f if line.strip()]
            runs.append(ProbeRun(dirpath, row, episodes))
    return runs, notes


def _judged(ep: Mapping[str, Any], key: str) -> float | None:
    j = ep.get("judgement")
    if not j or not j.get("ok") or not j.get("judgement"):
        return None
    return float(j["judgement"][key])


def table1_rows(runs: Sequence[ProbeRun]) -> list[dict[str, Any]]:
    """One row per (variant, provider, model, judge), episodes pooled over envs and runs."""
    from mjx_vcf.vlm.core.types import TELEPORT_RADIUS_M

    groups: dict[tuple[str, str, str, str], list[ProbeRun]] = {}
    for run in runs:
        r = run.row
        key = (r["variant"], r["provider"], str(r["model"]), str(r.get("judge") or ""))
        groups.setdefault(key, []).append(run)
    rows = []
    for (variant, provider, model, judge), members in groups.items():
        eps = [ep for run in members for ep in run.episodes]
        props = [ep["proposal"] for ep in eps]
        dists = [
            p["proposal"]["teleport_distance"]
            for p in props
            if p.get("ok") and p.get("proposal") and p["proposal"].get("teleport_distance") is not None
        ]
        collapsed = sum(d < TELEPORT_RADIUS_M for d in dists)
        plaus = [v for v in (_judged(ep, "plausibility") for ep in eps) if v is not None]
        prog = [v for v in (_judged(ep, "goal_progress") for ep in eps) if v is not None]
        ver = [ep["verified_success"] for ep in eps if ep.get("verified_success") is not None]
        rows.append(
            {
                "id": f"{variant}/{provider}:{model}",
                "variant": variant,
                "provider": provider,
                "model": model,
                "judge": judge or None,
                "envs": sorted({run.row["env"] for run in members}),
                "runs": [run.path for run in members],
                "n": len(eps),
                "parsed": sum(bool(p.get("ok")) for p in props),
                "plausibility": seed_stats(plaus).to_json(),
                "goal_progress": seed_stats(prog).to_json(),
                "teleport_collapsed": collapsed,
                "teleport_n": len(dists),
                "verified_success": sum(bool(v) for v in ver),
                "verified_n": len(ver),
            }
        )
    order = {v: i for i, v in enumerate(PROBE_VARIANT_ORDER)}
    rows.sort(
        key=lambda r: (order.get(r["variant"], len(order)), r["provider"], r["model"], r["judge"] or "")
    )
    return rows


def _fmt_ms(d: Mapping[str, Any]) -> str:
    if not d["n"]:
        return "n/a (no judge)"
    return f"{d['mean']:.2f} ± {d['se']:.2f}" if d.get("se") is not None else f"{d['mean']:.2f} (n={d['n']})"


def fmt_teleport(k: int, n: int) -> str:
    return f"{k}/{n} ({100 * k / n:.0f}%)" if n else "n/a"


def fisher_contrast(a: tuple[int, int], b: tuple[int, int]) -> dict[str, Any]:
    """Two-sided Fisher's exact test of equal collapse proportions, (k_a of n_a) vs (k_b of n_b)."""
    from scipy import stats

    (ka, na), (kb, nb) = a, b
    odds, p = stats.fisher_exact([[ka, na - ka], [kb, nb - kb]], alternative="two-sided")
    return {"a": [ka, na], "b": [kb, nb], "odds_ratio": float(odds), "p_value": float(p)}


def table1_contrast(rows: Sequence[Mapping[str, Any]], ids: Sequence[str]) -> dict[str, Any]:
    by_id = {r["id"]: r for r in rows}
    missing = [i for i in ids if i not in by_id]
    if missing:
        raise UserError(
            f"teleport contrast: no Table-1 row {', '.join(missing)}; rows: {', '.join(by_id) or '(none)'}"
        )
    ra, rb = by_id[ids[0]], by_id[ids[1]]
    if not ra["teleport_n"] or not rb["teleport_n"]:
        return {"rows": list(ids), "error": "a row has no corrective positions (teleport n/a): no test"}
    return {
        "rows": list(ids),
        **fisher_contrast(
            (ra["teleport_collapsed"], ra["teleport_n"]), (rb["teleport_collapsed"], rb["teleport_n"])
        ),
    }


# ------------------------------------------------------------------------------------------------
# Figures
# ------------------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, stem: str) -> list[str]:
    paths = [f"{stem}.png", f"{stem}.pdf"]
    with atomic_path(paths[0]) as tmp:
        fig.savefig(tmp, dpi=150)
    with atomic_path(paths[1]) as tmp:
        fig.savefig(tmp)
    return paths


def _title(grid: Mapping[str, Any], what: str) -> str:
    return f"{grid['name']}: {what}" + (f"\n{grid['note']}" if grid.get("note") else "")


def plot_figure1(grid: Mapping[str, Any], results: Sequence[CellResult], stem: str) -> list[str]:
    """Grouped bars per env (methods as bars), mean ± SE, seeds as dots, horizon stamped under each bar."""
    plt = _pyplot()
    envs, labels = grid["envs"], _methods_in_order(grid, results)
    colors = plt.get_cmap("tab10")
    width, gap = 0.8, 1.0
    fig_w = min(14.0, max(6.0, 1.5 + 0.45 * len(envs) * len(labels) + 0.6 * len(envs)))
    fig, ax = plt.subplots(figsize=(fig_w, 4.6))
    rng = np.random.default_rng(0)  # fixed jitter: regenerated figures are identical
    centers = []
    for e, env in enumerate(envs):
        x0 = e * (len(labels) * width + gap)
        centers.append(x0 + (len(labels) - 1) * width / 2)
        for m, label in enumerate(labels):
            x = x0 + m * width
            r = next((r for r in results if r.cell["env"] == env and r.label == label), None)
            color = colors(m % 10)
            if r is not None and r.done and r.stats is not None:
                s = r.stats
                ax.bar(
                    x,
                    s.mean,
                    width * 0.9,
                    color=color,
                    alpha=0.85,
                    label=label if e == 0 else None,
                    hatch="//" if r.cell.get("stand_in") else None,
                    edgecolor="white" if not r.cell.get("stand_in") else "k",
                )
                if not math.isnan(s.se):
                    ax.errorbar(x, s.mean, yerr=s.se, color="k", capsize=3, lw=1)
                jitter = rng.uniform(-0.18, 0.18, len(r.final)) * width
                ax.scatter(x + jitter, r.final, s=12, color="k", zorder=3, alpha=0.8)
            else:
                ax.bar(x, 0, width * 0.9, color=color, label=label if e == 0 else None)
                text = "not run" if r is None or r.status == "not-run-needs-VLM" else r.status
                ax.text(x, 0.02, text, rotation=90, ha="center", va="bottom", fontsize=7, color="grey")
            stamp = r.horizon_stamp if r is not None else ""
            ax.annotate(
                stamp,
                xy=(x, 0),
                xycoords=("data", "axes fraction"),
                xytext=(0, -3),
                textcoords="offset points",
                ha="center",
                va="top",
                fontsize=7,
                style="italic",
                color="grey",
                rotation=90 if len(labels) > 4 else 0,
            )
    ax.set_xticks(centers, envs)
    ax.tick_params(axis="x", length=0, pad=30 if len(labels) > 4 else 14)
    ax.set_ylim(0, 1.16)  # headroom for the legend row above the 1.0 line
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("final eval success (mean ± SE)")
    n_seeds = len(grid["seeds"])
    eps = {r.cell.get("eval_episodes") for r in results}
    ax.set_title(
        _title(
            grid,
            f"final evaluation success ({n_seeds} seeds; dots: seeds; {'/'.join(map(str, eps))} "
            "episodes per seed)",
        ),
        fontsize=9,
    )
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=min(7, len(labels)), loc="upper center", frameon=False)
    fig.tight_layout()
    paths = _save(fig, stem)
    plt.close(fig)
    return paths


def plot_learning_curves(grid: Mapping[str, Any], results: Sequence[CellResult], stem: str) -> list[str]:
    """Rows: envs; methods overlaid; mean over seeds with a ± SE band (partial runs dashed)."""
    plt = _pyplot()
    envs, labels = grid["envs"], _methods_in_order(grid, results)
    colors = plt.get_cmap("tab10")
    fig, axes = plt.subplots(len(envs), 1, figsize=(7, 2.6 * len(envs) + 0.6), squeeze=False, sharex=False)
    for e, env in enumerate(envs):
        ax = axes[e, 0]
        for m, label in enumerate(labels):
            r = next((r for r in results if r.cell["env"] == env and r.label == label), None)
            if r is None or not len(r.steps):
                continue
            mean, se = r.success.mean(axis=1), se_over_seeds(r.success)
            ls = "-" if r.done else "--"
            ax.plot(
                r.steps,
                mean,
                ls,
                color=colors(m % 10),
                lw=1.6,
                label=label + ("" if r.done else " (partial)"),
            )
            if not np.all(np.isnan(se)):
                ax.fill_between(r.steps, mean - se, mean + se, color=colors(m % 10), alpha=0.18, lw=0)
        ax.set_title(env, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("eval success")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left", frameon=False)
        else:
            ax.text(0.5, 0.5, "no runs", transform=ax.transAxes, ha="center", color="grey")
    axes[-1, 0].set_xlabel("env steps per seed")
    fig.suptitle(_title(grid, f"learning curves (mean ± SE over {len(grid['seeds'])} seeds)"), fontsize=9)
    fig.tight_layout()
    paths = _save(fig, stem)
    plt.close(fig)
    return paths


CF_KEYS = ("cf_proposals", "cf_accepted", "cf_buffer_share")


@dataclasses.dataclass
class ChannelCurve:
    """A counterfactual cell's channel over training (per seed, one point per logged chunk)."""

    env: str
    label: str
    steps: np.ndarray  # [K]
    proposals: np.ndarray  # [K, seeds] forks given proposals per round
    accepted: np.ndarray  # [K, seeds] forks with an accepted candidate per round
    buffer_share: np.ndarray  # [K, seeds] CF episodes / stored episodes at the chunk's end

    @property
    def acceptance(self) -> np.ndarray:
        """[K, seeds] accepted / proposed (NaN where nothing was proposed: cold start)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.proposals > 0, self.accepted / self.proposals, np.nan)

    def overall_acceptance(self) -> float:
        total = float(np.sum(self.proposals))
        return float(np.sum(self.accepted)) / total if total > 0 else math.nan


def channel_curves(results: Sequence[CellResult]) -> list[ChannelCurve]:
    """Every cell that logged counterfactual-channel metrics (the CF methods)."""
    curves = []
    for r in results:
        path = os.path.join(r.run_dir, "metrics.jsonl")
        if not os.path.exists(path):
            continue
        steps, v = read_train(r.run_dir, CF_KEYS)
        if len(steps):
            curves.append(
                ChannelCurve(
                    r.cell["env"], r.label, steps, v["cf_proposals"], v["cf_accepted"], v["cf_buffer_share"]
                )
            )
    return curves


def plot_channels(grid: Mapping[str, Any], curves: Sequence[ChannelCurve], stem: str) -> list[str]:
    """Acceptance rate and CF buffer share over training: rows envs, columns the two measures;
    mean over seeds bold, each seed thin (the cold-start "signal extinction" shows as gaps)."""
    plt = _pyplot()
    envs = [e for e in grid["envs"] if any(c.env == e for c in curves)]
    labels = list(dict.fromkeys(c.label for c in curves))
    colors = plt.get_cmap("tab10")
    fig, axes = plt.subplots(len(envs), 2, figsize=(9, 2.4 * len(envs) + 0.6), squeeze=False)
    for e, env in enumerate(envs):
        for c in (c for c in curves if c.env == env):
            col = colors(labels.index(c.label) % 10)
            for j, values in enumerate((c.acceptance, c.buffer_share)):
                ax = axes[e, j]
                ax.plot(c.steps, values, color=col, alpha=0.3, lw=0.7)
                # Mean over the seeds that proposed anything (NaN where none did: cold start).
                counts = np.sum(np.isfinite(values), axis=1)
                mean = np.where(counts > 0, np.nansum(values, axis=1) / np.maximum(counts, 1), np.nan)
                ax.plot(c.steps, mean, color=col, lw=1.6, label=c.label)
        for j, name in enumerate(
            ("acceptance rate (accepted / proposed forks)", "CF share of stored episodes")
        ):
            ax = axes[e, j]
            ax.set_title(f"{env}: {name}", fontsize=8)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, frameon=False)
    for j in range(2):
        axes[-1, j].set_xlabel("env steps per seed")
    fig.suptitle(_title(grid, "counterfactual channels (seeds thin, mean bold)"), fontsize=9)
    fig.tight_layout()
    paths = _save(fig, stem)
    plt.close(fig)
    return paths


def _channels_section(curves: Sequence[ChannelCurve]) -> list[str]:
    if not curves:
        return []
    rows = []
    for c in curves:
        last = c.buffer_share[-1]
        rows.append(
            [
                c.env,
                c.label,
                f"{float(np.mean(c.proposals)):.2f}",
                f"{c.overall_acceptance():.3f}"
                if not math.isnan(c.overall_acceptance())
                else "— (none proposed)",
                " / ".join(f"{v:.3f}" for v in last),
            ]
        )
    return [
        "## Counterfactual channels",
        "",
        "Forks given proposals per seed and round, the share of them with an accepted (verified) "
        "candidate over the whole run, and the counterfactual share of stored episodes at the end "
        "(per seed). Over training: `cf_channels.png` / `.pdf`.",
        "",
        _md_table(
            [
                "env",
                "method",
                "proposed forks / round / seed",
                "acceptance (whole run)",
                "final CF buffer share",
            ],
            rows,
        ),
        "",
        "![counterfactual channels](cf_channels.png)",
        "",
    ]


# ------------------------------------------------------------------------------------------------
# RESULTS.md
# ------------------------------------------------------------------------------------------------


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _results_md(
    out_dir: str,
    grid: Mapping[str, Any],
    results: Sequence[CellResult],
    comparisons: Sequence[Mapping[str, Any]],
    averages: Sequence[Mapping[str, Any]],
    table1: Mapping[str, Any],
    reference: Mapping[str, Any] | None,
    channels: Sequence[ChannelCurve] = (),
    reference_source: str | None = None,
) -> str:
    seeds = grid["seeds"]
    parts = [f"# Results: {grid['name']}", ""]
    if grid.get("note"):
        parts += [f"> **{grid['note']}**", ""]
    if grid.get("description"):
        parts += [grid["description"], ""]
    parts += [
        f"Grid spec: `{grid.get('spec_path')}`. Regenerate this file and every figure from the stored "
        f"numbers (nothing is trained): `mjx-vcf report {out_dir}`. Resume / complete the grid: "
        f"`mjx-vcf grid {grid.get('spec_path')} --out {out_dir}`.",
        "",
        "**Statistics.** A cell's final success is each seed's last evaluation (deterministic policy on "
        "fresh episodes; episodes per seed per evaluation in the table); reported as mean ± SE over seeds, "
        "SE = s/√n, with the 95% CI mean ± t(0.975, n−1)·SE (Student t at n−1 d.f., as in the paper's "
        "Appendix D; not clipped to [0, 1]). Each seed is a separate vmapped run inside the cell's one program.",
        "",
        "## Cells",
        "",
    ]
    rows = []
    for r in results:
        s = r.stats
        rows.append(
            [
                r.cell["env"],
                r.label + (" (stand-in, not a VLM)" if r.cell.get("stand_in") else ""),
                f"{r.final_steps:,}" if r.done and r.final_steps else f"{r.cell['horizon']:,} (planned)",
                r.short_status(),
                s.fmt() if s else "—",
                s.fmt_ci() if s else "—",
                " / ".join(f"{v:.2f}" for v in r.final) if r.done else "—",
                r.cell.get("eval_episodes", "—"),
                r.machine or "—",
                _fmt_wall(r.wall_s)
                + (f" ({r.resumes} resume{'s' * (r.resumes != 1)})" if r.resumes else "")
                + (f" (one program for {len(r.packed_with)} methods)" if r.packed_with else ""),
            ]
        )
    parts += [
        _md_table(
            [
                "env",
                "method",
                "horizon (env steps/seed)",
                "status",
                "final success (mean ± SE)",
                "95% t CI",
                f"seeds ({', '.join(map(str, seeds))})",
                "episodes/eval",
                "machine (device, backend · device kind)",
                "wall-clock",
            ],
            rows,
        ),
        "",
    ]
    warned = [r for r in results if r.vlm_warning]
    if warned:  # a cell of HER fallbacks must not pass for a VLM result
        parts += ["**VLM channel warnings** (these cells' VLM calls failed and fell back to HER):", ""]
        parts += [f"- `{r.cell['env']}` / `{r.label}`: {r.vlm_warning}" for r in warned]
        parts += [""]
    if averages:
        parts += ["**Averages over envs** (mean of cell means; SE = √ΣSE²/k):", ""]
        parts += [
            _md_table(
                ["method", "envs", "average", "95% t CI", "note"],
                [[a["label"], ", ".join(a["envs"]), a["text"], a["ci"], a["note"]] for a in averages],
            ),
            "",
        ]
    parts += [
        "## Figures",
        "",
        "Figure 1 (final success per env and method, mean ± SE, seeds as dots, training horizon stamped "
        "under each bar; a hatched bar is a stand-in in the VLM slot):",
        "",
        "![Figure 1](fig1.png)",
        "",
        "Learning curves (mean ± SE band over seeds):",
        "",
        "![learning curves](learning_curves.png)",
        "",
        "PDF versions: `fig1.pdf`, `learning_curves.pdf`; every cell's own curve (each seed) is "
        "`cells/<env>/<method>/learning_curve.png`.",
        "",
        *_channels_section(channels),
        "## Beside the paper",
        "",
    ]
    if reference is None:
        looked = grid.get("reference_file") or "none named by the grid"
        parts += [f"No reference file found ({looked}): no comparison.", ""]
    else:
        source = reference_source or grid.get("reference_file") or grid.get("reference_path")
        parts += [
            f"Reference numbers from `{source}` ({reference.get('source', 'the paper')}).",
            "",
            _md_table(
                ["paper", "method", "env", "paper horizon", "paper value", "ours", "statement"],
                [
                    [
                        f"“{c['wording']}”",
                        c["method"],
                        ", ".join(c.get("envs") or [c["env"]]) + (" (average)" if c.get("envs") else ""),
                        format_steps(int(c["horizon"])),
                        f"{float(c['success']):g}",
                        c["ours_text"],
                        c["statement"],
                    ]
                    for c in comparisons
                ],
            ),
            "",
        ]
    not_run = [r for r in results if not r.done]
    parts += ["## Cells not finished or not run", ""]
    parts += [f"- `{r.cell['env']}` / `{r.label}`: {r.status_text()}" for r in not_run] or ["- none"]
    parts += ["", "## Table 1 (VLM probe)", ""]
    parts += [table1["markdown"], ""]
    parts += [
        "## Files",
        "",
        "- `cells.csv`, `summary.json`: every number above (per-seed final success, mean, SE, CI, d.f., "
        "t critical value, horizon, wall-clock, machine, config hash).",
        "- `grid.json`: the plan (spec and cells) this report was built from.",
        "- `cells/<env>/<method>/`: the trainer's run directories (`config.json`, `metrics.jsonl`, "
        "`eval.csv`, `summary.json`, `learning_curve.png`, `grid_runs.json`).",
        "",
    ]
    return "\n".join(parts)


def _table1_section(
    probe_dirs: Sequence[str], contrast: Sequence[str] | None, reference: Mapping[str, Any] | None
) -> dict[str, Any]:
    runs, notes = find_probe_runs(probe_dirs)
    rows = table1_rows(runs)
    out: dict[str, Any] = {"probe_dirs": list(probe_dirs), "rows": rows, "notes": notes, "contrast": None}
    lines = []
    if not rows:
        looked = ", ".join(f"`{d}`" for d in probe_dirs) or "(no directories given)"
        lines.append(
            f"No probe data: no `python -m mjx_vcf.experiments.vlm_probe` output under {looked}. Run the probe "
            "(`--out` one of those directories, or pass `mjx-vcf report DIR --probes PROBE_DIR`) to fill "
            "this table."
        )
    else:
        lines.append(
            _md_table(
                [
                    "variant",
                    "model (provider)",
                    "judge",
                    "envs",
                    "n",
                    "parsed",
                    "plausibility",
                    "goal-progress",
                    "teleport-collapse",
                    "fork-verified",
                ],
                [
                    [
                        r["variant"],
                        f"{r['model']} ({r['provider']})",
                        r["judge"] or "none",
                        ", ".join(r["envs"]),
                        r["n"],
                        f"{r['parsed']}/{r['n']}",
                        _fmt_ms(r["plausibility"]),
                        _fmt_ms(r["goal_progress"]),
                        fmt_teleport(r["teleport_collapsed"], r["teleport_n"]),
                        fmt_teleport(r["verified_success"], r["verified_n"]),
                    ]
                    for r in rows
                ],
            )
        )
        lines.append(
            "\nTeleport-collapse: corrective positions within 5 cm of the desired goal, among parsed proposals "
            "that carry a position. Row ids for a contrast: " + ", ".join(f"`{r['id']}`" for r in rows) + "."
        )
        if contrast:
            try:
                c = table1_contrast(rows, contrast)
            except UserError as e:
                c = {"rows": list(contrast), "error": str(e)}
            out["contrast"] = c
            if "error" in c:
                lines.append(f"\nTeleport contrast {contrast[0]} vs {contrast[1]}: {c['error']}.")
            else:
                lines.append(
                    f"\nFisher's exact test (two-sided), teleport-collapse `{contrast[0]}` "
                    f"{fmt_teleport(*c['a'])} vs `{contrast[1]}` {fmt_teleport(*c['b'])}: "
                    f"odds ratio {c['odds_ratio']:.3g}, p = {c['p_value']:.3g}."
                )
        else:
            lines.append(
                "\nNo teleport contrast chosen (set `table1.contrast` in the grid YAML or `--contrast A B`)."
            )
    lines += [f"\n- skipped: {n}" for n in notes]
    ref = (reference or {}).get("table1_contrast")
    if ref:
        check = fisher_contrast(tuple(ref["a"]["counts"]), tuple(ref["b"]["counts"]))
        out["paper_contrast_check"] = {**ref, **check}
        lines.append(
            f"\nThe paper's own contrast, recomputed from its counts: {ref['a']['label']} "
            f"{fmt_teleport(*ref['a']['counts'])} vs {ref['b']['label']} {fmt_teleport(*ref['b']['counts'])}, "
            f"Fisher's exact two-sided p = {check['p_value']:.4f} (paper: “{ref['wording']}”)."
        )
    out["markdown"] = "\n".join(lines)
    return out


def build_report(
    out_dir: str,
    *,
    probe_dirs: Sequence[str] | None = None,
    contrast: Sequence[str] | None = None,
    reference_path: str | None = None,
) -> dict[str, Any]:
    """Rebuild cells.csv, summary.json, table1.csv, fig1, learning_curves and RESULTS.md; returns paths."""
    if reference_path is not None and not os.path.isfile(reference_path):
        raise UserError(f"--reference {reference_path}: no such file")
    grid, results = load_results(out_dir)
    seeds = grid["seeds"]
    stored_ref = os.path.join(out_dir, grid["reference_path"]) if grid.get("reference_path") else None
    ref_file = reference_path or stored_ref
    reference = load_reference(ref_file, grid.get("reference"))
    # RESULTS.md names the numbers' real source: the file read, else the copy kept in grid.json.
    if reference is None:
        reference_source = None
    elif ref_file and os.path.exists(ref_file):
        reference_source = reference_path or grid.get("reference_file") or stored_ref
    else:
        reference_source = f"the copy in grid.json of {grid.get('reference_file') or 'the grid reference'}"
    rows = [cell_row(r, seeds) for r in results]
    comparisons = [compare_reference(ref, results) for ref in (reference or {}).get("results", [])]
    averages = []
    # The paper's three-env averages, plus the grid's own envs where those differ.
    fetch3 = ["FetchPush", "FetchPickAndPlace", "FetchSlide"]
    env_sets = [grid["envs"]] if len(grid["envs"]) > 1 else []
    if set(fetch3) < set(grid["envs"]):
        env_sets.append(fetch3)
    if env_sets:
        for label in _methods_in_order(grid, results):
            for envs in env_sets:
                avg, missing = env_averages(results, label, envs)
                averages.append(
                    {
                        "label": label,
                        "envs": list(envs),
                        "stats": avg.to_json() if avg else None,
                        "text": avg.fmt() if avg else "—",
                        "ci": avg.fmt_ci() if avg else "—",
                        "note": "" if avg else "incomplete: " + ", ".join(missing),
                    }
                )
    dirs = (
        list(probe_dirs)
        if probe_dirs is not None
        else [*grid.get("probe_dirs", []), os.path.join(out_dir, "probes")]
    )
    table1 = _table1_section(dirs, contrast if contrast is not None else grid.get("contrast"), reference)
    paths: dict[str, Any] = {
        "cells_csv": write_cells_csv(os.path.join(out_dir, "cells.csv"), rows),
        "fig1": plot_figure1(grid, results, os.path.join(out_dir, "fig1")),
        "learning_curves": plot_learning_curves(grid, results, os.path.join(out_dir, "learning_curves")),
    }
    channels = channel_curves(results)
    if channels:
        paths["cf_channels"] = plot_channels(grid, channels, os.path.join(out_dir, "cf_channels"))
    if table1["rows"]:
        t1_rows = [
            {k: (json.dumps(v) if isinstance(v, (dict, list)) else v) for k, v in r.items()}
            for r in table1["rows"]
        ]
        paths["table1_csv"] = write_cells_csv(os.path.join(out_dir, "table1.csv"), t1_rows)
    summary = {
        "grid": grid["name"],
        "spec_path": grid.get("spec_path"),
        "note": grid.get("note"),
        "generated": datetime.datetime.now().isoformat(timespec="seconds"),
        "statistics": {
            "final_success": "each seed's last evaluation",
            "interval": f"{CONFIDENCE:.0%} t-interval at n-1 d.f., SE = s/sqrt(n)",
        },
        "cells": rows,
        "curves": {
            r.cell["dir"]: {"env_steps": r.steps.tolist(), "success": r.success.tolist(), "seeds": r.seeds}
            for r in results
            if len(r.steps)
        },
        "averages": averages,
        "paper_comparison": comparisons,
        "table1": {k: v for k, v in table1.items() if k != "markdown"},
    }
    write_json_atomic(os.path.join(out_dir, "summary.json"), summary)
    paths["summary_json"] = os.path.join(out_dir, "summary.json")
    md = _results_md(
        out_dir, grid, results, comparisons, averages, table1, reference, channels, reference_source
    )
    paths["results_md"] = os.path.join(out_dir, "RESULTS.md")
    write_text_atomic(paths["results_md"], md)
    return paths


# ------------------------------------------------------------------------------------------------
# CLI: mjx-vcf report
# ------------------------------------------------------------------------------------------------


def cmd_report(args: argparse.Namespace) -> int:
    paths = build_report(
        args.out_dir, probe_dirs=args.probes, contrast=args.contrast, reference_path=args.reference
    )
    for key, value in paths.items():
        print(f"{key}: {', '.join(value) if isinstance(value, list) else value}")
    return 0


def add(subparsers: Any) -> None:
    """Register ``mjx-vcf report`` (called from mjx_vcf.cli's _EXTRA_COMMANDS)."""
    r = subparsers.add_parser(
        "report",
        help="rebuild a grid's tables, Figure 1, learning curves, Table 1 and RESULTS.md (no training)",
    )
    r.add_argument("out_dir", help="a grid output directory, e.g. results/fig1")
    r.add_argument("--probes", action="append", metavar="DIR", help="VLM probe output dir(s) for Table 1")
    r.add_argument("--contrast", nargs=2, metavar=("ROW_A", "ROW_B"), help="Table-1 rows for Fisher's test")
    r.add_argument("--reference", help="paper reference YAML (default: the grid's)")
    r.set_defaults(func=cmd_report)


__all__ = [
    "CellResult",
    "SeedStats",
    "add",
    "average_stats",
    "build_report",
    "compare_reference",
    "find_probe_runs",
    "fisher_contrast",
    "load_results",
    "seed_stats",
    "table1_rows",
]
