"""Each method's difference from a baseline method (HER) in every env, with Welch's t interval:
the table RESULTS.md puts under the cells, and ``summary.json``'s ``differences``.

The question a grid answers is rarely "what does method X reach" alone but "does X beat HER here":
a difference with its own interval says so directly, where two overlapping per-cell intervals do
not. Both cells of a difference are read at the same horizon; cells of different horizons are read
at the shorter one where the longer run's curve has an evaluation there (what a run of that horizon
logs, :meth:`~mjx_vcf.experiments.report.cell_results.CellResult.success_at`), else left out with the reason.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mjx_vcf.experiments.grid.spec import format_steps
from mjx_vcf.experiments.report.cell_results import CellResult, methods_in_order
from mjx_vcf.experiments.report.stats import (
    SeedStats,
    average_differences,
    difference_statement,
    difference_stats,
)

BASELINE = "her"
"""The method every other method is set against (the paper's reference baseline)."""


def values_at(r: CellResult, horizon: int) -> list[float] | None:
    """A finished cell's per-seed success at ``horizon`` (its final evaluation, or a point of its curve)."""
    if not r.done:
        return None
    return r.final if r.final_steps == horizon else r.success_at(horizon)


def cell_difference(r: CellResult, base: CellResult) -> tuple[SeedStats | None, int | None, str]:
    """(difference stats, the horizon both were read at, why there is none) of ``r`` minus ``base``."""
    for cell in (base, r):
        if not cell.done:
            return None, None, f"{cell.label}: {cell.short_status()}"
    horizon = min(int(r.final_steps or 0), int(base.final_steps or 0))
    a, b = values_at(r, horizon), values_at(base, horizon)
    if a is None or b is None:
        return (
            None,
            None,
            (
                f"different horizons ({format_steps(int(r.final_steps or 0))} vs "
                f"{format_steps(int(base.final_steps or 0))}) and no evaluation of the longer run at the shorter one"
            ),
        )
    return difference_stats(a, b), horizon, ""


def difference_rows(
    grid: Mapping[str, Any], results: Sequence[CellResult], baseline: str = BASELINE
) -> list[dict[str, Any]]:
    """One row per (env, method other than ``baseline``): the difference of final success."""
    rows: list[dict[str, Any]] = []
    labels = [m for m in methods_in_order(grid, results) if m != baseline]
    for env in grid["envs"]:
        base = next((r for r in results if r.cell["env"] == env and r.label == baseline), None)
        for label in labels:
            r = next((r for r in results if r.cell["env"] == env and r.label == label), None)
            if r is None:
                continue
            row: dict[str, Any] = {"env": env, "label": label, "baseline": baseline, "horizon": None}
            if base is None:
                d, why = None, f"no {baseline} cell in this grid"
            else:
                d, row["horizon"], why = cell_difference(r, base)
            row["stats"] = d.to_json() if d else None
            row["text"] = d.fmt() if d else "—"
            row["ci"] = d.fmt_ci() if d else "—"
            if d is None:
                row["statement"] = why
            elif r.cell.get("stand_in"):
                row["statement"] = "a stand-in in the VLM slot (hand-written rules, not a VLM): " + (
                    difference_statement(d)
                )
            else:
                row["statement"] = difference_statement(d)
            row["_stats"] = d
            rows.append(row)
    return rows


def average_rows(
    grid: Mapping[str, Any], rows: Sequence[Mapping[str, Any]], baseline: str = BASELINE
) -> list[dict[str, Any]]:
    """Per method, the mean over the grid's envs of its per-env differences (every env needed)."""
    if len(grid["envs"]) < 2:
        return []
    out = []
    for label in dict.fromkeys(r["label"] for r in rows):
        mine = [r for r in rows if r["label"] == label]
        missing = [r["env"] for r in mine if r["_stats"] is None]
        parts = [r["_stats"] for r in mine if r["_stats"] is not None]
        avg = average_differences(parts) if parts and not missing and len(mine) == len(grid["envs"]) else None
        out.append(
            {
                "label": label,
                "baseline": baseline,
                "envs": list(grid["envs"]),
                "stats": avg.to_json() if avg else None,
                "text": avg.fmt() if avg else "—",
                "ci": avg.fmt_ci() if avg else "—",
                "statement": difference_statement(avg)
                if avg
                else "incomplete: " + ", ".join(missing or ["not every env has this method"]),
            }
        )
    return out


def public(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Rows without their in-memory statistics (for summary.json)."""
    return [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
