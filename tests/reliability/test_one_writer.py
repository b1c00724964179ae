"""One writer per run directory (mjx_vcf.host.runlock), with real second processes: a live
``train`` refuses a second ``train`` / ``--overwrite`` / ``--resume`` on its directory, a kill -9
frees the directory with no cleanup, a second grid skips a cell another process is writing, and the
workers of a ``grid --jobs 2`` killed by SIGKILL end with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from mjx_vcf.cli import main
from mjx_vcf.host import runlock
from tests.reliability.harness import FAST_COMPILE, ROOT, assert_one_line_user_error, child_env
from tests.runs import write_fetch_grid_spec as _write_spec

TINY_TRAIN = [
    "--env", "FetchReach", "--backend", "mujoco", "--num-envs", "2", "--seeds", "1,2", "--warmup", "100",
    "--eval-every", "100", "--checkpoint-every", "200", "--replay-capacity", "2000", "--no-progress",
    "--set", "eval_episodes=4", "--set", "sac.hidden=32,32", "--set", "sac.batch_size=32",
    "--set", "tensorboard=false",
]  # fmt: skip
"""The reliability suite's tiny run (conftest.rel_config) as ``train`` flags."""
LONG = 1_000_000
"""env steps/seed of a holder: it is killed long before it could finish."""


def _until(
    condition: Callable[[], bool], timeout: float, what: str, proc: subprocess.Popen | None = None
) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process exited first ({proc.returncode})")
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        time.sleep(0.05)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie nobody reaped yet has ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _child(args: list[str], log: Path) -> subprocess.Popen:
    with open(log, "w") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "mjx_vcf", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=child_env(**FAST_COMPILE),
            cwd=log.parent,
        )


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


def test_a_live_run_refuses_a_second_writer_and_a_kill_frees_it(tmp_path, capsys):
    run_dir = tmp_path / "run"
    holder = _child(
        ["train", *TINY_TRAIN, "--steps", str(LONG), "--out", str(run_dir)], tmp_path / "holder.log"
    )
    try:
        _until(lambda: (run_dir / "config.json").exists(), 120, "the holder wrote config.json", holder)
        assert runlock.holder(str(run_dir)) == holder.pid
        before = _snapshot(run_dir)
        second = f"process {holder.pid} is writing this run directory"
        fresh = ["train", *TINY_TRAIN, "--steps", "400", "--out", str(run_dir)]
        for argv in (fresh, [*fresh, "--overwrite"], ["train", "--resume", str(run_dir)]):
            assert_one_line_user_error(argv, second, capsys, limit_s=10)
        assert holder.poll() is None, "the first writer keeps running"
        after = _snapshot(run_dir)
        assert after["config.json"] == before["config.json"]
        assert set(before) <= set(after), "the refused writers deleted nothing"
    finally:
        holder.kill()
        holder.wait(timeout=30)
    # kill -9 released the lock, with nothing to clean up: the next writer gets past it (and is
    # refused only because the directory holds a run, which --resume would continue).
    assert runlock.holder(str(run_dir)) is None
    assert (run_dir / runlock.LOCK_FILE).read_text().strip() == str(holder.pid)
    assert_one_line_user_error(
        ["train", *TINY_TRAIN, "--steps", "400", "--out", str(run_dir)], "already holds a run", capsys, 10
    )


LOCKER = (
    "import sys, time; from mjx_vcf.host import runlock; runlock.acquire(sys.argv[1]); "
    "print('held', flush=True); time.sleep(600)"
)
"""A second process holding a run directory's lock (what a live train or grid worker does)."""


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_second_grid_skips_a_cell_another_process_writes(tmp_path, capsys, jobs):
    spec = _write_spec(tmp_path / "tiny.yaml")
    out = tmp_path / "out"
    cell = out / "cells" / "FetchReach" / "her"
    locker = subprocess.Popen(
        [sys.executable, "-c", LOCKER, str(cell)],
        stdout=subprocess.PIPE,
        text=True,
        env=child_env(),
        cwd=ROOT,
    )
    try:
        assert locker.stdout is not None and locker.stdout.readline().strip() == "held"
        argv = [
            "grid",
            spec,
            "--out",
            str(out),
            "--only",
            "method=her",
            "--jobs",
            jobs,
            "--no-report",
            "--quiet",
        ]
        assert main(argv) == 0
        text = capsys.readouterr().out
        assert f"skipped: being written by process {locker.pid}" in text, text
        assert "-> worker" not in text and "-> training" not in text, text
        assert sorted(os.listdir(cell)) == [runlock.LOCK_FILE], "nothing was written into the held cell"
    finally:
        locker.kill()
        locker.wait(timeout=30)


def test_grid_workers_die_with_a_killed_grid(tmp_path):
    """SIGKILL of ``grid --jobs 2`` (which it cannot pass on) ends its workers within seconds; they
    held their cells' locks, which the kernel then drops."""
    spec = _write_spec(tmp_path / "tiny.yaml", total_steps=LONG)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mjx_vcf", "grid", spec, "--out", str(out), "--jobs", "2", "--no-report"]
    grid = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env())
    assert grid.stdout is not None
    workers: list[int] = []
    for line in grid.stdout:
        if "-> worker " in line:
            workers.append(int(line.split("-> worker ")[1].split()[0]))
        if len(workers) == 2:
            break
    cells = [str(out / "cells" / "FetchReach" / m) for m in ("her", "per")]
    try:
        assert len(workers) == 2, "the grid launched two workers"
        _until(
            lambda: [runlock.holder(c) for c in cells] == workers, 120, "both workers hold their cells", grid
        )
        grid.send_signal(signal.SIGKILL)
        grid.wait(timeout=30)
        t0 = time.monotonic()
        # A thread group's leader turns zombie before its other threads have exited and closed
        # its files: the workers are gone once their locks are free too.
        _until(
            lambda: not any(map(_alive, workers)) and [runlock.holder(c) for c in cells] == [None, None],
            10,
            "the workers ended with their grid and their locks are free",
        )
        print(f"[figures] workers gone and locks free {time.monotonic() - t0:.2f} s after the grid's SIGKILL")
    finally:
        for pid in workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
