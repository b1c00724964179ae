"""Fetch Reach/Push/PickAndPlace/Slide as functional, vmappable JAX environments.

``envs.make("FetchPush", backend="mjx")`` returns a :class:`envs.base.FetchEnv`; ``envs.names()``
lists the registry. ``envs.make("ToyReach")`` returns the toy goal env of :mod:`envs.toy` (FetchReach's
API and shapes on a point mass, for fast tests).

Importing the package imports no JAX or MuJoCo: the task registry (:mod:`envs.tasks`) is plain
data that configs and the CLI read before anything heavy is loaded, so the env classes
(``EnvConfig``, ``FetchEnv``, ``State``) resolve lazily (PEP 562), on first use or on ``make``.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

from envs.xla_cpu import use_cpu_defaults

# Headless rendering: the GL backend must be chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

try:  # mjx_vcf/Fetch*-v4 ids; gymnasium is optional for the functional envs (GPU images lack it)
    from envs.gym_registration import register_gymnasium as register_gymnasium
except ModuleNotFoundError as e:
    if e.name != "gymnasium":
        raise
from envs.tasks import REGISTRY, TASKS, TOY_TASKS

use_cpu_defaults()  # before JAX's CPU backend starts (envs/xla_cpu.py says why)

_LAZY = ("EnvConfig", "FetchEnv", "State")
"""Names of :mod:`envs.base` (which imports JAX and MuJoCo) that the package exports."""


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module("envs.base"), name)
    globals()[name] = value
    return value


def names() -> list[str]:
    """The Fetch task names (the gymnasium ids' tasks); the toy envs are ``envs.tasks.TOY_TASKS``."""
    return list(TASKS)


def make(name: str, **config) -> Any:
    """Build a registered env: a Fetch task (an :class:`envs.base.FetchEnv`; ``config`` fields are
    those of :class:`envs.base.EnvConfig`) or a toy env (:func:`envs.toy.make`, which ignores them).

    Accepts the gymnasium ids too (``"FetchPush-v4"``).
    """
    if name.endswith("-v4"):
        name = name[: -len("-v4")]
    if name not in REGISTRY:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(REGISTRY)}")
    if name in TOY_TASKS:
        return importlib.import_module("envs.toy").make(name, **config)
    base = importlib.import_module("envs.base")
    return base.FetchEnv(base.EnvConfig(task=name, **config))


__all__ = ["EnvConfig", "FetchEnv", "State", "make", "names"]
