"""One line, never a traceback, for what the machine or a damaged file does to a run: a time limit
that is not a finite positive number, ``--out`` under /proc, a grid cell whose config.json is torn,
SIGTERM to ``grid --jobs 2``, a full disk (the run then resumes once space is freed) and a
read-only run folder. The disk cases mount a real tmpfs, so they need root (skipped otherwise)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mjx_vcf.cli import main
from mjx_vcf.host import checkpoint
from tests.reliability.harness import FAST_COMPILE, assert_one_line_user_error, child_env
from tests.reliability.test_one_writer import TINY_TRAIN
from tests.runs import write_fetch_grid_spec as _write_spec


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--time-limit", "nan"), ("--time-limit", "inf"), ("--time-limit", "-5"), ("--time-limit", "0"),
     ("--stop-after", "nan"), ("--stop-after", "-inf")],
)  # fmt: skip
def test_a_time_limit_must_be_finite_and_positive(flag, value, tmp_path, capsys):
    spec = _write_spec(tmp_path / "tiny.yaml")
    argv = ["grid", spec, "--out", str(tmp_path / "out"), f"{flag}={value}"]
    assert_one_line_user_error(argv, f"{flag} must be a finite number of seconds > 0", capsys, limit_s=5)


@pytest.mark.parametrize("command", ["train", "grid"])
def test_out_under_proc_is_one_line(command, tmp_path, capsys):
    where = "/proc/mjx-vcf-run"
    argv = (
        ["train", *TINY_TRAIN, "--steps", "400", "--out", where]
        if command == "train"
        else ["grid", _write_spec(tmp_path / "tiny.yaml"), "--out", where]
    )
    assert_one_line_user_error(argv, where, capsys, limit_s=5)


def test_a_cell_with_a_torn_config_json_is_one_line(tmp_path, capsys):
    spec = _write_spec(tmp_path / "tiny.yaml")
    out = tmp_path / "out"
    cell = out / "cells" / "FetchReach" / "her"
    cell.mkdir(parents=True)
    (cell / "config.json").write_text('{"env": "FetchRe')
    argv = ["grid", spec, "--out", str(out), "--no-report"]
    assert_one_line_user_error(argv, f"{cell}: config.json is unreadable", capsys, limit_s=5)
    assert (cell / "config.json").read_text() == '{"env": "FetchRe', "the damaged file is kept"


def test_sigterm_to_a_parallel_grid_ends_cleanly_and_stays_resumable(tmp_path, capsys):
    spec = _write_spec(tmp_path / "tiny.yaml")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mjx_vcf", "grid", spec, "--out", str(out), "--jobs", "2", "--no-report"]
    grid = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=child_env(**FAST_COMPILE, PYTHONFAULTHANDLER="1"),  # SIGABRT dumps every thread's stack
    )
    assert grid.stdout is not None
    lines = []
    for line in grid.stdout:
        lines.append(line)
        if sum("-> worker " in x for x in lines) == 2:
            break
    time.sleep(1.0)  # the workers are importing or training
    grid.send_signal(signal.SIGTERM)
    try:
        rest, _ = grid.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        # Its workers get 10 s to stop before they are killed, so this is a hang: show where.
        grid.send_signal(signal.SIGABRT)  # faulthandler prints where each of the driver's threads was
        rest, _ = grid.communicate(timeout=30)
        workers = "".join(p.read_text()[-2000:] for p in out.rglob("grid_worker.log"))
        pytest.fail(f"the grid had not exited 60 s after SIGTERM:\n{''.join(lines)}{rest}\n{workers}")
    text = "".join(lines) + rest
    assert grid.returncode == 128 + signal.SIGTERM, text
    assert "Traceback" not in text, text
    assert text.strip().splitlines()[-1] == (
        "mjx-vcf: terminated by signal 15; rerun the same grid command to resume its cells from their checkpoints"
    )
    assert main(["grid", spec, "--out", str(out), "--dry-run"]) == 0
    statuses = re.findall(
        r"FetchReach\s+(?:her|per)\s.*?\s(pending|partial|failed|done)\s", capsys.readouterr().out
    )
    assert len(statuses) == 2 and "failed" not in statuses, statuses


@pytest.fixture
def small_disk(tmp_path):
    """A real 16 MiB tmpfs, unmounted afterwards (skips where mounting is not permitted)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=False)


def _fill(disk: Path) -> Path:
    """Fill the file system of ``disk`` to its last byte (unbuffered writes, down to one byte)."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        for size in (1 << 16, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError:
                pass
    finally:
        os.close(fd)
    return filler


def _complete_checkpoints(run_dir: Path) -> list[int]:
    root = run_dir / checkpoint.CHECKPOINT_DIR
    return [s for s in checkpoint.steps(str(run_dir)) if checkpoint.is_complete(str(root / str(s)))]


def test_a_full_disk_then_a_read_only_folder_are_one_line_and_the_run_survives(small_disk, tmp_path):
    run_dir = small_disk / "run"
    train = [sys.executable, "-m", "mjx_vcf", "train"]
    log = tmp_path / "full.log"
    with open(log, "w") as f:
        proc = subprocess.Popen(
            [*train, *TINY_TRAIN, "--steps", "600", "--out", str(run_dir)],
            stdout=subprocess.DEVNULL,
            stderr=f,
            env=child_env(**FAST_COMPILE),
            cwd=tmp_path,
        )
    deadline = time.monotonic() + 300
    while not _complete_checkpoints(run_dir):
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)
    filler = _fill(small_disk)
    assert proc.wait(timeout=300) == 1
    err = log.read_text().strip().splitlines()
    assert len(err) == 1, "\n".join(err)
    assert "No space left on device" in err[0] and f"mjx-vcf train --resume {run_dir}" in err[0], err[0]
    kept = _complete_checkpoints(run_dir)
    assert kept, "the last complete checkpoint is kept"

    filler.unlink()  # space freed: the run continues from what it kept and completes
    resumed = subprocess.run(
        [*train, "--resume", str(run_dir)], capture_output=True, text=True, env=child_env(**FAST_COMPILE)
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"at round {kept[-1]} ({kept[-1] * 100:,} env steps/seed)" in resumed.stdout
    assert '"env_steps_per_seed": 600' in (run_dir / "summary.json").read_text()

    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    again = subprocess.run(
        [*train, "--resume", str(run_dir), "--steps", "800"], capture_output=True, text=True, env=child_env()
    )
    assert again.returncode == 2 and again.stdout == "", again
    assert again.stderr.strip() == (
        f"mjx-vcf: error: --resume {run_dir}: cannot write this run directory (Read-only file system)"
    )
    spec = _write_spec(tmp_path / "tiny.yaml")
    grid = subprocess.run(
        [sys.executable, "-m", "mjx_vcf", "grid", spec, "--out", str(small_disk / "grid")],
        capture_output=True,
        text=True,
        env=child_env(),
    )
    assert grid.returncode == 2 and len(grid.stderr.strip().splitlines()) == 1, grid.stderr
    assert "is not a writable directory" in grid.stderr or "cannot create it" in grid.stderr
