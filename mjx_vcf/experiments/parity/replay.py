"""Our side of the parity suite (:mod:`mjx_vcf.experiments.parity.suite`): the backends and model
variants compared against gymnasium, gymnasium's states moved into them, and the open-loop replay
of gymnasium's action sequences through a backend's ``step``.

The only simulation code written here is the scan that replays an action sequence; everything else
goes through :class:`envs.base.FetchEnv`, the physics backends and the model builder.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.model import (
    _named,
    _puck_prism_vertices,
    build_spec,
    env_setup_snapshot,
    model_index,
    reset_mocap_welds,
)
from envs.physics import MjxPhysics, MujocoPhysics
from envs.tasks import TaskSpec
from mjx_vcf.experiments.parity.gym import INTEGRATION_STATE


@dataclasses.dataclass(frozen=True)
class Variant:
    """A physics backend to compare against gymnasium, with a label."""

    label: str
    physics: Any  # MujocoPhysics or MjxPhysics
    model: mujoco.MjModel
    description: str


def _variant_from_spec(task: TaskSpec, label: str, spec: mujoco.MjSpec, description: str) -> Variant:
    """A C-MuJoCo backend on an edited spec, built exactly as envs.model builds its models."""
    model = spec.compile()
    reset_mocap_welds(model)
    physics = MujocoPhysics(model, task, model_index(model, task), env_setup_snapshot(model, task))
    return Variant(label, physics, model, description)


def trimming_variants(task: TaskSpec) -> list[Variant]:
    """Models between the original and the trimmed one, to measure what each edit costs.

    * ``original-no-base-contact``: the original model with only the base mesh's collisions off
      (what dropping the base-floor contact alone does);
    * ``trimmed-no-base-box``: edit 1 alone (robot meshes visual-only, no base-floor contact);
    * ``trimmed-box-margin0``: the trimmed model with the base box's margin 0 instead of the base
      mesh's 1 mm (as envs/model.py built it before the fix: such a box touches the floor only
      once the base has sunk into it);
    * Slide ``trimmed-cylinder``: edits 1+2 only (the original cylinder puck, 1 mm finger margins);
    * Slide ``trimmed-finger-margin``: the prism, but the fingers keep their 1 mm margin (C MuJoCo
      only: MJX has no margin for box-mesh pairs), to split edit 3's cost into its two parts;
    * Slide ``trimmed-prism64``: edit 3 with a 64-sided prism instead of 16 sides.
    """
    fingers = ("robot0:r_gripper_finger_link", "robot0:l_gripper_finger_link")

    def variant(
        label: str, description: str, collision: str, edit: Callable[[mujoco.MjSpec], None]
    ) -> Variant:
        spec = build_spec(task, collision)
        edit(spec)
        return _variant_from_spec(task, f"mujoco-{label}", spec, description)

    def set_attrs(*names: str, **attrs: Any) -> Callable[[mujoco.MjSpec], None]:
        def edit(spec: mujoco.MjSpec) -> None:
            for name in names:
                for k, v in attrs.items():
                    setattr(_named(spec.geoms, name), k, v)

        return edit

    out = [
        variant(
            "original-no-base-contact",
            "original, base mesh not colliding",
            "original",
            set_attrs("robot0:base_link", contype=0, conaffinity=0),
        ),
        variant(
            "trimmed-no-base-box",
            "edit 1 only: no base-floor contact",
            "trimmed",
            set_attrs("robot0:base_floor_box", contype=0),
        ),
        variant(
            "trimmed-box-margin0",
            "trimmed, base box margin 0",
            "trimmed",
            set_attrs("robot0:base_floor_box", margin=0.0),
        ),
    ]
    if task.name == "FetchSlide":

        def cylinder(spec: mujoco.MjSpec) -> None:
            set_attrs("object0", contype=1, conaffinity=1)(spec)
            set_attrs("object0_collision", contype=0, conaffinity=0)(spec)
            set_attrs(*fingers, margin=0.001)(spec)

        def prism64(spec: mujoco.MjSpec) -> None:
            puck = _named(spec.geoms, "object0")
            verts = _puck_prism_vertices(float(puck.size[0]), float(puck.size[1]), 64)
            _named(spec.meshes, "object0_prism").uservert = verts.ravel().tolist()

        out += [
            variant("trimmed-cylinder", "edits 1+2: puck stays a cylinder", "trimmed", cylinder),
            variant(
                "trimmed-finger-margin",
                "trimmed, 1 mm finger margins",
                "trimmed",
                set_attrs(*fingers, margin=0.001),
            ),
            variant("trimmed-prism64", "edit 3 with a 64-sided prism", "trimmed", prism64),
        ]
    return out


def transfer(physics: Any, model: mujoco.MjModel, state: np.ndarray) -> Any:
    """A backend physics value holding gymnasium's integration ``state`` (taken right after a
    reset, where gymnasium's data has just had a forward pass, so ours gets one too)."""
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state, INTEGRATION_STATE)
    mujoco.mj_forward(model, data)
    return physics.from_mjdata(data)


class Replayer:
    """Open-loop replay of action sequences through a backend's ``step``, batched and jitted.

    Returns per-step qpos/qvel (float64 on the host): positions are then computed from them by
    the same forward kinematics on both sides, so identical states give exactly zero error.
    """

    def __init__(self, variant: Variant):
        self.variant = variant
        phys = variant.physics
        is_mjx = isinstance(phys, MjxPhysics)

        def one(p0, actions):
            def body(p, a):
                p, _ = phys.step(p, a)
                return p, ((p.qpos, p.qvel) if is_mjx else p)

            return jax.lax.scan(body, p0, actions)[1]

        self._run = jax.jit(jax.vmap(one))
        self._is_mjx = is_mjx

    def __call__(self, states: Sequence[np.ndarray], actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = self.variant
        p0 = [transfer(v.physics, v.model, s) for s in states]
        p0 = jax.tree.map(lambda *xs: jnp.stack(xs), *p0)
        out = self._run(p0, jnp.asarray(actions, jnp.float32))
        if self._is_mjx:
            qpos, qvel = (np.asarray(x, np.float64) for x in out)
            return qpos, qvel
        bits = np.asarray(out)
        full = bits.reshape(-1, bits.shape[-1]).view(np.float64)
        data = mujoco.MjData(v.model)
        qpos, qvel = [], []
        for row in full:
            mujoco.mj_setState(v.model, data, row[: v.physics.state_size], INTEGRATION_STATE)
            qpos.append(data.qpos.copy())
            qvel.append(data.qvel.copy())
        lead = bits.shape[:-1]
        return np.array(qpos).reshape(*lead, -1), np.array(qvel).reshape(*lead, -1)


def positions(model: mujoco.MjModel, task: TaskSpec, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grip-site and object-site positions [..., 3] of qpos [..., nq] by forward kinematics."""
    idx = model_index(model, task)
    data = mujoco.MjData(model)
    flat = qpos.reshape(-1, qpos.shape[-1])
    grip, obj = np.empty((len(flat), 3)), np.zeros((len(flat), 3))
    for i, q in enumerate(flat):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        grip[i] = data.site_xpos[idx.grip_site]
        if task.has_object:
            obj[i] = data.site_xpos[idx.object_site]
    return grip.reshape(*qpos.shape[:-1], 3), obj.reshape(*qpos.shape[:-1], 3)
