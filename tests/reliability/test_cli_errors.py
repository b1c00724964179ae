"""Every CLI entry point (train, demo, eval, rollout, grid, report, vlm probe) turns a user-caused
error into one line ``mjx-vcf: error: ...`` with exit status 2 -- no traceback, and before anything
is compiled (each case is asserted to take well under a compile's time, in process)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.reliability.conftest import rel_config
from tests.reliability.harness import assert_one_line_user_error
from tests.runs import FETCH_ENV

TINY = ["train", "--env", "FetchReach", "--backend", "mujoco", "--steps", "400", "--num-envs", "2"]


def _run_dir(root: Path, config_text: str | None = None) -> str:
    """A run directory holding only a config.json (the tiny run's unless ``config_text``)."""
    run = root / "run"
    run.mkdir(exist_ok=True)
    (run / "config.json").write_text(
        config_text if config_text is not None else rel_config(run, env=FETCH_ENV).to_json()
    )
    return str(run)


def _file(root: Path) -> str:
    (root / "a_file").write_text("x")
    return str(root / "a_file")


def _grid_dir(root: Path, text: str) -> str:
    (root / "grid.json").write_text(text)
    return str(root)


# name -> (argv builder from a fresh tmp dir, text the one line must contain)
CASES = {
    "train --utd nan": (lambda t: [*TINY, "--utd", "nan"], "utd must be a finite number, got nan"),
    "train int field nan": (lambda t: [*TINY, "--set", "eval_every=nan"], "eval_every: expected an integer"),
    "train int field inf": (lambda t: [*TINY, "--set", "num_envs=inf"], "num_envs: expected an integer"),
    "train --warmup huge": (
        lambda t: [*TINY, "--warmup", "99999999999"],
        "warmup_steps 99,999,999,999 is out",
    ),
    "train --out a file": (lambda t: [*TINY, "--out", _file(t)], "exists and is not a directory"),
    "train --out under a file": (
        lambda t: [*TINY, "--out", _file(t) + "/run"],
        "a_file is not a writable directory",
    ),
    "train --out empty": (lambda t: [*TINY, "--out", ""], "--out: expected a directory, got an empty path"),
    "train --out too long": (
        lambda t: [*TINY, "--out", str(t / ("r" * 300))],
        "a path component is longer than 255 bytes",
    ),
    "train devices > visible": (
        lambda t: [*TINY, "--out", str(t / "run"), "--set", "devices=5"],
        "devices=5 but 1 cpu device(s) are visible",
    ),
    "resume config not an object": (
        lambda t: ["train", "--resume", _run_dir(t, "[1, 2]")],
        "config.json is not a run config (a JSON list)",
    ),
    "resume config with a bad value": (
        lambda t: ["train", "--resume", _run_dir(t, '{"sac": {"gamma": "high"}}')],
        "config.json: gamma: expected a number, got 'high'",
    ),
    "eval corrupt config": (lambda t: ["eval", _run_dir(t, '{"env": "Fe')], "config.json is unreadable"),
    "eval config not an object": (lambda t: ["eval", _run_dir(t, '"x"')], "not a run config (a JSON str)"),
    "eval invalid config": (
        lambda t: ["eval", _run_dir(t, '{"env": "FetchFoo"}')],
        "config.json: env 'FetchFoo' unknown",
    ),
    "rollout corrupt config": (
        lambda t: ["rollout", _run_dir(t, "{"), "--video", str(t / "v.gif")],
        "config.json is unreadable",
    ),
    "rollout --video .avi": (
        lambda t: ["rollout", _run_dir(t), "--video", str(t / "x.avi")],
        "unsupported video format '.avi'",
    ),
    "rollout --video no extension": (
        lambda t: ["rollout", _run_dir(t), "--video", str(t / "x")],
        "unsupported video format '(none)'",
    ),
    "rollout unknown camera": (
        lambda t: ["rollout", _run_dir(t), "--video", str(t / "v.gif"), "--camera", "nope"],
        "--camera 'nope' unknown; valid: default, table",
    ),
    "rollout --size 0": (
        lambda t: ["rollout", _run_dir(t), "--video", str(t / "v.gif"), "--size", "0"],
        "--size must be >= 16 pixels, got 0",
    ),
    "rollout --video under a file": (
        lambda t: ["rollout", _run_dir(t), "--video", _file(t) + "/v.gif"],
        "a_file: exists and is not a directory",
    ),
    "demo --out a file": (lambda t: ["demo", "--out", _file(t)], "exists and is not a directory"),
    "grid --out a file": (
        lambda t: ["grid", "experiments/smoke.yaml", "--out", _file(t)],
        "exists and is not a directory",
    ),
    "report torn grid.json": (
        lambda t: ["report", _grid_dir(t, '{"name": "x", "ce')],
        "grid.json is unreadable",
    ),
    "report grid.json a list": (lambda t: ["report", _grid_dir(t, "[]")], "is not a grid plan (no name"),
    "report grid.json bad cell": (
        lambda t: [
            "report",
            _grid_dir(t, json.dumps({"name": "g", "envs": [], "methods": [], "seeds": [1], "cells": [{}]})),
        ],
        "is not a grid plan (a cell lacks its fields)",
    ),
    "vlm probe --size 64": (
        lambda t: ["vlm", "probe", "--size", "64", "--out", str(t / "p")],
        "keyframes must be at least 224x224; got 64x64",
    ),
    "vlm probe --env FetchFoo": (
        lambda t: ["vlm", "probe", "--env", "FetchFoo", "--out", str(t / "p")],
        "--env 'FetchFoo' unknown; valid: FetchReach",
    ),
    "vlm probe --episodes 0": (
        lambda t: ["vlm", "probe", "--episodes", "0", "--out", str(t / "p")],
        "--episodes must be >= 1, got 0",
    ),
    "vlm probe --budget nan": (
        lambda t: ["vlm", "probe", "--budget", "nan", "--out", str(t / "p")],
        "--budget must be a finite number >= 0",
    ),
    "vlm probe bad flag value": (
        lambda t: ["vlm", "probe", "--episodes", "few"],
        "mjx-vcf vlm probe: argument --episodes: invalid int value: 'few'",
    ),
    "vlm probe missing key": (
        lambda t: ["vlm", "probe", "--provider", "anthropic", "--out", str(t / "p")],
        "ANTHROPIC_API_KEY",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_user_error_is_one_line_exit_2(case, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    build, message = CASES[case]
    assert_one_line_user_error(build(tmp_path), message, capsys, limit_s=5.0)
