"""Orbax checkpoints of the whole training state (learners, replay buffers, RNG, counters).

Writes are synchronous (the next training chunk donates the arrays being saved) and atomic: orbax
writes into a temporary directory and renames it when complete, and marks finished checkpoints
with ``commit_success.txt``. :func:`restore_latest` walks back from the newest step and skips any
directory that is partial or unreadable, saying so, so a kill during a write costs at most one
checkpoint interval.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Any

import jax
import orbax.checkpoint as ocp

CHECKPOINT_DIR = "checkpoints"


class NoCheckpointError(RuntimeError):
    """The run directory holds no readable checkpoint."""


def _manager(run_dir: str, keep: int) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(run_dir, CHECKPOINT_DIR)),
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False, create=True),
    )


def save(run_dir: str, step: int, tree: Any, meta: dict[str, Any], keep: int = 2) -> str:
    """Save ``tree`` as checkpoint ``step`` with JSON metadata beside it; returns its path."""
    mngr = _manager(run_dir, keep)
    mngr.save(step, args=ocp.args.StandardSave(tree), force=True)
    mngr.wait_until_finished()
    path = os.path.join(run_dir, CHECKPOINT_DIR, str(step))
    with open(os.path.join(path, "meta.json.tmp"), "w") as f:
        json.dump(meta, f)
    os.replace(os.path.join(path, "meta.json.tmp"), os.path.join(path, "meta.json"))
    mngr.close()
    return path


def _complete(path: str) -> bool:
    return os.path.exists(os.path.join(path, "commit_success.txt")) and os.path.exists(
        os.path.join(path, "meta.json")
    )


def steps(run_dir: str) -> list[int]:
    root = os.path.join(run_dir, CHECKPOINT_DIR)
    if not os.path.isdir(root):
        return []
    return sorted(int(n) for n in os.listdir(root) if n.isdigit())


def restore_latest(run_dir: str, abstract_tree: Any) -> tuple[int, Any, dict[str, Any]]:
    """(step, tree, meta) of the newest complete, readable checkpoint."""
    candidates = steps(run_dir)
    if not candidates:
        raise NoCheckpointError(f"no checkpoint in {os.path.join(run_dir, CHECKPOINT_DIR)}")
    mngr = _manager(run_dir, keep=max(2, len(candidates)))
    try:
        for step in reversed(candidates):
            path = os.path.join(run_dir, CHECKPOINT_DIR, str(step))
            if not _complete(path):
                print(
                    f"[checkpoint] skipping step {step}: incomplete (no commit marker or meta.json)",
                    file=sys.stderr,
                )
                continue
            try:
                tree = mngr.restore(step, args=ocp.args.StandardRestore(abstract_tree))
                with open(os.path.join(path, "meta.json")) as f:
                    meta = json.load(f)
            except Exception as e:  # corrupt files: fall back to the previous checkpoint
                print(
                    f"[checkpoint] skipping step {step}: unreadable ({type(e).__name__}: {e})",
                    file=sys.stderr,
                )
                continue
            return step, tree, meta
    finally:
        mngr.close()
    raise NoCheckpointError(f"no readable checkpoint among steps {candidates} in {run_dir}")


def abstract(tree: Any) -> Any:
    """Shape/dtype skeleton of a pytree, for restoring into."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)
