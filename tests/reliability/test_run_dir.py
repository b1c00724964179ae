"""Run directories: a fresh ``train`` never mixes its files with another run's, run files are
written atomically and validated when read, and ``--resume`` says what it does with other flags."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from mjx_vcf.host.runlog import read_evals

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
    from mjx_vcf.cli import main
    from mjx_vcf.host import checkpoint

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
    from mjx_vcf.host.trainer import Trainer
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


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """One finished tiny run, through the CLI (copied by the tests that change it)."""
    from mjx_vcf.cli import main

    run_dir = tmp_path_factory.mktemp("finished") / "run"
    assert main([*TINY_TRAIN, "--out", str(run_dir)]) == 0
    return run_dir


class _Killed(BaseException):
    """Stands in for a SIGKILL in the middle of a write (nothing after it runs)."""


def _torn_summary_writes(monkeypatch) -> None:
    """Make every write of a run summary die half-way through, like a kill mid-write."""
    real_dump, real_dumps = json.dump, json.dumps

    def dump(obj, fp, *args, **kwargs):
        if isinstance(obj, dict) and "final_success" in obj:
            fp.write(real_dumps(obj, *args, **kwargs)[:20])
            raise _Killed
        return real_dump(obj, fp, *args, **kwargs)

    def dumps(obj, *args, **kwargs):
        if isinstance(obj, dict) and "final_success" in obj:
            raise _Killed
        return real_dumps(obj, *args, **kwargs)

    monkeypatch.setattr(json, "dump", dump)
    monkeypatch.setattr(json, "dumps", dumps)


def test_a_kill_while_writing_the_summary_leaves_no_torn_file(finished_run, tmp_path, monkeypatch):
    """A resume of a finished run rewrites its summary; killed during that write, the previous
    summary.json must still be whole (it used to be truncated in place, and the grid then counted
    the torn file as a finished cell)."""
    from mjx_vcf.cli import main

    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    before = (run_dir / "summary.json").read_text()
    _torn_summary_writes(monkeypatch)
    with pytest.raises(_Killed):
        main(["train", "--resume", str(run_dir)])
    monkeypatch.undo()
    assert (run_dir / "summary.json").read_text() == before
    assert not [p.name for p in run_dir.iterdir() if ".tmp" in p.name]  # no temporary left behind


def test_a_torn_summary_is_not_a_finished_cell(tmp_path):
    """Validated on read: a torn summary.json makes the cell partial (the grid resumes it, which
    rewrites the summary), and the report shows it as such instead of crashing on it."""
    from mjx_vcf.experiments.grid import layout
    from mjx_vcf.experiments.report import cell_results
    from mjx_vcf.host.runlog import read_summary
    from tests.reliability.conftest import rel_config

    run_dir = tmp_path / "cells" / "her" / "FetchReach"
    run_dir.mkdir(parents=True)
    config = json.loads(rel_config(run_dir).to_json())
    (run_dir / "config.json").write_text(json.dumps(config))
    rows = [{"kind": "eval", "env_steps": s, "success_rate": [0.5, 1.0]} for s in (0, 100)]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    csv_rows = [f"{s},{seed},{v}" for s in (0, 100) for seed, v in zip((1, 2), (0.5, 1.0), strict=True)]
    (run_dir / "eval.csv").write_text("\n".join(["env_steps,seed,success_rate", *csv_rows]) + "\n")
    cell = {"dir": "cells/her/FetchReach", "config_hash": layout.config_hash(config), "seeds": [1, 2]}
    for torn in ('{"env": "FetchReach", "env_st', "[1, 2]", '{"env": "FetchReach"}', ""):
        (run_dir / "summary.json").write_text(torn)
        assert read_summary(str(run_dir)) is None
        status = layout.cell_status(str(run_dir), cell["config_hash"])
        assert status.status == "partial" and "summary.json is unreadable" in status.detail, torn
        assert cell_results.load_cell(str(tmp_path), cell).status == "partial"
    (run_dir / "summary.json").write_text(json.dumps({"env_steps_per_seed": 100, "wall_s": 3.0}))
    assert layout.cell_status(str(run_dir), cell["config_hash"]).status == "done"
    assert cell_results.load_cell(str(tmp_path), cell).wall_s == 3.0


RESUME_REFUSED = {  # flags beside --resume that would change what the run computes
    "--env": (["--env", "FetchPush"], "--env: --resume"),
    "--method": (["--method", "per"], "--method per: --resume"),
    "--seeds": (["--seeds", "3"], "--seeds: --resume"),
    "--set": (["--set", "sac.gamma=0.9"], "--set sac.gamma=0.9: --resume"),
    "two at once": (["--num-envs", "4", "--utd", "2"], "--num-envs, --utd: --resume"),
    "--out elsewhere": (["--out", "/tmp/elsewhere"], "--out /tmp/elsewhere with --resume"),
    "--overwrite": (["--overwrite"], "--overwrite and --resume exclude each other"),
    "shorter --steps": (["--steps", "100"], "can extend the run's 200 env steps/seed, not shorten them"),
}


@pytest.mark.parametrize("case", list(RESUME_REFUSED))
def test_resume_refuses_flags_it_cannot_apply(case, finished_run, capsys):
    from mjx_vcf.cli import main

    flags, message = RESUME_REFUSED[case]
    before = (finished_run / "config.json").read_text()
    assert main(["train", "--resume", str(finished_run), *flags]) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1 and lines[0].startswith("mjx-vcf: error: "), err
    assert message in lines[0], lines[0]
    assert (finished_run / "config.json").read_text() == before


def test_resume_applies_longer_steps_and_logging_flags(finished_run, tmp_path, capsys):
    """--steps extends the run (and its config.json, so a later plain --resume keeps the new
    horizon), progress flags apply, and flags repeating the saved values are accepted."""
    from mjx_vcf.cli import main

    run_dir = tmp_path / "run"
    shutil.copytree(finished_run, run_dir)
    same = ["--env", "FetchReach", "--seeds", "1", "--out", str(run_dir), "--method", "her"]
    argv = ["train", "--resume", str(run_dir), "--steps", "300", "--set", "progress=true", *same]
    assert main(argv) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "300/300 steps/seed" in out  # the progress line, off in the saved config
    assert json.loads((run_dir / "summary.json").read_text())["env_steps_per_seed"] == 300
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["total_steps"] == 300 and saved["progress"] is False  # only the horizon is kept
    assert read_evals(str(run_dir))[0].tolist() == [0, 100, 200, 300]
