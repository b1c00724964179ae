"""Bad input: every invalid value fails before compilation with one line on stderr, exit status 2,
no traceback. In process for the whole list (cheap), and through the real console entry point for
a few, with JAX's compile log switched on to show that nothing was compiled."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest

from tests.reliability.harness import assert_one_line_user_error, child_env

TINY = ["train", "--env", "FetchReach", "--backend", "mujoco", "--steps", "400", "--num-envs", "2"]

CASES = {
    "unknown env": (["train", "--env", "FetchDance"], "env 'FetchDance' unknown; valid: FetchReach"),
    "unknown method": (["train", "--method", "nope"], "unknown method 'nope'; valid: uniform, her"),
    "unknown backend": ([*TINY, "--backend", "cuda"], "backend 'cuda' unknown"),
    "negative steps": (["train", "--steps", "-5"], "total_steps must be > 0, got -5"),
    "zero envs": (["train", "--num-envs", "0"], "num_envs must be > 0, got 0"),
    "negative replay": (["train", "--replay-capacity", "-1"], "replay_capacity must be > 0, got -1"),
    "negative warmup": ([*TINY, "--warmup", "-1"], "warmup_steps must be >= 0"),
    "zero eval interval": ([*TINY, "--eval-every", "0"], "eval_every must be > 0"),
    "batch > buffer": (
        [*TINY, "--replay-capacity", "1000", "--set", "sac.batch_size=4096"],
        "sac.batch_size 4096 exceeds replay_capacity 1000",
    ),
    "negative batch": ([*TINY, "--set", "sac.batch_size=-3"], "sac.batch_size must be > 0"),
    "gamma out of range": ([*TINY, "--set", "sac.gamma=1.5"], "sac.gamma must be in (0, 1)"),
    "W out of range": (
        [*TINY, "--method", "semantic-per", "--set", "sampler.window=30"],
        "sampler.window (W) 30 too wide",
    ),
    "negative W": (
        [*TINY, "--method", "semantic-per", "--set", "sampler.window=-1"],
        "window (W) must be >= 0",
    ),
    "w_max out of range": (
        [*TINY, "--method", "semantic-per", "--set", "sampler.w_max=0.5"],
        "w_max must be >= 1",
    ),
    "unknown sampler": ([*TINY, "--set", "sampler.kind=bogus"], "unknown sampler 'bogus'"),
    "duplicate seeds": ([*TINY, "--seeds", "1,1"], "seeds must be distinct"),
    "fractional updates": ([*TINY, "--num-envs", "1", "--utd", "0.3"], "whole number of updates"),
    "unknown field": ([*TINY, "--set", "sac.gama=0.9"], "unknown field sac.gama"),
    "not a number": ([*TINY, "--set", "sac.gamma=high"], "sac.gamma: expected a number, got 'high'"),
    "bad flag value": (["train", "--steps", "lots"], "argument --steps: invalid int value: 'lots'"),
    "unknown flag": (["train", "--stepz", "5"], "unrecognized arguments: --stepz 5"),
    "VLM method without provider": ([*TINY, "--method", "verified-cf"], "needs a VLM provider"),
    "unknown provider": (
        [*TINY, "--method", "verified-cf", "--set", "vlm.provider=gpt-17"],
        "vlm.provider 'gpt-17' unknown; valid: anthropic, openai-compatible, geometric, oracle, replay",
    ),
    "missing API key": (
        [*TINY, "--method", "verified-cf", "--set", "vlm.provider=anthropic"],
        "vlm.provider 'anthropic' needs an API key: $ANTHROPIC_API_KEY is not set",
    ),
    "replay without cassette": (
        [*TINY, "--method", "verified-cf", "--set", "vlm.provider=replay"],
        "needs vlm.cassette_dir",
    ),
    "negative budget": ([*TINY, "--set", "vlm.budget_usd=-1"], "vlm.budget_usd >= 0"),
    "zero candidates": (
        [*TINY, "--method", "oracle-cf", "--set", "cf.candidates=0"],
        "candidates must be >= 1",
    ),
    "forks > envs": ([*TINY, "--method", "oracle-cf", "--set", "cf.forks_per_round=9"], "exceeds num_envs"),
    "not a run directory": (["train", "--resume", "/nonexistent/run"], "no config.json there"),
    "eval without run": (["eval", "/nonexistent/run"], "not a run directory"),
}


# Non-finite and nonsense numbers: comparisons with NaN are all False, so
# checks like ``lr <= 0`` used to let NaN and inf through to a failure minutes later, or none.
NONFINITE = {
    "sac.actor_lr=nan": "sac.actor_lr must be a finite number, got nan",
    "sac.critic_lr=inf": "sac.critic_lr must be a finite number, got inf",
    "sac.alpha_lr=-inf": "sac.alpha_lr must be a finite number, got -inf",
    "sac.init_alpha=nan": "sac.init_alpha must be a finite number, got nan",
    "sac.target_entropy=inf": "sac.target_entropy must be a finite number, got inf",
    "norm_clip=nan": "norm_clip must be a finite number, got nan",
    "obs_clip=inf": "obs_clip must be a finite number, got inf",
    "vlm.timeout_s=nan": "vlm.timeout_s must be a finite number, got nan",
    "vlm.budget_usd=inf": "vlm.budget_usd must be a finite number, got inf",
    "vlm.per_call_cap_usd=nan": "vlm.per_call_cap_usd must be a finite number, got nan",
    "sampler.alpha=inf": "sampler.alpha must be a finite number, got inf",
    "her.k=0": "her.k must be >= 1 with her.strategy 'future'",
    "solver_iterations=-1": "solver_iterations must be None (the model's own) or >= 1, got -1",
    "ls_iterations=0": "ls_iterations must be None (the model's own) or >= 1, got 0",
    "utd=nan": "utd must be a finite number, got nan",
    "total_steps=inf": "total_steps: expected an integer, got 'inf'",
    "warmup_steps=99999999999": "warmup_steps 99,999,999,999 is out of range (at most 2,147,483,647",
    "seeds=1,4294967296": "seeds must be in [0, 2,147,483,648)",
    "cf.goal_reach=0": "cf.goal_reach must be > 0",
}


@pytest.mark.parametrize("setting", list(NONFINITE))
def test_nonfinite_or_nonsense_number_is_one_line_exit_2(setting, capsys):
    from mjx_vcf.cli import main

    rc = main([*TINY, "--set", setting])
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2 and out == "" and len(lines) == 1 and lines[0].startswith("mjx-vcf: error: "), err
    assert NONFINITE[setting] in lines[0], lines[0]


def test_every_bad_number_is_named_in_one_line(capsys):
    """All problems together, those of --set parsing and those of validation each in one line."""
    from mjx_vcf.cli import main

    bad = ["sac.actor_lr=nan", "vlm.timeout_s=inf", "her.k=0", "solver_iterations=-1"]
    assert main([*TINY, "--utd", "nan", *(a for s in bad for a in ("--set", s))]) == 2
    line = capsys.readouterr().err.strip()
    for text in ("utd must be a finite", "sac.actor_lr must be", "vlm.timeout_s must be", "her.k must be"):
        assert text in line, line
    assert "solver_iterations must be" in line
    assert main([*TINY, "--set", "sac.gama=1", "--set", "sac.gamma=x", "--set", "her.k=1.5"]) == 2
    line = capsys.readouterr().err.strip()
    assert "unknown field sac.gama" in line and "sac.gamma: expected a number" in line, line
    assert "her.k: expected an integer, got '1.5'" in line, line


def test_config_json_is_always_valid_json():
    """A non-finite value that got past validate() would be written as a bare NaN (not JSON)."""
    import dataclasses

    from mjx_vcf.config.train import SACConfig, TrainConfig

    config = dataclasses.replace(TrainConfig(), sac=SACConfig(actor_lr=float("nan")))
    with pytest.raises(ValueError, match="not JSON compliant"):
        config.to_json()


@pytest.mark.parametrize("case", list(CASES))
def test_invalid_value_is_one_line_exit_2(case, capsys, monkeypatch):
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    argv, message = CASES[case]
    assert_one_line_user_error(argv, message, capsys, limit_s=2.0)


def test_api_key_present_passes_validation(monkeypatch):
    from mjx_vcf.config.train import TrainConfig

    monkeypatch.setenv("ANTHROPIC_API_KEY", "sk-ant-test-0000000000")
    TrainConfig.for_method("verified-cf", **{"vlm.provider": "anthropic"}).validate()
    monkeypatch.delenv("ANTHROPIC_API_KEY")
    TrainConfig.for_method(
        "her", **{"vlm.provider": "anthropic"}
    ).validate()  # unused provider: no key needed


def test_bad_fault_spec_is_a_user_error(capsys, monkeypatch, tmp_path):
    from mjx_vcf.cli import main

    monkeypatch.setenv("MJX_VCF_FAULT", "nan_everything@3")
    assert main([*TINY, "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "mjx-vcf: error: MJX_VCF_FAULT: cannot read 'nan_everything@3'"
    )


def test_corrupt_config_json_on_resume_is_one_line(capsys, tmp_path):
    from mjx_vcf.cli import main

    (tmp_path / "config.json").write_text('{"env": "FetchRe')
    assert main(["train", "--resume", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config.json is unreadable" in err[0]


ENTRY_CASES = ("unknown env", "missing API key", "bad flag value")


@pytest.mark.parametrize("case", ENTRY_CASES)
def test_console_entry_point_fails_fast_without_compiling(case, tmp_path):
    """``mjx-vcf train ...`` in a child with ``JAX_LOG_COMPILES=1``: any compilation would log to
    stderr, so a single stderr line also shows that nothing was compiled."""
    argv, message = CASES[case]
    exe = shutil.which("mjx-vcf", path=os.path.dirname(sys.executable))
    cmd = [exe] if exe else [sys.executable, "-m", "mjx_vcf.cli"]
    t0 = time.perf_counter()
    proc = subprocess.run(
        [*cmd, *argv],
        env=child_env(JAX_LOG_COMPILES="1"),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    elapsed = time.perf_counter() - t0
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and proc.stdout == "", proc.stderr
    assert len(lines) == 1 and lines[0].startswith("mjx-vcf: error: ") and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    # Interpreter start + importing JAX is all it costs (a compile of the tiny run alone takes
    # longer than this on a 2-core CPU).
    assert elapsed < 20.0, f"{case}: {elapsed:.1f}s"
