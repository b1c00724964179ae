"""The one useful line is not buried: a checkpoint fallback without orbax's
event-loop tracebacks, probe renderers closed explicitly, Ctrl-C as one line with the resume
command, and a replaced checkpoint described by what was found in it."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import pytest

from mjx_vcf.host import checkpoint
from tests.reliability.harness import child_env
from tests.reliability.test_run_dir import TINY_TRAIN
from tests.reliability.test_vlm_auth import KEY, ErrorServer

# Many leaves: a failed restore leaves one orphaned read per leaf, each of which used to print
# a traceback ('Event loop is closed', 'Future exception was never retrieved').
CHILD_FALLBACK = """
import sys, pathlib
import jax.numpy as jnp
from mjx_vcf.host import checkpoint
run = sys.argv[1]
tree = {f"w{i}": jnp.arange(1000.0) + i for i in range(200)}
for step in (2, 4):
    checkpoint.save(run, step, tree, {"env_steps": step * 100}, keep=2)
for p in (pathlib.Path(run) / "checkpoints" / "4").rglob("d/*"):
    if p.is_file():
        with open(p, "r+b") as f:
            f.truncate(p.stat().st_size // 2)
print("--- restore", file=sys.stderr, flush=True)
step, _, _ = checkpoint.restore_latest(run, checkpoint.abstract(tree))
print(f"--- restored {step}", file=sys.stderr, flush=True)
"""


def test_checkpoint_fallback_prints_only_its_own_lines(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", CHILD_FALLBACK, str(tmp_path / "run")],
        env=child_env(),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    after = proc.stderr.split("--- restore\n", 1)[1].splitlines()
    assert len(after) == 3, "\n".join(after[:40])  # skipping 4, restored 2, the child's own line
    assert after[0].startswith("[checkpoint] skipping step 4 (") and "differ from their checksums" in after[0]
    assert after[1] == "[checkpoint] restored step 2, the newest usable checkpoint"
    assert "Traceback" not in proc.stderr and "Event loop is closed" not in proc.stderr


def test_replacing_a_corrupt_checkpoint_says_what_was_found(tmp_path: Path, capfd) -> None:
    run = str(tmp_path / "run")
    tree = {"w": jnp.arange(1000.0), "n": jnp.int32(7)}
    for step in (2, 4):
        checkpoint.save(run, step, tree, {"env_steps": step * 100}, keep=2)
    data = max(
        (p for p in (Path(run) / "checkpoints" / "4").rglob("d/*") if p.is_file()),
        key=lambda p: p.stat().st_size,
    )
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    capfd.readouterr()
    assert checkpoint.restore_latest(run, checkpoint.abstract(tree))[0] == 2
    why = re.search(r"skipping step 4 \(.*?\): (.*)$", capfd.readouterr().err, re.M)
    assert why is not None and why.group(1).startswith(("corrupt", "unreadable"))
    checkpoint.save(run, 4, tree, {"env_steps": 400}, keep=2)
    err = capfd.readouterr().err
    assert f"[checkpoint] replacing step 4, which held: {why.group(1)}" in err, err
    assert "interrupted" not in err  # it was damaged, not left by an interrupted save


def test_ctrl_c_in_train_is_one_line_with_the_resume_command(tmp_path: Path, capsys, monkeypatch) -> None:
    from mjx_vcf.cli import main

    def interrupted_once_started(self, *args, **kwargs):
        Path(self.run_dir).mkdir(parents=True, exist_ok=True)  # what run() does first
        Path(self.run_dir, "config.json").write_text(self.config.to_json())
        raise KeyboardInterrupt

    monkeypatch.setattr("mjx_vcf.host.trainer.Trainer.run", interrupted_once_started)
    run_dir = str(tmp_path / "my run")
    assert main([*TINY_TRAIN, "--out", run_dir]) == 130
    resume = f"mjx-vcf train --resume {shlex.quote(run_dir)}"
    assert capsys.readouterr().err.splitlines() == [
        f"mjx-vcf: interrupted; continue from its last checkpoint with: {resume}"
    ]
    assert main(["train", "--resume", run_dir]) == 130  # a resumed run is interrupted the same way
    assert capsys.readouterr().err.splitlines()[-1].endswith(resume)

    def interrupted_while_building(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("mjx_vcf.host.trainer.Trainer.__init__", interrupted_while_building)
    fresh = str(tmp_path / "fresh")
    assert main([*TINY_TRAIN, "--out", fresh]) == 130
    assert capsys.readouterr().err.splitlines() == [
        f"mjx-vcf: interrupted; nothing was written to {fresh} yet: run the same command again"
    ]


@pytest.fixture
def renderers(monkeypatch: pytest.MonkeyPatch) -> list:
    """Every envs.render.Renderer built, with whether it was closed."""
    import envs.render

    made: list = []

    class Counting(envs.render.Renderer):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.closed = False
            made.append(self)

        def close(self) -> None:
            self.closed = True
            super().close()

    monkeypatch.setattr(envs.render, "Renderer", Counting)
    return made


def test_probe_closes_every_renderer_it_opened(renderers, tmp_path: Path, capsys, monkeypatch) -> None:
    """Closed by the probe itself, so ``mujoco.Renderer.__del__`` has nothing left to do at exit
    (where it used to fail with EGL tracebacks). Both renderers: the probe's keyframe files and
    the VLM provider's query images (the provider answers 400 here)."""
    from mjx_vcf.cli import main

    monkeypatch.setenv("ANTHROPIC_API_KEY", KEY)
    server = ErrorServer(400, None)  # not retried: a counted failure, at once
    try:
        argv = ["vlm", "probe", "--provider", "anthropic", "--base-url", server.url, "--episodes", "1"]
        assert main([*argv, "--out", str(tmp_path / "p"), "--env", "FetchReach"]) == 0
    finally:
        server.close()
    assert len(renderers) == 2 and all(r.closed for r in renderers), [r.closed for r in renderers]
