"""Checkpoints that are not the run's own: saved by another env, method, ``sac.gamma`` or seed list
(refused with one line naming the fields, exit 2, every file kept), unreadable with intact files
(refused, kept), or proven damaged by their checksums (deleted by the run's writer, and the run
resumes from the previous checkpoint and says so)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from mjx_vcf.config.train import METHODS
from mjx_vcf.host import checkpoint
from tests.reliability.conftest import rel_config
from tests.reliability.harness import FAST_COMPILE, Launch, assert_one_line_user_error, comparable
from tests.runs import TOY_ENV


def _foreign_run(ref_dir: Path, run_dir: Path, config) -> dict[str, dict[str, str]]:
    """``run_dir``: ``config`` as its config.json beside the reference run's checkpoints; returns
    the checkpoints' file checksums, to show that nothing of them changed."""
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(config.to_json())
    shutil.copytree(ref_dir / checkpoint.CHECKPOINT_DIR, run_dir / checkpoint.CHECKPOINT_DIR)
    return _files(run_dir)


def _files(run_dir: Path) -> dict[str, dict[str, str]]:
    root = run_dir / checkpoint.CHECKPOINT_DIR
    return {p.name: checkpoint.file_checksums(str(p)) for p in sorted(root.iterdir())}


FOREIGN = {
    "env": (lambda c: dataclasses.replace(c, env="FetchPush"), f'env: "{TOY_ENV}" -> "FetchPush"'),
    "method": (lambda c: METHODS["per"](dataclasses.replace(c, method="per")), 'method: "her" -> "per"'),
    "sac.gamma": (lambda c: dataclasses.replace(c, sac=dataclasses.replace(c.sac, gamma=0.95)), "sac.gamma"),
    "seeds": (lambda c: dataclasses.replace(c, seeds=(1, 3)), "seeds: [1, 2] -> [1, 3]"),
}


@pytest.mark.parametrize("field", list(FOREIGN))
def test_a_checkpoint_of_another_config_is_refused_and_kept(field, reference_run, tmp_path, capsys):
    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    change, named = FOREIGN[field]
    before = _foreign_run(ref_dir, run_dir, change(rel_config(run_dir)))
    for argv in (["train", "--resume", str(run_dir)], ["eval", str(run_dir)]):
        assert_one_line_user_error(argv, "was saved by another config than this run's", capsys, limit_s=60)
    # assert_one_line_user_error consumed the output: the refusal again, for its wording.
    with pytest.raises(checkpoint.ForeignCheckpoint) as refused:
        checkpoint.refuse_foreign(str(run_dir), change(rel_config(run_dir)).to_dict(), frozenset({"out_dir"}))
    assert named in str(refused.value) and "it is kept" in str(refused.value)
    assert _files(run_dir) == before, "every checkpoint file is kept as it was"


@pytest.mark.parametrize("layout", [None, 1])
def test_a_checkpoint_of_another_state_layout_is_refused_and_kept(layout, reference_run, tmp_path, capsys):
    """A checkpoint saved before a pack's seeds became one vmapped learner (layout 1; its
    meta.json has no ``state_layout``) is refused by `train --resume` and `eval` before it is read,
    with one line naming both layouts, and kept."""
    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    _foreign_run(ref_dir, run_dir, rel_config(run_dir))
    for path in (run_dir / checkpoint.CHECKPOINT_DIR).iterdir():
        meta = json.loads((path / checkpoint.META_FILE).read_text())
        assert meta["state_layout"] == checkpoint.STATE_LAYOUT
        meta.pop("state_layout") if layout is None else meta.update(state_layout=layout)
        meta["meta_crc32"] = checkpoint._meta_crc(meta)  # an intact meta.json of the older version
        (path / checkpoint.META_FILE).write_text(json.dumps(meta))
    before = _files(run_dir)
    for argv in (["train", "--resume", str(run_dir)], ["eval", str(run_dir)]):
        assert_one_line_user_error(
            argv, "training-state layout 1; this version reads layout 2", capsys, limit_s=60
        )
    assert _files(run_dir) == before, "every checkpoint file is kept as it was"


def test_host_only_fields_may_differ(reference_run, tmp_path):
    """total_steps, eval_every, out_dir (and the other host-only fields) change no number of the
    checkpoint: no refusal."""
    from mjx_vcf.host.trainer import CHECKPOINT_MAY_DIFFER

    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    config = rel_config(run_dir, total_steps=1600, eval_every=200, threads=2)
    _foreign_run(ref_dir, run_dir, config)
    checkpoint.refuse_foreign(str(run_dir), config.to_dict(), CHECKPOINT_MAY_DIFFER)


def _flip_newest(run_dir: Path) -> None:
    files = [p for p in (run_dir / checkpoint.CHECKPOINT_DIR / "8").rglob("d/*") if p.is_file()]
    target = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))


# orbax's failed reads leave a background event-loop error that pytest reports as unraisable.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_only_the_writer_deletes_a_proven_damaged_checkpoint(reference_run, tmp_path):
    from tests.reliability.test_kill_resume import _abstract

    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    shutil.copytree(ref_dir, run_dir)
    _flip_newest(run_dir)
    abstract = _abstract(rel_config(run_dir))
    assert checkpoint.restore_latest(str(run_dir), abstract)[0] == 6
    assert checkpoint.steps(str(run_dir)) == [6, 8], "a reader (eval, rollout) deletes nothing"
    assert checkpoint.restore_latest(str(run_dir), abstract, writer=True)[0] == 6
    assert checkpoint.steps(str(run_dir)) == [6], "the writer deleted the damaged step 8"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_an_unreadable_checkpoint_with_intact_files_is_kept(reference_run, tmp_path):
    """A checkpoint that cannot be restored into the state asked for (here: other network sizes,
    as a config.json edited by hand would ask) while its files match their checksums is not
    proven damaged: refused with one line, kept."""
    from tests.reliability.test_kill_resume import _abstract

    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    shutil.copytree(ref_dir, run_dir)
    other = rel_config(run_dir, sac=dataclasses.replace(rel_config(run_dir).sac, hidden=(16, 16)))
    with pytest.raises(checkpoint.UnprovenDamage, match="its files match their checksums: it is kept"):
        checkpoint.restore_latest(str(run_dir), _abstract(other), writer=True)
    assert checkpoint.steps(str(run_dir)) == [6, 8]


def test_a_flipped_byte_is_deleted_as_damaged_and_the_run_resumes_from_the_previous(reference_run, tmp_path):
    """The real CLI resumes a finished run whose newest checkpoint has one byte flipped: step 8
    is deleted as damaged (said so), the run resumes from step 6, saves step 8 afresh and logs
    exactly the uninterrupted run's numbers."""
    ref_dir, _ = reference_run
    run_dir = tmp_path / "run"
    shutil.copytree(ref_dir, run_dir)
    (run_dir / "summary.json").unlink()
    _flip_newest(run_dir)
    launch = Launch(run_dir, "flip", **FAST_COMPILE)
    assert launch.wait() == 0, launch.stderr
    assert "[checkpoint] skipping step 8" in launch.stderr, launch.stderr
    assert "(deleted: proven damaged by its checksums)" in launch.stderr
    assert "[checkpoint] restored step 6, the newest usable checkpoint" in launch.stderr
    assert "resumed" in launch.stdout and "at round 6 (600 env steps/seed)" in launch.stdout
    assert "Traceback" not in launch.stderr
    assert checkpoint.steps(str(run_dir)) == [6, 8]
    meta = json.loads((run_dir / checkpoint.CHECKPOINT_DIR / "8" / "meta.json").read_text())
    assert meta["files"] == checkpoint.file_checksums(str(run_dir / checkpoint.CHECKPOINT_DIR / "8"))
    assert comparable(run_dir) == comparable(ref_dir)
