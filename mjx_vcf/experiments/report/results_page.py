"""A grid's RESULTS.md: the cells table, averages over envs, figures, the comparison with the
paper, unfinished cells, Table 1 and the list of files, as markdown text.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mjx_vcf.experiments.grid.spec import format_steps
from mjx_vcf.experiments.report.cell_results import CellResult
from mjx_vcf.experiments.report.channels import ChannelCurve, channels_section
from mjx_vcf.experiments.report.tables import fmt_wall, md_table


def results_md(
    out_dir: str,
    grid: Mapping[str, Any],
    results: Sequence[CellResult],
    comparisons: Sequence[Mapping[str, Any]],
    averages: Sequence[Mapping[str, Any]],
    table1: Mapping[str, Any],
    reference: Mapping[str, Any] | None,
    channels: Sequence[ChannelCurve] = (),
    reference_source: str | None = None,
    differences: tuple[Sequence[Mapping[str, Any]], Sequence[Mapping[str, Any]]] = ((), ()),
    paper_differences: Sequence[Mapping[str, Any]] = (),
) -> str:
    """RESULTS.md of a grid from what :func:`mjx_vcf.experiments.report.report.build_report` computed."""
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
                fmt_wall(r.wall_s)
                + (f" ({r.resumes} resume{'s' * (r.resumes != 1)})" if r.resumes else "")
                + (f" (one program for {len(r.packed_with)} methods)" if r.packed_with else ""),
            ]
        )
    parts += [
        md_table(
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
            md_table(
                ["method", "envs", "average", "95% t CI", "note"],
                [[a["label"], ", ".join(a["envs"]), a["text"], a["ci"], a["note"]] for a in averages],
            ),
            "",
        ]
    parts += difference_section(*differences)
    parts += [
        "## Figures",
        "",
        "Figure 1 (final success per env and method, mean ± SE, seeds as dots, training horizon stamped "
        "under each bar; a hatched bar is a stand-in in the VLM slot; an open red diamond is the "
        "paper's reported value for that cell, its horizon written beside it):",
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
        *channels_section(channels),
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
            md_table(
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
    if reference is not None and paper_differences:
        parts += [
            "The paper's differences between two methods, beside ours (Welch's difference of our two "
            "cells, each read at the paper's horizon for it):",
            "",
            md_table(
                ["paper", "difference", "env", "paper value", "ours", "statement"],
                [
                    [
                        f"“{c['wording']}”",
                        f"{c['method']}@{format_steps(int(c['horizon']))} − "
                        f"{c['baseline']}@{format_steps(int(c.get('baseline_horizon', c['horizon'])))}",
                        c["env"],
                        f"{float(c['difference']):+g}",
                        c["ours_text"],
                        c["statement"],
                    ]
                    for c in paper_differences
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


def difference_section(rows: Sequence[Mapping[str, Any]], averages: Sequence[Mapping[str, Any]]) -> list[str]:
    """RESULTS.md's table of every method's difference from the baseline (HER), per env and averaged."""
    if not rows:
        return []
    base = rows[0]["baseline"]
    parts = [
        f"**Difference from {base}** (final success of the method minus {base}'s in the same env, both "
        f"read at the same horizon; Welch's SE = √(SE²+SE²) and 95% t CI at the Welch-Satterthwaite d.f.; "
        "the seeds are independent runs, not pairs):",
        "",
        md_table(
            ["env", "method", "horizon", f"method − {base}", "95% t CI", "d.f.", "statement"],
            [
                [
                    r["env"],
                    r["label"],
                    format_steps(r["horizon"]) if r["horizon"] else "—",
                    r["text"],
                    r["ci"],
                    f"{r['stats']['dof']:.1f}" if r["stats"] and r["stats"]["dof"] is not None else "—",
                    r["statement"],
                ]
                for r in rows
            ],
        ),
        "",
    ]
    if averages:
        parts += [
            "Averaged over envs (mean of the per-env differences; SE = √ΣSE²/k, Satterthwaite d.f.):",
            "",
            md_table(
                ["method", "envs", f"method − {base}", "95% t CI", "statement"],
                [[a["label"], ", ".join(a["envs"]), a["text"], a["ci"], a["statement"]] for a in averages],
            ),
            "",
        ]
    return parts
