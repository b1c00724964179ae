"""A grid's report, rebuilt from stored numbers only: ``cells.csv``, ``summary.json``,
``table1.csv``, Figure 1, the learning curves, the counterfactual channels and RESULTS.md.

``mjx-vcf report results/fig1`` reads what ``mjx-vcf grid`` and the trainer left on disk (the
plan in ``grid.json``; per cell ``config.json``, ``metrics.jsonl``, ``summary.json``,
``grid_runs.json``; VLM probe outputs) and rebuilds every table, figure and the markdown report.
Nothing is trained or evaluated here, so a report can be regenerated anywhere, any time, and its
numbers are exactly the logged ones (statistics: :mod:`mjx_vcf.experiments.report.stats`).
"""

from __future__ import annotations

import datetime
import json
import os
from collections.abc import Sequence
from typing import Any

from mjx_vcf.errors import UserError
from mjx_vcf.experiments.report.cell_results import load_results, methods_in_order
from mjx_vcf.experiments.report.channels import channel_curves, plot_channels
from mjx_vcf.experiments.report.differences import average_rows, difference_rows, public
from mjx_vcf.experiments.report.figures import plot_figure1, plot_learning_curves
from mjx_vcf.experiments.report.paper import compare_difference, compare_reference, load_reference
from mjx_vcf.experiments.report.results_page import results_md
from mjx_vcf.experiments.report.stats import CONFIDENCE
from mjx_vcf.experiments.report.table1 import table1_section
from mjx_vcf.experiments.report.tables import cell_row, env_averages, write_cells_csv
from mjx_vcf.host.runlog import write_json_atomic, write_text_atomic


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
    paper_differences = [compare_difference(ref, results) for ref in (reference or {}).get("differences", [])]
    differences = difference_rows(grid, results)
    difference_averages = average_rows(grid, differences)
    averages = []
    # The paper's three-env averages, plus the grid's own envs where those differ.
    fetch3 = ["FetchPush", "FetchPickAndPlace", "FetchSlide"]
    env_sets = [grid["envs"]] if len(grid["envs"]) > 1 else []
    if set(fetch3) < set(grid["envs"]):
        env_sets.append(fetch3)
    if env_sets:
        for label in methods_in_order(grid, results):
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
    table1 = table1_section(dirs, contrast if contrast is not None else grid.get("contrast"), reference)
    paths: dict[str, Any] = {
        "cells_csv": write_cells_csv(os.path.join(out_dir, "cells.csv"), rows),
        "fig1": plot_figure1(grid, results, os.path.join(out_dir, "fig1"), reference),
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
        "differences": {"per_env": public(differences), "averages": difference_averages},
        "paper_comparison": comparisons,
        "paper_differences": paper_differences,
        "table1": {k: v for k, v in table1.items() if k != "markdown"},
    }
    write_json_atomic(os.path.join(out_dir, "summary.json"), summary)
    paths["summary_json"] = os.path.join(out_dir, "summary.json")
    md = results_md(
        out_dir,
        grid,
        results,
        comparisons,
        averages,
        table1,
        reference,
        channels,
        reference_source,
        differences=(differences, difference_averages),
        paper_differences=paper_differences,
    )
    paths["results_md"] = os.path.join(out_dir, "RESULTS.md")
    write_text_atomic(paths["results_md"], md)
    return paths
