"""``mjx-vcf train``'s flags are generated from TrainConfig (mjx_vcf.config.flags): one per field,
helped by the field's docstring, the old spellings kept, SB3's HER spellings as aliases, and each
flag recorded as typed (what ``--resume`` names when it refuses one)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest

from mjx_vcf.cli import _flag_overrides, _train_config, build_parser, main
from mjx_vcf.config import fields, flags
from mjx_vcf.config.train import TrainConfig


def _parse(*argv: str):
    return build_parser().parse_args(["train", *argv])


def _config(*argv: str) -> TrainConfig:
    return _train_config(_parse(*argv))


def _train_parser():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices["train"]


def _leaf_paths(config, prefix: str = "") -> list[str]:
    out = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out += _leaf_paths(value, f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


def test_every_field_has_one_flag_helped_by_its_docstring():
    actions = [a for a in _train_parser()._actions if isinstance(a, flags._ConfigFlag)]
    primary = {}
    for action in actions:
        if not action.help.startswith("alias of"):
            assert action.path not in primary, action.path
            primary[action.path] = action
    assert sorted(primary) == sorted(_leaf_paths(TrainConfig()))
    gamma = primary["sac.gamma"]
    assert gamma.option_strings == ["--sac.gamma"]
    assert gamma.help.startswith(fields.field_docs(type(TrainConfig().sac))["gamma"])
    assert primary["total_steps"].option_strings == ["--steps"]
    assert primary["progress"].option_strings == ["--progress", "--no-progress"]


# The train flags as they were spelt before they were generated, each with its --set twin.
OLD_SPELLINGS = [
    (["--env", "FetchReach"], "env=FetchReach"),
    (["--steps", "1600"], "total_steps=1600"),
    (["--seeds", "1,2"], "seeds=1,2"),
    (["--out", "runs/x"], "out_dir=runs/x"),
    (["--num-envs", "4"], "num_envs=4"),
    (["--backend", "mujoco"], "backend=mujoco"),
    (["--utd", "0.5"], "utd=0.5"),
    (["--warmup", "800"], "warmup_steps=800"),
    (["--eval-every", "1600"], "eval_every=1600"),
    (["--checkpoint-every", "3200"], "checkpoint_every=3200"),
    (["--replay-capacity", "5000"], "replay_capacity=5000"),
    (["--collision", "original"], "collision=original"),
    (["--no-progress"], "progress=false"),
    # New flags and the SB3 aliases, each the same config as its --set.
    (["--sac.gamma", "0.9"], "sac.gamma=0.9"),
    (["--cf.verifier.teleport-rho", "0.1"], "cf.verifier.teleport_rho=0.1"),
    (["--no-tensorboard"], "tensorboard=false"),
    (["--threads", "2"], "threads=2"),
    (["--her.n-sampled-goal", "2"], "her.k=2"),
    (["--her.goal-selection-strategy", "final"], "her.strategy=final"),
    (["--set", "her.n_sampled_goal=2"], "her.k=2"),
]


@pytest.mark.parametrize(("argv", "setting"), OLD_SPELLINGS, ids=[" ".join(a) for a, _ in OLD_SPELLINGS])
def test_each_flag_sets_what_its_set_twin_sets(argv, setting):
    config = _config(*argv)
    assert config == _config("--set", setting)
    assert config != TrainConfig.for_method("her")


def test_method_flag_picks_the_preset_and_flags_apply_on_top():
    config = _config("--method", "per", "--her.n-sampled-goal", "2")
    assert config.method == "per" and config.sampler.kind == "per" and config.her.k == 2
    assert config.her.strategy == "none"  # the per preset's, not the dataclass default
    assert _config("--set", "method=per") == _config("--method", "per")


def test_flags_are_recorded_as_typed_and_under_their_field():
    args = _parse(
        "--warmup", "800", "--her.n-sampled-goal", "3", "--set", "her.goal_selection_strategy=final"
    )
    assert _flag_overrides(args) == {
        "warmup_steps": ("--warmup", 800),
        "her.k": ("--her.n-sampled-goal", 3),
        "her.strategy": ("--set her.goal_selection_strategy=final", "final"),
    }
    # A later spelling of the same field wins, as a later --set does.
    assert _config("--steps", "800", "--steps", "1600").total_steps == 1600
    assert _config("--ls-iterations", "5", "--ls-iterations", "none").ls_iterations is None


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--steps", "lots"], "argument --steps: invalid int value: 'lots'"),
        (["--her.n-sampled-goal", "1.5"], "argument --her.n-sampled-goal: invalid int value: '1.5'"),
        (["--sac.gamma", "high"], "argument --sac.gamma: invalid float value: 'high'"),
        (["--her.goal-selection-strategy", "episode"], "HER strategy 'episode' is not implemented"),
        (["--set", "her.goal_selection_strategy=episode"], "SB3's goal_selection_strategy 'episode'"),
        (["--threads", "many"], "argument --threads: invalid int value: 'many'"),
    ],
)
def test_bad_flag_values_are_one_line(argv, message, capsys):
    try:
        rc = main(["train", "--env", "FetchReach", *argv])
    except SystemExit as e:  # argparse's own errors exit from the parser
        rc = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("mjx-vcf: error: ") and message in err[0], err


def test_train_help_is_the_field_docstrings(capsys):
    t0 = time.perf_counter()
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    elapsed = time.perf_counter() - t0
    out = capsys.readouterr().out
    folded = " ".join(out.split())
    for text in (
        "--her.n-sampled-goal INT alias of --her.k",
        "Stable- Baselines3's n_sampled_goal is this k",
        "--sac.batch-size INT Transitions per gradient step. (default: 256)",
        "--steps INT Env steps per seed.",
        "One of: uniform, her, per,",
    ):
        assert text in folded, text
    assert "``" not in out and ":mod:" not in out
    assert elapsed < 5.0, f"train --help took {elapsed:.1f}s"


def test_the_readme_flag_example_builds_its_config():
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    example = "mjx-vcf train --env FetchPush --sac.gamma 0.95 --her.n-sampled-goal 8 --set cf.candidates=8"
    assert f"`{example}`" in readme
    config = _config(*example.split()[2:])
    assert (config.sac.gamma, config.her.k, config.cf.candidates) == (0.95, 8, 8)
