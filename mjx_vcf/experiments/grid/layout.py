"""A grid's layout on disk: its file names, what a cell's ``config.json`` hash covers, each cell's
status, the per-cell run records and the plan ``grid.json`` as the report reads it.

This is the one module that both the grid runner (:mod:`mjx_vcf.experiments.grid.runner`) and the
report (:mod:`mjx_vcf.experiments.report.report`) read a grid directory through, so "done" means the same
thing to both. It needs no JAX: a report can be rebuilt on any machine.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Mapping
from typing import Any

from mjx_vcf.config.compare import field_diff
from mjx_vcf.config.fields import fields_with_role
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.errors import UserError
from mjx_vcf.host.runlog import read_summary

GRID_FILE = "grid.json"
"""The grid's plan (spec + every cell), written by ``mjx-vcf grid``; all the report needs to start."""
CELLS_DIR = "cells"
ERROR_FILE = "grid_error.txt"
"""Written into a cell's directory when its run raised; removed once it completes."""
RUNS_FILE = "grid_runs.json"
"""Per cell: one record per invocation that trained it (host, device kind, fresh/resume, wall)."""

NOT_RUN_VLM = "not run: needs a VLM provider"
"""The status text of a cell that needs a VLM when no usable provider is configured."""
STOPPED = "stopped"
"""Outcome prefix of a cell its time limit stopped at a checkpoint (partial, not failed)."""
BUSY = "skipped: being written by"
"""Outcome prefix of a cell another live process holds (mjx_vcf.host.runlock): left to it, not failed."""

UNHASHED = fields_with_role(TrainConfig, "unhashed")
"""Fields that do not change what a cell computes: a finished cell stays finished when they change.
``devices`` only places the same computation on more GPUs (results agree to float tolerance), so a
cell may resume on a machine with another GPU count; ``threads`` only splits the mujoco backend's
env batch over CPU threads (results identical to the bit), so a cell may resume on another CPU."""


def config_hash(config: Mapping[str, Any]) -> str:
    """Hash of what a cell computes: a TrainConfig dict (or its config.json) minus bookkeeping fields."""
    body = {k: v for k, v in config.items() if k not in UNHASHED}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class CellStatus:
    status: str
    """'done', 'partial', 'pending', 'changed', 'damaged' (config.json unreadable; the report
    also calls a cell damaged whose logs fail :mod:`mjx_vcf.experiments.report.log_check`), 'failed'
    or 'not-run-needs-VLM'."""
    detail: str = ""


def read_runs(run_dir: str) -> list[dict[str, Any]]:
    """The cell's invocation records (grid_runs.json), oldest first; [] before its first run."""
    path = os.path.join(run_dir, RUNS_FILE)
    return read_json(path) if os.path.exists(path) else []


def is_failure(outcome: str) -> bool:
    """Whether an invocation record's outcome is a failure (a time-limit stop is not one)."""
    return outcome != "done" and not outcome.startswith((STOPPED, BUSY))


def read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def config_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The fields (dotted) in which two config dicts differ, ``key: old -> new``, bookkeeping fields aside."""
    return field_diff(old, new, UNHASHED)


def cell_status(run_dir: str, expected_hash: str, reason: str = "") -> CellStatus:
    """What is on disk for a cell, judged against the hash the spec now gives it."""
    if reason:
        return CellStatus("not-run-needs-VLM", reason)
    cfg_path = os.path.join(run_dir, "config.json")
    if not os.path.exists(cfg_path):
        return CellStatus("pending")
    try:
        stored_config = read_json(cfg_path)
    except (OSError, ValueError) as e:  # written atomically by the trainer: torn means damaged
        return CellStatus("damaged", f"config.json is unreadable ({e})")
    if not isinstance(stored_config, dict):
        return CellStatus(
            "damaged", f"config.json is not a run config (a JSON {type(stored_config).__name__})"
        )
    stored = config_hash(stored_config)
    if stored != expected_hash:
        return CellStatus("changed", f"stored config {stored} != spec {expected_hash}")
    if read_summary(run_dir) is not None:
        return CellStatus("done")
    if os.path.exists(os.path.join(run_dir, ERROR_FILE)):
        with open(os.path.join(run_dir, ERROR_FILE)) as f:
            first = f.readline().strip()
        return CellStatus("failed", first)
    if os.path.exists(os.path.join(run_dir, "summary.json")):  # torn or foreign: resuming rewrites it
        return CellStatus("partial", "summary.json is unreadable; rerun the grid to resume and rewrite it")
    return CellStatus("partial")


_GRID_KEYS = ("name", "envs", "methods", "seeds", "cells")
"""What the report needs of a grid.json (and a cell, below) before it reads anything else."""
_CELL_KEYS = frozenset({"dir", "config_hash", "seeds", "label", "method", "env", "horizon"})


def load_grid(out_dir: str) -> dict[str, Any]:
    path = os.path.join(out_dir, GRID_FILE)
    if not os.path.exists(path):
        raise UserError(f"{out_dir}: no {GRID_FILE} there (run `mjx-vcf grid SPEC --out {out_dir}` first)")
    rerun = f"rerun `mjx-vcf grid SPEC --out {out_dir}` to rewrite it"
    try:
        data = read_json(path)
    except (OSError, ValueError) as e:
        raise UserError(f"{path} is unreadable ({e}); {rerun}") from None
    missing = [k for k in _GRID_KEYS if not isinstance(data, dict) or k not in data]
    if missing or not all(isinstance(c, dict) and set(c) >= _CELL_KEYS for c in data["cells"]):
        what = f"no {', '.join(missing)}" if missing else "a cell lacks its fields"
        raise UserError(f"{path} is not a grid plan ({what}); {rerun}")
    return data
