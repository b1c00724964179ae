"""Run directories: a fresh ``train`` never mixes its files with another run's, run files are
written atomically and validated when read, and ``--resume`` says what it does with other flags."""

from __future__ import annotations

import json
from pathlib import Path

from mjx_vcf.runlog import read_evals

# The tiny CPU run through the CLI: one seed, two evaluations, one checkpoint.
TINY_TRAIN = [
    "train",
    "--env",
    "FetchReach",
    "--backend",
    "mujoco",
    "--num-envs",
    "2",
    "--seeds",
    "1",
    "--steps",
    "200",
    "--warmup",
    "100",
    "--eval-every",
    "100",
    "--checkpoint-every",
    "200",
    "--replay-capacity",
    "2000",
    "--no-progress",
    "--set",
    "sac.hidden=32,32",
    "--set",
    "sac.batch_size=32",
    "--set",
    "eval_episodes=2",
    "--set",
    "tensorboard=false",
]


def _finished_looking_run(run_dir: Path) -> None:
    """What a finished 2000-step run leaves (the parts that matter here), written by hand."""
    (run_dir / "checkpoints" / "40").mkdir(parents=True)
    (run_dir / "checkpoints" / "40" / "meta.json").write_text("{}")
    (run_dir / "config.json").write_text(json.dumps({"total_steps": 2000}))
    rows = [
        {"kind": "eval", "env_steps": s, "success_rate": [0.5], "mean_return": [-20.0]} for s in (0, 2000)
    ]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run_dir / "eval.csv").write_text("env_steps,seed,success_rate,mean_return,wall_s\n0,1,0.5,-20.0,1.0\n")
    (run_dir / "summary.json").write_text(json.dumps({"env_steps_per_seed": 2000}))


def test_train_refuses_a_directory_holding_another_run(tmp_path, capsys):
    from mjx_vcf.cli import main

    run_dir = tmp_path / "run"
    _finished_looking_run(run_dir)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    assert main([*TINY_TRAIN, "--out", str(run_dir)]) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1, err
    assert lines[0].startswith(
        f"mjx-vcf: error: --out {run_dir} already holds a run (checkpoints, config.json"
    )
    assert f"--resume {run_dir}" in lines[0] and "--overwrite" in lines[0]
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before  # nothing touched
    # A directory of unrelated files is refused too (without the resume hint), an empty one is not.
    other = tmp_path / "notes"
    other.mkdir()
    (other / "todo.txt").write_text("x")
    assert main([*TINY_TRAIN, "--out", str(other), "--set", "sac.gamma=7"]) == 2  # config error first
    assert main([*TINY_TRAIN, "--out", str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "already holds 1 file(s) (todo.txt)" in err and "--resume" not in err


def test_overwrite_replaces_the_old_run_entirely(tmp_path, capsys):
    from mjx_vcf import checkpoint
    from mjx_vcf.cli import main

    run_dir = tmp_path / "run"
    _finished_looking_run(run_dir)
    (run_dir / "mine.txt").write_text("not the trainer's")
    assert main([*TINY_TRAIN, "--out", str(run_dir), "--overwrite"]) == 0, capsys.readouterr().err
    steps, _, _ = read_evals(str(run_dir))
    assert steps.tolist() == [0, 100, 200]  # only the new run's evaluations
    assert checkpoint.steps(str(run_dir)) == [2]  # the old step 40 is gone
    assert json.loads((run_dir / "config.json").read_text())["total_steps"] == 200
    assert json.loads((run_dir / "summary.json").read_text())["env_steps_per_seed"] == 200
    assert (run_dir / "eval.csv").read_text().count("\n") == 1 + 3  # header + 3 evaluations x 1 seed
    assert (run_dir / "mine.txt").exists()  # only what a run writes is deleted


def test_a_run_the_warm_up_covers_warns_before_training(tmp_path, capsys):
    """The default warm-up (10k steps) outlasts e.g. ``--steps 2000``: such a run used to do zero
    updates and exit 0 in silence. Building the trainer (no compile) now warns on stderr."""
    from mjx_vcf.train import Trainer
    from tests.reliability.conftest import rel_config

    cases = {  # (total_steps, warmup_steps) -> warned; 2 envs: a round is 100 env steps per seed
        (200, 200): True,  # the last vector step starts at 198 < 200
        (200, 10_000): True,
        (100, 0): True,  # the first round never learns (its replay is still empty)
        (200, 198): False,
        (800, 100): False,  # the suite's tiny run
    }
    for (total, warmup), warned in cases.items():
        Trainer(rel_config(tmp_path / "run", total_steps=total, warmup_steps=warmup))
        err = capsys.readouterr().err
        assert ("no gradient update will happen" in err) == warned, (total, warmup, err)
        if warned:
            assert len(err.strip().splitlines()) == 1 and "lower --warmup or raise --steps" in err
