"""What each config field is for, written on the field itself, and what its docstring says.

A run config is read by several parts of the system that each treat some fields specially: the
program cache ignores the host loop's fields, a pack lets its runs differ in their learner fields, a
``--resume`` may change only the fields that do not change what the run computes, and a grid
cell's hash leaves out its bookkeeping. Each of those is a *role* (:data:`ROLES`), set on the field
with :func:`field` (``field(2, host_only=True, unhashed=True)``) and read back with
:func:`fields_with_role`; a new role is one more entry of :data:`ROLES` and one more keyword on the
fields that have it. The same metadata holds a field's other spellings (``aliases``: accepted by
the overrides and as flags) and its command-line flag when that is not the generated one
(``flag``). :func:`field_docs` reads the per-field docstrings the CLI's help is made of.

A leaf (dataclasses, ast and inspect only): every config module imports it, JAX-free.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
from typing import Any

ROLES: dict[str, str] = {
    "host_only": "read only by the host loop (its schedule, logs and files), never by the device "
    "program: runs that differ only in these share one compiled Program",
    "per_group": "may differ between the runs of one packed Program (each run keeps its own learners, "
    "replay, sampler and channels; the rest is the shared env batch and schedule)",
    "learner_shape": "sets the shape of the learners' arrays (widths, batch, replay): the runs of one "
    "packed Program, one vmapped learner, must agree on it even where it is per_group",
    "resume_may_change": "a --resume may change it: the horizon (extended only) and fields that change "
    "how a run is logged, kept or placed, never what it computes",
    "unhashed": "left out of a grid cell's config hash: changing it leaves a finished cell finished",
}
"""Every field role and what it means. A role is a keyword of :func:`field`."""

_ROLES = "roles"
_ALIASES = "aliases"
_FLAG = "flag"


def field(
    default: Any = dataclasses.MISSING,
    *,
    default_factory: Any = dataclasses.MISSING,
    aliases: tuple[str, ...] = (),
    flag: str | None = None,
    **roles: bool,
) -> Any:
    """A dataclass field carrying its roles (keywords named in :data:`ROLES`, True where it has
    them), its ``aliases`` (other names the overrides and the CLI accept for it) and its CLI
    ``flag`` when that is not the generated ``--name``. An unknown role is a TypeError when the
    config class is defined, so a misspelt role cannot silently drop a field from its list."""
    unknown = sorted(set(roles) - set(ROLES))
    if unknown:
        raise TypeError(f"unknown field role(s) {', '.join(unknown)}; known: {', '.join(ROLES)}")
    metadata: dict[str, Any] = {
        _ROLES: frozenset(r for r, on in roles.items() if on),
        _ALIASES: tuple(aliases),
    }
    if flag is not None:
        metadata[_FLAG] = flag
    return dataclasses.field(default=default, default_factory=default_factory, metadata=metadata)


def roles_of(f: dataclasses.Field) -> frozenset[str]:
    """The roles of one dataclass field (none for a plain ``dataclasses.field``)."""
    return f.metadata.get(_ROLES, frozenset())


def fields_with_role(cls: type, role: str) -> tuple[str, ...]:
    """Names of ``cls``'s fields that have ``role``, in field order (``cls``: a config dataclass
    or an instance of one)."""
    if role not in ROLES:
        raise KeyError(f"unknown field role {role!r}; known: {', '.join(ROLES)}")
    return tuple(f.name for f in dataclasses.fields(cls) if role in roles_of(f))


def aliases_of(f: dataclasses.Field) -> tuple[str, ...]:
    """The other names of one dataclass field."""
    return f.metadata.get(_ALIASES, ())


def aliases(cls: type) -> dict[str, str]:
    """``{alias: field name}`` of ``cls``'s fields."""
    return {a: f.name for f in dataclasses.fields(cls) for a in aliases_of(f)}


def flag_of(f: dataclasses.Field) -> str | None:
    """The field's own CLI flag (``--steps``), or None where the generated spelling is its flag."""
    return f.metadata.get(_FLAG)


@functools.cache
def _class_nodes(path: str) -> dict[str, ast.ClassDef]:
    """The top-level classes of one source file, parsed once per process (``inspect.getsource``
    parses the whole module again for every class)."""
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), filename=path)
    return {node.name: node for node in tree.body if isinstance(node, ast.ClassDef)}


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field name: docstring}`` of a dataclass, from the string literal written under each
    field (PEP 257 attribute docstrings, the form tyro reads too), whitespace folded to single
    spaces. Read from the source, so it is empty where the source is not installed."""
    try:
        node = _class_nodes(inspect.getsourcefile(cls) or "").get(cls.__name__)
    except (OSError, TypeError, SyntaxError):
        return {}
    docs = {}
    for field_node, after in itertools.pairwise(node.body if node else []):
        if (
            isinstance(field_node, ast.AnnAssign)
            and isinstance(field_node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[field_node.target.id] = " ".join(after.value.value.split())
    return docs
