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

from mjx_vcf.experiments.cell_results import CellResult
from mjx_vcf.experiments.spec import format_steps
from mjx_vcf.experiments.stats import average_stats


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
    """The reference YAML at ``path``, else the copy kept in grid.json (``fallback``), else None."""
    if path and os.path.exists(path):
        with open(path) as f:
            return yaml.safe_load(f)
    return dict(fallback) if fallback else None
