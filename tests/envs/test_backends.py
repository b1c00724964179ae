"""The physics-backend table (envs/backends.py) is what the env, the config and the CLI read."""

from __future__ import annotations

import inspect

import pytest

from envs import backends
from envs.base import EnvConfig, resolve_backend
from mjx_vcf.cli import build_parser
from mjx_vcf.config.train import TrainConfig


@pytest.mark.parametrize("name", list(backends.BACKENDS))
def test_each_backend_names_its_physics_class_and_its_arguments(name):
    spec = backends.BACKENDS[name]
    cls = spec.physics_class()
    assert cls.name == name
    params = inspect.signature(cls.__init__).parameters
    options = spec.physics_options(EnvConfig(max_worlds=7, threads=3))
    assert set(options) <= set(params), f"{cls.__name__} takes {sorted(options)}"
    assert set(options) == set(params) - {"self", "model", "task", "index", "snapshot"}
    assert all(hasattr(EnvConfig, field) for field, _ in spec.options)


def test_auto_and_unknown_names():
    # warp on an NVIDIA GPU where its pinned warp-lang is installed, else MJX-JAX on any accelerator
    assert backends.auto_choice("gpu", warp=True) == "warp"
    assert backends.auto_choice("gpu", warp=False) == "mjx"
    assert backends.auto_choice("tpu", warp=True) == "mjx"
    assert backends.auto_choice("rocm", warp=True) == "mjx"
    assert backends.auto_choice("cpu", warp=True) == "mujoco"
    assert backends.resolve("auto", "gpu").name == ("warp" if backends.warp_installed() else "mjx")
    assert backends.resolve("auto", "tpu").name == "mjx"
    assert backends.resolve("auto", "cpu").name == "mujoco"
    assert backends.resolve("warp", "cpu").name == "warp"
    assert resolve_backend("auto") == "mujoco"  # the tests run on CPU JAX
    with pytest.raises(ValueError, match=r"unknown physics backend 'cuda'; valid: auto, mjx, warp, mujoco"):
        backends.resolve("cuda", "gpu")
    assert backends.choices() == ("auto", "mjx", "warp", "mujoco")


def test_config_validation_reads_the_table():
    for name in backends.choices():
        assert TrainConfig(backend=name).problems() == []
    assert TrainConfig(backend="cuda").problems() == [
        "backend 'cuda' unknown; valid: auto, mjx, warp, mujoco"
    ]
    for name, spec in backends.BACKENDS.items():
        problems = TrainConfig(backend=name, collision="original").problems()
        if spec.original_collision:
            assert problems == []
        else:
            assert problems == ["collision 'original' runs only on the mujoco backend"]


def test_cli_help_names_every_backend_of_the_table():
    """The flags' help is the TrainConfig field docstring: it must keep naming every backend."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for command in ("train", "demo"):
        backend = next(a for a in sub.choices[command]._actions if a.dest == "backend")
        assert all(f"'{name}'" in backend.help for name in backends.choices()), backend.help
    assert backends.help_text() == "auto | mjx | warp | mujoco"
