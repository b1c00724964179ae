"""A mypy plugin for ``flax.struct.dataclass``: the classes it decorates get the ``replace`` method
flax adds at run time (``dataclasses.replace`` bound to the instance), which mypy cannot see, so
every ``state.replace(...)`` of the project's pytrees is checked instead of reported as missing."""

from __future__ import annotations

from collections.abc import Callable

from mypy.nodes import ARG_STAR2, Argument, Var
from mypy.plugin import ClassDefContext, Plugin
from mypy.plugins.common import add_method_to_class
from mypy.types import AnyType, TypeOfAny

DECORATORS = frozenset({"flax.struct.dataclass"})
"""Full names of the decorators that add ``replace``."""


def _add_replace(ctx: ClassDefContext) -> None:
    info = ctx.cls.info
    if "replace" in info.names:
        return
    kwargs = Argument(
        Var("changes", AnyType(TypeOfAny.explicit)), AnyType(TypeOfAny.explicit), None, ARG_STAR2
    )
    self_type = ctx.api.named_type(info.fullname) if info.fullname else AnyType(TypeOfAny.special_form)
    add_method_to_class(ctx.api, ctx.cls, "replace", [kwargs], self_type)


class FlaxStructPlugin(Plugin):
    """Adds ``replace(**changes) -> Self`` to every ``flax.struct.dataclass``."""

    def get_class_decorator_hook(self, fullname: str) -> Callable[[ClassDefContext], None] | None:
        return _add_replace if fullname in DECORATORS else None


def plugin(version: str) -> type[Plugin]:
    return FlaxStructPlugin
