"""Whole training runs on the toy goal env: a tiny run's logs and files, exact resume from a
checkpoint or a deadline, packed runs' checkpoints, and one lowered program per device-side config.
Runs that need Fetch's physics are in test_trainer_fetch.py."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np
import pytest

from mjx_vcf.config.train import ConfigError, TrainConfig
from tests.runs import assert_rows_close, tiny_config, tiny_method_config
from tests.runs import eval_rows as _eval_rows
from tests.runs import train_rows as _train_rows


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from mjx_vcf.host.trainer import Trainer

    run_dir = str(tmp_path_factory.mktemp("tiny_run"))
    summary = Trainer(tiny_config(run_dir), run_dir).run()
    return run_dir, summary


def test_tiny_training_runs_with_finite_losses(tiny_run):
    run_dir, summary = tiny_run
    assert summary["env_steps_per_seed"] == 600
    rows = _train_rows(run_dir)
    assert [r[0] for r in rows] == [200, 400, 600]
    losses = np.array([r[1] for r in rows])
    assert np.all(np.isfinite(losses)) and np.all(losses[1:] > 0)
    for name in ("config.json", "eval.csv", "learning_curve.png", "summary.json"):
        assert os.path.exists(os.path.join(run_dir, name)), name
    assert [r[0] for r in _eval_rows(run_dir)] == [0, 200, 400, 600]
    # Start-up (process start to the first training chunk) is logged once per attempt, after the
    # compile it includes, and summarised.
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        events = [r for r in map(json.loads, f) if r["kind"] == "event"]
    names = [e["event"] for e in events]
    assert names.count("training") == 1 and names.index("compiled") < names.index("training")
    startup = events[names.index("training")]["startup_s"]
    assert startup >= events[names.index("compiled")]["compile_s"] > 0
    assert summary["startup_s"] == startup


def test_checkpoint_resume_reproduces_the_uninterrupted_run(tiny_run, tmp_path):
    from mjx_vcf.host.trainer import Trainer

    full_dir, _ = tiny_run
    part_dir = str(tmp_path / "part")
    # Same run, stopped after its checkpoint at 400 steps...
    Trainer(tiny_config(part_dir, total_steps=400), part_dir).run()
    with open(os.path.join(part_dir, "config.json")) as f:
        saved = json.load(f)
    saved["total_steps"] = 600
    with open(os.path.join(part_dir, "config.json"), "w") as f:
        json.dump(saved, f)
    # ...then resumed to 600: every logged number equals the uninterrupted run's.
    Trainer(TrainConfig.from_dict(saved), part_dir).run(resume=True)
    assert _eval_rows(part_dir) == _eval_rows(full_dir)
    assert _train_rows(part_dir) == _train_rows(full_dir)


def test_packed_checkpoints_are_single_run_checkpoints(tiny_run, tmp_path):
    """A pack stopped at 400 steps: one of its runs resumes alone, then the pack resumes from the
    newest round both runs have (the lone run is already further) -- and every number equals the
    uninterrupted pack's, bit for bit. Against the single runs they are equal up to the test
    processes' LLVM -O1 rounding (``assert_rows_close``; bit for bit under XLA's default, as
    tests/program/test_pack_equality.py shows), which PER's draws would amplify, so the PER run is
    compared with the uninterrupted pack only."""
    from mjx_vcf.host.trainer import Trainer

    her_dir, per_dir = str(tmp_path / "her"), str(tmp_path / "per")
    her400, per400 = (
        tiny_config(her_dir, total_steps=400),
        tiny_method_config("per", per_dir, total_steps=400, seeds=(3,)),  # another seed count
    )
    Trainer.packed([her400, per400], [her_dir, per_dir]).run()
    Trainer(dataclasses.replace(her400, total_steps=600), her_dir).run(resume=True)
    assert_rows_close(_eval_rows(her_dir), _eval_rows(tiny_run[0]))
    her600, per600 = (
        dataclasses.replace(her400, total_steps=600),
        dataclasses.replace(per400, total_steps=600),
    )
    Trainer.packed([her600, per600], [her_dir, per_dir]).run(resume=True)
    whole = {m: str(tmp_path / f"{m}_whole") for m in ("her", "per")}
    Trainer.packed(
        [
            dataclasses.replace(her600, out_dir=whole["her"]),
            dataclasses.replace(per600, out_dir=whole["per"]),
        ],
        [whole["her"], whole["per"]],
    ).run()
    assert len(_eval_rows(per_dir)[0][1]) == 1
    assert _eval_rows(per_dir) == _eval_rows(whole["per"])
    assert _train_rows(per_dir) == _train_rows(whole["per"])
    assert _eval_rows(her_dir) == _eval_rows(whole["her"])
    assert _train_rows(her_dir) == _train_rows(whole["her"])
    assert_rows_close(_eval_rows(her_dir), _eval_rows(tiny_run[0]))
    assert_rows_close(_train_rows(her_dir), _train_rows(tiny_run[0]))


def test_unpackable_runs_are_refused_clearly(tmp_path):
    from mjx_vcf.host.trainer import Trainer
    from mjx_vcf.program.program import Program

    a = tiny_config(str(tmp_path / "a"))
    with pytest.raises(ConfigError, match="differ in num_envs"):
        Program([a, dataclasses.replace(a, num_envs=4)])
    with pytest.raises(ConfigError, match="as many distinct run directories"):
        Trainer.packed([a, a], [str(tmp_path / "a")] * 2)


def test_resumed_states_lower_to_the_fresh_program(tiny_run):
    """A resumed run must hit the compiled program (and the persistent compilation cache) of a fresh
    one: restored arrays and fresh states lower to the same training program."""
    from mjx_vcf.host import checkpoint
    from mjx_vcf.program.program import Program, committed

    run_dir, _ = tiny_run
    with open(os.path.join(run_dir, "config.json")) as f:
        program = Program((TrainConfig.from_dict(json.load(f)),))
    (states,), progress = committed(program.init_states(program.seed_keys()))
    _, tree, _ = checkpoint.restore_latest(
        run_dir, checkpoint.abstract({"states": states, "progress": progress})
    )
    fresh = program.run_rounds.lower((states,), progress, 1).as_text()
    resumed = program.run_rounds.lower((tree["states"],), tree["progress"], 1).as_text()
    assert fresh == resumed


def test_host_only_fields_leave_the_program_unchanged(tiny_run, tmp_path, monkeypatch):
    """Runs that differ only in the host loop's fields lower to one training program (so a process
    may share it: Program.shared); a device-side field makes a new one."""
    from mjx_vcf.host.trainer import Trainer
    from mjx_vcf.program.program import HOST_ONLY_FIELDS, Program, committed

    def lowered(config):
        program = Program((config,))
        states, progress = committed(program.init_states(program.seed_keys()))
        return program.run_rounds.lower(states, progress, 1).as_text()

    base = tiny_config(str(tmp_path / "a"))
    other = dataclasses.replace(
        base,
        out_dir=str(tmp_path / "b"),
        total_steps=800,
        eval_every=400,
        eval_episodes=2,
        checkpoint_every=400,
        keep_checkpoints=1,
        progress=True,
        tensorboard=True,
    )
    assert {
        f.name for f in dataclasses.fields(base) if getattr(base, f.name) != getattr(other, f.name)
    } == set(HOST_ONLY_FIELDS)
    assert lowered(base) == lowered(other)
    # One Program (with its compiled chunks) serves both runs in this process ...
    first = Trainer(tiny_config(str(tmp_path / "c")), str(tmp_path / "c"))
    assert Trainer(other, other.out_dir).program is first.program
    # ... but not a run with other physics threads, other seeds, or under a fault plan.
    assert Trainer(tiny_config(str(tmp_path / "d"), threads=1)).program is not first.program
    assert Program.shared((dataclasses.replace(base, seeds=(1,)),)) is not first.program
    monkeypatch.setenv("MJX_VCF_FAULT", "nan_reward@250")
    assert Program.shared((base,)) is not first.program


def test_the_training_program_is_lowered_before_the_first_evaluation(tiny_run):
    """Fresh or resumed, a run lowers its first chunk's program before anything else it traces:
    the persistent cache key depends on what the process traced before, so a resume (no
    evaluation at step 0) must lower in the fresh run's order to hit the fresh run's entry."""
    run_dir, _ = tiny_run
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    kinds = [r.get("event") if r["kind"] == "event" else r["kind"] for r in rows]
    assert kinds.index("compiled") < kinds.index("eval") and rows[kinds.index("eval")]["env_steps"] == 0


def test_deadline_stops_at_a_checkpoint_and_the_resumed_run_is_unchanged(tiny_run, tmp_path):
    """A deadline already passed: the run stops after its first chunk with a checkpoint there and
    no summary; resumed without one, every logged number equals the uninterrupted run's."""
    from mjx_vcf.host import checkpoint
    from mjx_vcf.host.trainer import Trainer

    full_dir, _ = tiny_run
    part_dir = str(tmp_path / "part")
    # Checkpoints every 400 steps, so the one at 200 is the deadline's own save.
    trainer = Trainer(tiny_config(part_dir, checkpoint_every=400), part_dir)
    out = trainer.run(deadline=time.time())
    assert trainer.stopped_at_deadline and out["stopped_at_deadline"] and out["env_steps_per_seed"] == 200
    assert not os.path.exists(os.path.join(part_dir, "summary.json"))
    assert checkpoint.steps(part_dir) == [2]  # round 2 = 200 env steps per seed
    with open(os.path.join(part_dir, "metrics.jsonl")) as f:
        assert sum('"event": "stopped"' in line for line in f) == 1
    resumed = Trainer(tiny_config(part_dir, checkpoint_every=400), part_dir)
    resumed.run(resume=True)
    assert not resumed.stopped_at_deadline
    assert _eval_rows(part_dir) == _eval_rows(full_dir)
    assert _train_rows(part_dir) == _train_rows(full_dir)
