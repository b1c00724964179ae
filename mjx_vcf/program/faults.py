"""Test-only fault injection, switched on by the ``MJX_VCF_FAULT`` environment variable.

Used by ``tests/reliability`` and ``benchmarks/soak.py`` to show that the trainer detects bad
values where they appear and survives being killed; never set it in a real run. The value is a
comma-separated list of ``NAME@N``:

* **Device faults** ``{nan,inf}_{obs,reward,loss}@STEP`` and ``{nan,inf,neg}_priority@STEP``
  corrupt one value inside the jitted training program during the vector step in which the
  per-seed env-step counter reaches ``STEP`` (use a multiple of ``num_envs``; the updates only run
  after the warm-up, so ``reward``/``loss``/``priority`` need ``STEP > warmup_steps``):

  - ``obs``: the observation the policy acts on (env 0 of every seed, first component), which is
    also what enters the replay buffer;
  - ``reward``: the first reward of every update's (HER-relabelled) batch;
  - ``loss``: the first importance weight of every update's batch, so the critic loss and its
    gradients become non-finite;
  - ``priority``: the first |TD error| handed to ``sampling.update`` (which has a guard: the row
    gets the insertion priority and is counted as ``td_rejected``; the run goes on).

  ``NAME@STEP:MEMBER`` corrupts one learner only: row ``MEMBER`` of the program's member axis (a
  pack's runs' seeds in order, e.g. 3 is the second seed of the second run of two-seed runs).

* **Kill faults** ``kill_ckpt_{write,commit,meta}@ROUND`` SIGKILL the process while it saves the
  checkpoint of episode round ``ROUND``: ``write`` while orbax is writing the temporary directory
  (a watcher thread fires once the array directory appears), ``commit`` after orbax renamed it into
  place but before ``meta.json`` exists, ``meta`` after ``meta.json.tmp`` is written but before
  its atomic rename.

Zero cost when unset: :meth:`FaultPlan.inject` returns its input unchanged at trace time for a
source with no fault, so a normal run compiles exactly the program it would without this module.
Device faults are read once, when :class:`~mjx_vcf.program.program.Program` is built (a static flag of the
compiled program); kill faults are read at every checkpoint save.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp

from mjx_vcf.config.train import ConfigError

ENV_VAR = "MJX_VCF_FAULT"

DEVICE_SOURCES: dict[str, tuple[str, ...]] = {
    "obs": ("nan", "inf"),
    "reward": ("nan", "inf"),
    "loss": ("nan", "inf"),
    "priority": ("nan", "inf", "neg"),
}
"""Injection site -> the values it can be corrupted with."""

VALUES: dict[str, float] = {"nan": float("nan"), "inf": float("inf"), "neg": -1.0}

CHECKPOINT_PHASES = ("write", "commit", "meta")
"""Where in ``checkpoint.save`` a ``kill_ckpt_<phase>`` fault fires (see the module docstring)."""

ORBAX_TMP_MARKER = ".orbax-checkpoint-tmp"
"""What orbax appends to a step directory's name while writing it."""


@dataclasses.dataclass(frozen=True)
class Fault:
    """One parsed ``NAME@N`` entry."""

    name: str
    """``nan_obs``, ``neg_priority``, ``kill_ckpt_write``, ..."""
    at: int
    """Env step (device faults) or episode round of the checkpoint (kill faults)."""
    member: int | None = None
    """Device faults: the one learner (member-axis row) corrupted; None: every learner."""

    @property
    def source(self) -> str:
        """Injection site of a device fault (``obs``, ``reward``, ``loss``, ``priority``)."""
        return self.name.split("_", 1)[1]

    @property
    def value(self) -> float:
        return VALUES[self.name.split("_", 1)[0]]


def _known_names() -> list[str]:
    device = [f"{v}_{s}" for s, values in DEVICE_SOURCES.items() for v in values]
    return device + [f"kill_ckpt_{p}" for p in CHECKPOINT_PHASES]


def parse(spec: str) -> tuple[Fault, ...]:
    """Faults of an ``MJX_VCF_FAULT`` value; raises ConfigError naming the bad entry."""
    faults = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        name, sep, rest = item.partition("@")
        at, colon, member = rest.strip().partition(":")
        member_ok = not colon or (member.isdigit() and not name.startswith("kill_"))
        if name not in _known_names() or not sep or not at.isdigit() or not member_ok:
            raise ConfigError(
                f"{ENV_VAR}: cannot read {item!r}; expected NAME@N (a device fault: or NAME@N:MEMBER) "
                f"with NAME one of {', '.join(_known_names())}"
            )
        faults.append(Fault(name, int(at), int(member) if colon else None))
    return tuple(faults)


@dataclasses.dataclass(frozen=True)
class FaultPlan:
    """The device faults of one compiled program (hashable, static)."""

    faults: tuple[Fault, ...] = ()
    stride: int = 1
    """Env steps per seed and vector step (``num_envs``): the window in which ``at`` falls."""

    @classmethod
    def from_env(cls, stride: int, environ: Mapping[str, str] = os.environ) -> FaultPlan:
        faults = parse(environ.get(ENV_VAR, ""))
        return cls(tuple(f for f in faults if not f.name.startswith("kill_")), stride)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def inject(self, source: str, x: Any, env_steps: Any, member: Any = None) -> Any:
        """``x`` with its first entry corrupted during the vector step whose post-step env-step
        counter ``env_steps`` is the first to reach a fault's ``at`` (traced). ``x``: an array
        (``[..., B]``: entry 0 of the last axis) or an observation dict (``observation[..., 0, 0]``).
        ``member``: the learner index of ``x`` (a scalar inside the member vmap, or ``[M]`` for the
        rows of a member-axis ``x``), which a fault naming one learner must match. Returns ``x``
        itself, at trace time, when ``source`` has no fault."""
        assert source in DEVICE_SOURCES, source
        for fault in self.faults:
            if fault.source != source:
                continue
            hit = (env_steps >= fault.at) & (env_steps - self.stride < fault.at)
            if fault.member is not None:
                hit = hit & (member == fault.member)
            if isinstance(x, Mapping):
                obs = x["observation"]
                x = {**x, "observation": obs.at[..., 0, 0].set(jnp.where(hit, fault.value, obs[..., 0, 0]))}
            else:
                x = x.at[..., 0].set(jnp.where(hit, jnp.asarray(fault.value, x.dtype), x[..., 0]))
        return x


# -- kill faults (host side, checkpoint.save) ----------------------------------------------------


def _kill(message: str) -> None:
    print(f"[fault] SIGKILL {message}", file=sys.stderr, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)


def _kill_during_write(root: str, step: int, timeout_s: float = 30.0) -> None:
    """Watch ``root`` from a thread and SIGKILL once orbax's temporary directory for ``step`` holds
    its array directory, i.e. while the arrays are being written."""
    prefix = f"{step}{ORBAX_TMP_MARKER}"

    def watch() -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                tmp = [n for n in os.listdir(root) if n.startswith(prefix)]
                if tmp and os.path.isdir(os.path.join(root, tmp[0], "default")):
                    _kill(f"while orbax writes {os.path.join(root, tmp[0])}")
            except OSError:
                pass
            time.sleep(0.0005)

    threading.Thread(target=watch, name="fault-kill", daemon=True).start()


def checkpoint_phase(phase: str, step: int, root: str, environ: Mapping[str, str] = os.environ) -> None:
    """Called by ``checkpoint.save`` at each ``phase`` of saving ``step`` under ``root``; SIGKILLs
    the process when ``MJX_VCF_FAULT`` asks for ``kill_ckpt_<phase>@<step>``. A ``write`` kill that
    the save outran (the write finished before the watcher saw it) fires at ``commit`` instead."""
    spec = environ.get(ENV_VAR, "")
    if not spec:
        return
    faults = parse(spec)
    if phase == "commit" and Fault("kill_ckpt_write", step) in faults:
        _kill(f"after the write of checkpoint {step} (the write finished before the watcher fired)")
    if Fault(f"kill_ckpt_{phase}", step) not in faults:
        return
    if phase == "write":
        _kill_during_write(root, step)
    else:
        _kill(f"at checkpoint phase {phase!r} of round {step}")
