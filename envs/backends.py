"""The physics backends, one table: each backend's name, the :mod:`envs.physics` class that
implements it and what it can do.

The env constructor (:class:`envs.base.FetchEnv`), the run config's validation
(:class:`mjx_vcf.config.train.TrainConfig`), the CLI's help and the gymnasium vector env all read
this table, so a backend is added or changed in one place. Plain data, like :mod:`envs.tasks`:
configs and the CLI read it before JAX or MuJoCo is imported; the physics class itself is looked
up only when an env is built (:meth:`Backend.physics_class`).
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

AUTO = "auto"
"""Pick a backend from the JAX platform: :data:`AUTO_ON_ACCELERATOR` on a GPU/TPU, else
:data:`AUTO_ON_CPU`."""
AUTO_ON_ACCELERATOR = "mjx"
AUTO_ON_CPU = "mujoco"
ACCELERATOR_PLATFORMS = ("gpu", "cuda", "rocm", "tpu")
"""``jax.default_backend()`` values that count as an accelerator for :data:`AUTO`."""


@dataclasses.dataclass(frozen=True)
class Backend:
    """One physics backend and its capabilities."""

    name: str
    """The name configs, the CLI and ``envs.make(backend=...)`` use."""
    physics: str
    """Its class in :mod:`envs.physics` (an implementation of ``envs.physics.Physics``)."""
    summary: str
    """What it is, in a few words."""
    on_device: bool
    """Steps inside the jitted program on the accelerator (False: a host callback)."""
    original_collision: bool
    """Can run gymnasium's original collision meshes (``collision='original'``)."""
    zero_margins: bool
    """Needs every geom margin zeroed (MuJoCo Warp implements no margin for its box-box and
    multi-CCD collisions)."""
    batch_buffers: bool
    """Shares contact buffers across a vmapped batch, sized by ``EnvConfig.max_worlds``, so a
    caller that knows its batch size passes it."""
    options: tuple[tuple[str, str], ...] = ()
    """``(EnvConfig field, physics constructor argument)`` pairs the backend takes."""

    def physics_class(self) -> type[Any]:
        """The implementing class (imports :mod:`envs.physics`, hence JAX and MuJoCo)."""
        return getattr(importlib.import_module("envs.physics"), self.physics)

    def physics_options(self, config: Any) -> dict[str, Any]:
        """The constructor arguments of :meth:`physics_class` taken from an ``EnvConfig``."""
        return {arg: getattr(config, field) for field, arg in self.options}


BACKENDS: dict[str, Backend] = {
    b.name: b
    for b in (
        Backend(
            name="mjx",
            physics="MjxPhysics",
            summary="MJX's JAX implementation, on device",
            on_device=True,
            original_collision=False,
            zero_margins=False,
            batch_buffers=False,
        ),
        Backend(
            name="warp",
            physics="WarpPhysics",
            summary="MJX's MuJoCo Warp implementation, on device; needs warp-lang",
            on_device=True,
            original_collision=False,
            zero_margins=True,
            batch_buffers=True,
            options=(("max_worlds", "max_worlds"), ("warp_graph_mode", "graph_mode")),
        ),
        Backend(
            name="mujoco",
            physics="MujocoPhysics",
            summary="C MuJoCo through a host callback, threaded over the batch",
            on_device=False,
            original_collision=True,
            zero_margins=False,
            batch_buffers=False,
            options=(("threads", "threads"),),
        ),
    )
}


def choices() -> tuple[str, ...]:
    """Every value a ``backend`` setting may take: :data:`AUTO` and the table's names."""
    return (AUTO, *BACKENDS)


def help_text() -> str:
    """The CLI's help for a ``--backend`` flag."""
    return " | ".join(choices())


def unknown(name: str) -> str:
    """The one-line error for a backend name that is not in the table."""
    return f"unknown physics backend {name!r}; valid: {', '.join(choices())}"


def resolve(name: str, platform: str) -> Backend:
    """The backend ``name`` selects on JAX platform ``platform`` (``jax.default_backend()``);
    ValueError for a name that is not :func:`choices`."""
    if name == AUTO:
        name = AUTO_ON_ACCELERATOR if platform in ACCELERATOR_PLATFORMS else AUTO_ON_CPU
    if name not in BACKENDS:
        raise ValueError(unknown(name))
    return BACKENDS[name]


def with_original_collision() -> tuple[str, ...]:
    """The backends that run gymnasium's original collision meshes."""
    return tuple(n for n, b in BACKENDS.items() if b.original_collision)
