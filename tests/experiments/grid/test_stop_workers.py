"""Stopping a grid's workers (``workers.stop_workers``): SIGTERM, a grace period, then SIGKILL,
and never a hang, also when the SIGTERM that stops the grid interrupted ``Popen.poll`` while it
held its internal lock (which a ``Popen.wait`` would then wait on forever)."""

from __future__ import annotations

import subprocess
import sys
import time

from mjx_vcf.experiments.grid.workers import stop_workers

IGNORES_SIGTERM = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); time.sleep(60)"


def _start(code: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def test_a_worker_that_stops_on_sigterm_and_one_that_ignores_it(capsys):
    polite = _start("import time; print('ready', flush=True); time.sleep(60)")
    stubborn = _start(IGNORES_SIGTERM)
    t0 = time.time()
    stop_workers([polite, stubborn], grace_s=1.0)
    assert time.time() - t0 < 10
    assert polite.returncode == -15 and stubborn.returncode == -9
    assert "stopped 2 running worker(s)" in capsys.readouterr().out


def test_no_hang_when_popens_lock_was_left_held():
    stubborn = _start(IGNORES_SIGTERM)
    assert stubborn._waitpid_lock.acquire(False)  # as an exception raised inside Popen.poll leaves it
    t0 = time.time()
    stop_workers([stubborn], grace_s=0.5)
    assert time.time() - t0 < 10 and stubborn.returncode == -9
