"""Fetch Reach/Push/PickAndPlace/Slide as functional, vmappable JAX environments.

``envs.make("FetchPush", backend="mjx")`` returns a :class:`envs.base.FetchEnv`; ``envs.names()``
lists the registry.
"""

from __future__ import annotations

import os

# Headless rendering: the GL backend must be chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from envs.base import EnvConfig, FetchEnv, State

try:  # mjx_vcf/Fetch*-v4 ids; gymnasium is optional for the functional envs (GPU images lack it)
    from envs.gym_registration import register_gymnasium as register_gymnasium
except ModuleNotFoundError as e:
    if e.name != "gymnasium":
        raise
from envs.tasks import TASKS


def names() -> list[str]:
    """Registered task names."""
    return list(TASKS)


def make(name: str, **config) -> FetchEnv:
    """Build a registered Fetch env; ``config`` fields are those of :class:`EnvConfig`.

    Accepts the gymnasium ids too (``"FetchPush-v4"``).
    """
    if name.endswith("-v4"):
        name = name[: -len("-v4")]
    if name not in TASKS:
        raise ValueError(f"unknown Fetch env {name!r}; valid: {', '.join(TASKS)}")
    return FetchEnv(EnvConfig(task=name, **config))


__all__ = ["EnvConfig", "FetchEnv", "State", "make", "names"]
