"""Fixtures and the tiny run configuration of the reliability suite (helpers: harness.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mjx_vcf.config.train import TrainConfig
from tests.reliability.harness import FAST_COMPILE, Launch, write_run_config
from tests.runs import TOY_ENV, tiny_config


def rel_config(run_dir: str | Path, **overrides) -> TrainConfig:
    """The trainer tests' tiny CPU run (the toy env, 2 envs, 2 seeds, 32x32 nets), with one
    evaluation per episode round (100 env steps) and a checkpoint every two. The toy env because
    its programs stay in the persistent compilation cache, so each child launch loads them instead
    of compiling them again (a tiny run's CLI launch: 8.3 s on FetchReach, 5.1 s on the toy env
    with a warm cache, 2-core CPU); a resume through Fetch's physics state is tested in
    tests/host/test_trainer_fetch.py, and the cases that need Fetch (VLM channels, cameras) pass
    ``env=FETCH_ENV``."""
    base = {"env": TOY_ENV, "total_steps": 800, "eval_every": 100, "checkpoint_every": 200}
    return tiny_config(str(run_dir), **{**base, **overrides})


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory) -> tuple[Path, dict]:
    """The uninterrupted tiny run every interrupted one is compared with: the real CLI in a child
    process, compiled like the interrupted launches (harness.FAST_COMPILE)."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    write_run_config(run_dir, rel_config(run_dir))
    launch = Launch(run_dir, "ref", **FAST_COMPILE)
    assert launch.wait() == 0, launch.stderr
    return run_dir, json.loads((run_dir / "summary.json").read_text())
