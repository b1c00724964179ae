"""``mjx-vcf grid --launcher ray`` on a real Ray cluster on this machine (no mocks of Ray): a local
Ray instance and a cluster joined through ``ray start`` train the same numbers as the local
runner; a Ray worker SIGKILLed mid-unit is retried and resumes from its checkpoint; a driver
stopped by SIGTERM cancels its tasks and a relaunch skips finished cells and resumes the rest; the
non-shared-storage mode brings every run file back whole. Without Ray, ``--launcher ray`` is one
line of error, and ``mjx-vcf --help`` imports neither Ray nor JAX."""

from __future__ import annotations

import csv
import glob
import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator

import pytest
import yaml

# Ray's usage statistics would be reported over the network: off in every Ray process the tests start.
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

from mjx_vcf.cli import main
from mjx_vcf.host import runlock
from tests.runs import TINY_GRID, TOY_ENV

ENV = TOY_ENV
"""The toy goal env: what is tested is where and how the cells run, not their physics, and its
programs stay in the persistent compilation cache the local grid fills for every Ray worker."""

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

SPEC = {
    **TINY_GRID,
    "name": "tiny_ray",
    "note": "ray launcher test grid",
    "envs": [ENV],
    "methods": ["her", "per"],
    "total_steps": 600,
}
"""test_grid.py's tiny grid (its trainer settings), 2 methods, to 600 steps: checkpoints at 200 and
400 before the summary, so a worker is caught mid-unit with time to spare."""
TIMING_KEYS = ("wall_s", "compile_s", "startup_s", "learning_curve")
"""summary.json fields that are clocks or paths, not results."""
WAIT_S = 600
"""Bound on every wait for a grid (tiny cells take ~1 min each on a shared 2-core machine)."""


def _numbers(run_dir: str) -> tuple[list[list[str]], dict]:
    """A cell's results as stored text: eval.csv's rows without the wall clock, summary.json
    without clocks and paths."""
    with open(os.path.join(run_dir, "eval.csv")) as f:
        rows = [[v for k, v in r.items() if k != "wall_s"] for r in csv.DictReader(f)]
    with open(os.path.join(run_dir, "summary.json")) as f:
        summary = {k: v for k, v in json.load(f).items() if k not in TIMING_KEYS}
    return rows, summary


def _cell(out: str, env: str, method: str) -> str:
    return os.path.join(out, "cells", env, method)


def _runs(run_dir: str) -> list[dict]:
    with open(os.path.join(run_dir, "grid_runs.json")) as f:
        return json.load(f)


def _ray_args(out: str, address: str | None, *extra: str) -> list[str]:
    """``--out OUT --launcher ray [--address A]`` and ``extra``."""
    return ["--out", out, "--launcher", "ray", *(["--address", address] if address else []), *extra]


def _assert_same_numbers(out: str, local: str, cells: list[tuple[str, str]]) -> None:
    for env, method in cells:
        assert _numbers(_cell(out, env, method)) == _numbers(_cell(local, env, method)), (env, method)


@pytest.fixture(scope="module")
def spec_path(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("ray_spec") / "tiny_ray.yaml"
    with open(path, "w") as f:
        yaml.safe_dump(SPEC, f)
    return str(path)


@pytest.fixture(scope="module")
def local_grid(spec_path, tmp_path_factory) -> str:
    """The local runner's grid for the same spec: the numbers every Ray run must reproduce."""
    out = str(tmp_path_factory.mktemp("local") / "out")
    assert main(["grid", spec_path, "--out", out, "--jobs", "2", "--quiet", "--no-report"]) == 0
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_text(path: str, text: str, proc: subprocess.Popen, timeout: float) -> None:
    end = time.time() + timeout
    while time.time() < end:
        with open(path) as f:
            if text in f.read():
                return
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    with open(path) as f:
        raise AssertionError(f"{path}: no {text!r} within {timeout} s:\n{f.read()[-3000:]}")


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """A Ray cluster on 127.0.0.1 started with ``ray start``: a head without CPUs (no unit runs on
    it) and one joined node offering two worker processes; stopped at the end (SIGTERM of the
    blocking ``ray start`` processes, which stop what they started)."""
    pytest.importorskip("ray")
    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths have a length limit
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": ROOT, "RAY_USAGE_STATS_ENABLED": "0"}
    common = ["--block", "--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
    procs: list[subprocess.Popen] = []
    try:
        for name, args in (
            ("head", ["--head", "--port", str(port), "--num-cpus", "0", "--include-dashboard", "false"]),
            ("worker", ["--address", f"127.0.0.1:{port}", "--num-cpus", "2"]),
        ):
            log = os.path.join(temp, f"{name}.log")
            with open(log, "w") as f:
                extra = ["--temp-dir", temp] if name == "head" else []
                cmd = [ray_cli, "start", *args, *extra, *common]
                procs.append(subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env))
            _wait_for_text(log, "Ray runtime started", procs[-1], 180)
        yield f"127.0.0.1:{port}"
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=90)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class Driver:
    """``mjx-vcf grid`` in a subprocess, its output read line by line (bounded waits)."""

    def __init__(self, args: list[str]):
        env = {**os.environ, "PYTHONPATH": ROOT}
        cmd = [sys.executable, "-m", "mjx_vcf.cli", "grid", *args]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self.lines: list[str] = []
        self._queue: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._queue.put(line)

    def wait_for(self, pattern: str, timeout: float = WAIT_S) -> re.Match:
        end = time.time() + timeout
        while time.time() < end:
            try:
                line = self._queue.get(timeout=1.0)
            except queue.Empty:
                if self.proc.poll() is not None and self._queue.empty():
                    break
                continue
            self.lines.append(line)
            if m := re.search(pattern, line):
                return m
        raise AssertionError(f"no line matching {pattern!r}:\n{''.join(self.lines)[-4000:]}")

    def finish(self, timeout: float = WAIT_S) -> int:
        code = self.proc.wait(timeout=timeout)
        time.sleep(0.5)
        while not self._queue.empty():
            self.lines.append(self._queue.get())
        return code

    @property
    def text(self) -> str:
        return "".join(self.lines)


def _worker_child(ray_pid: int, timeout: float = 120) -> int:
    """The grid worker process that the Ray worker ``ray_pid`` started for its unit."""
    end = time.time() + timeout
    while time.time() < end:
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    cmdline = f.read()
            except (OSError, IndexError, ValueError):
                continue
            if ppid == ray_pid and b"mjx_vcf.cli" in cmdline:
                return int(entry)
        time.sleep(0.2)
    raise AssertionError(f"Ray worker {ray_pid} started no grid worker in {timeout} s")


def _hold_at_checkpoint(run_dir: str, pid: int, timeout: float = WAIT_S) -> None:
    """Freeze the worker ``pid`` (SIGSTOP) once its cell has a complete checkpoint and no summary:
    mid-unit, however fast or slow this machine is."""
    from mjx_vcf.experiments.grid.runner import has_complete_checkpoint

    end = time.time() + timeout
    while time.time() < end:
        os.kill(pid, signal.SIGSTOP)
        if has_complete_checkpoint(run_dir) and not os.path.exists(os.path.join(run_dir, "summary.json")):
            return
        os.kill(pid, signal.SIGCONT)
        time.sleep(0.1)
    raise AssertionError(f"{run_dir}: no checkpoint within {timeout} s")


def _gone(pid: int, timeout: float = 60) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except OSError:
            return True
        time.sleep(0.2)
    return False


# -- without Ray, and the flags ---------------------------------------------------------------------


def test_launcher_ray_without_ray_is_one_line(spec_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an environment without the extra sees
    assert main(["grid", spec_path, "--out", str(tmp_path / "o"), "--launcher", "ray"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'mjx-vcf[ray]'" in err
    assert not os.path.exists(tmp_path / "o" / "cells")


def test_ray_flags_are_checked_before_anything_runs(spec_path, tmp_path, capsys):
    out = str(tmp_path / "o")
    assert main(["grid", spec_path, "--out", out, "--storage", "copy"]) == 2
    assert "--storage only apply with --launcher ray" in capsys.readouterr().err
    assert main(["grid", spec_path, "--out", out, "--launcher", "ray", "--gpus-per-unit", "1.5"]) == 2
    assert "--gpus-per-unit must be a fraction" in capsys.readouterr().err
    assert main(["grid", spec_path, "--out", out, "--launcher", "ray", "--jobs", "2"]) == 2
    assert "--jobs is the local pool's" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(out, "cells"))


def test_help_imports_neither_ray_nor_jax():
    code = (
        "import sys\nfrom mjx_vcf.cli import main\n"
        "try:\n    main(['grid', '--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('ray', 'jax') if m in sys.modules))"
    )
    env = {**os.environ, "PYTHONPATH": ROOT}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert "--launcher {local,ray}" in out.stdout and "--gpus-per-unit" in out.stdout
    assert out.stdout.strip().endswith("[]"), out.stdout[-300:]


def test_returned_files_are_written_whole_and_records_appended(tmp_path, monkeypatch):
    """The non-shared path's file transfer alone: checkpoints stay behind, the earlier records
    in grid_runs.json are kept, scratch paths are renamed, and summary.json is written last."""
    pytest.importorskip("ray")
    from mjx_vcf.experiments.grid import ray_pool
    from mjx_vcf.experiments.grid.cells import plan
    from mjx_vcf.experiments.grid.spec import spec_from_dict

    cell = plan(spec_from_dict(SPEC))[0]
    work, out = str(tmp_path / "scratch"), str(tmp_path / "out")
    src = os.path.join(work, cell.dir)
    os.makedirs(os.path.join(src, "checkpoints", "200"))
    os.makedirs(os.path.join(src, "tb"))
    contents = {
        "config.json": json.dumps({"out_dir": src}),
        "summary.json": json.dumps({"learning_curve": os.path.join(src, "learning_curve.png")}),
        "grid_runs.json": json.dumps([{"action": "fresh", "outcome": "done"}]),
        "eval.csv": "env_steps,seed\n0,42\n",
        os.path.join("tb", "events"): "x",
        os.path.join("checkpoints", "200", "state"): "never copied",
    }
    for name, text in contents.items():
        with open(os.path.join(src, name), "w") as f:
            f.write(text)
    files = ray_pool.collect_run_files(work, [cell])
    assert sorted(os.path.relpath(k, cell.dir) for k in files) == sorted(
        n for n in contents if not n.startswith("checkpoints")
    )
    dst = os.path.join(out, cell.dir)
    os.makedirs(dst)
    with open(os.path.join(dst, "grid_runs.json"), "w") as f:
        json.dump([{"action": "fresh", "outcome": "failed: earlier"}], f)
    order: list[str] = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (order.append(os.path.basename(b)), real_replace(a, b)))
    ray_pool.write_returned_files(out, [cell], files, work)
    assert order[-1] == "summary.json" and not glob.glob(os.path.join(dst, "*.tmp*"))
    assert [r["outcome"] for r in _runs(dst)] == ["failed: earlier", "done"]
    with open(os.path.join(dst, "config.json")) as f:
        assert json.load(f)["out_dir"] == dst
    with open(os.path.join(dst, "summary.json")) as f:
        assert json.load(f)["learning_curve"] == os.path.join(dst, "learning_curve.png")
    assert not os.path.exists(os.path.join(dst, "checkpoints"))
    with open(os.path.join(dst, "tb", "events")) as f:
        assert f.read() == "x"


# -- on a real Ray cluster --------------------------------------------------------------------------


@pytest.mark.slow
def test_local_ray_instance_reproduces_the_local_runner(spec_path, local_grid, tmp_path, capsys):
    """ray.init(num_cpus=2) in this process, 2 methods: every cell's eval.csv numbers and
    summary equal the local runner's, with the same grid_runs.json records, and the report builds."""
    ray = pytest.importorskip("ray")

    out = str(tmp_path / "ray")
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths have a length limit
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=temp, _node_ip_address="127.0.0.1")
    try:
        assert main(["grid", spec_path, "--out", out, "--launcher", "ray", "--no-report"]) == 0
    finally:
        ray.shutdown()
    text = capsys.readouterr().out
    assert "storage: shared (1 of 1 node(s) see" in text and text.count("-> ray task on ") == 2
    cells = [(e, m) for e in SPEC["envs"] for m in SPEC["methods"]]
    _assert_same_numbers(out, local_grid, cells)
    for env, method in cells:
        assert [r["outcome"] for r in _runs(_cell(out, env, method))] == ["done"]
        assert f"{env}/{method}" in text and re.search(rf"{env}/{method} +\| done +\| \S+ \| 0\n", text)
    assert main(["report", out]) == 0
    assert os.path.exists(os.path.join(out, "RESULTS.md"))


@pytest.mark.slow
def test_non_shared_storage_brings_every_file_back(spec_path, local_grid, cluster, tmp_path, capsys):
    """--storage copy on the ray-start cluster: the units train in the node's scratch folder and
    return their run files; every file the local runner wrote is there, whole, with its numbers,
    and no checkpoint crossed over."""
    out, scratch = str(tmp_path / "copy"), str(tmp_path / "scratch")
    args = _ray_args(out, cluster, "--storage", "copy", "--scratch", scratch)
    assert main(["grid", spec_path, *args, "--only", f"env={ENV}", "--no-report"]) == 0
    text = capsys.readouterr().out
    assert "storage: copy (forced;" in text and "storage copy" in text
    cells = [(ENV, "her"), (ENV, "per")]
    _assert_same_numbers(out, local_grid, cells)
    for env, method in cells:
        run_dir, local_dir = _cell(out, env, method), _cell(local_grid, env, method)
        expected = set(os.listdir(local_dir)) - {"checkpoints", runlock.LOCK_FILE} | {"grid_worker.log"}
        assert set(os.listdir(run_dir)) == expected, (env, method)
        for name in ("config.json", "summary.json", "grid_runs.json"):
            with open(os.path.join(run_dir, name)) as f:
                text_json = f.read()
            json.loads(text_json)
            assert scratch not in text_json, name  # paths name the results folder, not the scratch
        with open(os.path.join(run_dir, "metrics.jsonl")) as f:
            assert all(json.loads(line) for line in f)
        assert [r["outcome"] for r in _runs(run_dir)] == ["done"]
    # Each unit's scratch run is removed once its files are back.
    assert glob.glob(os.path.join(scratch, "*", "units", "*")) == []
    # Done cells are skipped by the next invocation, whichever storage it uses.
    assert main(["grid", spec_path, *args, "--only", f"env={ENV}", "--no-report"]) == 0
    assert "0 to train, 2 done" in capsys.readouterr().out


@pytest.mark.slow
def test_a_killed_ray_worker_is_retried_and_resumes(spec_path, local_grid, cluster, tmp_path):
    """SIGKILL of the Ray worker running a unit, after the unit's first checkpoint: its grid worker
    dies with it, the driver submits the unit again, the retry resumes from the checkpoint, the
    final numbers equal an uninterrupted run's and the status table shows the retry."""
    out = str(tmp_path / "kill")
    run_dir = _cell(out, ENV, "her")
    only = ["--only", f"env={ENV},method=her"]
    driver = Driver([spec_path, *_ray_args(out, cluster, "--no-report", *only)])
    ray_pid = int(driver.wait_for(rf"{ENV} +her .*-> ray task on .* pid (\d+), attempt 1").group(1))
    child = _worker_child(ray_pid)
    _hold_at_checkpoint(run_dir, child)
    os.kill(ray_pid, signal.SIGKILL)
    assert _gone(child), "the grid worker outlived its Ray worker"
    driver.wait_for(rf"{ENV}/her: WorkerCrashedError on .*; retry 1/3")
    assert driver.finish() == 0, driver.text
    assert re.search(rf"{ENV}/her +\| done +\| \S+ \| 1 \(WorkerCrashedError\)", driver.text), driver.text
    _assert_same_numbers(out, local_grid, [(ENV, "her")])
    runs = _runs(run_dir)
    assert [(r["action"], r["outcome"]) for r in runs] == [("resume", "done")]


@pytest.mark.slow
def test_an_interrupted_driver_cancels_and_a_relaunch_resumes(
    spec_path, local_grid, cluster, tmp_path, capsys
):
    """SIGTERM of the driver while the her cell is done and the per cell is mid-unit: the task
    is cancelled and its worker stopped; the relaunch skips her and resumes per from its
    checkpoint, with the local runner's numbers for both."""
    out = str(tmp_path / "interrupt")
    args = _ray_args(out, cluster, "--only", f"env={ENV}", "--no-report")
    driver = Driver([spec_path, *args])
    ray_pid = int(driver.wait_for(rf"{ENV} +per .*-> ray task on .* pid (\d+)").group(1))
    child = _worker_child(ray_pid)
    _hold_at_checkpoint(_cell(out, ENV, "per"), child)
    driver.wait_for(rf"{ENV}/her: done")
    driver.proc.send_signal(signal.SIGTERM)
    assert driver.finish(timeout=120) != 0
    assert "cancelled 1 unit(s); run the same command again to resume them" in driver.text, driver.text
    assert _gone(child), "the cancelled unit's worker kept running"
    assert main(["grid", spec_path, *args]) == 0
    text = capsys.readouterr().out
    assert "1 to train, 1 done" in text and text.count("-> ray task on ") == 1
    _assert_same_numbers(out, local_grid, [(ENV, "her"), (ENV, "per")])
    assert [r["action"] for r in _runs(_cell(out, ENV, "her"))] == ["fresh"]
    assert [(r["action"], r["outcome"]) for r in _runs(_cell(out, ENV, "per"))] == [("resume", "done")]
