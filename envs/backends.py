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
import importlib.metadata
from typing import Any

AUTO = "auto"
"""Pick a backend from the JAX platform and what is installed: :data:`AUTO_ON_CUDA` on an NVIDIA
GPU where warp-lang :data:`WARP_VERSION` is installed, :data:`AUTO_ON_ACCELERATOR` on any other
GPU/TPU, :data:`AUTO_ON_CPU` on a CPU. Why warp first on a GPU: on an NVIDIA H200 (2026-12-24) its
FetchPush env stepped 61,064 env-steps/s at batch 1,536 (the 3 seeds x 512 envs training batch)
against MJX-JAX's 5,933 (10.3x, measured back to back on one host) with the same scripted success
as C MuJoCo (benchmarks/results/h200_2026-12-24/)."""
AUTO_ON_CUDA = "warp"
AUTO_ON_ACCELERATOR = "mjx"
AUTO_ON_CPU = "mujoco"
ACCELERATOR_PLATFORMS = ("gpu", "cuda", "rocm", "tpu")
"""``jax.default_backend()`` values that count as an accelerator for :data:`AUTO`."""
CUDA_PLATFORMS = ("gpu", "cuda")
"""The platforms MuJoCo Warp's CUDA kernels run on (jaxlib's CUDA build reports ``gpu``)."""
WARP_VERSION = "1.14.0"
"""The warp-lang MJX 3.11's Warp FFI works with (1.19 removed a symbol it imports): the ``warp``
extra pins it, and :data:`AUTO` only picks warp when this version is installed."""


def warp_installed() -> bool:
    """True where warp-lang :data:`WARP_VERSION` is installed (read from its metadata: nothing is
    imported)."""
    try:
        return importlib.metadata.version("warp-lang") == WARP_VERSION
    except importlib.metadata.PackageNotFoundError:
        return False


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
        name = auto_choice(platform, warp_installed())
    if name not in BACKENDS:
        raise ValueError(unknown(name))
    return BACKENDS[name]


def auto_choice(platform: str, warp: bool) -> str:
    """The backend :data:`AUTO` names on JAX platform ``platform``, ``warp``: whether warp-lang
    :data:`WARP_VERSION` is installed."""
    if platform in CUDA_PLATFORMS and warp:
        return AUTO_ON_CUDA
    return AUTO_ON_ACCELERATOR if platform in ACCELERATOR_PLATFORMS else AUTO_ON_CPU


def with_original_collision() -> tuple[str, ...]:
    """The backends that run gymnasium's original collision meshes."""
    return tuple(n for n, b in BACKENDS.items() if b.original_collision)
