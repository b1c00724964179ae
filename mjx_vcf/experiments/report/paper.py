"""Our results beside the paper's reported numbers (``experiments/paper_reference.yaml``), each
with a plain statement of how they relate: within our 95% CI or not, at the paper's horizon or
not, a VLM result or a stand-in.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import yaml

from mjx_vcf.experiments.grid.spec import format_steps
from mjx_vcf.experiments.report.cell_results import CellResult
from mjx_vcf.experiments.report.differences import values_at
from mjx_vcf.experiments.report.stats import (
    SeedStats,
    average_stats,
    difference_statement,
    difference_stats,
    seed_stats,
)


def _find(results: Sequence[CellResult], method: str, env: str) -> list[CellResult]:
    """The cells of ``method`` on ``env`` at the method's own settings: a sweep's cells (another
    learning rate, ...) are not the method the paper reports."""
    return [
        r for r in results if r.cell["method"] == method and r.cell["env"] == env and not r.cell.get("sweep")
    ]


def _cells_stats(per_cell: Sequence[Sequence[float]]) -> SeedStats:
    """One cell's seed statistics, or the average over several cells (an envs average)."""
    if len(per_cell) == 1:
        return seed_stats(per_cell[0])
    return average_stats([seed_stats(v) for v in per_cell])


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
    horizon = int(ref["horizon"])
    horizons = sorted({int(c.final_steps or c.cell["horizon"]) for c in cells})
    notes = []
    stats = _cells_stats([c.final for c in cells])
    if horizons != [horizon]:
        at = [v for v in (c.success_at(horizon) for c in cells) if v is not None]
        if len(at) == len(cells):  # a longer run's curve passes the paper's horizon
            stats = _cells_stats(at)
            out["read_at"] = horizon
            notes.append(
                f"ours read off our {'/'.join(format_steps(h) for h in horizons)} curve at its "
                f"{format_steps(horizon)} evaluation (what a {format_steps(horizon)} run logs)"
            )
            horizons = [horizon]
    out["ours"] = stats.to_json()
    out["ours_text"] = f"{stats.fmt()} (n={stats.n}{'' if len(cells) == 1 else f' over {len(cells)} envs'})"
    out["ours_horizons"] = horizons
    if stand_in:
        p = stand_in[0].cell["provider"]
        out["statement"] = (
            f"ours ran with provider={p} (hand-written rules in the VLM slot), not a VLM: not comparable to "
            "the paper's VLM number"
        )
        return out
    if horizons != [horizon]:
        ours_h = "/".join(format_steps(h) for h in horizons)
        notes.append(
            f"different horizon (ours {ours_h}, paper {format_steps(horizon)}): not a within-horizon comparison"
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


def compare_difference(ref: Mapping[str, Any], results: Sequence[CellResult]) -> dict[str, Any]:
    """Ours beside one of the paper's differences (``method``@``horizon`` minus
    ``baseline``@``baseline_horizon`` on ``env``): Welch's difference of our cells, each read at
    the paper's horizon (a final evaluation or a point of a longer run's curve)."""
    out: dict[str, Any] = {**ref, "ours": None, "ours_text": "—"}
    horizon = int(ref["horizon"])
    base_horizon = int(ref.get("baseline_horizon", horizon))
    values, why = [], []
    for method, h in ((ref["method"], horizon), (ref["baseline"], base_horizon)):
        cells = _find(results, method, ref["env"])
        if not cells:
            why.append(f"{method} not in this grid")
        elif not cells[0].done:
            why.append(f"{method}: {cells[0].short_status()}")
        elif cells[0].cell.get("stand_in"):
            why.append(f"{method} ran with provider={cells[0].cell['provider']}, not a VLM")
        else:
            v = values_at(cells[0], h)
            if v is None:
                why.append(
                    f"{method}: no evaluation at {format_steps(h)} (ours ends at {cells[0].horizon_stamp})"
                )
            values.append(v)
    if why:
        out["statement"] = "; ".join(why)
        return out
    d = difference_stats(values[0], values[1])
    value = float(ref["difference"])
    out["ours"] = d.to_json()
    out["ours_text"] = f"{d.fmt()} (n={len(values[0])} + {len(values[1])} seeds)"
    if math.isnan(d.ci_low):
        rel = f"ours {d.mean:+.2f}; no CI"
    elif d.ci_low <= value <= d.ci_high:
        rel = f"the paper's {value:+g} lies inside our 95% CI {d.fmt_ci()}"
    else:
        rel = f"the paper's {value:+g} lies outside our 95% CI {d.fmt_ci()} (ours {d.mean:+.2f})"
    out["statement"] = f"{rel}; {difference_statement(d, 'ours is ')}"
    return out


def load_reference(path: str | None, fallback: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The reference YAML at ``path``, else the copy kept in grid.json (``fallback``), else None."""
    if path and os.path.exists(path):
        with open(path) as f:
            return yaml.safe_load(f)
    return dict(fallback) if fallback else None
