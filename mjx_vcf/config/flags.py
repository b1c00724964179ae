"""Command-line flags generated from a config dataclass: one flag per field, its help the
field's docstring, so a field is documented once and every flag follows it.

Why a small generator of our own and not tyro (what cleanrl's ``tyro.cli(Args)`` uses): tyro
builds the config from the flags and the class defaults alone, while a run's config is a method
preset with the flags applied on top (``--method per`` sets the HER and sampler fields, a flag
then changes one of them); ``train --resume`` must know which flags were typed, and how, to
refuse by its spelling each one that would change what the run computes; and the existing
spellings (``--steps``, ``--set a.b=v``) and one-line usage errors (``OneLineParser``) must keep
working. tyro returns the built object, not what was typed, and parses with its own argparse
fork, so each of these would be a workaround around it; it would also add a dependency
(with docstring_parser and rich) and import time to a ``--help`` that stays JAX-free and fast.
This module reads the same attribute docstrings tyro reads (:func:`~mjx_vcf.config.fields.field_docs`)
and uses stdlib argparse.

Spellings: a top-level field ``num_envs`` is ``--num-envs``, a nested one ``sac.batch_size`` is
``--sac.batch-size`` (tyro's style), and a boolean also gets ``--no-progress`` /
``--sac.no-clip-target-q``. A field's ``flag`` metadata replaces the generated spelling
(``--steps`` for ``total_steps``); each of its aliases adds one (``--her.n-sampled-goal``).
Integers and floats are parsed by argparse (``argument --steps: invalid int value: 'lots'``);
every other value goes to the config's own coercion (:mod:`mjx_vcf.config.overrides`) as text.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

from mjx_vcf.config import fields

GIVEN = "config_flags"
"""The namespace attribute that holds the config flags typed (see :func:`given`)."""


class _ConfigFlag(argparse.Action):
    """Records ``{dotted field: (flag as typed, value)}`` in the namespace, in the order typed
    (a later spelling of the same field wins, as a later ``--set`` does)."""

    def __init__(self, option_strings: list[str], dest: str, path: str, negative: str = "", **kw: Any):
        # No namespace attribute per flag: what was typed is all in GIVEN.
        super().__init__(option_strings, dest, default=argparse.SUPPRESS, **kw)
        self.path, self.negative = path, negative

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        if self.nargs == 0:  # a boolean: --x sets True, --no-x False
            values = option_string != self.negative
        recorded = dict(getattr(namespace, GIVEN, None) or {})
        recorded.pop(self.path, None)
        recorded[self.path] = (option_string, values)
        setattr(namespace, GIVEN, recorded)


def _plain(doc: str) -> str:
    """A docstring as help text: reST roles and literals as plain words, '%' escaped for argparse."""
    return re.sub(r":\w+:`~?([^`]+)`", r"\1", doc).replace("``", "").replace("%", "%%")


def given(args: argparse.Namespace) -> dict[str, tuple[str, Any]]:
    """``{dotted field: (flag as typed, value)}`` of every generated flag given, in typed order."""
    return dict(getattr(args, GIVEN, None) or {})


def _number(kind: type, optional: bool) -> Callable[[str], Any]:
    """argparse's ``type`` for an int or float field; 'none' reads as None where the field is
    optional. Named after ``kind``, so a bad value reads ``invalid int value: 'lots'``."""

    def parse(text: str) -> Any:
        return None if optional and text.strip().lower() in ("none", "null") else kind(text)

    parse.__name__ = kind.__name__
    return parse


def _value_kind(tp: Any) -> tuple[Any, bool]:
    """(the type without ``| None``, whether None was allowed)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return (args[0] if len(args) == 1 else tp), len(args) < len(typing.get_args(tp))
    return tp, False


def _spellings(f: dataclasses.Field, prefix: str) -> list[str]:
    """The field's flags: its own (``flag`` metadata) or the generated one, then its aliases."""
    own = fields.flag_of(f) or _generated(prefix, f.name)
    return [own, *(_generated(prefix, a) for a in fields.aliases_of(f))]


def _generated(prefix: str, name: str) -> str:
    return f"--{prefix}{name.replace('_', '-')}"


def _add_field(
    group: Any, f: dataclasses.Field, tp: Any, prefix: str, default: Any, doc: str, note: str
) -> None:
    kind, optional = _value_kind(tp)
    path = prefix + f.name
    help_text = _plain(" ".join(t for t in (doc, note, f"(default: {default})") if t))
    spellings = _spellings(f, prefix)
    if kind is bool:
        for flag in spellings:
            negative = flag.replace(f"--{prefix}", f"--{prefix}no-", 1)
            group.add_argument(
                flag,
                negative,
                action=_ConfigFlag,
                nargs=0,
                dest=path,
                path=path,
                negative=negative,
                help=help_text,
            )
            help_text = f"alias of {spellings[0]}"
        return
    if kind in (int, float):
        convert: Any = _number(kind, optional)
        metavar = kind.__name__.upper() + ("|none" if optional else "")
    else:
        convert = str
        metavar = "A,B,..." if typing.get_origin(kind) is tuple else "TEXT"
    for flag in spellings:
        group.add_argument(
            flag, action=_ConfigFlag, path=path, type=convert, metavar=metavar, help=help_text, dest=path
        )
        help_text = f"alias of {spellings[0]}"


def add_config_flags(
    parser: argparse.ArgumentParser,
    defaults: Any,
    notes: Mapping[str, str] | None = None,
    prefix: str = "",
    title: str = "config fields",
    description: str = "",
) -> None:
    """One flag per field of the config dataclass instance ``defaults`` (whose values the help
    shows as defaults), nested configs in one argument group each. ``notes``: text added to a
    field's help by dotted name."""
    notes = notes or {}
    cls: type = type(defaults)
    docs, hints = fields.field_docs(cls), typing.get_type_hints(cls)
    group = parser.add_argument_group(title, _plain(description) or None)
    nested = []
    for f in dataclasses.fields(cls):
        path, value = prefix + f.name, getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            nested.append((f, value, docs.get(f.name, "")))
            continue
        _add_field(group, f, hints[f.name], prefix, value, docs.get(f.name, ""), notes.get(path, ""))
    for f, value, doc in nested:
        add_config_flags(parser, value, notes, f"{prefix}{f.name}.", f"{prefix}{f.name}", doc)
