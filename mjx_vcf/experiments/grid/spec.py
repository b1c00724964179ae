"""A grid spec: one YAML file naming the (method, env) cells of an experiment, parsed and
validated into a :class:`GridSpec` before anything is planned or trained.

The schema is in experiments/README.md. Step counts may be written ``500_000``, ``"500k"`` or
``"1M"`` (:func:`parse_steps`); :func:`format_steps` writes them back for tables and figures.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import re
from collections.abc import Callable, Mapping
from typing import Any

import yaml

from envs import backends
from envs.tasks import REGISTRY
from mjx_vcf.config.train import METHODS
from mjx_vcf.errors import ConfigError, UserError, raise_problems

_SPEC_KEYS = {
    "name": "grid name (default: the YAML file's stem)",
    "description": "one paragraph, copied into RESULTS.md",
    "note": "a banner for RESULTS.md and the figures (e.g. 'CPU smoke run, not paper numbers')",
    "envs": "list of Fetch tasks",
    "methods": "list of method presets (mjx_vcf.config.train.METHODS)",
    "seeds": "seeds of every cell (default 42, 123, 999)",
    "total_steps": "default horizon: env steps per seed for every method (default 500k)",
    "horizons": "per-method horizon overrides: {method: steps} or {method: {env|default: steps}}",
    "num_envs": "parallel envs per seed",
    "backend": backends.help_text(),
    "overrides": "trainer overrides for every cell (dotted keys or nested maps)",
    "method_overrides": "{method: overrides} applied after 'overrides'",
    "sweep": "{field: [values]}: every cell once per combination of values (dotted keys or nested maps)",
    "vlm": "vlm.* settings applied to the cells that need a VLM (provider, model, base_url, ...)",
    "reference": "paper reference numbers (default: paper_reference.yaml beside the spec)",
    "table1": "{probe_dirs: [...], contrast: [ROW_A, ROW_B]} for the Table-1 report",
}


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
    sweep: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    """(dotted field, its values) pairs: each (method, env) cell is trained once per combination."""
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

    def sweep_points(self) -> list[dict[str, Any]]:
        """Every combination of the swept values, in the spec's order (``[{}]`` without a sweep)."""
        keys = [k for k, _ in self.sweep]
        return [
            dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(v for _, v in self.sweep))
        ]


def sweep_parts(point: Mapping[str, Any]) -> list[str]:
    """A sweep point as ``field=value`` strings: ``["sac.actor_lr=0.001", "sac.tau=0.01"]``."""
    return [f"{k}={_value_text(v)}" for k, v in point.items()]


def sweep_label(point: Mapping[str, Any]) -> str:
    """A sweep point as cells and tables show it: ``sac.actor_lr=0.001 sac.tau=0.01`` (no commas:
    ``--only`` splits on them)."""
    return " ".join(sweep_parts(point))


def _value_text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "x".join(_value_text(v) for v in value)
    return str(value)


SWEEP_FIXED = ("env", "method", "seeds", "total_steps", "out_dir")
"""Keys a sweep may not vary: the grid's own axes and bookkeeping."""


def _sweep(value: Any, problems: list[str]) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    out = []
    for key, values in flatten(_mapping(value, "sweep")).items():
        if key in SWEEP_FIXED:
            problems.append(f"sweep: {key!r} is one of the grid's own keys, not a sweep field")
        elif not isinstance(values, list) or not values:
            problems.append(f"sweep.{key}: expected a non-empty list of values, got {values!r}")
        elif len({repr(v) for v in values}) != len(values):
            problems.append(f"sweep.{key}: duplicate values in {values}")
        elif len({_value_text(v) for v in values}) != len(values):
            problems.append(f"sweep.{key}: values {values} print alike, so their cells would share a name")
        else:
            out.append((key, tuple(values)))
    return tuple(out)


def _str_list(value: Any, name: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{name}: expected a non-empty list of names, got {value!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{name}: duplicate entries in {value}")
    return tuple(value)


def _seeds(value: Any) -> tuple[int, ...]:
    if isinstance(value, str):
        value = [s for s in value.replace(" ", "").split(",") if s]
    # Strictly integers: int() would turn 1.7 into 1 and true into 1, silently training other seeds.
    if not isinstance(value, (list, tuple)) or not all(
        (isinstance(x, int) and not isinstance(x, bool)) or (isinstance(x, str) and re.fullmatch(r"-?\d+", x))
        for x in value
    ):
        raise ConfigError(f"seeds: expected a list of integers, got {value!r}")
    return tuple(int(x) for x in value)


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
    """Validate a grid spec; ``vlm`` / ``overrides`` (from the command line) win over the file's.

    Like the trainer's config, it names every problem it finds in one ConfigError (checks that
    depend on an unusable key are skipped), so a spec is fixed in one edit, not one per run."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source or 'grid spec'}: expected a YAML mapping at the top level")
    problems: list[str] = []

    def checked(parse: Callable[..., Any], *args: Any, fallback: Any) -> Any:
        try:
            return parse(*args)
        except ConfigError as e:
            problems.append(str(e))
            return fallback

    unknown = sorted(set(data) - set(_SPEC_KEYS))
    if unknown:
        problems.append(f"unknown grid key(s) {', '.join(unknown)}; valid: {', '.join(_SPEC_KEYS)}")
    stem = os.path.splitext(os.path.basename(source))[0] if source else "grid"
    envs = checked(_str_list, data.get("envs"), "envs", fallback=None)
    methods = checked(_str_list, data.get("methods"), "methods", fallback=None)
    bad_envs = [e for e in envs or () if e not in REGISTRY]
    if bad_envs:
        problems.append(f"envs: unknown {', '.join(bad_envs)}; valid: {', '.join(REGISTRY)}")
    bad_methods = [m for m in methods or () if m not in METHODS]
    if bad_methods:
        problems.append(f"methods: unknown {', '.join(bad_methods)}; valid: {', '.join(METHODS)}")
    seeds = checked(_seeds, data.get("seeds", [42, 123, 999]), fallback=())
    horizons: dict[str, dict[str, int]] = {}
    for method, value in checked(_mapping, data.get("horizons"), "horizons", fallback={}).items():
        if methods is not None and method not in methods:
            problems.append(f"horizons: method {method!r} is not in this grid's methods")
            continue
        per_env = value if isinstance(value, Mapping) else {"default": value}
        for env in per_env:
            if env != "default" and envs is not None and env not in envs:
                problems.append(f"horizons.{method}: env {env!r} is not in this grid's envs")
        horizons[method] = {
            env: checked(parse_steps, v, f"horizons.{method}.{env}", fallback=0) for env, v in per_env.items()
        }
    method_overrides = {}
    for method, value in checked(
        _mapping, data.get("method_overrides"), "method_overrides", fallback={}
    ).items():
        if methods is not None and method not in methods:
            problems.append(f"method_overrides: method {method!r} is not in this grid's methods")
        method_overrides[method] = flatten(
            checked(_mapping, value, f"method_overrides.{method}", fallback={})
        )
    sweep = checked(_sweep, data.get("sweep"), problems, fallback=())
    base = flatten(checked(_mapping, data.get("overrides"), "overrides", fallback={}))
    for key in ("num_envs", "backend"):
        if data.get(key) is not None:
            base[key] = data[key]
    for key in ("env", "method", "seeds", "total_steps", "out_dir"):
        if key in base or any(key in ov for ov in method_overrides.values()):
            problems.append(f"overrides: set {key!r} through the grid's own keys, not as an override")
    base.update(overrides or {})
    vlm_settings = dict(checked(_mapping, data.get("vlm"), "vlm", fallback={}))
    vlm_settings.update({k: v for k, v in (vlm or {}).items() if v is not None})
    table1 = checked(_mapping, data.get("table1"), "table1", fallback={})
    unknown_t1 = sorted(set(table1) - {"probe_dirs", "contrast"})
    if unknown_t1:
        problems.append(f"table1: unknown key(s) {', '.join(unknown_t1)}; valid: probe_dirs, contrast")
    contrast = table1.get("contrast")
    if contrast is not None and (not isinstance(contrast, list) or len(contrast) != 2):
        problems.append("table1.contrast: expected two row ids, e.g. [ACHIEVED_GOAL/anthropic:m, ...]")
    reference = data.get("reference")
    if reference is None and source is not None:
        reference = os.path.join(os.path.dirname(source), "paper_reference.yaml")
    name = str(data.get("name") or stem)
    if name in (".", "..") or os.path.basename(name) != name or "\\" in name:
        # The name is a directory under results/: a path would write outside it (name: ../x).
        problems.append(f"name: {name!r} must be one plain directory name (no '/', '\\' or '..')")
    total_steps = checked(parse_steps, data.get("total_steps", 500_000), "total_steps", fallback=0)
    raise_problems(problems)
    return GridSpec(
        name=name,
        envs=envs,
        methods=methods,
        seeds=seeds,
        total_steps=total_steps,
        horizons=horizons,
        overrides=base,
        method_overrides=method_overrides,
        sweep=sweep,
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
