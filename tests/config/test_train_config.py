"""TrainConfig's checks and the train command's user errors: every bad value is one clear line."""

from __future__ import annotations

import json

import pytest

from mjx_vcf.config.train import ConfigError, TrainConfig


def test_config_errors_are_clear():
    with pytest.raises(ConfigError, match="unknown method 'nope'; valid: uniform, her"):
        TrainConfig.for_method("nope")
    bad = [
        ({"env": "FetchDance"}, "env 'FetchDance' unknown"),
        ({"num_envs": -1}, "num_envs must be > 0"),
        ({"sac.batch_size": 10**7}, "exceeds replay_capacity"),
        ({"sac.gamma": 1.5}, "sac.gamma must be in"),
        ({"utd": 0.3, "num_envs": 1}, "whole number"),
        ({"backend": "mjx", "collision": "original"}, "runs only on the mujoco backend"),
    ]
    for overrides, message in bad:
        with pytest.raises(ConfigError, match=message):
            TrainConfig.for_method("her", **overrides).validate()
    with pytest.raises(ConfigError, match="unknown field sac.gama"):
        TrainConfig.for_method("her", **{"sac.gama": 0.9})
    with pytest.raises(ConfigError, match="expected an integer"):
        TrainConfig.for_method("her", total_steps="lots")
    cfg = TrainConfig.for_method("her", seeds="1,2", **{"sac.hidden": "64,64"})
    assert cfg.seeds == (1, 2) and cfg.sac.hidden == (64, 64)
    assert TrainConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_cli_user_errors_are_one_line(capsys):
    from mjx_vcf.cli import main

    assert main(["train", "--method", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mjx-vcf: error: unknown method")
    assert main(["train", "--env", "FetchPush", "--num-envs", "0"]) == 2
    assert "num_envs must be > 0" in capsys.readouterr().err
    assert main(["eval", "/nonexistent/run"]) == 2
    assert "not a run directory" in capsys.readouterr().err
