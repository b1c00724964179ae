"""The happy path and the recovery path each print only their own lines: a restore into
checkpoints whose arrays do not fit the run (a shape mismatch: orbax's read coroutines used to
re-raise ~1,900 lines of tracebacks through ``sys.unraisablehook``), and TensorBoard logging of a
record with NaN rates (a warning per NaN, 21 per VLM run)."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

from mjx_vcf.host.runlog import RunLogger
from tests.reliability.harness import child_env

CHILD_MISMATCH = """
import sys
import jax.numpy as jnp
from mjx_vcf.host import checkpoint
run = sys.argv[1]
tree = {f"w{i}": jnp.arange(1000.0) + i for i in range(200)}
for step in (2, 4):
    checkpoint.save(run, step, tree, {"env_steps": step * 100}, keep=2)
other = {f"w{i}": jnp.zeros(2000) for i in range(200)}
print("--- restore", file=sys.stderr, flush=True)
try:
    checkpoint.restore_latest(run, checkpoint.abstract(other))
except (checkpoint.NoCheckpointError, checkpoint.UnprovenDamage) as e:
    print(f"--- refused: {type(e).__name__}", file=sys.stderr, flush=True)
import gc; gc.collect()
"""


def test_a_restore_into_mismatched_shapes_prints_only_its_lines(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", CHILD_MISMATCH, str(tmp_path / "run")],
        env=child_env(),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    after = proc.stderr.split("--- restore\n", 1)[1].splitlines()
    # the arrays match their checksums, so the newest is kept and the restore refused: its one line
    assert after == ["--- refused: UnprovenDamage"], f"{len(after)} lines:\n" + "\n".join(after[:40])
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr


class _Recorder:
    """Stands in for the TensorBoard writer: the scalars it was handed."""

    def __init__(self) -> None:
        self.tags: dict[str, float] = {}

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        self.tags[tag] = value

    def close(self) -> None:
        pass


def test_nan_rates_reach_no_tensorboard_warning(tmp_path: Path, caplog, capfd) -> None:
    caplog.set_level(logging.WARNING)
    values = {
        "vlm_parse_rate": float("nan"),
        "vlm_latency": float("inf"),
        "success_rate": np.array([np.nan, 0.5]),
        "loss": 0.25,
        "note": "text",
    }
    log = RunLogger(str(tmp_path), seeds=(1, 2), tensorboard=True, progress=False)
    assert log._tb is not None  # a real tensorboardX writer
    log.write("train", 100, **values)
    log.close()
    assert "NaN or Inf" not in caplog.text + "".join(capfd.readouterr())
    recorder = _Recorder()
    log._tb = recorder
    log.write("train", 200, **values)
    # finite values are all kept; the NaN seed and its NaN mean are left out (they stay in the JSONL)
    assert recorder.tags == {"train/loss": 0.25, "train/success_rate/seed2": 0.5}
    assert '"vlm_parse_rate": "nan"' in (tmp_path / "metrics.jsonl").read_text()
