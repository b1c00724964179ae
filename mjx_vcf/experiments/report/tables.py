"""A grid report's tables: one row per cell (``cells.csv``, ``summary.json``), a label's
average over envs, and the markdown tables of RESULTS.md.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

from mjx_vcf.experiments.report.cell_results import CellResult
from mjx_vcf.experiments.report.stats import SeedStats, average_stats
from mjx_vcf.host.runlog import format_seconds, write_text_atomic


def fmt_wall(seconds: float | None) -> str:
    """A wall-clock time for the tables ("—" when none was recorded)."""
    if seconds is None:
        return "—"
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


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table (``|`` inside a cell escaped)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)
