"""Helpers shared by the reliability tests and ``benchmarks/soak.py`` (no pytest needed): child
processes running the real CLI, and readers for what a run leaves on disk."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from mjx_vcf.config.train import TrainConfig

ROOT = Path(__file__).resolve().parents[2]


def child_env(platform: str | None = "cpu", **extra: str) -> dict[str, str]:
    """Environment of a child ``python -m mjx_vcf...``: JAX on ``platform`` (None: whatever the
    machine has), this checkout first on the path, no inherited fault or API-key variables unless
    given in ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in ("MJX_VCF_FAULT", "ANTHROPIC_API_KEY")}
    if platform is not None:
        env["JAX_PLATFORMS"] = platform
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


FAST_COMPILE = {
    "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()
}
"""Child env for CPU runs that are compared only with each other: LLVM at -O1, as in the test
processes (tests/conftest.py). It changes float results in the last bits, so a run and its
reference must both use it (or both not). Not -O0: there a fault plan's extra ops (MJX_VCF_FAULT,
even one that never fires) changed the rounding of a FetchReach run's losses by round 4 (2-core
CPU, 2026-12-24), so a faulted launch no longer reproduced its reference; -O1 and XLA's default
reproduce it bit for bit."""


def write_run_config(run_dir: Path, config: TrainConfig) -> None:
    """A run directory holding only ``config.json``: ``--resume`` starts it from step 0."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(config.to_json())


class Launch:
    """One ``python -m mjx_vcf train --resume RUN_DIR`` child, with its output captured to files."""

    def __init__(self, run_dir: Path, tag: str, platform: str | None = "cpu", **env: str):
        self.run_dir = run_dir
        self.out = run_dir.parent / f"{run_dir.name}.{tag}.out"
        self.err = run_dir.parent / f"{run_dir.name}.{tag}.err"
        cmd = [sys.executable, "-m", "mjx_vcf", "train", "--resume", str(run_dir)]
        self.started = time.time()
        # cwd: the run's parent, since MuJoCo writes MUJOCO_LOG.TXT into the cwd on unstable physics.
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen(
                cmd, stdout=out, stderr=err, env=child_env(platform, **env), cwd=run_dir.parent
            )

    def wait(self, timeout: float = 240) -> int:
        return self.proc.wait(timeout=timeout)

    def kill_when(self, ready: Callable[[], bool], delay_s: float, timeout: float = 240) -> bool:
        """SIGKILL ``delay_s`` after ``ready()`` first holds; False if the child exited first."""
        deadline = time.monotonic() + timeout
        while not ready():
            if self.proc.poll() is not None:
                return False
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.run_dir}: child never got ready")
            time.sleep(0.02)
        time.sleep(delay_s)
        if self.proc.poll() is not None:
            return False
        self.proc.kill()
        self.proc.wait(timeout=30)
        return True

    @property
    def stdout(self) -> str:
        return self.out.read_text()

    @property
    def stderr(self) -> str:
        return self.err.read_text()


def rows(run_dir: str | Path, kind: str) -> list[dict]:
    """Records of one kind from ``metrics.jsonl`` (torn last lines of a killed run skipped)."""
    path = Path(run_dir) / "metrics.jsonl"
    out = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if record.get("kind") == kind:
                out.append(record)
    return out


def last_logged_step(run_dir: str | Path, since: float = 0.0) -> int:
    """Env step of the newest training record written after ``since`` (a ``time.time()``; 0
    when there is none)."""
    return max((r["env_steps"] for r in rows(run_dir, "train") if r["time"] >= since), default=0)


def comparable(run_dir: str | Path) -> list[tuple]:
    """Every logged number that must match between an interrupted and an uninterrupted run."""
    skip = {"time", "wall_s", "chunk_seconds", "sps"}
    out = []
    for kind in ("train", "eval"):
        for r in rows(run_dir, kind):
            out.append(tuple(sorted((k, json.dumps(v)) for k, v in r.items() if k not in skip)))
    return out


def resumed_at(launch: Launch) -> int:
    """Env step a launch resumed from (0 when it started from scratch)."""
    m = re.search(r"resumed .* at round \d+ \(([\d,]+) env steps/seed\)", launch.stdout)
    return int(m.group(1).replace(",", "")) if m else 0


def assert_one_line_user_error(argv: list[str], message: str, capsys, limit_s: float) -> None:
    """``mjx-vcf argv`` fails as the CLI promises for a user's mistake: exit 2, nothing on stdout,
    exactly one ``mjx-vcf: error:`` line naming ``message``, within ``limit_s`` (before anything
    is built or compiled)."""
    import time

    from mjx_vcf.cli import main

    t0 = time.perf_counter()
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors exit from parse_args
        rc = e.code
    elapsed = time.perf_counter() - t0
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2 and out == "", (rc, out, err)
    assert len(lines) == 1 and lines[0].startswith("mjx-vcf: error: "), err
    assert message in lines[0], lines[0]
    assert elapsed < limit_s, f"{argv}: {elapsed:.2f}s (must fail before anything is built or compiled)"
