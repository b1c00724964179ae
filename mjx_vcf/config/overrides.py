"""Reading config values from text and JSON: dotted overrides and dict round trips, for any
(nested, frozen) config dataclass.

``apply_overrides(config, {"sac.gamma": "0.95"})`` is how ``--set``, the CLI flags and a grid
spec's ``overrides`` change a config; ``from_dict`` rebuilds one from its ``config.json``. Values
are coerced to the field's annotated type (``"1_000"`` and ``"1e3"`` for an int, ``"none"`` for
an optional field, ``"42,123"`` for a tuple), and every unknown name or unreadable value of one
call is named in one :class:`ConfigError` line. A field's aliases (its ``aliases`` metadata,
:mod:`mjx_vcf.config.fields`) are accepted wherever its name is. JAX-free.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, TypeVar

from mjx_vcf.config import fields
from mjx_vcf.errors import ConfigError, raise_problems

T = TypeVar("T")


def coerce(tp: Any, value: Any, name: str) -> Any:
    """``value`` (text, JSON or already typed) as the annotated type ``tp`` of field ``name``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(tp, value, name)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace(" ", "").split(",") if v]
        args = typing.get_args(tp)
        return tuple(coerce(args[0] if args else str, v, name) for v in value)
    if tp is bool:
        return _coerce_bool(value, name)
    if tp is int:
        return _coerce_int(value, name)
    if tp is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected a number, got {value!r}") from None
    if tp is str:
        return str(value)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, dict):
            return from_dict(tp, value)
        raise ConfigError(f"{name}: expected a mapping for {tp.__name__}")
    return value


def _coerce_union(tp: Any, value: Any, name: str) -> Any:
    args = typing.get_args(tp)
    is_none = value is None or (isinstance(value, str) and value.lower() in ("none", "null"))
    if is_none and type(None) in args:
        return None
    for arg in args:
        if arg is type(None):
            continue
        try:
            return coerce(arg, value, name)
        except (ConfigError, ValueError, TypeError):
            continue
    raise ConfigError(f"{name}: cannot read {value!r} as {tp}")


def _coerce_bool(value: Any, name: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
        return True
    if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"{name}: expected a boolean, got {value!r}")


def _coerce_int(value: Any, name: str) -> int:
    """An int from an int, a whole float or text ("1_000", "1e3"); never from a bool, a
    fraction or a non-finite number (int(inf) would raise, int(2.5) would truncate)."""
    bad = ConfigError(f"{name}: expected an integer, got {value!r}")
    if isinstance(value, bool):
        raise bad
    if isinstance(value, str):
        try:
            value = float(value.replace("_", ""))
        except ValueError:
            raise bad from None
    if isinstance(value, float) and (not math.isfinite(value) or value != int(value)):
        raise bad
    try:
        return int(value)
    except (TypeError, ValueError):
        raise bad from None


def _resolve(cls: type, names: typing.Iterable[str]) -> dict[str, str]:
    """``{name as given: field name}`` for each of ``names`` that is a field of ``cls`` or an
    alias of one (the others are left out: the caller names them)."""
    known = {f.name for f in dataclasses.fields(cls)}
    alias_of = fields.aliases(cls)
    return {n: alias_of.get(n, n) for n in names if n in known or n in alias_of}


def _named_twice(resolved: dict[str, str], prefix: str) -> list[str]:
    """A problem for each field given under two spellings (its name and an alias): which one
    should win is not the config's guess to make."""
    spellings: dict[str, list[str]] = {}
    for given, name in resolved.items():
        spellings.setdefault(name, []).append(prefix + given)
    return [
        f"{' and '.join(given)} name the same field {prefix}{name}: give one"
        for name, given in spellings.items()
        if len(given) > 1
    ]


def _valid(cls: type) -> str:
    return ", ".join(sorted(f.name for f in dataclasses.fields(cls)))


def canonical_path(cls: type, dotted: str) -> str:
    """``dotted`` (``her.n_sampled_goal``) with every alias replaced by its field's name
    (``her.k``); parts that name no field are kept as given (the overrides then report them)."""
    out: list[str] = []
    node: Any = cls
    for part in dotted.split("."):
        is_config = isinstance(node, type) and dataclasses.is_dataclass(node)
        name = fields.aliases(node).get(part, part) if is_config else part
        out.append(name)
        node = typing.get_type_hints(node).get(name) if is_config else None
    return ".".join(out)


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """A ``cls`` built from a (nested) dict such as ``dataclasses.asdict`` writes; missing fields
    take their defaults."""
    resolved = _resolve(cls, data)
    unknown = sorted(set(data) - set(resolved))
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} field(s): {', '.join(unknown)}; valid: {_valid(cls)}")
    raise_problems(_named_twice(resolved, ""))
    hints = typing.get_type_hints(cls)
    kwargs = {name: coerce(hints[name], data[given], name) for given, name in resolved.items()}
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def apply_overrides(config: T, overrides: dict[str, Any]) -> T:
    """``config`` with dotted-path overrides applied (``{"sac.gamma": 0.95, "cf.verifier.horizon": 50}``)."""
    return _override(config, overrides, "")


def _unknown(key: str, cls: type, prefix: str) -> str:
    if prefix:
        return f"unknown field {prefix}{key} (valid {prefix.rstrip('.')} fields: {_valid(cls)})"
    return f"unknown config field {key!r} (valid: {_valid(cls)})"


def _override(obj: Any, overrides: dict[str, Any], prefix: str) -> Any:
    cls = type(obj)
    resolved = _resolve(cls, dict.fromkeys(key.partition(".")[0] for key in overrides))  # typed order
    problems = _named_twice(resolved, prefix)  # every bad override, not just the first: one line
    hints = typing.get_type_hints(cls)
    nested: dict[str, dict[str, Any]] = {}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        given, _, rest = key.partition(".")
        if given not in resolved:
            problems.append(_unknown(key, cls, prefix))
        elif rest:
            nested.setdefault(resolved[given], {})[rest] = value
        else:
            try:
                changes[resolved[given]] = coerce(hints[resolved[given]], value, prefix + resolved[given])
            except ConfigError as e:
                problems.append(str(e))
    for head, sub in nested.items():
        current = changes.get(head, getattr(obj, head))
        if not dataclasses.is_dataclass(current):
            problems.append(f"{prefix}{head} has no fields to set")
            continue
        try:
            changes[head] = _override(current, sub, f"{prefix}{head}.")
        except ConfigError as e:
            problems.append(str(e))
    raise_problems(problems)
    try:
        return dataclasses.replace(obj, **changes)
    except ValueError as e:
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: {e}") from None
