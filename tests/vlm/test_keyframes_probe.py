"""Keyframes rendered from real env states, the oracle provider, and the probe end to end."""

from __future__ import annotations

import importlib.util
import io
import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from PIL import Image

from mjx_vcf.experiments.probe.vlm_probe import collect_failed_episodes, run_probe
from mjx_vcf.vlm.core.keyframes import (
    TARGET_RGBA,
    KeyframeConfig,
    KeyframeRenderer,
    even_steps,
    steps_including,
)
from mjx_vcf.vlm.core.types import EpisodeRecord, FailureKind
from mjx_vcf.vlm.providers.local import OracleProvider
from mjx_vcf.vlm.providers.provider import QueryConfig

from .conftest import MockAPI, anthropic_provider


def test_step_selection() -> None:
    assert even_steps(50, 5) == (0, 12, 25, 38, 50)
    assert even_steps(50, 3) == (0, 25, 50)
    assert steps_including((0, 12, 25, 38, 50), 30) == (0, 12, 30, 38, 50)
    assert steps_including((0, 12, 25, 38, 50), 25) == (0, 12, 25, 38, 50)
    with pytest.raises(ValueError, match="at least 224"):
        KeyframeConfig(width=128)


@pytest.fixture(scope="module")
def push_records(make_env: Callable[..., Any]) -> tuple[Any, list[EpisodeRecord]]:
    env = make_env("FetchPush", backend="mujoco")
    return env, collect_failed_episodes("FetchPush", 2, seed=0, env=env)


def test_collected_episodes_and_rendered_keyframes(push_records) -> None:
    env, records = push_records
    rec = records[0]
    assert isinstance(rec, EpisodeRecord) and not rec.success and rec.T == 50 and len(rec.states) == 51
    renderer = KeyframeRenderer(KeyframeConfig(), {"FetchPush": env})
    steps = renderer.steps_for(rec)
    kf = renderer.keyframes(rec, steps)
    again = renderer.keyframes(rec, steps)
    assert kf.steps == (0, 12, 25, 38, 50) and kf.hashes == again.hashes  # marker does not drift
    img = np.asarray(Image.open(io.BytesIO(kf.pngs[0])))
    assert img.shape == (224, 224, 3) and img.std() > 5
    r = renderer._renderer("FetchPush")
    np.testing.assert_allclose(r.model.site_rgba[0], TARGET_RGBA, atol=1e-6)
    np.testing.assert_allclose(env.model.site_rgba[0], (1.0, 0.0, 0.0, 1.0))  # env model untouched


def test_oracle_forks_the_state(push_records) -> None:
    env, records = push_records
    rec = records[0]
    calls = []

    def rollout(env_: Any, state: Any, policy: str, n: int) -> tuple[np.ndarray, Any, bool]:
        calls.append((state.step_count, policy, n))
        return np.full((n, 4), 0.5), state, True

    oracle = OracleProvider(
        {"FetchPush": env}, policy_factory=lambda task: f"scripted:{task}", rollout_fn=rollout
    )
    r = oracle.propose_actions(rec, 20)
    assert r.ok and r.provider == "oracle" and r.served_by == "local" and r.proposal.actions.shape == (50, 4)
    assert int(calls[0][0]) == 20 and calls[0][1] == "scripted:FetchPush"
    no_states = EpisodeRecord(
        rec.task, rec.obs, rec.achieved_goal, rec.desired_goal, rec.actions, episode_id=1
    )
    assert oracle.propose_actions(no_states, 20).failure == FailureKind.MISSING_INPUT
    assert oracle.localise(rec).failure == FailureKind.UNSUPPORTED
    real = OracleProvider({"FetchPush": env}).propose_actions(rec, 0)
    if importlib.util.find_spec("envs.scripted") is None:
        assert real.failure == FailureKind.UNSUPPORTED and "scripted" in real.error
    else:  # the real scripted controller, in a fork from step 0
        assert real.ok and real.proposal.actions.shape == (50, 4) and "in the fork" in real.proposal.text


def test_probe_geometric(push_records, tmp_path) -> None:
    env, records = push_records
    from mjx_vcf.vlm.providers.local import GeometricProvider

    report = run_probe(
        "FetchPush", "ACTION", GeometricProvider(), episodes=2, records=records, out_dir=tmp_path, env=env
    )
    row = report.row
    assert (
        row["n"] == 2 and row["parsed"] == 2 and row["provider"] == "geometric" and row["teleport"] == "n/a"
    )
    assert row["verified"].endswith("/2") and np.isnan(row["plausibility_mean"])
    assert len(list((report.out_dir / "keyframes").glob("*.png"))) == 10
    assert len((report.out_dir / "results.jsonl").read_text().splitlines()) == 2
    assert "geometric:rules-v1" in report.format_row()


def test_probe_anthropic_with_judge(push_records, tmp_path, api_key: str) -> None:
    env, records = push_records
    provider = anthropic_provider(
        MockAPI("localise_ok", "achieved_goal_teleport"), QueryConfig(), env_for={"FetchPush": env}
    )
    judge = anthropic_provider(MockAPI("judge_ok"), QueryConfig(), env_for={"FetchPush": env})
    recs = [
        EpisodeRecord(**{**r.__dict__, "desired_goal": np.array([1.234, 0.812, 0.6103])}) for r in records
    ]
    report = run_probe(
        "FetchPush",
        "ACHIEVED_GOAL",
        provider,
        episodes=2,
        records=recs,
        judge=judge,
        out_dir=tmp_path,
        env=env,
    )
    row = report.row
    assert (
        row["parsed"] == 2
        and row["teleport"] == "2/2 (100%)"
        and row["plausibility_mean"] == pytest.approx(0.7)
    )
    assert row["judge"] == "anthropic:claude-opus-4-7" and row["cost_usd"] > 0
    summary = json.loads((report.out_dir / "summary.json").read_text())
    assert summary["metrics"]["vlm/teleport_collapse_rate"] == 1.0


def test_probe_cli(tmp_path, capsys) -> None:
    from mjx_vcf.experiments.probe.vlm_probe import main

    assert (
        main(
            [
                "--env",
                "FetchReach",
                "--variant",
                "ACTION",
                "--provider",
                "geometric",
                "--episodes",
                "1",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    assert "geometric:rules-v1" in capsys.readouterr().out
