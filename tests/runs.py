"""The tiny training runs the whole-run tests share: one config shape, small enough for a 2-core
CPU, on the toy goal env by default (:mod:`envs.toy`: its programs compile in seconds and stay in
the persistent compilation cache) or on a Fetch task where a test needs Fetch's physics."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from mjx_vcf.config.train import TrainConfig

TOY_ENV = "ToyReach"
"""The env of every whole-run test that does not test physics."""
FETCH_ENV = "FetchReach"
"""The Fetch task of the whole-run tests that need Fetch (thread splits, scripted verifier forks)."""


def tiny_config(out_dir: str, **overrides) -> TrainConfig:
    """SAC+HER for 600 env steps per seed, 2 envs, 2 seeds, evaluated and checkpointed every 200."""
    base = TrainConfig.for_method(
        "her",
        env=TOY_ENV,
        backend="mujoco",
        total_steps=600,
        num_envs=2,
        warmup_steps=100,
        eval_every=200,
        eval_episodes=4,
        checkpoint_every=200,
        replay_capacity=2000,
        seeds=(1, 2),
        out_dir=out_dir,
        tensorboard=False,
        progress=False,
        **{"sac.hidden": (32, 32), "sac.batch_size": 32},
    )
    return dataclasses.replace(base, **overrides)


def tiny_method_config(method: str, out_dir: str, dotted: dict | None = None, **overrides) -> TrainConfig:
    """``tiny_config``'s run settings under another method preset (``dotted``: e.g. cf.* fields)."""
    run = {"env", "backend", "total_steps", "num_envs", "warmup_steps", "eval_every", "eval_episodes",
           "checkpoint_every", "replay_capacity", "seeds", "out_dir", "tensorboard", "progress"}  # fmt: skip
    base = dataclasses.replace(tiny_config(out_dir), **{k: v for k, v in overrides.items() if k in run})
    shared = {f: getattr(base, f) for f in run}
    dotted = {"sac.hidden": (32, 32), "sac.batch_size": 32, **(dotted or {})}
    config = TrainConfig.for_method(method, **shared, **dotted)
    return dataclasses.replace(config, **{k: v for k, v in overrides.items() if k not in run})


def metrics_of(run_dir: str, kind: str) -> list[dict]:
    """The rows of one kind ('eval', 'train', 'event') of a run's metrics.jsonl."""
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [r for r in map(json.loads, f) if r["kind"] == kind]


def eval_rows(run_dir: str) -> list[tuple]:
    """Every evaluation's (env steps, success rates, mean returns): equal rows, equal runs."""
    return [
        (r["env_steps"], tuple(r["success_rate"]), tuple(r["mean_return"]))
        for r in metrics_of(run_dir, "eval")
    ]


def train_rows(run_dir: str) -> list[tuple]:
    """Every training log row's (env steps, critic losses, mean Q)."""
    return [
        (r["env_steps"], tuple(r["critic_loss"]), tuple(r["q_mean"])) for r in metrics_of(run_dir, "train")
    ]


PACK_RTOL = 1e-5
"""How far a pack member's logged numbers may lie from its single run's in the test processes
(relative and absolute; :func:`assert_rows_close`)."""


def assert_rows_close(got: list[tuple], want: list[tuple], rtol: float = PACK_RTOL) -> None:
    """Rows of (env step, per-seed values...) equal in their steps and close in their values. With
    XLA's default LLVM optimisation a pack member is bit-equal to its single run
    (tests/program/test_pack_equality.py trains in a subprocess to show it); the test processes
    compile at -O1 (tests/conftest.py), under which a member of a wider vmapped learner may round
    a loss in the last bit (1e-7 relative over these short runs, 2-core CPU, 2026-12-24)."""
    assert [r[0] for r in got] == [r[0] for r in want]
    for g, w in zip(got, want, strict=True):
        for a, b in zip(g[1:], w[1:], strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=rtol)


def cf_rows(run_dir: str) -> list[tuple]:
    """Every training log row's (env steps, counterfactual proposals, accepted ones)."""
    return [
        (r["env_steps"], tuple(r["cf_proposals"]), tuple(r["cf_accepted"]))
        for r in metrics_of(run_dir, "train")
    ]


TINY_GRID = {
    "name": "tiny",
    "note": "test grid",
    "reference": os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "paper_reference.yaml"
    ),
    "envs": [TOY_ENV],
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
"""A grid of tiny_config's run settings: her and per run, verified-cf has no VLM provider."""


def write_grid_spec(path, **changes) -> str:
    """TINY_GRID (with ``changes``) written as a YAML grid spec at ``path``; returns the path."""
    import yaml

    with open(path, "w") as f:
        yaml.safe_dump({**TINY_GRID, **changes}, f)
    return str(path)


def write_fetch_grid_spec(path, **changes) -> str:
    """TINY_GRID on the Fetch task (``FETCH_ENV``), for grid tests whose cells must be Fetch's."""
    return write_grid_spec(path, **{"envs": [FETCH_ENV], **changes})


def fetch_tiny_config(out_dir: str, **overrides) -> TrainConfig:
    """``tiny_config`` on the Fetch task (``FETCH_ENV``), for whole-run tests that need Fetch."""
    return tiny_config(out_dir, **{"env": FETCH_ENV, **overrides})
