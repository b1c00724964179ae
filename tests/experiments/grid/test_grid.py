"""The experiment grid and its report (issue 7) on CPU: a tiny FetchReach grid runs, a second
invocation skips finished cells, an interrupted cell resumes from its checkpoint and reproduces the
uninterrupted run, a changed config is refused, the report rebuilds everything from stored numbers
alone, statistics match a hand computation, VLM cells without a provider are reported as not run,
and Table 1 is built from probe outputs with Fisher's exact test."""

from __future__ import annotations

import json
import math
import os
import shutil
import time

import numpy as np
import pytest
import yaml

from mjx_vcf.cli import main
from mjx_vcf.config.train import ConfigError
from mjx_vcf.experiments.grid import cells as cells_mod
from mjx_vcf.experiments.grid import layout as layout_mod
from mjx_vcf.experiments.grid import spec as spec_mod
from mjx_vcf.experiments.grid import workers as workers_mod
from mjx_vcf.experiments.report import cell_results as cell_results_mod
from mjx_vcf.experiments.report import channels as channels_mod
from mjx_vcf.experiments.report import paper as paper_mod
from mjx_vcf.experiments.report import stats as stats_mod
from mjx_vcf.experiments.report import table1 as table1_mod
from mjx_vcf.host import runlog

# The trainer settings of tests/test_train.py's tiny run: the same compiled programs (shared through
# the persistent compilation cache in conftest.py), so this file adds little compile time.
TINY = {
    "name": "tiny",
    "note": "test grid",
    "reference": os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "paper_reference.yaml"
    ),
    "envs": ["FetchReach"],
    "methods": ["her", "per", "verified-cf"],
    "seeds": [42, 123],
    "total_steps": 400,
    "backend": "mujoco",
    "num_envs": 2,
    "overrides": {
        "warmup_steps": 100,
        "eval_every": 200,
        "eval_episodes": 4,
        "checkpoint_every": 200,
        "replay_capacity": 2000,
        "tensorboard": False,
        "progress": False,
        "sac": {"hidden": [32, 32], "batch_size": 32},
    },
}

T_975 = {1: 12.706204736174707, 2: 4.302652729911275}
"""Student t 97.5% quantiles (tables), for the hand computations."""


def _write_spec(path, **changes) -> str:
    spec = {**TINY, **changes}
    with open(path, "w") as f:
        yaml.safe_dump(spec, f)
    return str(path)


def _read(path: str) -> str:
    with open(path) as f:
        return f.read()


def _eval_rows(run_dir: str) -> list[tuple]:
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return [
        (r["env_steps"], tuple(r["success_rate"]), tuple(r["mean_return"]))
        for r in rows
        if r["kind"] == "eval"
    ]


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
        run_dir = os.path.join(out, "cells", "FetchReach", method)
        for name in ("config.json", "metrics.jsonl", "summary.json", "grid_runs.json", "learning_curve.png"):
            assert os.path.exists(os.path.join(run_dir, name)), (method, name)
        assert [r[0] for r in _eval_rows(run_dir)] == [0, 200, 400]
    assert not os.path.exists(os.path.join(out, "cells", "FetchReach", "verified-cf"))
    for name in ("grid.json", "cells.csv", "summary.json", "RESULTS.md", "fig1.png", "fig1.pdf"):
        assert os.path.exists(os.path.join(out, name)), name
    assert os.path.exists(os.path.join(out, "learning_curves.pdf"))
    rows = _cells_csv(out)
    assert rows["FetchReach/her"]["status"] == "done" and rows["FetchReach/per"]["status"] == "done"
    vcf = rows["FetchReach/verified-cf"]
    assert vcf["status"] == "not-run-needs-VLM" and vcf["mean"] == ""
    assert vcf["status_text"].startswith("not run: needs a VLM provider")
    md = _read(os.path.join(out, "RESULTS.md"))
    assert "`FetchReach` / `verified-cf`: not run: needs a VLM provider" in md
    assert "> **test grid**" in md and "No probe data" in md
    # The paper's FetchSlide numbers have no cell in a FetchReach grid: said so, not invented.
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
        seq_dir = os.path.join(out, "cells", "FetchReach", method)
        par_dir = os.path.join(par, "cells", "FetchReach", method)
        assert _eval_rows(par_dir) == _eval_rows(seq_dir), method
        assert os.path.getsize(os.path.join(par_dir, workers_mod.WORKER_LOG)) > 0
        runs = json.loads(_read(os.path.join(par_dir, "grid_runs.json")))
        assert [r["outcome"] for r in runs] == ["done"]
    assert _cells_csv(par)["FetchReach/her"]["mean"] == _cells_csv(out)["FetchReach/her"]["mean"]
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
        run_dir = os.path.join(packed, "cells", "FetchReach", method)
        assert _eval_rows(run_dir) == _eval_rows(os.path.join(out, "cells", "FetchReach", method)), method
        runs = json.loads(_read(os.path.join(run_dir, "grid_runs.json")))
        assert [r["outcome"] for r in runs] == ["done"]
        assert runs[0]["packed_with"] == ["FetchReach/her", "FetchReach/per"]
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
        seq_dir = os.path.join(out, "cells", "FetchReach", method)
        run_dir = os.path.join(par, "cells", "FetchReach", method)
        assert _eval_rows(run_dir) == _eval_rows(seq_dir), method
        runs = json.loads(_read(os.path.join(run_dir, "grid_runs.json")))
        assert runs[-1]["outcome"] == "done"
        assert runs[-1]["packed_with"] == ["FetchReach/her", "FetchReach/per"]


def test_final_statistics_match_a_hand_computation(tiny_grid):
    _, out = tiny_grid
    run_dir = os.path.join(out, "cells", "FetchReach", "her")
    last = _eval_rows(run_dir)[-1][1]  # each seed's last evaluation
    mean = sum(last) / 2
    sd = math.sqrt(sum((v - mean) ** 2 for v in last) / (2 - 1))
    se = sd / math.sqrt(2)
    row = _cells_csv(out)["FetchReach/her"]
    assert float(row["mean"]) == pytest.approx(mean)
    assert float(row["se"]) == pytest.approx(se)
    assert float(row["ci95_low"]) == pytest.approx(mean - T_975[1] * se)
    assert float(row["ci95_high"]) == pytest.approx(mean + T_975[1] * se)
    assert [float(row["success_seed_42"]), float(row["success_seed_123"])] == pytest.approx(list(last))
    assert row["eval_episodes_per_seed"] == "4" and row["final_env_steps"] == "400"
    assert row["backend"] == "mujoco" and row["device"].startswith("cpu")


def test_seed_stats_by_hand():
    s = stats_mod.seed_stats([0.2, 0.5, 0.8])
    se = 0.3 / math.sqrt(3)
    assert (s.n, s.dof) == (3, 2)
    assert s.mean == pytest.approx(0.5) and s.sd == pytest.approx(0.3) and s.se == pytest.approx(se)
    assert (s.ci_low, s.ci_high) == pytest.approx((0.5 - T_975[2] * se, 0.5 + T_975[2] * se))
    one = stats_mod.seed_stats([0.4])
    assert one.mean == 0.4 and math.isnan(one.se) and one.fmt() == "0.40 (n=1)" and one.fmt_ci() == "n/a"
    # Average of independent cell means: SE = sqrt(sum SE^2) / k, CI at sum(n - 1) d.f.
    avg = stats_mod.average_stats([s, stats_mod.seed_stats([0.1, 0.2, 0.3])])
    assert avg.mean == pytest.approx(0.35) and avg.dof == 4
    assert avg.se == pytest.approx(math.sqrt(se**2 + (0.1 / math.sqrt(3)) ** 2) / 2)


def test_second_invocation_skips_finished_cells(tiny_grid, monkeypatch, capsys):
    spec, out = tiny_grid
    before = os.path.getmtime(os.path.join(out, "cells", "FetchReach", "her", "summary.json"))

    def no_training(*args, **kwargs):
        raise AssertionError("a finished cell was trained again")

    monkeypatch.setattr("mjx_vcf.host.trainer.Trainer.__init__", no_training)
    assert main(["grid", spec, "--out", out, "--quiet", "--no-report"]) == 0
    text = capsys.readouterr().out
    assert "0 to train, 2 done" in text and text.count("-> skipped") == 3
    assert os.path.getmtime(os.path.join(out, "cells", "FetchReach", "her", "summary.json")) == before


def test_interrupted_cell_resumes_from_its_checkpoint(tiny_grid, tmp_path, capsys):
    spec, out = tiny_grid
    copy = str(tmp_path / "out")
    shutil.copytree(out, copy)
    run_dir = os.path.join(copy, "cells", "FetchReach", "her")
    full = _eval_rows(run_dir)
    # Cut off before its summary was written: config.json and the checkpoints are there. (That the
    # trainer's resume reproduces an uninterrupted run exactly is tests/test_train.py's business;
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
    partial_row = next(line for line in md.splitlines() if line.startswith("| FetchReach | her |"))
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


# -- planning: VLM cells, specs, shards -----------------------------------------------------------------


def _plan(**changes):
    # Four envs per seed: the counterfactual channel forks up to 4 of them per round.
    spec = spec_mod.spec_from_dict(
        {**TINY, "num_envs": 4, "methods": ["her", "verified-cf", "vlm-cf"], **changes}
    )
    return {c.method: c for c in cells_mod.plan(spec)}


def test_vlm_cells_need_a_usable_provider(monkeypatch):
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    cells = _plan()
    assert cells["her"].runnable and not cells["her"].needs_vlm
    assert cells["verified-cf"].reason.startswith(layout_mod.NOT_RUN_VLM) and cells["vlm-cf"].needs_vlm
    cells = _plan(vlm={"provider": "anthropic"})
    assert "ANTHROPIC_API_KEY is not set" in cells["verified-cf"].reason
    monkeypatch.setenv("ANTHROPIC_API_KEY", "sk-test-not-used")
    cells = _plan(vlm={"provider": "anthropic", "model": "claude-opus-4-7"})
    assert cells["verified-cf"].runnable and cells["verified-cf"].label == "verified-cf [provider=anthropic]"
    assert not cells["verified-cf"].stand_in and cells["verified-cf"].dir.endswith("verified-cf@anthropic")
    # The provider is applied to VLM cells only: a baseline's config (and hash) does not change.
    assert cells["her"].config_hash == _plan()["her"].config_hash
    assert "vlm.base_url" in _plan(vlm={"provider": "openai-compatible"})["vlm-cf"].reason


def test_stand_in_providers_are_labelled_never_as_a_vlm():
    cells = _plan(method_overrides={"vlm-cf": {"vlm.provider": "geometric"}})
    assert cells["vlm-cf"].runnable and cells["vlm-cf"].stand_in
    assert cells["vlm-cf"].label == "vlm-cf [provider=geometric]"
    assert not cells["verified-cf"].runnable  # the override was for vlm-cf alone


def test_grid_spec_errors_are_clear(tmp_path, capsys):
    with pytest.raises(ConfigError, match="unknown grid key"):
        spec_mod.spec_from_dict({**TINY, "metods": ["her"]})
    with pytest.raises(ConfigError, match="unknown nope"):
        spec_mod.spec_from_dict({**TINY, "methods": ["nope"]})
    with pytest.raises(ConfigError, match="not in this grid's methods"):
        spec_mod.spec_from_dict({**TINY, "horizons": {"uniform": "1M"}})
    with pytest.raises(ConfigError, match="grid's own keys"):
        spec_mod.spec_from_dict({**TINY, "overrides": {"total_steps": 5}})
    with pytest.raises(ConfigError, match="sac.gama"):
        cells_mod.plan(spec_mod.spec_from_dict({**TINY, "overrides": {"sac.gama": 0.9}}))
    # Every problem of a spec in one error, as the trainer's config reports them.
    with pytest.raises(ConfigError) as many:
        spec_mod.spec_from_dict(
            {**TINY, "metods": 1, "envs": ["FetchFoo"], "seeds": [1.5], "total_steps": "lots"}
        )
    for part in (
        "unknown grid key(s) metods",
        "envs: unknown FetchFoo",
        "seeds: expected",
        "total_steps: expected",
    ):
        assert part in str(many.value), part
    spec = spec_mod.spec_from_dict(
        {
            **TINY,
            "methods": ["her", "per"],
            "horizons": {"her": "250k", "per": {"default": "3M", "FetchReach": 1_000}},
        }
    )
    assert (spec.horizon("her", "FetchReach"), spec.horizon("per", "FetchReach")) == (250_000, 1_000)
    assert [spec_mod.format_steps(s) for s in (250_000, 3_000_000, 1_600, 400)] == [
        "250k",
        "3M",
        "1.6k",
        "400",
    ]
    assert main(["grid", str(tmp_path / "missing.yaml")]) == 2
    assert main(["grid", _write_spec(tmp_path / "s.yaml"), "--only", "method=nope", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "no such grid spec" in err and "--only method=nope: not in this grid" in err


def test_shards_split_cells_evenly_by_horizon():
    spec = spec_mod.spec_from_dict(
        {
            **TINY,
            "methods": ["her", "per", "uniform", "verified-cf"],
            "envs": ["FetchReach", "FetchPush"],
            "horizons": {"uniform": 1200},
        }
    )
    cells = cells_mod.plan(spec)
    shards = [cells_mod.shard(cells, i, 2) for i in range(2)]
    runnable = [[c.index for c in s if c.runnable] for s in shards]
    assert sorted(runnable[0] + runnable[1]) == [c.index for c in cells if c.runnable]
    assert not set(runnable[0]) & set(runnable[1])
    loads = [sum(cells[i].horizon for i in r) for r in runnable]
    assert loads == [2000, 2000]  # 1200 + 400 + 400 on each


# -- the paper comparison ------------------------------------------------------------------------------


def _fake_cell(
    method: str, env: str, finals: list[float], steps: int, provider=None, curve=None
) -> cell_results_mod.CellResult:
    """A finished cell; ``curve`` adds evaluations {env_steps: per-seed success} before the final one."""
    cell = {
        "method": method,
        "env": env,
        "label": method,
        "horizon": steps,
        "stand_in": provider == "geometric",
        "provider": provider,
        "seeds": [1, 2, 3],
        "dir": "x",
        "config_hash": "h",
    }
    points = {0: [0, 0, 0], **(curve or {}), steps: finals}
    return cell_results_mod.CellResult(
        cell,
        "done",
        "",
        "x",
        np.array(sorted(points)),
        np.array([points[k] for k in sorted(points)], np.float64),
        [1, 2, 3],
        stats=stats_mod.seed_stats(finals),
    )


def test_paper_comparison_statements():
    ref = {"method": "her", "env": "FetchSlide", "horizon": 250_000, "success": 0.18, "wording": "w"}
    same = paper_mod.compare_reference(ref, [_fake_cell("her", "FetchSlide", [0.15, 0.2, 0.25], 250_000)])
    assert "inside our 95% CI" in same["statement"] and "horizon" not in same["statement"]
    far = paper_mod.compare_reference(ref, [_fake_cell("her", "FetchSlide", [0.6, 0.62, 0.64], 500_000)])
    assert "different horizon (ours 500k, paper 250k)" in far["statement"]
    assert "ours differ: higher by 0.44" in far["statement"]
    vref = {
        "method": "verified-cf",
        "env": "FetchSlide",
        "horizon": 500_000,
        "success": 0.617,
        "wording": "w",
    }
    stand_in = paper_mod.compare_reference(
        vref, [_fake_cell("verified-cf", "FetchSlide", [0.6, 0.6, 0.6], 500_000, provider="geometric")]
    )
    assert "provider=geometric" in stand_in["statement"] and "not a VLM" in stand_in["statement"]


def test_a_longer_run_is_read_at_the_papers_horizon():
    """HER@250k off a 500k curve: the 250k evaluation is compared, within the paper's horizon."""
    ref = {"method": "her", "env": "FetchSlide", "horizon": 250_000, "success": 0.18, "wording": "w"}
    her = _fake_cell("her", "FetchSlide", [0.6, 0.62, 0.64], 500_000, curve={250_000: [0.1, 0.2, 0.3]})
    out = paper_mod.compare_reference(ref, [her])
    assert out["read_at"] == 250_000 and out["ours"]["mean"] == pytest.approx(0.2)
    assert "read off our 500k curve at its 250k evaluation" in out["statement"]
    assert "different horizon" not in out["statement"] and "inside our 95% CI" in out["statement"]
    assert out["ours_horizons"] == [250_000]
    # Without an evaluation at 250k the comparison stays a cross-horizon one.
    her = _fake_cell("her", "FetchSlide", [0.6, 0.62, 0.64], 500_000, curve={240_000: [0.1, 0.2, 0.3]})
    assert "different horizon (ours 500k, paper 250k)" in paper_mod.compare_reference(ref, [her])["statement"]


def test_welch_difference_matches_scipy():
    from scipy import stats as sps

    a, b = [0.55, 0.7, 0.6], [0.1, 0.25, 0.15, 0.2]
    d = stats_mod.difference_stats(a, b)
    welch = sps.ttest_ind(a, b, equal_var=False)
    low, high = welch.confidence_interval(0.95)
    assert d.mean == pytest.approx(np.mean(a) - np.mean(b))
    assert (d.ci_low, d.ci_high) == (pytest.approx(low), pytest.approx(high))
    assert d.dof == pytest.approx(welch.df)
    assert stats_mod.difference_statement(d) == "higher by 0.44: the 95% CI [0.29, 0.59] excludes 0"
    same = stats_mod.difference_stats([0.2, 0.3, 0.4], [0.25, 0.3, 0.35])
    assert stats_mod.difference_statement(same).startswith("no detectable difference")
    flat = stats_mod.difference_stats([0.0, 0.0, 0.0], [0.05, 0.05, 0.05])
    assert flat.se == 0 and math.isnan(flat.ci_low) and "no CI" in stats_mod.difference_statement(flat)
    # The envs average: mean of the differences, SE = sqrt(sum SE^2) / k, Satterthwaite d.f.
    e = stats_mod.difference_stats([0.3, 0.4, 0.2], [0.1, 0.1, 0.15])
    avg = stats_mod.average_differences([d, e])
    var = d.se**2 + e.se**2
    assert avg.mean == pytest.approx((d.mean + e.mean) / 2) and avg.se == pytest.approx(math.sqrt(var) / 2)
    assert avg.dof == pytest.approx(var**2 / (d.se**4 / d.dof + e.se**4 / e.dof))
    t = sps.t.ppf(0.975, avg.dof)
    assert avg.ci_low == pytest.approx(avg.mean - t * avg.se)


def test_differences_from_her_and_the_papers_differences():
    from mjx_vcf.experiments.report import differences as diff_mod

    grid = {"envs": ["FetchPush", "FetchPickAndPlace"], "methods": ["her", "geometric-cf", "per"]}
    results = [
        _fake_cell("her", "FetchPush", [0.1, 0.2, 0.15], 500_000),
        _fake_cell("geometric-cf", "FetchPush", [0.5, 0.6, 0.55], 500_000),
        _fake_cell("per", "FetchPush", [0.0, 0.05, 0.0], 200_000),  # shorter, no 200k point in HER's curve
        _fake_cell("her", "FetchPickAndPlace", [0.3, 0.4, 0.35], 500_000, curve={250_000: [0.1, 0.1, 0.2]}),
        _fake_cell(
            "geometric-cf", "FetchPickAndPlace", [0.3, 0.5, 0.4], 500_000, curve={250_000: [0.1, 0.2, 0.2]}
        ),
        _fake_cell("per", "FetchPickAndPlace", [0.0, 0.0, 0.1], 250_000),  # read at HER's 250k point
    ]
    rows = {(r["env"], r["label"]): r for r in diff_mod.difference_rows(grid, results)}
    push = rows[("FetchPush", "geometric-cf")]
    assert push["horizon"] == 500_000 and push["stats"]["mean"] == pytest.approx(0.4)
    assert "higher by 0.40" in push["statement"]
    assert (
        rows[("FetchPush", "per")]["stats"] is None
        and "different horizons" in rows[("FetchPush", "per")]["statement"]
    )
    pnp = rows[("FetchPickAndPlace", "per")]
    assert pnp["horizon"] == 250_000 and pnp["stats"]["mean"] == pytest.approx(0.1 / 3 - 0.4 / 3)
    averages = {a["label"]: a for a in diff_mod.average_rows(grid, list(rows.values()))}
    assert averages["geometric-cf"]["stats"]["mean"] == pytest.approx((0.4 + 0.05) / 2)
    assert averages["per"]["stats"] is None and "incomplete: FetchPush" in averages["per"]["statement"]
    # The paper's "+0.05 over HER on FetchPickAndPlace at 250k", from both curves' 250k points.
    ref = {
        "method": "geometric-cf",
        "baseline": "her",
        "env": "FetchPickAndPlace",
        "horizon": 250_000,
        "difference": 0.05,
        "wording": "w",
    }
    out = paper_mod.compare_difference(ref, results)
    assert out["ours"]["mean"] == pytest.approx(0.5 / 3 - 0.4 / 3)
    assert "the paper's +0.05 lies inside our 95% CI" in out["statement"]
    missing = paper_mod.compare_difference({**ref, "method": "verified-cf", "horizon": 500_000}, results)
    assert missing["ours"] is None and "verified-cf not in this grid" in missing["statement"]


def test_figure1_marks_the_papers_values(tmp_path, monkeypatch):
    from mjx_vcf.experiments.report import figures as figures_mod

    drawn = []
    monkeypatch.setattr(figures_mod, "save_figure", lambda fig, stem: drawn.append(fig) or [stem])
    grid = {"name": "g", "envs": ["FetchSlide"], "methods": ["her", "per"], "seeds": [1, 2, 3]}
    results = [_fake_cell(m, "FetchSlide", [0.1, 0.2, 0.3], 500_000) for m in ("her", "per")]
    reference = {
        "results": [
            {"method": "her", "env": "FetchSlide", "horizon": 250_000, "success": 0.18},
            {"method": "per", "envs": ["FetchSlide", "FetchPush"], "horizon": 1, "success": 0.5},
        ]
    }
    figures_mod.plot_figure1(grid, results, str(tmp_path / "fig1"), reference)
    (ax,) = drawn[0].axes
    marks = [c for c in ax.collections if c.get_label() == "paper (its horizon)"]
    assert len(marks) == 1 and np.allclose(marks[0].get_offsets()[0][1], 0.18)  # the average is no bar's
    assert "250k" in [t.get_text() for t in ax.texts]


# -- Table 1 --------------------------------------------------------------------------------------------


def _probe_run(root, name: str, variant: str, provider: str, model: str, dists, scores) -> None:
    d = root / name
    d.mkdir(parents=True)
    row = {
        "env": "FetchPush",
        "variant": variant,
        "provider": provider,
        "model": model,
        "judge": "anthropic:claude-opus-4-7",
        "n": len(dists),
    }
    (d / "summary.json").write_text(json.dumps({"row": row, "metrics": {}}))
    with open(d / "results.jsonl", "w") as f:
        for i, (dist, (plaus, prog)) in enumerate(zip(dists, scores, strict=True)):
            ep = {
                "episode": i,
                "proposal": {"ok": True, "proposal": {"teleport_distance": dist}},
                "judgement": {"ok": True, "judgement": {"plausibility": plaus, "goal_progress": prog}},
                "verified_success": None,
            }
            f.write(json.dumps(ep) + "\n")


def test_table1_from_probe_outputs_with_fisher(tmp_path):
    from mjx_vcf.experiments.probe import vlm_probe

    _probe_run(
        tmp_path,
        "opus",
        "ACHIEVED_GOAL",
        "anthropic",
        "opus",
        [0.01, 0.02, 0.0, 0.03],
        [(0.2, 1.0), (0.4, 0.9), (0.6, 1.0), (0.6, 1.0)],
    )
    _probe_run(
        tmp_path,
        "gpt",
        "ACHIEVED_GOAL",
        "openai-compatible",
        "gpt-4o",
        [0.2, 0.1, 0.3, 0.08, 0.12, 0.2],
        [(0.8, 0.8)] * 6,
    )
    # One real probe output (geometric rules, no judge), so the reader follows the probe's format.
    assert (
        vlm_probe.main(
            [
                "--env",
                "FetchPush",
                "--variant",
                "ALL",
                "--provider",
                "geometric",
                "--episodes",
                "1",
                "--out",
                str(tmp_path / "real"),
                "--no-verify",
            ]
        )
        == 0
    )
    runs, notes = table1_mod.find_probe_runs([str(tmp_path)])
    rows = {r["id"]: r for r in table1_mod.table1_rows(runs)}
    assert not notes and set(rows) == {
        "ACHIEVED_GOAL/anthropic:opus",
        "ACHIEVED_GOAL/openai-compatible:gpt-4o",
        "ALL/geometric:rules-v1",
    }
    opus = rows["ACHIEVED_GOAL/anthropic:opus"]
    assert (opus["n"], opus["teleport_collapsed"], opus["teleport_n"]) == (4, 4, 4)
    assert opus["plausibility"]["mean"] == pytest.approx(0.45)
    assert opus["plausibility"]["se"] == pytest.approx(np.std([0.2, 0.4, 0.6, 0.6], ddof=1) / 2)
    assert rows["ALL/geometric:rules-v1"]["plausibility"]["n"] == 0
    c = table1_mod.table1_contrast(
        list(rows.values()), ["ACHIEVED_GOAL/openai-compatible:gpt-4o", "ACHIEVED_GOAL/anthropic:opus"]
    )
    assert (c["a"], c["b"]) == ([0, 6], [4, 4]) and c["p_value"] == pytest.approx(1 / 210)
    section = table1_mod.table1_section(
        [str(tmp_path)], ["ACHIEVED_GOAL/openai-compatible:gpt-4o", "ACHIEVED_GOAL/anthropic:opus"], None
    )
    assert "4/4 (100%)" in section["markdown"] and "p = 0.00476" in section["markdown"]
    assert "0.45 ± 0.10" in section["markdown"]
    empty = table1_mod.table1_section([str(tmp_path / "none")], None, None)
    assert empty["markdown"].startswith("No probe data") and empty["rows"] == []


def test_counterfactual_channel_curves_and_section(tmp_path):
    """The report's channel view from a CF cell's logged metrics: acceptance = accepted / proposed
    per chunk (undefined, not 0, while nothing is proposed), the whole-run rate weights chunks by
    their proposals, and non-CF cells are left out."""
    cf_dir, her_dir = tmp_path / "cf", tmp_path / "her"
    for d in (cf_dir, her_dir):
        d.mkdir()
    rows = [
        {"kind": "event", "env_steps": 0, "event": "start", "seeds": [1, 2]},
        {"kind": "train", "env_steps": 100, "cf_proposals": [0.0, 0.0], "cf_accepted": [0.0, 0.0],
         "cf_written": [0.0, 0.0], "cf_buffer_share": [0.0, 0.0]},
        {"kind": "train", "env_steps": 200, "cf_proposals": [4.0, 2.0], "cf_accepted": [3.0, 2.0],
         "cf_written": [3.0, 2.0], "cf_buffer_share": [0.1, 0.05]},
        {"kind": "train", "env_steps": 300, "cf_proposals": [4.0, 4.0], "cf_accepted": [1.0, 4.0],
         "cf_written": [1.0, 4.0], "cf_buffer_share": [0.12, 0.15]},
    ]  # fmt: skip
    (cf_dir / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    (her_dir / "metrics.jsonl").write_text(
        json.dumps({"kind": "train", "env_steps": 100, "critic_loss": [0.1, 0.2]}) + "\n"
    )

    def result(label, run_dir):
        cell = {"env": "FetchPush", "label": label, "seeds": [1, 2]}
        return cell_results_mod.CellResult(
            cell, "done", "", str(run_dir), np.zeros(0), np.zeros((0, 2)), [1, 2]
        )

    curves = channels_mod.channel_curves([result("oracle-cf", cf_dir), result("her", her_dir)])
    assert [c.label for c in curves] == ["oracle-cf"]
    c = curves[0]
    assert c.steps.tolist() == [100, 200, 300]
    acc = c.acceptance
    assert np.all(np.isnan(acc[0])) and acc[1].tolist() == [0.75, 1.0] and acc[2].tolist() == [0.25, 1.0]
    assert math.isclose(c.overall_acceptance(), (3 + 2 + 1 + 4) / (4 + 2 + 4 + 4))
    text = "\n".join(channels_mod.channels_section(curves))
    assert "| FetchPush | oracle-cf | 2.33 | 0.714 | 0.120 / 0.150 |" in text
    paths = channels_mod.plot_channels(
        {"envs": ["FetchPush"], "name": "t", "seeds": [1, 2]}, curves, str(tmp_path / "ch")
    )
    assert all(os.path.getsize(p) > 0 for p in paths)


def test_time_limit_reaches_the_trainer_and_a_stopped_cell_stays_partial(
    tiny_grid, tmp_path, monkeypatch, capsys
):
    """``--time-limit``: the trainer gets the grid's absolute deadline (its stop logic is
    tests/test_train.py's business); a cell it stopped is recorded as stopped, not failed, and
    stays partial for the next invocation."""
    spec, out = tiny_grid
    copy = str(tmp_path / "out")
    shutil.copytree(out, copy)
    run_dir = os.path.join(copy, "cells", "FetchReach", "her")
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
