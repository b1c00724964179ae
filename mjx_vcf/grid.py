"""The experiment grid (issue 7): one YAML file -> every (method, env) cell -> one Trainer run each.

The paper's results are a grid of (method, env) cells, three seeds each, trained at stated
horizons. Run by hand, such a grid loses track of which cells finished, which were cut off and
which were never run because they need a VLM. Here each cell owns a run directory whose
``config.json`` hash says exactly what it trained, so ``mjx-vcf grid SPEC --out DIR`` can simply be
repeated (or split into time-limited calls, or sharded over machines) until the grid is complete:

* a cell with ``summary.json`` and a matching config hash is done and skipped;
* a cell with a matching ``config.json`` but no summary was interrupted and resumes from its newest
  complete checkpoint (or restarts cleanly when none was written);
* a cell whose stored config differs from the spec is refused, before anything trains, with the
  differing fields named: results are never silently mixed across configurations;
* a cell that needs a VLM runs only when a usable provider is configured; otherwise it is recorded
  as "not run: needs a VLM provider", never filled with a stand-in. An explicitly configured
  stand-in provider ('geometric', 'oracle') runs, labelled ``method [provider=name]``.

The seeds of a cell train together in one program (vmap), so a cell is one ``Trainer.run``.
Statistics, figures and RESULTS.md come from :mod:`mjx_vcf.report`, from stored numbers only;
it shares this module's status helpers, so "done" means the same thing to both.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import yaml

from mjx_vcf.config import ConfigError
from mjx_vcf.errors import UserError, check_output_dir, parse_set
from mjx_vcf.runlog import clear_logs, format_seconds, read_summary, write_json_atomic, write_text_atomic

GRID_FILE = "grid.json"
"""The grid's plan (spec + every cell), written by ``mjx-vcf grid``; all the report needs to start."""
CELLS_DIR = "cells"
ERROR_FILE = "grid_error.txt"
"""Written into a cell's directory when its run raised; removed once it completes."""
RUNS_FILE = "grid_runs.json"
"""Per cell: one record per invocation that trained it (host, device kind, fresh/resume, wall)."""

NOT_RUN_VLM = "not run: needs a VLM provider"
STAND_IN_PROVIDERS = ("geometric", "oracle")
"""Offline rules in the VLM slot: they may run when asked for explicitly, never as a VLM result."""

# Fields that do not change what a cell computes: a finished cell stays finished when they change.
# `devices` only places the same computation on more GPUs (results agree to float tolerance), so a
# cell may resume on a machine with another GPU count. `threads` only splits the mujoco backend's
# env batch over CPU threads (results identical to the bit), so a cell may resume on another CPU.
_UNHASHED = ("out_dir", "progress", "tensorboard", "keep_checkpoints", "devices", "threads")

_SPEC_KEYS = {
    "name": "grid name (default: the YAML file's stem)",
    "description": "one paragraph, copied into RESULTS.md",
    "note": "a banner for RESULTS.md and the figures (e.g. 'CPU smoke run, not paper numbers')",
    "envs": "list of Fetch tasks",
    "methods": "list of method presets (mjx_vcf.config.METHODS)",
    "seeds": "seeds of every cell (default 42, 123, 999)",
    "total_steps": "default horizon: env steps per seed for every method (default 500k)",
    "horizons": "per-method horizon overrides: {method: steps} or {method: {env|default: steps}}",
    "num_envs": "parallel envs per seed",
    "backend": "auto | mjx | warp | mujoco",
    "overrides": "trainer overrides for every cell (dotted keys or nested maps)",
    "method_overrides": "{method: overrides} applied after 'overrides'",
    "vlm": "vlm.* settings applied to the cells that need a VLM (provider, model, base_url, ...)",
    "reference": "paper reference numbers (default: paper_reference.yaml beside the spec)",
    "table1": "{probe_dirs: [...], contrast: [ROW_A, ROW_B]} for the Table-1 report",
}


# ------------------------------------------------------------------------------------------------
# The spec
# ------------------------------------------------------------------------------------------------


def parse_steps(value: Any, name: str) -> int:
    """An env-step count from YAML: ``500000``, ``500_000``, ``"500k"``, ``"1M"`` or ``"2.5e5"``."""
    if isinstance(value, bool):
        raise ConfigError(f"{name}: expected a step count, got {value!r}")
    if isinstance(value, (int, float)):
        steps = value
    elif isinstance(value, str):
        text = value.strip().replace("_", "").replace(",", "")
        scale = {"k": 1_000, "m": 1_000_000}.get(text[-1:].lower(), 1)
        try:
            steps = float(text[:-1] if scale > 1 else text) * scale
        except ValueError:
            raise ConfigError(f"{name}: expected a step count like 500000 or '500k', got {value!r}") from None
    else:
        raise ConfigError(f"{name}: expected a step count, got {value!r}")
    if steps <= 0 or steps != int(steps):
        raise ConfigError(f"{name}: expected a positive whole step count, got {value!r}")
    return int(steps)


def format_steps(steps: int) -> str:
    """``250000 -> '250k'``, ``3000000 -> '3M'``, ``1600 -> '1.6k'``, ``400 -> '400'`` (figure stamps)."""
    for scale, suffix in ((1_000_000, "M"), (1_000, "k")):
        if steps >= scale:
            return f"{steps / scale:.3g}{suffix}"
    return str(steps)


def flatten(overrides: Mapping[str, Any] | None, prefix: str = "") -> dict[str, Any]:
    """Nested YAML maps to the trainer's dotted override keys: ``{sac: {hidden: [32]}} -> {"sac.hidden": [32]}``."""
    out: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A parsed grid YAML (see experiments/README.md for the schema)."""

    name: str
    envs: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...] = (42, 123, 999)
    total_steps: int = 500_000
    horizons: Mapping[str, Mapping[str, int]] = dataclasses.field(default_factory=dict)
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    method_overrides: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    vlm: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    description: str = ""
    note: str = ""
    reference: str | None = None
    probe_dirs: tuple[str, ...] = ()
    contrast: tuple[str, str] | None = None
    source: str | None = None
    raw: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def horizon(self, method: str, env: str) -> int:
        per_method = self.horizons.get(method, {})
        return per_method.get(env, per_method.get("default", self.total_steps))


def _str_list(value: Any, name: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{name}: expected a non-empty list of names, got {value!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{name}: duplicate entries in {value}")
    return tuple(value)


def _mapping(value: Any, name: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{name}: expected a mapping, got {value!r}")
    return dict(value)


def spec_from_dict(
    data: Mapping[str, Any],
    *,
    source: str | None = None,
    vlm: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> GridSpec:
    """Validate a grid spec; ``vlm`` / ``overrides`` (from the command line) win over the file's."""
    from envs.tasks import TASKS
    from mjx_vcf.config import METHODS

    if not isinstance(data, Mapping):
        raise ConfigError(f"{source or 'grid spec'}: expected a YAML mapping at the top level")
    unknown = sorted(set(data) - set(_SPEC_KEYS))
    if unknown:
        raise ConfigError(f"unknown grid key(s) {', '.join(unknown)}; valid: {', '.join(_SPEC_KEYS)}")
    stem = os.path.splitext(os.path.basename(source))[0] if source else "grid"
    envs = _str_list(data.get("envs"), "envs")
    methods = _str_list(data.get("methods"), "methods")
    bad_envs = [e for e in envs if e not in TASKS]
    if bad_envs:
        raise ConfigError(f"envs: unknown {', '.join(bad_envs)}; valid: {', '.join(TASKS)}")
    bad_methods = [m for m in methods if m not in METHODS]
    if bad_methods:
        raise ConfigError(f"methods: unknown {', '.join(bad_methods)}; valid: {', '.join(METHODS)}")
    seeds = data.get("seeds", [42, 123, 999])
    if isinstance(seeds, str):
        seeds = [s for s in seeds.replace(" ", "").split(",") if s]
    # Strictly integers: int() would turn 1.7 into 1 and true into 1, silently training other seeds.
    if not isinstance(seeds, (list, tuple)) or not all(
        (isinstance(x, int) and not isinstance(x, bool)) or (isinstance(x, str) and re.fullmatch(r"-?\d+", x))
        for x in seeds
    ):
        raise ConfigError(f"seeds: expected a list of integers, got {seeds!r}")
    seeds = tuple(int(x) for x in seeds)
    horizons: dict[str, dict[str, int]] = {}
    for method, value in _mapping(data.get("horizons"), "horizons").items():
        if method not in methods:
            raise ConfigError(f"horizons: method {method!r} is not in this grid's methods")
        per_env = value if isinstance(value, Mapping) else {"default": value}
        for env in per_env:
            if env != "default" and env not in envs:
                raise ConfigError(f"horizons.{method}: env {env!r} is not in this grid's envs")
        horizons[method] = {env: parse_steps(v, f"horizons.{method}.{env}") for env, v in per_env.items()}
    method_overrides = {}
    for method, value in _mapping(data.get("method_overrides"), "method_overrides").items():
        if method not in methods:
            raise ConfigError(f"method_overrides: method {method!r} is not in this grid's methods")
        method_overrides[method] = flatten(_mapping(value, f"method_overrides.{method}"))
    base = flatten(_mapping(data.get("overrides"), "overrides"))
    for key in ("num_envs", "backend"):
        if data.get(key) is not None:
            base[key] = data[key]
    for key in ("env", "method", "seeds", "total_steps", "out_dir"):
        if key in base or any(key in ov for ov in method_overrides.values()):
            raise ConfigError(f"overrides: set {key!r} through the grid's own keys, not as an override")
    base.update(overrides or {})
    vlm_settings = {k: v for k, v in _mapping(data.get("vlm"), "vlm").items()}
    vlm_settings.update({k: v for k, v in (vlm or {}).items() if v is not None})
    table1 = _mapping(data.get("table1"), "table1")
    unknown_t1 = sorted(set(table1) - {"probe_dirs", "contrast"})
    if unknown_t1:
        raise ConfigError(f"table1: unknown key(s) {', '.join(unknown_t1)}; valid: probe_dirs, contrast")
    contrast = table1.get("contrast")
    if contrast is not None and (not isinstance(contrast, list) or len(contrast) != 2):
        raise ConfigError("table1.contrast: expected two row ids, e.g. [ACHIEVED_GOAL/anthropic:m, ...]")
    reference = data.get("reference")
    if reference is None and source is not None:
        reference = os.path.join(os.path.dirname(source), "paper_reference.yaml")
    name = str(data.get("name") or stem)
    if name in (".", "..") or os.path.basename(name) != name or "\\" in name:
        # The name is a directory under results/: a path would write outside it (name: ../x).
        raise ConfigError(f"name: {name!r} must be one plain directory name (no '/', '\\' or '..')")
    return GridSpec(
        name=name,
        envs=envs,
        methods=methods,
        seeds=seeds,
        total_steps=parse_steps(data.get("total_steps", 500_000), "total_steps"),
        horizons=horizons,
        overrides=base,
        method_overrides=method_overrides,
        vlm=vlm_settings,
        description=str(data.get("description") or "").strip(),
        note=str(data.get("note") or "").strip(),
        reference=reference,
        probe_dirs=tuple(table1.get("probe_dirs") or ()),
        contrast=tuple(contrast) if contrast else None,
        source=source,
        raw=dict(data),
    )


def load_spec(
    path: str, *, vlm: Mapping[str, Any] | None = None, overrides: Mapping[str, Any] | None = None
) -> GridSpec:
    if not os.path.exists(path):
        raise UserError(f"{path}: no such grid spec")
    with open(path) as f:
        try:
            data = yaml.safe_load(f)
        except yaml.YAMLError as e:
            raise UserError(f"{path}: not valid YAML ({e})") from None
    return spec_from_dict(data, source=path, vlm=vlm, overrides=overrides)


# ------------------------------------------------------------------------------------------------
# Cells
# ------------------------------------------------------------------------------------------------


def needs_vlm(config: Any) -> bool:
    """Whether a TrainConfig asks the host VLM channel for anything (the trainer's own test)."""
    return config.needs_vlm


def vlm_unavailable(settings: Any) -> str:
    """Why the configured VLM provider cannot serve a run ('' when it can). Checked before training
    so that a missing key costs nothing, and so that such a cell is never filled with a stand-in."""
    p = settings.provider
    if p is None:
        return "none configured: set vlm.provider in the grid YAML or pass --vlm-provider"
    if p == "anthropic" and not os.environ.get("ANTHROPIC_API_KEY"):
        return "vlm.provider=anthropic but ANTHROPIC_API_KEY is not set"
    if p == "openai-compatible" and not settings.base_url:
        return "vlm.provider=openai-compatible needs vlm.base_url"
    if p == "replay":
        if not settings.cassette_dir or not os.path.exists(settings.cassette_dir):
            return f"vlm.provider=replay needs an existing vlm.cassette_dir (got {settings.cassette_dir!r})"
        if not settings.model:
            return "vlm.provider=replay needs vlm.model (the recorded model)"
    return ""


def config_hash(config: Mapping[str, Any]) -> str:
    """Hash of what a cell computes: a TrainConfig dict (or its config.json) minus bookkeeping fields."""
    body = {k: v for k, v in config.items() if k not in _UNHASHED}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class Cell:
    """One (method, env) cell: all its seeds in one Trainer run."""

    index: int
    env: str
    method: str
    horizon: int
    dir: str
    """Run directory relative to the grid's output directory."""
    label: str
    """Figure/table label: the method, plus ``[provider=...]`` for cells in the VLM slot."""
    needs_vlm: bool
    provider: str | None
    model: str | None
    stand_in: bool
    """The VLM slot is filled by offline rules ('geometric' / 'oracle'): not a VLM result."""
    reason: str
    """'' when runnable, else why not (starts with NOT_RUN_VLM)."""
    config_hash: str
    seeds: tuple[int, ...]
    eval_episodes: int
    config: Any = dataclasses.field(repr=False, compare=False, default=None)

    @property
    def runnable(self) -> bool:
        return not self.reason

    @property
    def id(self) -> str:
        return f"{self.env}/{self.label}"

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("config")
        d["seeds"] = list(self.seeds)
        return d


def plan(spec: GridSpec) -> list[Cell]:
    """Every cell of ``spec``, env-major, with its config built and (if runnable) validated."""
    from mjx_vcf.config import TrainConfig, apply_overrides

    cells = []
    for env in spec.envs:
        for method in spec.methods:
            horizon = spec.horizon(method, env)
            overrides = {
                "env": env,
                "total_steps": horizon,
                "seeds": spec.seeds,
                **spec.overrides,
                **spec.method_overrides.get(method, {}),
            }
            where = f"cell {env}/{method}"
            try:
                config = TrainConfig.for_method(method, **overrides)
                vlm_cell = needs_vlm(config)
                if vlm_cell and spec.vlm:
                    vlm_ov = {f"vlm.{k}": v for k, v in spec.vlm.items()}
                    # An explicit vlm.* override of this method (or of all cells) wins over `vlm:`.
                    vlm_ov.update({k: v for k, v in overrides.items() if k.startswith("vlm.")})
                    config = apply_overrides(config, vlm_ov)
            except ConfigError as e:
                raise ConfigError(f"{where}: {e}") from None
            provider, model = (config.vlm.provider, config.vlm.model) if vlm_cell else (None, None)
            reason = ""
            if vlm_cell:
                if provider is not None:
                    from mjx_vcf.vlm.factory import PROVIDERS

                    if provider not in PROVIDERS:
                        raise ConfigError(
                            f"{where}: vlm.provider {provider!r} unknown; valid: {', '.join(PROVIDERS)}"
                        )
                why = vlm_unavailable(config.vlm)
                reason = f"{NOT_RUN_VLM} ({why})" if why else ""
            if not reason:
                try:
                    config.validate()
                except ConfigError as e:
                    raise ConfigError(f"{where}: {e}") from None
            label = f"{method} [provider={provider}]" if vlm_cell and provider else method
            leaf = f"{method}@{provider}" if vlm_cell and provider else method
            cells.append(
                Cell(
                    index=len(cells),
                    env=env,
                    method=method,
                    horizon=horizon,
                    dir=os.path.join(CELLS_DIR, env, leaf),
                    label=label,
                    needs_vlm=vlm_cell,
                    provider=provider,
                    model=model,
                    stand_in=vlm_cell and provider in STAND_IN_PROVIDERS,
                    reason=reason,
                    config_hash=config_hash(config.to_dict()),
                    seeds=tuple(config.seeds),
                    eval_episodes=config.eval_episodes,
                    config=config,
                )
            )
    return cells


def select(cells: Sequence[Cell], only: Iterable[str] = ()) -> list[Cell]:
    """Cells matching every ``--only`` filter: ``method=her,env=FetchSlide`` (a key given twice
    accepts either value: ``method=her,method=per``)."""
    wanted: dict[str, set[str]] = {}
    for item in only:
        for part in item.split(","):
            key, sep, value = part.partition("=")
            key, value = key.strip(), value.strip()
            if not sep or key not in ("method", "env") or not value:
                raise UserError(f"--only expects method=NAME and/or env=NAME, got {part!r}")
            wanted.setdefault(key, set()).add(value)
    for key, values in wanted.items():
        known = {getattr(c, key) for c in cells}
        missing = sorted(values - known)
        if missing:
            raise UserError(
                f"--only {key}={','.join(missing)}: not in this grid ({', '.join(sorted(known))})"
            )
    return [c for c in cells if all(getattr(c, k) in v for k, v in wanted.items())]


def shard(cells: Sequence[Cell], index: int, count: int) -> list[Cell]:
    """Runnable cells of shard ``index`` of ``count``: greedy longest-first over horizon x seeds, so
    the paper's mixed 250k/3M horizons spread evenly over machines; deterministic, so every shard
    computes the same assignment independently."""
    load = [0] * count
    owner: dict[int, int] = {}
    for c in sorted((c for c in cells if c.runnable), key=lambda c: (-c.horizon * len(c.seeds), c.index)):
        k = min(range(count), key=lambda i: (load[i], i))
        owner[c.index] = k
        load[k] += c.horizon * len(c.seeds)
    return [c for c in cells if owner.get(c.index, index) == index]


# ------------------------------------------------------------------------------------------------
# Status on disk (shared with the report: no JAX needed)
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CellStatus:
    status: str
    """'done', 'partial', 'pending', 'changed', 'failed' or 'not-run-needs-VLM'."""
    detail: str = ""


def read_runs(run_dir: str) -> list[dict[str, Any]]:
    """The cell's invocation records (grid_runs.json), oldest first; [] before its first run."""
    path = os.path.join(run_dir, RUNS_FILE)
    return _read_json(path) if os.path.exists(path) else []


def _read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def _diff(old: Mapping[str, Any], new: Mapping[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        if key in _UNHASHED and not prefix:
            continue
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += _diff(a, b, f"{prefix}{key}.")
        elif json.dumps(a, sort_keys=True) != json.dumps(b, sort_keys=True):
            out.append(f"{prefix}{key}: {json.dumps(a)} -> {json.dumps(b)}")
    return out


def has_complete_checkpoint(run_dir: str) -> bool:
    from mjx_vcf import checkpoint

    root = os.path.join(run_dir, checkpoint.CHECKPOINT_DIR)
    return any(checkpoint.is_complete(os.path.join(root, str(s))) for s in checkpoint.steps(run_dir))


def cell_status(run_dir: str, expected_hash: str, reason: str = "") -> CellStatus:
    """What is on disk for a cell, judged against the hash the spec now gives it."""
    if reason:
        return CellStatus("not-run-needs-VLM", reason)
    cfg_path = os.path.join(run_dir, "config.json")
    if not os.path.exists(cfg_path):
        return CellStatus("pending")
    stored = config_hash(_read_json(cfg_path))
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
        data = _read_json(path)
    except (OSError, ValueError) as e:
        raise UserError(f"{path} is unreadable ({e}); {rerun}") from None
    missing = [k for k in _GRID_KEYS if not isinstance(data, dict) or k not in data]
    if missing or not all(isinstance(c, dict) and set(c) >= _CELL_KEYS for c in data["cells"]):
        what = f"no {', '.join(missing)}" if missing else "a cell lacks its fields"
        raise UserError(f"{path} is not a grid plan ({what}); {rerun}")
    return data


def _reference_data(spec: GridSpec) -> dict[str, Any] | None:
    if spec.reference and os.path.exists(spec.reference):
        with open(spec.reference) as f:
            return yaml.safe_load(f)
    return None


def write_plan(spec: GridSpec, cells: Sequence[Cell], out_dir: str) -> str:
    """``grid.json``: the spec and every cell. Deterministic, so shards may all write it."""
    os.makedirs(out_dir, exist_ok=True)
    ref = (
        os.path.relpath(os.path.abspath(spec.reference), os.path.abspath(out_dir)) if spec.reference else None
    )
    data = {
        "name": spec.name,
        "spec_path": spec.source,
        "spec": spec.raw,
        "description": spec.description,
        "note": spec.note,
        "envs": list(spec.envs),
        "methods": list(spec.methods),
        "seeds": list(spec.seeds),
        "reference_path": ref,  # relative to the output directory (the report loads it from there)
        "reference_file": spec.reference,  # as the spec named it (shown in RESULTS.md)
        "reference": _reference_data(spec),
        "probe_dirs": list(spec.probe_dirs),
        "contrast": list(spec.contrast) if spec.contrast else None,
        "cells": [c.to_json() for c in cells],
    }
    path = os.path.join(out_dir, GRID_FILE)
    write_json_atomic(path, data)
    return path


# ------------------------------------------------------------------------------------------------
# Running
# ------------------------------------------------------------------------------------------------


def _clear_logs(run_dir: str) -> None:
    """Start a cell afresh: drop logs of an attempt that never reached a checkpoint (appending to
    them would duplicate evaluation steps). Only files the trainer (or the grid) writes are removed."""
    clear_logs(run_dir)
    if os.path.exists(os.path.join(run_dir, ERROR_FILE)):
        os.remove(os.path.join(run_dir, ERROR_FILE))


def _machine() -> dict[str, Any]:
    import jax

    dev = jax.devices()[0]
    return {
        "host": platform.node(),
        "platform": dev.platform,
        "device_kind": getattr(dev, "device_kind", str(dev)),
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
    }


def run_cell(cell: Cell, out_dir: str, *, quiet: bool = False) -> dict[str, Any]:
    """Train (or resume) one cell; returns the invocation record appended to its grid_runs.json."""
    return run_pack([cell], out_dir, quiet=quiet)[0]


def make_packs(cells: Sequence[Cell], statuses: Mapping[int, CellStatus]) -> list[list[Cell]]:
    """Group ``cells`` into packs that can share one Program (train.pack_key: same env, physics,
    env count and schedule), in grid order. Cells that need the host VLM channel, and cells whose
    last attempt failed (a deterministic failure must only block itself), run alone."""
    from mjx_vcf.packing import pack_key

    packs: dict[str, list[Cell]] = {}
    alone: list[list[Cell]] = []
    for c in cells:
        if c.config.needs_vlm or statuses[c.index].status == "failed":
            alone.append([c])
        else:
            packs.setdefault(pack_key(c.config), []).append(c)
    return sorted([*packs.values(), *alone], key=lambda p: p[0].index)


def run_pack(
    cells: Sequence[Cell], out_dir: str, *, quiet: bool = False, deadline: float | None = None
) -> list[dict[str, Any]]:
    """Train (or resume) ``cells`` -- one cell, or a pack (:func:`make_packs`) as one packed
    Program; one invocation record per cell, appended to each cell's grid_runs.json.
    ``deadline``: see ``Trainer.run`` (the cells then stay partial, outcome ``stopped ...``)."""
    from mjx_vcf.train import Trainer

    run_dirs = [os.path.join(out_dir, c.dir) for c in cells]
    statuses = [cell_status(d, c.config_hash, c.reason) for c, d in zip(cells, run_dirs, strict=True)]
    # A pack resumes from the newest round every member has; members without a checkpoint make
    # the whole pack start afresh (the trainer then drops their logs itself).
    resume = any(
        s.status in ("partial", "failed") and has_complete_checkpoint(d)
        for s, d in zip(statuses, run_dirs, strict=True)
    )
    for d in run_dirs:
        if not resume:
            _clear_logs(d)
        os.makedirs(d, exist_ok=True)
    configs = [
        dataclasses.replace(c.config, out_dir=d, progress=c.config.progress and not quiet)
        for c, d in zip(cells, run_dirs, strict=True)
    ]
    base: dict[str, Any] = {
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "action": "resume" if resume else "fresh",
        **({"packed_with": [c.id for c in cells]} if len(cells) > 1 else {}),
        **_machine(),
    }
    t0 = time.time()
    outcome, error = "done", None
    try:
        trainer = Trainer(configs[0], run_dirs[0]) if len(cells) == 1 else Trainer.packed(configs, run_dirs)
        result = trainer.run(resume=resume, deadline=deadline)
        if trainer.stopped_at_deadline:
            steps = (result[0] if isinstance(result, list) else result)["env_steps_per_seed"]
            outcome = f"{STOPPED}: time limit reached at {steps:,} env steps/seed (checkpointed)"
    except Exception as e:  # one broken cell must not cost the rest of a many-hour grid
        outcome = f"failed: {type(e).__name__}: {e}"
        error = f"{type(e).__name__}: {e}\n\n{traceback.format_exc()}"
    record = {**base, "outcome": outcome, "wall_s": time.time() - t0}
    for d in run_dirs:
        if error is None and os.path.exists(os.path.join(d, ERROR_FILE)):
            os.remove(os.path.join(d, ERROR_FILE))
        elif error is not None:
            write_text_atomic(os.path.join(d, ERROR_FILE), error)
        write_json_atomic(os.path.join(d, RUNS_FILE), [*read_runs(d), record])
    return [dict(record) for _ in run_dirs]


def _status_line(i: int, n: int, cell: Cell, status: CellStatus) -> str:
    return (
        f"{i:>3}/{n:<3} {cell.env:<18} {cell.label:<34} {format_steps(cell.horizon):>6} x {len(cell.seeds)} seeds  "
        f"{status.status:<18} {status.detail or cell.dir}"
    )


def run_grid(
    spec: GridSpec,
    out_dir: str,
    *,
    only: Sequence[str] = (),
    dry_run: bool = False,
    shard_spec: str | None = None,
    stop_after: float | None = None,
    quiet: bool = False,
    report: bool = True,
    jobs: int = 1,
    worker_args: Sequence[str] = (),
    pack: bool = False,
    deadline: float | None = None,
) -> int:
    """Run every selected cell that is not done; returns the exit status (1 if any cell failed).

    ``pack`` trains the cells that can share a Program (:func:`make_packs`) as one packed run:
    each env's physics is compiled once for all its methods and stepped as one batch.
    ``jobs > 1`` trains up to that many cells (or packs) at once, each in its own
    ``mjx-vcf grid --only`` worker process (``worker_args``: the spec path and the options every
    worker repeats). ``deadline`` (a ``time.time()`` value): running programs checkpoint and stop
    before it (``Trainer.run``), and no cell starts after it."""
    cells = plan(spec)
    chosen = select(cells, only)
    if shard_spec:
        idx, sep, cnt = shard_spec.partition("/")
        if not sep or not idx.isdigit() or not cnt.isdigit() or not 0 <= int(idx) < int(cnt):
            raise UserError(f"--shard expects I/N with 0 <= I < N, got {shard_spec!r}")
        chosen = shard(chosen, int(idx), int(cnt))
    statuses = {c.index: cell_status(os.path.join(out_dir, c.dir), c.config_hash, c.reason) for c in chosen}
    if dry_run:
        print(f"[grid] {spec.name}: {len(chosen)} of {len(cells)} cells -> {out_dir}")
        for i, c in enumerate(chosen, 1):
            print(_status_line(i, len(chosen), c, statuses[c.index]))
        counts: dict[str, int] = {}
        for s in statuses.values():
            counts[s.status] = counts.get(s.status, 0) + 1
        print("[grid] " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
        return 0
    changed = [c for c in chosen if statuses[c.index].status == "changed"]
    if changed:
        lines = []
        for c in changed:
            run_dir = os.path.join(out_dir, c.dir)
            diff = _diff(_read_json(os.path.join(run_dir, "config.json")), json.loads(c.config.to_json()))
            lines.append(f"{run_dir} ({'; '.join(diff[:4]) or 'hash differs'})")
        raise UserError(
            f"{len(changed)} cell(s) were run with a different config than the spec now gives: "
            + ", ".join(lines)
            + ". Delete those directories to rerun them, or use another --out."
        )
    write_plan(spec, cells, out_dir)
    todo = [c for c in chosen if c.runnable and statuses[c.index].status != "done"]
    print(
        f"[grid] {spec.name}: {len(chosen)} cells selected, {len(todo)} to train, "
        f"{sum(statuses[c.index].status == 'done' for c in chosen)} done, "
        f"{sum(not c.runnable for c in chosen)} not run (need a VLM provider) -> {out_dir}",
        flush=True,
    )
    t_start = time.time()
    for i, c in enumerate(chosen, 1):
        if not c.runnable or statuses[c.index].status == "done":
            print(f"[grid] {_status_line(i, len(chosen), c, statuses[c.index])} -> skipped", flush=True)
    # Units of work: one cell each, or with --pack the cells that share one Program.
    units = make_packs(todo, statuses) if pack else [[c] for c in todo]
    # No cell starts after --stop-after or the --time-limit deadline (an absolute time for both
    # paths; parallel workers get the deadline itself through worker_args).
    cutoffs = [t for t in (None if stop_after is None else t_start + stop_after, deadline) if t is not None]
    launch_until = min(cutoffs) if cutoffs else None
    if jobs > 1:
        failed = _run_parallel(units, chosen, statuses, out_dir, jobs, worker_args, launch_until, pack)
        return _finish(out_dir, t_start, failed, report)
    position = {c.index: i for i, c in enumerate(chosen, 1)}
    spent_s, spent_work, failed = 0.0, 0, 0
    remaining = sum(c.horizon * len(c.seeds) for c in todo)
    for unit in units:
        elapsed = time.time() - t_start
        if launch_until is not None and time.time() >= launch_until:
            print(f"[grid] {LAUNCH_CUTOFF}: not starting {unit[0].id} and later cells", flush=True)
            break
        eta = (
            f"{format_seconds(spent_s / spent_work * remaining)}"
            if spent_work
            else "? (after the first cell)"
        )
        for c in unit:
            verb = f"training, packed with {len(unit) - 1} more" if len(unit) > 1 else "training"
            print(
                f"[grid] {_status_line(position[c.index], len(chosen), c, statuses[c.index])} -> {verb} | "
                f"elapsed {format_seconds(elapsed)} | eta {eta}",
                flush=True,
            )
        records = run_pack(unit, out_dir, quiet=quiet, deadline=deadline)
        work = sum(c.horizon * len(c.seeds) for c in unit)
        spent_s, spent_work, remaining = spent_s + records[0]["wall_s"], spent_work + work, remaining - work
        for c, record in zip(unit, records, strict=True):
            if _failed(record["outcome"]):
                failed += 1
            print(
                f"[grid] {c.id}: {record['outcome']} ({format_seconds(record['wall_s'])}, {record['action']})",
                flush=True,
            )
    return _finish(out_dir, t_start, failed, report)


def _finish(out_dir: str, t_start: float, failed: int, report: bool) -> int:
    print(f"[grid] finished in {format_seconds(time.time() - t_start)}; {failed} cell(s) failed", flush=True)
    if report:
        from mjx_vcf.report import build_report

        paths = build_report(out_dir)
        print(f"[grid] report: {paths['results_md']}", flush=True)
    return 1 if failed else 0


WORKER_LOG = "grid_worker.log"
LAUNCH_CUTOFF = "--stop-after / --time-limit reached"
STOPPED = "stopped"
"""Outcome prefix of a cell its time limit stopped at a checkpoint (partial, not failed)."""


def _failed(outcome: str) -> bool:
    return outcome != "done" and not outcome.startswith(STOPPED)


def _run_parallel(
    units: Sequence[Sequence[Cell]],
    chosen: Sequence[Cell],
    statuses: Mapping[int, CellStatus],
    out_dir: str,
    jobs: int,
    worker_args: Sequence[str],
    launch_until: float | None,
    pack: bool,
) -> int:
    """Train ``units`` (cells, or packs of cells) in up to ``jobs`` concurrent worker processes;
    returns how many cells failed.

    Why processes on one accelerator: a cell's program is compiled on one CPU core for minutes and
    then runs launch-bound (small kernels, host round trips of XLA's loops), leaving the GPU idle
    most of the time; concurrent cells overlap their compiles and fill each other's gaps. Measured
    limit: 24 workers on a 16-core host spent over 5 minutes just compiling
    (benchmarks/results/h100_2026-12-14/grid_jobs24_attempt.md),
    so keep ``jobs`` at most the core count and prefer ``--pack``, which compiles each env's
    physics once. (Several accelerators are a different matter: mjx_vcf.distributed splits seeds
    over a device mesh.) Each worker is ``mjx-vcf grid SPEC --only method=M,...,env=E [--pack]``
    and resumes / records exactly as a sequential run does; its output goes to
    ``<first cell>/grid_worker.log``. Workers do not preallocate GPU memory
    (XLA_PYTHON_CLIENT_PREALLOCATE=false unless the caller set a memory policy)."""
    env = dict(os.environ)
    if "XLA_PYTHON_CLIENT_MEM_FRACTION" not in env:
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    position = {c.index: i for i, c in enumerate(chosen, 1)}
    queue = [list(u) for u in units]
    running: dict[int, tuple[list[Cell], Any, Any, float]] = {}
    # A SIGTERM (a job's `timeout`, a scheduler) must not orphan the workers: orphans keep training
    # and would race a relaunched grid for the same run directories. Turn it into an exception so
    # the `finally` below stops them; each resumes from its last checkpoint on the next launch.
    # (Signal handlers can only be installed from the main thread.)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        failed = _drive_workers(
            queue,
            running,
            position,
            len(chosen),
            statuses,
            out_dir,
            jobs,
            worker_args,
            launch_until,
            env,
            pack,
        )
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        stop_workers([proc for _, proc, _, _ in running.values()])
    return failed


class GridTerminated(Exception):
    """The grid process received SIGTERM."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise GridTerminated(f"signal {signum}")


def stop_workers(procs: Sequence[Any], grace_s: float = 10.0) -> None:
    """SIGTERM every still-running worker, wait up to ``grace_s`` for all, then SIGKILL the rest."""
    live = [p for p in procs if p.poll() is None]
    for p in live:
        p.terminate()
    deadline = time.time() + grace_s
    for p in live:
        try:
            p.wait(timeout=max(0.0, deadline - time.time()))
        except subprocess.TimeoutExpired:  # it ignored SIGTERM
            p.kill()
            p.wait()
    if live:
        print(f"[grid] stopped {len(live)} running worker(s); they resume from their checkpoints", flush=True)


def _drive_workers(
    queue: list[list[Cell]],
    running: dict[int, tuple[list[Cell], Any, Any, float]],
    position: Mapping[int, int],
    n_chosen: int,
    statuses: Mapping[int, CellStatus],
    out_dir: str,
    jobs: int,
    worker_args: Sequence[str],
    launch_until: float | None,
    env: dict[str, str],
    pack: bool,
) -> int:
    """The worker loop of :func:`_run_parallel`; ``running`` is shared so the caller can stop
    whatever is still running when this loop is interrupted."""
    t_start, failed = time.time(), 0
    while queue or running:
        while queue and len(running) < jobs:
            if launch_until is not None and time.time() >= launch_until:
                print(
                    f"[grid] {LAUNCH_CUTOFF}: not starting {', '.join(c.id for unit in queue for c in unit)}",
                    flush=True,
                )
                queue.clear()
                break
            unit = queue.pop(0)
            for c in unit:
                os.makedirs(os.path.join(out_dir, c.dir), exist_ok=True)
            log_path = os.path.join(out_dir, unit[0].dir, WORKER_LOG)
            log = open(log_path, "a")  # noqa: SIM115 (closed when the worker exits)
            only = ",".join([*(f"method={c.method}" for c in unit), f"env={unit[0].env}"])
            cmd = [
                sys.executable, "-m", "mjx_vcf.cli", "grid", *worker_args, "--out", out_dir,
                "--only", only, "--no-report", "--quiet", *(["--pack"] if pack else []),
            ]  # fmt: skip
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            running[proc.pid] = (unit, proc, log, time.time())
            for c in unit:
                print(
                    f"[grid] {_status_line(position[c.index], n_chosen, c, statuses[c.index])} -> worker "
                    f"{proc.pid} ({len(running)}/{jobs} running, {len(queue)} queued) | elapsed "
                    f"{format_seconds(time.time() - t_start)}",
                    flush=True,
                )
        time.sleep(0.5)
        for pid, (unit, proc, log, t0) in list(running.items()):
            code = proc.poll()
            if code is None:
                continue
            log.close()
            del running[pid]
            for c in unit:
                records = read_runs(os.path.join(out_dir, c.dir))
                outcome = (
                    records[-1]["outcome"] if records else f"failed: worker exited {code} before training"
                )
                if code != 0 and outcome == "done":
                    outcome = f"failed: worker exited {code}"
                if _failed(outcome):
                    failed += 1
                print(
                    f"[grid] {c.id}: {outcome} ({format_seconds(time.time() - t0)}, worker {pid}; log "
                    f"{os.path.join(out_dir, unit[0].dir, WORKER_LOG)})",
                    flush=True,
                )
    return failed


# ------------------------------------------------------------------------------------------------
# CLI: mjx-vcf grid
# ------------------------------------------------------------------------------------------------


def cmd_grid(args: argparse.Namespace) -> int:
    vlm = {
        "provider": args.vlm_provider,
        "model": args.vlm_model,
        "base_url": args.vlm_base_url,
        "cassette_dir": args.vlm_cassette_dir,
    }
    spec = load_spec(args.spec, vlm=vlm, overrides=parse_set(args.set or []))
    if args.compile_cache:
        import jax

        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    out_dir = args.out or os.path.join("results", spec.name)
    check_output_dir(out_dir, "--out")
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    # What every parallel worker repeats (the cell selection and --out are added per worker).
    worker_args = [args.spec]
    for flag, value in (
        ("--vlm-provider", args.vlm_provider),
        ("--vlm-model", args.vlm_model),
        ("--vlm-base-url", args.vlm_base_url),
        ("--vlm-cassette-dir", args.vlm_cassette_dir),
        ("--compile-cache", args.compile_cache or _active_compile_cache()),
    ):
        if value:
            worker_args += [flag, value]
    for item in args.set or []:
        worker_args += ["--set", item]
    if args.time_limit is not None and args.time_limit <= 0:
        raise UserError(f"--time-limit must be > 0 seconds, got {args.time_limit}")
    deadline = args.deadline if args.time_limit is None else time.time() + args.time_limit
    if deadline is not None:  # one absolute deadline for the whole grid, workers included
        worker_args += ["--deadline", repr(deadline)]
    return run_grid(
        spec,
        out_dir,
        only=args.only or (),
        dry_run=args.dry_run,
        shard_spec=args.shard,
        stop_after=args.stop_after,
        quiet=args.quiet,
        report=not args.no_report,
        jobs=args.jobs,
        worker_args=worker_args,
        pack=args.pack,
        deadline=deadline,
    )


def _active_compile_cache() -> str | None:
    """The persistent compilation cache this process uses, if any (workers share it)."""
    import jax

    return jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR") or None


def add(subparsers: Any) -> None:
    """Register ``mjx-vcf grid`` (called from mjx_vcf.cli's _EXTRA_COMMANDS)."""
    g = subparsers.add_parser(
        "grid",
        help="run every (method, env) cell of a grid YAML (skip done, resume partial), then report",
        description="Run an experiments/*.yaml grid: one Trainer run per (method, env) cell, seeds "
        "vmapped inside it. Finished cells are skipped, interrupted ones resume from their checkpoints.",
    )
    g.add_argument("spec", help="grid YAML, e.g. experiments/fig1.yaml")
    g.add_argument("--out", help="output directory (default results/<grid name>)")
    g.add_argument("--only", action="append", metavar="KEY=VALUE,...", help="e.g. method=her,env=FetchSlide")
    g.add_argument("--dry-run", action="store_true", help="list the cells and their status; train nothing")
    g.add_argument("--vlm-provider", help="anthropic | openai-compatible | replay | geometric | oracle")
    g.add_argument("--vlm-model", help="model id for the VLM cells")
    g.add_argument("--vlm-base-url", help="openai-compatible server URL")
    g.add_argument("--vlm-cassette-dir", help="recorded answers for --vlm-provider replay")
    g.add_argument("--set", action="append", metavar="KEY=VALUE", help="trainer override for every cell")
    g.add_argument("--shard", metavar="I/N", help="run only shard I of N (balanced by horizon)")
    g.add_argument("--stop-after", type=float, metavar="SECONDS", help="start no new cell after this long")
    g.add_argument(
        "--time-limit",
        type=float,
        metavar="SECONDS",
        help="stop training this long after the start: running cells checkpoint at their last round "
        "boundary that fits and stay partial (the next invocation resumes them); for time-limited machines",
    )
    g.add_argument("--deadline", type=float, help=argparse.SUPPRESS)  # --time-limit, as passed to workers
    g.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="K",
        help="train up to K cells at once, one worker process each (overlaps compiles; shares the GPU)",
    )
    g.add_argument(
        "--pack",
        action="store_true",
        help="train each env's cells as one packed program (physics compiled once, stepped as one batch; "
        "same numbers as cell-by-cell)",
    )
    g.add_argument("--compile-cache", metavar="DIR", help="persistent XLA compilation cache directory")
    g.add_argument("--quiet", action="store_true", help="no per-chunk trainer progress lines")
    g.add_argument("--no-report", action="store_true", help="skip the report at the end")
    g.set_defaults(func=cmd_grid)


__all__ = [
    "NOT_RUN_VLM",
    "Cell",
    "CellStatus",
    "GridSpec",
    "add",
    "cell_status",
    "config_hash",
    "load_grid",
    "load_spec",
    "needs_vlm",
    "plan",
    "run_grid",
    "select",
    "shard",
    "spec_from_dict",
]
