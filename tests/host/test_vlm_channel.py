"""The host-side VLM channel inside a real (tiny) training run, with the offline geometric provider
standing in the VLM slot (labelled as such in the metrics)."""

from __future__ import annotations

import json
import os

import pytest

from tests.runs import tiny_config


def _last_train_record(run_dir: str) -> dict:
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return [r for r in rows if r["kind"] == "train"][-1]


@pytest.mark.parametrize("method", ["verified-cf", "vlm-cf"])
def test_host_channel_feeds_the_buffer(tmp_path, method):
    from mjx_vcf.config.train import TrainConfig
    from mjx_vcf.host.trainer import Trainer

    run_dir = str(tmp_path / method)
    base = tiny_config(run_dir, env="FetchPush", total_steps=800)
    overrides = {
        "vlm.provider": "geometric",
        "vlm.min_success": 0.0,
        "cf.forks_per_round": 2,
        "cf.candidates": 2,
    }
    config = TrainConfig.for_method(method, **{**_as_overrides(base), **overrides})
    Trainer(config, run_dir).run()
    r = _last_train_record(run_dir)
    # Calls were made by the geometric stand-in, and the metrics say so.
    assert r["vlm_submitted"] > 0 and r["vlm_answers"] > 0
    assert any(k.startswith("vlm_metrics_vlm/calls/geometric/") for k in r)
    assert not any("anthropic" in k for k in r)
    assert r["vlm_localised"] > 0
    if method == "verified-cf":
        # Only what the verifier accepted was written.
        assert r["vlm_written"] == r["vlm_accepted"] <= r["vlm_verified"]
    else:
        assert r["vlm_written"] + r["vlm_teleport_rejected"] == r["vlm_goal_proposals"]


def _as_overrides(cfg) -> dict:
    """The fields of a TrainConfig as flat dotted overrides (so a method preset can be re-applied)."""
    out = {}
    for key, value in cfg.to_dict().items():
        if key in ("method", "her", "sampler", "localizer", "cf", "vlm"):
            continue
        if isinstance(value, dict):
            for k, v in value.items():
                out[f"{key}.{k}"] = tuple(v) if isinstance(v, list) else v
        else:
            out[key] = tuple(value) if isinstance(value, list) else value
    return out
