"""The experiment grid run end to end on the toy goal env: every cell trains and is reported, a
second invocation skips finished cells, parallel workers, packs and a SIGTERM'd relaunch
reproduce the sequential grid, an interrupted cell resumes from its checkpoint, a changed config
is refused, and the report rebuilds everything from stored numbers alone."""

from __future__ import annotations

import json
import math
import os
import shutil
import time

import pytest

from mjx_vcf.cli import main
from mjx_vcf.experiments.grid import workers as workers_mod
from mjx_vcf.experiments.report import stats as stats_mod
from mjx_vcf.host import runlog
from tests.runs import TINY_GRID as TINY
from tests.runs import eval_rows as _eval_rows
from tests.runs import write_grid_spec as _write_spec

T_975 = {1: 12.706204736174707, 2: 4.302652729911275}
"""Student t 97.5% quantiles (tables), for the hand computations."""


def _read(path: str) -> str:
    with open(path) as f:
        return f.read()


def _cells_csv(out: str) -> dict[str, dict[str, str]]:
    import csv

    with open(os.path.join(out, "cells.csv")) as f:
        return {f"{r['env']}/{r['label']}": r for r in csv.DictReader(f)}


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    spec = _write_spec(root / "tiny.yaml")
    out = str(root / "out")
    assert main(["grid", spec, "--out", out, "--quiet"]) == 0
    return spec, out


# -- the run -----------------------------------------------------------------------------------------


def test_grid_runs_every_cell_and_reports(tiny_grid):
    spec, out = tiny_grid
    for method in ("her", "per"):
        run_dir = os.path.join(out, "cells", "ToyReach", method)
        for name in ("config.json", "metrics.jsonl", "summary.json", "grid_runs.json", "learning_curve.png"):
            assert os.path.exists(os.path.join(run_dir, name)), (method, name)
        assert [r[0] for r in _eval_rows(run_dir)] == [0, 200, 400]
    assert not os.path.exists(os.path.join(out, "cells", "ToyReach", "verified-cf"))
    for name in ("grid.json", "cells.csv", "summary.json", "RESULTS.md", "fig1.png", "fig1.pdf"):
        assert os.path.exists(os.path.join(out, name)), name
    assert os.path.exists(os.path.join(out, "learning_curves.pdf"))
    rows = _cells_csv(out)
    assert rows["ToyReach/her"]["status"] == "done" and rows["ToyReach/per"]["status"] == "done"
    vcf = rows["ToyReach/verified-cf"]
    assert vcf["status"] == "not-run-needs-VLM" and vcf["mean"] == ""
    assert vcf["status_text"].startswith("not run: needs a VLM provider")
    md = _read(os.path.join(out, "RESULTS.md"))
    assert "`ToyReach` / `verified-cf`: not run: needs a VLM provider" in md
    assert "> **test grid**" in md and "No probe data" in md
    # The paper's FetchSlide numbers have no cell in a ToyReach grid: said so, not invented.
    assert "not in this grid" in md
    summary = json.loads(_read(os.path.join(out, "summary.json")))
    assert {c["status"] for c in summary["cells"]} == {"done", "not-run-needs-VLM"}


def test_parallel_workers_reproduce_the_sequential_grid(tiny_grid, tmp_path, capsys):
    """--jobs 2: each cell trains in its own worker process, with exactly the sequential run's
    numbers (CPU is deterministic), each worker's output in its cell's log, the report built once."""
    spec, out = tiny_grid
    par = str(tmp_path / "par")
    assert main(["grid", spec, "--out", par, "--jobs", "2"]) == 0
    text = capsys.readouterr().out
    assert text.count("-> worker ") == 2 and "verified-cf" in text and "-> skipped" in text
    for method in ("her", "per"):
        seq_dir = os.path.join(out, "cells", "ToyReach", method)
        par_dir = os.path.join(par, "cells", "ToyReach", method)
        assert _eval_rows(par_dir) == _eval_rows(seq_dir), method
        assert os.path.getsize(os.path.join(par_dir, workers_mod.WORKER_LOG)) > 0
        runs = json.loads(_read(os.path.join(par_dir, "grid_runs.json")))
        assert [r["outcome"] for r in runs] == ["done"]
    assert _cells_csv(par)["ToyReach/her"]["mean"] == _cells_csv(out)["ToyReach/her"]["mean"]
    # Nothing left to do: a second parallel invocation starts no worker.
    assert main(["grid", spec, "--out", par, "--jobs", "2", "--no-report"]) == 0
    assert "-> worker " not in capsys.readouterr().out
    assert main(["grid", spec, "--out", par, "--jobs", "0"]) != 0
    assert "--jobs must be >= 1, got 0" in capsys.readouterr().err


def test_packed_grid_reproduces_the_cell_by_cell_grid(tiny_grid, tmp_path, capsys):
    """--pack trains each env's runnable cells as one packed program: every cell's numbers equal
    the cell-by-cell grid's, each cell keeps its own run directory and records who it was packed
    with. (A pack in a --jobs worker: the SIGTERM test below.)"""
    spec, out = tiny_grid
    packed = str(tmp_path / "packed")
    assert main(["grid", spec, "--out", packed, "--pack", "--no-report"]) == 0
    assert capsys.readouterr().out.count("packed with 1 more") == 2
    for method in ("her", "per"):
        run_dir = os.path.join(packed, "cells", "ToyReach", method)
        assert _eval_rows(run_dir) == _eval_rows(os.path.join(out, "cells", "ToyReach", method)), method
        runs = json.loads(_read(os.path.join(run_dir, "grid_runs.json")))
        assert [r["outcome"] for r in runs] == ["done"]
        assert runs[0]["packed_with"] == ["ToyReach/her", "ToyReach/per"]
    assert main(["grid", spec, "--out", packed, "--pack", "--no-report"]) == 0
    assert "-> skipped" in capsys.readouterr().out


def test_sigterm_stops_the_workers_and_a_relaunch_resumes(tiny_grid, tmp_path):
    """A `timeout` around `grid --jobs` must not orphan its workers (an orphan keeps training and
    races the next launch for its run directory): SIGTERM stops every worker before the grid
    exits, and a relaunch finishes the cells with the sequential run's numbers -- the first
    launch with one worker per cell, the relaunch with both cells packed in one worker."""
    import re
    import signal
    import subprocess
    import sys
    import time

    spec, out = tiny_grid
    par = str(tmp_path / "par")
    cmd = [sys.executable, "-m", "mjx_vcf.cli", "grid", spec, "--out", par, "--jobs", "2", "--no-report"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pids: list[int] = []
    lines: list[str] = []
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        pids += [int(m) for m in re.findall(r"-> worker (\d+)", line)]
        if len(pids) == 2:
            break
    assert len(pids) == 2, "".join(lines)
    time.sleep(1.0)  # both workers are importing / training now
    proc.send_signal(signal.SIGTERM)
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "stopped 2 running worker(s)" in rest, rest
    for pid in pids:  # reaped by the grid, not re-parented and still running
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert main(["grid", spec, "--out", par, "--jobs", "2", "--pack", "--no-report", "--quiet"]) == 0
    for method in ("her", "per"):
        seq_dir = os.path.join(out, "cells", "ToyReach", method)
        run_dir = os.path.join(par, "cells", "ToyReach", method)
        assert _eval_rows(run_dir) == _eval_rows(seq_dir), method
        runs = json.loads(_read(os.path.join(run_dir, "grid_runs.json")))
        assert runs[-1]["outcome"] == "done"
        assert runs[-1]["packed_with"] == ["ToyReach/her", "ToyReach/per"]


def test_final_statistics_match_a_hand_computation(tiny_grid):
    _, out = tiny_grid
    run_dir = os.path.join(out, "cells", "ToyReach", "her")
    last = _eval_rows(run_dir)[-1][1]  # each seed's last evaluation
    mean = sum(last) / 2
    sd = math.sqrt(sum((v - mean) ** 2 for v in last) / (2 - 1))
    se = sd / math.sqrt(2)
    row = _cells_csv(out)["ToyReach/her"]
    assert float(row["mean"]) == pytest.approx(mean)
    assert float(row["se"]) == pytest.approx(se)
    assert float(row["ci95_low"]) == pytest.approx(mean - T_975[1] * se)
    assert float(row["ci95_high"]) == pytest.approx(mean + T_975[1] * se)
    assert [float(row["success_seed_42"]), float(row["success_seed_123"])] == pytest.approx(list(last))
    assert row["eval_episodes_per_seed"] == "4" and row["final_env_steps"] == "400"
    assert row["backend"] == "toy" and row["device"].startswith("cpu")  # the toy env has no physics backend


def test_second_invocation_skips_finished_cells(tiny_grid, monkeypatch, capsys):
    spec, out = tiny_grid
    before = os.path.getmtime(os.path.join(out, "cells", "ToyReach", "her", "summary.json"))

    def no_training(*args, **kwargs):
        raise AssertionError("a finished cell was trained again")

    monkeypatch.setattr("mjx_vcf.host.trainer.Trainer.__init__", no_training)
    assert main(["grid", spec, "--out", out, "--quiet", "--no-report"]) == 0
    text = capsys.readouterr().out
    assert "0 to train, 2 done" in text and text.count("-> skipped") == 3
    assert os.path.getmtime(os.path.join(out, "cells", "ToyReach", "her", "summary.json")) == before


def test_interrupted_cell_resumes_from_its_checkpoint(tiny_grid, tmp_path, capsys):
    spec, out = tiny_grid
    copy = str(tmp_path / "out")
    shutil.copytree(out, copy)
    run_dir = os.path.join(copy, "cells", "ToyReach", "her")
    full = _eval_rows(run_dir)
    # Cut off before its summary was written: config.json and the checkpoints are there. (That the
    # trainer's resume reproduces an uninterrupted run exactly is tests/host/test_trainer.py's business;
    # here: the grid sees a partial cell and resumes it instead of starting over.)
    os.remove(os.path.join(run_dir, "summary.json"))
    assert main(["grid", spec, "--out", copy, "--dry-run"]) == 0
    listing = capsys.readouterr().out
    assert "partial" in listing and "done" in listing and "not-run-needs-VLM" in listing
    # The report names the partial cell's newest evaluation but keeps it out of the results.
    assert main(["report", copy]) == 0
    md = _read(os.path.join(copy, "RESULTS.md"))
    steps, success, _ = runlog.read_evals(run_dir)
    latest = stats_mod.seed_stats([float(v) for v in success[-1]]).fmt()
    assert f"latest evaluation at {int(steps[-1]):,} env steps/seed: {latest}" in md
    assert "not a final result" in md
    partial_row = next(line for line in md.splitlines() if line.startswith("| ToyReach | her |"))
    assert "partial" in partial_row and latest not in partial_row
    assert main(["grid", spec, "--out", copy, "--quiet", "--no-report", "--only", "method=her"]) == 0
    assert "1 to train" in capsys.readouterr().out
    runs = json.loads(_read(os.path.join(run_dir, "grid_runs.json")))
    assert [r["action"] for r in runs] == ["fresh", "resume"] and runs[-1]["outcome"] == "done"
    assert os.path.exists(os.path.join(run_dir, "summary.json"))
    assert _eval_rows(run_dir) == full  # nothing redone, nothing duplicated
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        assert sum('"event": "resume"' in line for line in f) == 1


def test_changed_config_is_refused_and_new_cells_are_pending(tiny_grid, tmp_path, capsys):
    spec, out = tiny_grid
    assert main(["grid", spec, "--out", out, "--set", "sac.batch_size=64", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "different config" in err and "sac.batch_size: 32 -> 64" in err
    grown = _write_spec(tmp_path / "grown.yaml", methods=["her", "per", "uniform", "verified-cf"])
    assert main(["grid", grown, "--out", out, "--dry-run"]) == 0
    lines = {line.split()[2]: line for line in capsys.readouterr().out.splitlines()[1:-1]}
    assert "done" in lines["her"] and "pending" in lines["uniform"]


def test_report_rebuilds_everything_from_stored_numbers(tiny_grid, tmp_path, monkeypatch):
    _, out = tiny_grid
    copy = str(tmp_path / "out")
    shutil.copytree(out, copy)
    md_before = _read(os.path.join(copy, "RESULTS.md"))
    csv_before = _read(os.path.join(copy, "cells.csv"))
    for name in ("RESULTS.md", "cells.csv", "summary.json", "fig1.png", "fig1.pdf", "learning_curves.png"):
        os.remove(os.path.join(copy, name))

    def refuse(*args, **kwargs):
        raise AssertionError("the report must not build a training program")

    monkeypatch.setattr("mjx_vcf.program.program.Program.__init__", refuse)
    assert main(["report", copy]) == 0
    for name in ("RESULTS.md", "cells.csv", "summary.json", "fig1.png", "fig1.pdf", "learning_curves.png"):
        assert os.path.exists(os.path.join(copy, name)), name
    assert _read(os.path.join(copy, "RESULTS.md")) == md_before.replace(out, copy)
    assert _read(os.path.join(copy, "cells.csv")) == csv_before


def test_time_limit_reaches_the_trainer_and_a_stopped_cell_stays_partial(
    tiny_grid, tmp_path, monkeypatch, capsys
):
    """``--time-limit``: the trainer gets the grid's absolute deadline (its stop logic is
    tests/host/test_trainer.py's business); a cell it stopped is recorded as stopped, not failed, and
    stays partial for the next invocation."""
    spec, out = tiny_grid
    copy = str(tmp_path / "out")
    shutil.copytree(out, copy)
    run_dir = os.path.join(copy, "cells", "ToyReach", "her")
    os.remove(os.path.join(run_dir, "summary.json"))
    seen: dict = {}

    def stopped_run(self, resume=False, deadline=None):
        seen["deadline"], seen["resume"] = deadline, resume
        self.stopped_at_deadline = True
        return {"env_steps_per_seed": 1234, "stopped_at_deadline": True}

    monkeypatch.setattr("mjx_vcf.host.trainer.Trainer.run", stopped_run)
    t0 = time.time()
    args = [
        "grid",
        spec,
        "--out",
        copy,
        "--quiet",
        "--no-report",
        "--only",
        "method=her",
        "--time-limit",
        "600",
    ]
    assert main(args) == 0
    assert t0 + 600 <= seen["deadline"] <= time.time() + 600 and seen["resume"]
    runs = json.loads(_read(os.path.join(run_dir, "grid_runs.json")))
    assert runs[-1]["outcome"] == "stopped: time limit reached at 1,234 env steps/seed (checkpointed)"
    assert "0 cell(s) failed" in capsys.readouterr().out
    assert main(["grid", spec, "--out", copy, "--dry-run", "--only", "method=her"]) == 0
    assert " partial " in capsys.readouterr().out.splitlines()[1]
    assert main(["grid", spec, "--out", copy, "--time-limit", "0"]) == 2  # a clear error, not a silent no-op


def test_report_names_a_vlm_channel_without_answers(tiny_grid, tmp_path):
    """A cell whose summary.json says its VLM channel got no answer is named in RESULTS.md."""
    _, out = tiny_grid
    copy = str(tmp_path / "out")
    shutil.copytree(out, copy)
    (summary_path,) = [
        os.path.join(d, "summary.json")
        for d, _, files in os.walk(os.path.join(copy, "cells"))
        if "summary.json" in files
    ][:1]
    with open(summary_path) as f:
        summary = json.load(f)
    warning = (
        "VLM channel (anthropic claude-opus-4-7): 0 of 9 calls gave a usable answer (no VLM answer at all)"
    )
    summary["vlm"] = {"no_answer": True, "warning": warning}
    with open(summary_path, "w") as f:
        json.dump(summary, f)
    assert main(["report", copy]) == 0
    md = _read(os.path.join(copy, "RESULTS.md"))
    assert "**VLM channel warnings**" in md and warning in md
    assert "VLM channel warnings" not in _read(os.path.join(out, "RESULTS.md"))


def test_report_names_the_reference_it_read(tiny_grid, tmp_path):
    """``report --reference FILE`` compares with FILE, and RESULTS.md names FILE (not the grid's)."""
    _, out = tiny_grid
    copy = str(tmp_path / "out")
    shutil.copytree(out, copy)
    mine = tmp_path / "my_reference.yaml"
    shutil.copy(TINY["reference"], mine)
    assert main(["report", copy, "--reference", str(mine)]) == 0
    md = _read(os.path.join(copy, "RESULTS.md"))
    assert f"Reference numbers from `{mine}`" in md
    assert f"Reference numbers from `{TINY['reference']}`" in _read(os.path.join(out, "RESULTS.md"))
