"""Whole training runs that need Fetch's physics: C MuJoCo's thread split under a resume, and
packed counterfactual methods whose scripted verifier forks Fetch episodes (the toy env has no
scripted controller)."""

from __future__ import annotations

import json
import os

import pytest

from tests.runs import (
    FETCH_ENV,
    assert_rows_close,
    tiny_config,
    tiny_method_config,
)
from tests.runs import cf_rows as _cf_rows
from tests.runs import eval_rows as _eval_rows
from tests.runs import train_rows as _train_rows


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The tiny run on FetchReach (C MuJoCo)."""
    from mjx_vcf.host.trainer import Trainer

    run_dir = str(tmp_path_factory.mktemp("tiny_run"))
    summary = Trainer(tiny_config(run_dir, env=FETCH_ENV), run_dir).run()
    return run_dir, summary


def test_resume_with_another_thread_count_reproduces_the_uninterrupted_run(tiny_run, tmp_path, monkeypatch):
    """The first half on one thread, the resumed half with the env batch split three ways: every
    logged number equals the uninterrupted run's (which ran on the default thread count)."""
    from envs.physics import MujocoPhysics
    from mjx_vcf.host.trainer import Trainer

    monkeypatch.setattr(MujocoPhysics, "min_chunk", 1)  # split even these 4- and 8-env batches
    full_dir, _ = tiny_run
    part_dir = str(tmp_path / "part")
    Trainer(tiny_config(part_dir, env=FETCH_ENV, total_steps=400, threads=1), part_dir).run()
    Trainer(tiny_config(part_dir, env=FETCH_ENV, threads=3), part_dir).run(resume=True)
    with open(os.path.join(part_dir, "metrics.jsonl")) as f:
        assert sum('"event": "resume"' in line for line in f) == 1
    assert _eval_rows(part_dir) == _eval_rows(full_dir)
    assert _train_rows(part_dir) == _train_rows(full_dir)


@pytest.fixture(scope="module")
def packed_runs(tiny_run, tmp_path_factory):
    """her (the tiny run's config), oracle-cf and geometric-cf packed (snapshots in two groups
    only; closed- and open-loop candidates verified in one shared rollout). Each counterfactual
    member equals its single run bit for bit in tests/program/test_pack_equality.py; here her's
    single run is the tiny run. (A PER run with another seed count is packed in test_trainer.py's
    checkpoint test.)"""
    from mjx_vcf.host.trainer import Trainer

    root = tmp_path_factory.mktemp("packed")
    configs = {
        "her": tiny_config(str(root / "her"), env=FETCH_ENV),
        "oracle-cf": tiny_method_config(
            "oracle-cf", str(root / "oracle-cf"), {"cf.forks_per_round": 2}, env=FETCH_ENV
        ),
        "geometric-cf": tiny_method_config(
            "geometric-cf", str(root / "geometric-cf"), {"cf.forks_per_round": 2}, env=FETCH_ENV
        ),
    }
    dirs = [c.out_dir for c in configs.values()]
    summaries = Trainer.packed(list(configs.values()), dirs).run()
    return configs, tiny_run[0], dict(zip(configs, dirs, strict=True)), summaries


def test_a_pack_with_counterfactual_runs_trains_each_as_its_own_run(packed_runs):
    configs, her_single, packed, summaries = packed_runs
    assert [s["method"] for s in summaries] == list(configs)
    assert_rows_close(_eval_rows(packed["her"]), _eval_rows(her_single))
    assert_rows_close(_train_rows(packed["her"]), _train_rows(her_single))
    for m in configs:
        with open(os.path.join(packed[m], "summary.json")) as f:
            assert json.load(f)["packed_with"] == list(configs)
    for m in ("oracle-cf", "geometric-cf"):
        rows = _cf_rows(packed[m])
        assert sum(sum(r[1]) for r in rows) > 0, f"{m} proposed nothing: the shared rollout went untested"


def test_one_cell_of_a_pack_is_evaluated_and_rendered_alone(packed_runs, tmp_path, capsys):
    """A pack's checkpoints are each run's own: `mjx-vcf eval` and `rollout` of one cell restore
    that cell alone (its config, its seeds) from the pack's checkpoint."""
    from mjx_vcf.cli import main

    configs, _, packed, _ = packed_runs
    capsys.readouterr()
    assert main(["eval", packed["oracle-cf"], "--episodes", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["seeds"] == list(configs["oracle-cf"].seeds)
    assert out["env_steps_per_seed"] == configs["oracle-cf"].total_steps
    assert len(out["success_rate"]) == len(configs["oracle-cf"].seeds)
    video = str(tmp_path / "her.gif")
    assert main(["rollout", packed["her"], "--video", video, "--size", "32"]) == 0
    assert os.path.getsize(video) > 0
