"""Run logging: JSONL of every record, CSV of evaluations, TensorBoard events, progress line, plot.

The host loop hands over plain dicts of numbers; nothing here touches JAX.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

LOG_FILES = ("metrics.jsonl", "eval.csv", "summary.json", "learning_curve.png")
"""The files a run's logging writes into its directory (besides ``config.json``, its checkpoints
and ``tb/``); :func:`clear_logs` removes exactly these, never a file the trainer did not write."""
TB_DIR = "tb"


def clear_logs(run_dir: str) -> None:
    """Start a run directory's logs afresh: appending to an earlier attempt's logs would mix two
    runs' records (duplicate evaluation steps)."""
    for name in LOG_FILES:
        path = os.path.join(run_dir, name)
        if os.path.exists(path):
            os.remove(path)
    if os.path.isdir(os.path.join(run_dir, TB_DIR)):
        shutil.rmtree(os.path.join(run_dir, TB_DIR))


def _tmp_path(path: str) -> str:
    """A temporary name beside ``path`` that keeps its extension (matplotlib picks the format from
    it) and is unique to this process (grid shards may write the same file at once)."""
    base, ext = os.path.splitext(path)
    return f"{base}.tmp{os.getpid()}{ext}"


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """Yield a temporary path to write ``path``'s new content to; it replaces ``path`` in one
    rename when the block succeeds (and is removed when it fails). A kill mid-write thus leaves the
    previous file or none, never a torn one that a reader would take for a finished file (the
    grid counts a cell with a ``summary.json`` as done)."""
    tmp = _tmp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text_atomic(path: str, text: str, newline: str | None = None) -> None:
    """Write ``path`` whole or not at all (see :func:`atomic_path`), flushed to disk first."""
    with atomic_path(path) as tmp, open(tmp, "w", newline=newline) as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def write_json_atomic(path: str, data: Any) -> None:
    """``data`` as indented JSON at ``path``, whole or not at all."""
    write_text_atomic(path, json.dumps(data, indent=2))


def read_summary(run_dir: str) -> dict[str, Any] | None:
    """A run's ``summary.json`` if it is a finished run's summary; None when it is missing or
    unreadable (torn, not an object, or without its step count), so a damaged file never counts
    as a finished run."""
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("env_steps_per_seed"), int):
        return None
    return data


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else str(f)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


class RunLogger:
    """Appends records to ``metrics.jsonl`` (kind = 'train' | 'eval' | 'event') and ``eval.csv``."""

    def __init__(self, run_dir: str, seeds: Sequence[int], tensorboard: bool = True, progress: bool = True):
        self.run_dir = run_dir
        self.seeds = list(seeds)
        self.progress = progress
        os.makedirs(run_dir, exist_ok=True)
        self.jsonl_path = os.path.join(run_dir, "metrics.jsonl")
        self.csv_path = os.path.join(run_dir, "eval.csv")
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(os.path.join(run_dir, TB_DIR))
            except ImportError:  # pragma: no cover - optional
                self._tb = None
        self._t0 = time.time()

    # -- resume support -------------------------------------------------------------------------
    def truncate_after(self, env_steps: int) -> None:
        """Drop records past ``env_steps`` (work lost after the last checkpoint is redone), and any
        line a kill left half-written. Both files are replaced atomically (a kill during the
        rewrite leaves the old file)."""
        if os.path.exists(self.jsonl_path):
            with open(self.jsonl_path) as f:
                rows = [r for r in map(json_or_none, f) if r is not None]
            keep = [r for r in rows if r.get("env_steps", 0) <= env_steps]
            with open(self.jsonl_path + ".tmp", "w") as f:
                for r in keep:
                    f.write(json.dumps(r) + "\n")
            os.replace(self.jsonl_path + ".tmp", self.jsonl_path)
        if os.path.exists(self.csv_path):
            with open(self.csv_path) as f:
                rows = [r for r in csv.DictReader(f) if None not in r.values() and None not in r]
            keep = [r for r in rows if _float_or_inf(r["env_steps"]) <= env_steps]
            self._write_csv(keep, mode="w", path=self.csv_path + ".tmp")
            os.replace(self.csv_path + ".tmp", self.csv_path)

    def _write_csv(self, rows: list[dict[str, Any]], mode: str, path: str | None = None) -> None:
        fields = ["env_steps", "seed", "success_rate", "mean_return", "wall_s"]
        path = path or self.csv_path
        new = mode == "w" or not os.path.exists(path)
        with open(path, mode, newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            if new:
                w.writeheader()
            for r in rows:
                w.writerow({k: r[k] for k in fields})

    # -- records --------------------------------------------------------------------------------
    def write(self, kind: str, env_steps: int, **values: Any) -> None:
        record = {"kind": kind, "env_steps": int(env_steps), "time": time.time(), **_jsonable(values)}
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self._tb is not None:
            for tag, v in _tb_scalars(kind, values, self.seeds):
                self._tb.add_scalar(tag, v, env_steps)

    def eval(self, env_steps: int, success: np.ndarray, returns: np.ndarray, wall_s: float) -> None:
        self.write("eval", env_steps, success_rate=success, mean_return=returns, wall_s=wall_s)
        rows = [
            {
                "env_steps": env_steps,
                "seed": s,
                "success_rate": float(v),
                "mean_return": float(r),
                "wall_s": round(wall_s, 3),
            }
            for s, v, r in zip(self.seeds, success, returns, strict=True)
        ]
        self._write_csv(rows, mode="a")

    def line(
        self, env_steps: int, total_steps: int, sps: float, success: np.ndarray | None, extra: str = ""
    ) -> None:
        """``env_steps``/``total_steps`` are per seed; ``sps`` is over all seeds (what the machine does)."""
        if not self.progress:
            return
        frac = min(1.0, env_steps / max(total_steps, 1))
        width = 24
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        per_seed_sps = sps / max(len(self.seeds), 1)
        eta = (total_steps - env_steps) / per_seed_sps if sps > 0 else float("nan")
        succ = (
            "n/a" if success is None else f"{np.mean(success):.2f} [{' '.join(f'{v:.2f}' for v in success)}]"
        )
        msg = (
            f"[{bar}] {env_steps:>9,d}/{total_steps:,d} steps/seed | {sps:,.0f} env-steps/s (all seeds) | "
            f"success {succ} | elapsed {format_seconds(time.time() - self._t0)} | eta {format_seconds(eta)}"
        )
        print(msg + (f" | {extra}" if extra else ""), file=sys.stdout, flush=True)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def _tb_scalars(kind: str, values: dict[str, Any], seeds: Sequence[int]) -> Iterator[tuple[str, float]]:
    """(tag, value) of every finite number of a record, per seed and their mean for per-seed
    arrays. Non-finite ones are left out: they are in metrics.jsonl, and TensorBoard would only
    warn about each (a VLM run's rates are NaN until its first answer: 21 warnings per run)."""
    for key, value in values.items():
        if not _is_numeric(value):
            continue
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            points = [(f"{kind}/{key}", float(arr))]
        elif arr.ndim == 1 and arr.shape[0] == len(seeds):
            points = [(f"{kind}/{key}/seed{s}", float(v)) for s, v in zip(seeds, arr, strict=True)]
            points.append((f"{kind}/{key}/mean", float(arr.mean())))
        else:
            continue
        yield from ((tag, v) for tag, v in points if math.isfinite(v))


def json_or_none(line: str) -> dict[str, Any] | None:
    """A JSONL record, or None for a blank or half-written (killed mid-write) line."""
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        return None
    return record if isinstance(record, dict) else None


def _float_or_inf(value: str) -> float:
    try:
        return float(value)
    except ValueError:
        return math.inf


def _is_numeric(value: Any) -> bool:
    try:
        np.asarray(value, dtype=np.float64)
        return True
    except (TypeError, ValueError):
        return False


def process_started() -> float:
    """``time.time()`` at which this process started (Linux: from /proc, exact to a clock tick;
    elsewhere: when this module was first imported, which for the CLI is within a second of it)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
        with open("/proc/stat") as f:
            boot = next(float(line.split()[1]) for line in f if line.startswith("btime "))
        return boot + float(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: starttime, in ticks
    except (OSError, ValueError, IndexError, StopIteration):
        return _IMPORTED


_IMPORTED = time.time()


def format_seconds(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def metrics_rows(run_dir: str) -> Iterator[dict[str, Any]]:
    """The rows of a run's metrics.jsonl, skipping a torn last line (a run killed mid-write)."""
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            r = json_or_none(line)
            if r is not None:
                yield r


def read_evals(run_dir: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(env_steps [K], success [K, seeds], seeds) from a run's metrics.jsonl."""
    steps, succ, seeds = [], [], []
    for r in metrics_rows(run_dir):
        if r.get("kind") == "eval":
            steps.append(r["env_steps"])
            succ.append(r["success_rate"])
        elif r.get("kind") == "event" and r.get("event") == "start":
            seeds = r.get("seeds", seeds)
    return np.asarray(steps), np.asarray(succ, dtype=np.float64), seeds


def read_train(run_dir: str, keys: tuple[str, ...]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(env_steps [K], {key: [K, seeds]}) of the run's training rows that carry every key (each
    row's values are that chunk's per-round means)."""
    steps, values = [], {k: [] for k in keys}
    for r in metrics_rows(run_dir):
        if r.get("kind") != "train" or any(k not in r for k in keys):
            continue
        steps.append(r["env_steps"])
        for k in keys:
            values[k].append(r[k])
    return np.asarray(steps), {k: np.asarray(v, dtype=np.float64) for k, v in values.items()}


def plot_learning_curve(run_dir: str, title: str, out_path: str | None = None) -> str:
    """Success rate vs env steps: each seed thin, mean bold with a +-SE band. Returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, succ, seeds = read_evals(run_dir)
    out_path = out_path or os.path.join(run_dir, "learning_curve.png")
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    if len(steps):
        for i in range(succ.shape[1]):
            label = f"seed {seeds[i]}" if i < len(seeds) else f"seed {i}"
            ax.plot(steps, succ[:, i], lw=0.8, alpha=0.6, label=label)
        mean = succ.mean(axis=1)
        se = succ.std(axis=1, ddof=1) / np.sqrt(succ.shape[1]) if succ.shape[1] > 1 else np.zeros_like(mean)
        ax.plot(steps, mean, color="k", lw=2, label="mean")
        ax.fill_between(steps, mean - se, mean + se, color="k", alpha=0.15, label="±SE")
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel("eval success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return out_path
