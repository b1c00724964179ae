"""SIGKILL at chosen and random points of a real training run, then ``--resume``; corrupted and
partial checkpoint directories.

The run is the real CLI (``python -m mjx_vcf train --resume RUN_DIR``) in a child process,
launched four times on one run directory that starts as a kill after orbax's commit of the first
checkpoint leaves it: stopped by an injected NaN observation; killed while orbax writes (the
test-only ``MJX_VCF_FAULT`` hooks of mjx_vcf.program.faults); killed at a random moment; run to the end.
Each launch resumes the previous one. The run must complete, its final checkpoint must be valid,
no stop may cost more than one checkpoint interval, and on CPU every logged number must equal an
uninterrupted run's. The commit and meta kill points themselves are exercised on a small tree.
"""

from __future__ import annotations

import random
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_vcf.host import checkpoint
from tests.reliability.conftest import rel_config
from tests.reliability.harness import (
    FAST_COMPILE,
    Launch,
    child_env,
    comparable,
    last_logged_step,
    resumed_at,
    rows,
    write_run_config,
)

CHECKPOINT_EVERY = 200  # env steps per seed (rel_config): the most a kill may cost
SEED = 20_250_101  # the random kill's delay; printed on failure


def _checkpoint_dir(run_dir: Path) -> Path:
    return run_dir / checkpoint.CHECKPOINT_DIR


def _abstract(config):
    from mjx_vcf.program.program import Program

    program = Program((config,))
    (states,), progress = program.init_states(program.seed_keys())
    return checkpoint.abstract({"states": states, "progress": progress})


def test_kills_divergence_and_resumes_reproduce_the_uninterrupted_run(tmp_path, reference_run):
    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    config = rel_config(run_dir)
    write_run_config(run_dir, config)
    rng = random.Random(SEED)
    lost: list[int] = []

    # 1. What ``kill_ckpt_commit@2`` leaves (test_kill_hooks_*): the first checkpoint committed by
    #    orbax without its meta.json, and the killed attempt's log records (here, a whole run's).
    #    No complete checkpoint exists, so the next launch must start over and drop those records.
    shutil.copytree(_checkpoint_dir(ref_dir) / "6", _checkpoint_dir(run_dir) / "2")
    (_checkpoint_dir(run_dir) / "2" / "meta.json").unlink()
    for name in ("metrics.jsonl", "eval.csv"):
        shutil.copy(ref_dir / name, run_dir / name)
    logged = 200  # what the attempt killed while saving checkpoint 2 had logged

    # 2. A NaN observation at env step 450 stops the run with one line and exit status 3, before
    #    the poisoned round is logged or saved.
    b = Launch(run_dir, "b", **FAST_COMPILE, MJX_VCF_FAULT="nan_obs@450")
    assert b.wait() == 3, b.stderr
    assert "skipping step 2" in b.stderr and "incomplete, interrupted save (no meta.json)" in b.stderr
    assert "from the beginning" in b.stderr and "replacing step 2" in b.stderr
    assert "Traceback" not in b.stderr
    assert b.stderr.strip().splitlines()[-1] == (
        "mjx-vcf: error: training diverged: non-finite observation at env step 450 (seeds 1, 2); "
        "training stopped before saving, the last good checkpoint (env step 400) is kept"
    )
    assert [ln for ln in b.stderr.splitlines() if ln.startswith("mjx-vcf:")] == [
        b.stderr.strip().splitlines()[-1]
    ]
    lost.append(logged - resumed_at(b))
    logged = last_logged_step(run_dir)
    assert logged == 400  # the round with the NaN was neither logged nor saved
    step, tree, _ = checkpoint.restore_latest(str(run_dir), _abstract(config))
    assert step == 4
    # Nothing poisoned was saved: no NaN anywhere, and nothing non-finite but the sum tree's min
    # channels, which hold +inf for empty leaves by design (learner/replay/sum_tree.py).
    floats = [
        (jax.tree_util.keystr(p), x)
        for p, x in jax.tree_util.tree_leaves_with_path(tree)
        if x.dtype.kind == "f"
    ]
    assert not any(np.isnan(x).any() for _, x in floats)
    assert [p for p, x in floats if not np.isfinite(x).all()] in (
        [],
        ["['states'].replay.priority.tree.nodes"],
    )

    # 3. Resumed from the kept checkpoint (the fault gone); killed while orbax writes checkpoint
    #    6, leaving a partial temporary directory.
    c = Launch(run_dir, "c", **FAST_COMPILE, MJX_VCF_FAULT="kill_ckpt_write@6")
    assert c.wait() == -9, c.stderr
    assert resumed_at(c) == 400 and "[fault] SIGKILL while orbax writes" in c.stderr
    assert any(".orbax-checkpoint-tmp" in p.name for p in _checkpoint_dir(run_dir).iterdir())
    lost.append(logged - resumed_at(c))
    logged = last_logged_step(run_dir)

    # 4. Killed at a random moment (in a chunk, an evaluation, logging or a save) once this
    #    launch has trained past a random step.
    d = Launch(run_dir, "d", **FAST_COMPILE)
    target = rng.choice([500, 600, 700])
    delay = rng.uniform(0.0, 0.3)
    killed = d.kill_when(lambda: last_logged_step(run_dir, d.started) >= target, delay)
    assert "partial write of an interrupted save (removed)" in d.stderr
    assert resumed_at(d) == 400
    lost.append(logged - resumed_at(d))
    logged = last_logged_step(run_dir) if killed else 0

    # 5. Runs to the end.
    e = Launch(run_dir, "e", **FAST_COMPILE)
    assert e.wait() == 0, e.stderr
    if killed:
        lost.append(logged - resumed_at(e))

    info = f"random kill {delay:.2f}s after step {target} (killed: {killed}), work lost per stop {lost}"
    assert all(0 <= x <= CHECKPOINT_EVERY for x in lost), info
    assert '"env_steps_per_seed": 800' in (run_dir / "summary.json").read_text()
    # The final checkpoint is complete and restorable, and holds the whole run.
    step, _, meta = checkpoint.restore_latest(str(run_dir), _abstract(config))
    assert step == 8 and meta["env_steps"] == 800 and meta["checksums"]
    assert sorted(int(p.name) for p in _checkpoint_dir(run_dir).iterdir()) == [6, 8]  # keep=2
    # Every logged number equals the uninterrupted run's (resumes truncate the redone records).
    assert comparable(run_dir) == comparable(ref_dir), info
    events = [r["event"] for r in rows(run_dir, "event")]
    assert events.count("start") == 1 and events.count("resume") >= 2, events  # old records dropped
    print(f"[figures] {info}; {len(comparable(run_dir))} logged records equal the uninterrupted run's")


CORRUPTIONS = {
    "no commit marker": lambda d: (d / "commit_success.txt").unlink(),
    "no meta.json": lambda d: (d / "meta.json").unlink(),
    "garbage meta.json": lambda d: (d / "meta.json").write_text("{not json"),
    "array files deleted": lambda d: [p.unlink() for p in d.rglob("d/*") if p.is_file()],
    "array files truncated": lambda d: [_truncate(p) for p in d.rglob("d/*") if p.is_file()],
    "one byte flipped": lambda d: _flip(max((p for p in d.rglob("d/*") if p.is_file()), key=_size)),
    "manifest zeroed": lambda d: [p.write_bytes(b"\0" * 16) for p in d.rglob("manifest.ocdbt")],
    "tree metadata garbage": lambda d: (d / "default" / "_METADATA").write_text("]["),
}


def _size(p: Path) -> int:
    return p.stat().st_size


def _truncate(p: Path) -> None:
    with open(p, "r+b") as f:
        f.truncate(_size(p) // 2)


def _flip(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def abstract_tree(reference_run):
    ref_dir, _ = reference_run
    return _abstract(rel_config(ref_dir))


# orbax's failed reads leave a background event-loop error that pytest reports as unraisable.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("how", list(CORRUPTIONS))
def test_corrupt_newest_checkpoint_falls_back_to_the_last_good_one(
    how, reference_run, abstract_tree, tmp_path, capfd
):
    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    shutil.copytree(ref_dir, run_dir)
    good_step, good_tree, _ = checkpoint.restore_latest(str(ref_dir), abstract_tree)
    assert good_step == 8 and checkpoint.steps(str(run_dir)) == [6, 8]
    capfd.readouterr()
    CORRUPTIONS[how](_checkpoint_dir(run_dir) / "8")
    step, tree, meta = checkpoint.restore_latest(str(run_dir), abstract_tree)
    err = capfd.readouterr().err
    assert step == 6 and meta["env_steps"] == 600, how
    assert re.search(r"\[checkpoint\] skipping step 8 \(.*\): (incomplete|unreadable|corrupt)", err), err
    assert "[checkpoint] restored step 6, the newest usable checkpoint" in err
    # What came back is checkpoint 6 exactly (its checksums verified), not a mix.
    assert int(np.asarray(tree["progress"].env_steps)) == 600


def test_harmless_damage_is_not_a_reason_to_drop_a_checkpoint(reference_run, abstract_tree, tmp_path):
    """Garbage in orbax's own step metadata leaves the arrays intact (checksums match): kept."""
    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    shutil.copytree(ref_dir, run_dir)
    (_checkpoint_dir(run_dir) / "8" / "_CHECKPOINT_METADATA").write_text("][")
    assert checkpoint.restore_latest(str(run_dir), abstract_tree)[0] == 8


def test_every_checkpoint_corrupt_is_a_clear_error(reference_run, abstract_tree, tmp_path):
    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    shutil.copytree(ref_dir, run_dir)
    for step in (6, 8):
        (_checkpoint_dir(run_dir) / str(step) / "meta.json").write_text("")
    with pytest.raises(checkpoint.NoCheckpointError, match=r"no readable checkpoint among steps \[6, 8\]"):
        checkpoint.restore_latest(str(run_dir), abstract_tree)


CHILD_SAVE = """
import sys
import jax.numpy as jnp
from mjx_vcf.host import checkpoint
tree = {"w": jnp.arange(1000.0), "n": jnp.int32(7)}
for step in (2, 4):
    checkpoint.save(sys.argv[1], step, tree, {"env_steps": step * 100}, keep=1)
"""


@pytest.mark.parametrize("phase", ["commit", "meta"])
def test_kill_hooks_keep_the_previous_checkpoint_even_with_keep_1(phase, tmp_path, capfd):
    """``kill_ckpt_<phase>@4`` in a child saving a small tree with ``keep=1``: the child dies by
    SIGKILL with checkpoint 4 committed by orbax but without meta.json; checkpoint 2 survives
    (older checkpoints are deleted only once a newer one is complete), 4 is skipped as
    incomplete, and saving 4 again replaces it."""
    run_dir = tmp_path / "small"
    proc = subprocess.run(
        [sys.executable, "-c", CHILD_SAVE, str(run_dir)],
        env=child_env(MJX_VCF_FAULT=f"kill_ckpt_{phase}@4"),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        proc.returncode == -9 and f"[fault] SIGKILL at checkpoint phase '{phase}' of round 4" in proc.stderr
    )
    step4 = _checkpoint_dir(run_dir) / "4"
    assert (step4 / "commit_success.txt").exists() and not (step4 / "meta.json").exists()
    assert (step4 / "meta.json.tmp").exists() == (phase == "meta")
    tree = {"w": jnp.arange(1000.0), "n": jnp.int32(7)}
    step, restored, meta = checkpoint.restore_latest(str(run_dir), checkpoint.abstract(tree))
    assert step == 2 and meta["env_steps"] == 200
    np.testing.assert_array_equal(restored["w"], tree["w"])
    checkpoint.save(str(run_dir), 4, tree, {"env_steps": 400}, keep=1)
    assert (
        "replacing step 4, which held: incomplete, interrupted save (no meta.json)" in capfd.readouterr().err
    )
    assert checkpoint.steps(str(run_dir)) == [4]
    assert checkpoint.restore_latest(str(run_dir), checkpoint.abstract(tree))[0] == 4


def test_resume_drops_a_log_line_torn_by_a_kill(tmp_path):
    """A kill in the middle of a metrics write leaves half a JSON line (and half a CSV row): the
    resume's truncation drops it instead of failing to parse it."""
    from mjx_vcf.host.runlog import RunLogger

    log = RunLogger(str(tmp_path), [1, 2], tensorboard=False, progress=False)
    log.eval(100, np.array([0.5, 0.25]), np.array([-10.0, -20.0]), 1.0)
    log.write("train", 200, critic_loss=[0.1, 0.2])
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"kind": "train", "env_steps": 300, "critic_lo')
    with open(tmp_path / "eval.csv", "a") as f:
        f.write("300,1,0.")
    log.truncate_after(200)
    assert [r["env_steps"] for r in rows(tmp_path, "eval") + rows(tmp_path, "train")] == [100, 200]
    assert (tmp_path / "metrics.jsonl").read_text().endswith("\n")
    assert (tmp_path / "eval.csv").read_text().splitlines()[1:] == [
        "100,1,0.5,-10.0,1.0",
        "100,2,0.25,-20.0,1.0",
    ]
