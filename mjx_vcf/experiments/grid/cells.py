"""A grid's plan: every (method, env) cell of a spec with its trainer config built, the
``--only`` selection, the ``--shard`` split, and the plan written to ``grid.json``.

A cell owns one run directory (``cells/<env>/<method>``; a sweep's cells
``cells/<env>/<method>~<field>=<value>...``) whose config hash says exactly what it trains. A cell that needs a VLM is planned with the reason it cannot run when no usable provider
is configured, and is never filled with a stand-in; an explicitly configured stand-in provider
('geometric', 'oracle') runs, labelled ``method [provider=name]``.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from collections.abc import Iterable, Sequence
from typing import Any

import yaml

from mjx_vcf.config.overrides import apply_overrides
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.config.vlm import PROVIDERS
from mjx_vcf.errors import ConfigError, UserError
from mjx_vcf.experiments.grid.layout import CELLS_DIR, GRID_FILE, NOT_RUN_VLM, CellStatus, config_hash
from mjx_vcf.experiments.grid.spec import GridSpec, format_steps, sweep_label, sweep_parts
from mjx_vcf.host.runlog import write_json_atomic

ONLY_KEYS = ("method", "env", "id")
"""The cell attributes ``--only`` filters on."""
STAND_IN_PROVIDERS = ("geometric", "oracle")
"""Offline rules in the VLM slot: they may run when asked for explicitly, never as a VLM result."""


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
    sweep: tuple[tuple[str, Any], ...] = ()
    """This cell's point of the spec's ``sweep`` ((dotted field, value) pairs; empty: no sweep)."""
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
        d["sweep"] = dict(self.sweep)
        return d


def plan(spec: GridSpec) -> list[Cell]:
    """Every cell of ``spec``, env-major (then method, then sweep point), with its config built and
    (if runnable) validated. A sweep point's values are applied after ``overrides`` and
    ``method_overrides``."""
    cells = []
    for env, method, point in itertools.product(spec.envs, spec.methods, spec.sweep_points()):
        horizon = spec.horizon(method, env)
        overrides = {
            "env": env,
            "total_steps": horizon,
            "seeds": spec.seeds,
            **spec.overrides,
            **spec.method_overrides.get(method, {}),
            **point,
        }
        where = f"cell {env}/{method}" + (f" [{sweep_label(point)}]" if point else "")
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
            if provider is not None and provider not in PROVIDERS:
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
        if point:
            label += f" [{sweep_label(point)}]"
            leaf += "".join(f"~{part}" for part in sweep_parts(point))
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
                sweep=tuple(point.items()),
                config=config,
            )
        )
    return cells


def select(cells: Sequence[Cell], only: Iterable[str] = ()) -> list[Cell]:
    """Cells matching every ``--only`` filter: ``method=her,env=FetchSlide`` (a key given twice
    accepts either value: ``method=her,method=per``); ``id=ENV/LABEL`` names one cell exactly
    (a sweep's cells share their method and env: ``id=FetchPush/her [sac.actor_lr=0.001]``)."""
    wanted: dict[str, set[str]] = {}
    for item in only:
        for part in item.split(","):
            key, sep, value = part.partition("=")
            key, value = key.strip(), value.strip()
            if not sep or key not in ONLY_KEYS or not value:
                raise UserError(f"--only expects method=NAME, env=NAME and/or id=ENV/LABEL, got {part!r}")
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


def status_line(i: int, n: int, cell: Cell, status: CellStatus) -> str:
    """A cell's progress line: ``i/n``, env, label, horizon x seeds, status and detail (or directory)."""
    return (
        f"{i:>3}/{n:<3} {cell.env:<18} {cell.label:<34} {format_steps(cell.horizon):>6} x {len(cell.seeds)} seeds  "
        f"{status.status:<18} {status.detail or cell.dir}"
    )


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
