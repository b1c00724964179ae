"""``mjx-vcf report`` validates every number it reads back: a finished cell whose logs are damaged
(a torn last line, a success rate out of [0, 1], steps out of order, summary.json or eval.csv
disagreeing with metrics.jsonl) is shown as ``damaged`` with the reason, never reported.

One real one-cell grid (the tiny CPU run of tests/runs.py, on FetchReach) is trained once; each case damages
a copy of it.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from mjx_vcf.cli import main
from mjx_vcf.experiments.report.cell_results import load_results
from tests.runs import FETCH_ENV, TINY_GRID

TINY = {**TINY_GRID, "envs": [FETCH_ENV]}
"""The tiny grid on the Fetch task, as these cases were written for."""


@pytest.fixture(scope="module")
def finished_grid(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("damaged")
    spec = root / "tiny.yaml"
    spec.write_text(yaml.safe_dump({**TINY, "methods": ["her"], "seeds": [42, 123]}))
    out = root / "out"
    assert main(["grid", str(spec), "--out", str(out), "--quiet"]) == 0
    return out


def _cell_dir(grid: Path) -> Path:
    (config,) = (grid / "cells").rglob("config.json")
    return config.parent


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def _tear_last_eval(run: Path) -> None:
    """A kill mid-write of the final evaluation's record: half of it, nothing after."""
    lines = _lines(run / "metrics.jsonl")
    last = max(i for i, line in enumerate(lines) if json.loads(line)["kind"] == "eval")
    (run / "metrics.jsonl").write_text("".join(lines[:last]) + lines[last][: len(lines[last]) // 2])


def _edit_eval(run: Path, edit: Callable[[list[dict]], None]) -> None:
    """Apply ``edit`` to the eval records of metrics.jsonl and write eval.csv to match, so only the
    edited numbers themselves are wrong."""
    records = [json.loads(line) for line in _lines(run / "metrics.jsonl")]
    edit([r for r in records if r["kind"] == "eval"])
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    with open(run / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    seeds = sorted({int(r["seed"]) for r in rows}, key=[int(r["seed"]) for r in rows].index)
    by_step = {}
    for r in records:
        if r["kind"] == "eval":
            by_step.update({(r["env_steps"], s): v for s, v in zip(seeds, r["success_rate"], strict=True)})
    fields = list(rows[0])
    with open(run / "eval.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for i, row in enumerate(rows):
            step = [r["env_steps"] for r in records if r["kind"] == "eval"][i // len(seeds)]
            w.writerow({**row, "env_steps": step, "success_rate": by_step[(step, int(row["seed"]))]})


def _set_final_rate(evals: list[dict]) -> None:
    evals[-1]["success_rate"][0] = 5.0


def _swap_steps(evals: list[dict]) -> None:
    evals[0]["env_steps"], evals[1]["env_steps"] = evals[1]["env_steps"], evals[0]["env_steps"]


def _edit_summary(run: Path) -> None:
    summary = json.loads((run / "summary.json").read_text())
    summary["final_success"] = [1.0 - v for v in summary["final_success"]]
    (run / "summary.json").write_text(json.dumps(summary))


def _edit_csv(run: Path) -> None:
    text = (run / "eval.csv").read_text().splitlines()
    head, first = text[0].split(","), text[1].split(",")
    col = head.index("success_rate")
    first[col] = "0.123"
    (run / "eval.csv").write_text("\n".join([text[0], ",".join(first), *text[2:]]) + "\n")


DAMAGE: dict[str, tuple[Callable[[Path], None], str]] = {
    "torn last line": (_tear_last_eval, "is not a JSON record (torn or edited)"),
    "success rate 5.0": (lambda run: _edit_eval(run, _set_final_rate), "not 2 numbers in [0, 1]"),
    "steps out of order": (lambda run: _edit_eval(run, _swap_steps), "evaluation steps not increasing"),
    "summary disagrees": (_edit_summary, "is not the last evaluation's"),
    "eval.csv disagrees": (_edit_csv, "eval.csv and metrics.jsonl disagree"),
}


def test_an_intact_cell_is_done(finished_grid) -> None:
    _, (cell,) = load_results(str(finished_grid))
    assert cell.status == "done" and cell.stats is not None, cell.detail


@pytest.mark.parametrize("case", list(DAMAGE))
def test_a_damaged_cell_is_not_reported(case, finished_grid, tmp_path, capsys) -> None:
    grid = tmp_path / "out"
    shutil.copytree(finished_grid, grid)
    damage, reason = DAMAGE[case]
    damage(_cell_dir(grid))
    _, (cell,) = load_results(str(grid))
    assert cell.status == "damaged" and reason in cell.detail, (cell.status, cell.detail)
    assert cell.stats is None and not cell.done
    assert main(["report", str(grid)]) == 0
    capsys.readouterr()
    md = (grid / "RESULTS.md").read_text()
    assert "damaged" in md and reason in md
    with open(grid / "cells.csv", newline="") as f:
        (row,) = csv.DictReader(f)
    assert row["status"] == "damaged", row
    assert "5.00" not in md


def test_a_partial_cell_keeps_its_torn_last_line_quietly(finished_grid, tmp_path) -> None:
    """An unfinished run's torn last line is what a kill leaves; the resume repairs it, so the
    cell stays partial (its numbers before the line still validated)."""
    grid = tmp_path / "out"
    shutil.copytree(finished_grid, grid)
    run = _cell_dir(grid)
    _tear_last_eval(run)
    os.remove(run / "summary.json")
    _, (cell,) = load_results(str(grid))
    assert cell.status == "partial", (cell.status, cell.detail)
