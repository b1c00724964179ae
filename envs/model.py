"""Builds the Fetch MuJoCo models from the XML and meshes shipped inside gymnasium-robotics.

Nothing of the Fetch assets is copied into this repository: the XML is read from the installed
package and edited in memory with `mujoco.MjSpec`.

Two collision models:

* ``"original"``: the package's XML unchanged (exactly what gymnasium's ``Fetch*-v4`` simulate).
  C MuJoCo only: MJX cannot load its collision meshes with non-zero margins, and trimmed to margin
  0 it takes ~10 minutes to compile.
* ``"trimmed"``: what every backend simulates by default. Every edit and the reason for it:

  1. Robot link meshes become visual-only (``contype = conaffinity = 0``, margin 0). In
     gymnasium's Fetch the contacts that actually occur are floor-base, table-object,
     finger-table, finger-object and floor-object (counted over random and scripted episodes by
     ``python -m mjx_vcf.experiments.parity.suite FetchPush --contacts``); link-link self contacts and
     palm contacts are rare. The finger boxes, the object, the table and the floor keep their
     original geometry.
  2. A thin box under the base that collides with the floor only (bit 2 of
     contype/conaffinity): the base mesh resting on the floor is the most frequent contact of all,
     and removing it shifts the arm's steady state enough to move a pushed block by ~2 cm.
  3. FetchSlide's puck: MJX has no box-cylinder collision, so the cylinder stays as the visual
     (and the inertial) geom and a convex prism of equal cross-section area and height becomes the
     colliding geom (massless, so the body's inertia is the cylinder's). MJX has no margin for
     box-mesh pairs, so in Slide the finger boxes' 0.001 m margin is set to 0.

  docs/PARITY.md reports what each edit costs in trajectory error against the original model.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import math
import os
from typing import Literal

import mujoco
import numpy as np

from envs.tasks import TASKS, TaskSpec

CollisionModel = Literal["original", "trimmed"]
COLLISION_MODELS: tuple[str, ...] = ("original", "trimmed")

# Contact bit used by the base box and the floor only (the default bit 1 is everything else).
_FLOOR_ONLY_BIT = 2
# Sides of the convex prism that stands in for the Slide puck's cylinder in collisions.
PUCK_PRISM_SIDES = 16


def fetch_asset_dir() -> str:
    """Folder of the Fetch XML files inside the installed gymnasium-robotics package.

    Located without importing the package (its ``__init__`` registers every env family and pulls
    in PettingZoo), so a machine that carries only the package's asset folder works too.
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(
            "gymnasium-robotics is needed for the Fetch assets: pip install gymnasium-robotics==1.4.2"
        )
    for root in spec.submodule_search_locations:
        path = os.path.join(root, "envs", "assets", "fetch")
        if os.path.isdir(path):
            return path
    raise FileNotFoundError(f"no envs/assets/fetch under {list(spec.submodule_search_locations)}")


def _mesh_body_frame_vertices(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """Vertices of a mesh geom expressed in its parent body's frame."""
    mesh_id = model.geom_dataid[geom_id]
    adr, num = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    verts = model.mesh_vert[adr : adr + num].astype(np.float64)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[geom_id])
    return verts @ rot.reshape(3, 3).T + model.geom_pos[geom_id]


def _puck_prism_vertices(radius: float, half_height: float, sides: int) -> np.ndarray:
    """Regular prism with the cylinder's cross-section area (so contact area is preserved)."""
    r = radius * math.sqrt(2 * math.pi / (sides * math.sin(2 * math.pi / sides)))
    ang = 2 * math.pi * np.arange(sides) / sides
    ring = np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)
    top = np.concatenate([ring, np.full((sides, 1), half_height)], axis=1)
    bottom = np.concatenate([ring, np.full((sides, 1), -half_height)], axis=1)
    return np.concatenate([top, bottom], axis=0)


def _named(elements, name: str):
    """Look an element up by iterating: MjSpec's own name lookups (``spec.geom(name)``) go stale
    after ``add_geom`` in mujoco 3.11 and return the wrong element."""
    for element in elements:
        if element.name == name:
            return element
    raise KeyError(f"{name!r} not in the Fetch spec")


def build_spec(task: TaskSpec, collision: CollisionModel) -> mujoco.MjSpec:
    """The task's MjSpec with the chosen collision model applied (see module docstring)."""
    if collision not in COLLISION_MODELS:
        raise ValueError(f"unknown collision model {collision!r}; valid: {', '.join(COLLISION_MODELS)}")
    spec = mujoco.MjSpec.from_file(os.path.join(fetch_asset_dir(), task.xml_file))
    if collision == "original":
        return spec

    # Measure the base mesh once on the untouched model so the box sits where the mesh rests.
    original = spec.compile()
    base_gid = mujoco.mj_name2id(original, mujoco.mjtObj.mjOBJ_GEOM, "robot0:base_link")
    base_verts = _mesh_body_frame_vertices(original, base_gid)
    lo, hi = base_verts.min(axis=0), base_verts.max(axis=0)
    # Read before the loop below zeroes the mesh margins: the box keeps the mesh's 1 mm margin,
    # without which it only touches the floor once the base has sunk into it (docs/PARITY.md).
    base_margin = float(original.geom_margin[base_gid])

    base_geom = None
    for geom in spec.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.name.startswith("robot0:"):
            geom.contype = 0
            geom.conaffinity = 0
            geom.margin = 0.0
            if geom.name == "robot0:base_link":
                base_geom = geom
        elif geom.name == "floor0":
            geom.conaffinity = geom.conaffinity | _FLOOR_ONLY_BIT
    assert base_geom is not None, "robot0:base_link geom not found in the Fetch XML"

    base_body = _named(spec.bodies, "robot0:base_link")
    box_half_z = 0.005
    base_body.add_geom(
        name="robot0:base_floor_box",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, box_half_z],
        pos=[(hi[0] + lo[0]) / 2, (hi[1] + lo[1]) / 2, lo[2] + box_half_z],
        contype=_FLOOR_ONLY_BIT,
        conaffinity=0,
        margin=base_margin,
        solimp=list(base_geom.solimp),
        solref=list(base_geom.solref),
        mass=0.0,
        rgba=[0.0, 0.0, 0.0, 0.0],
        group=3,
    )

    if task.name == "FetchSlide":
        puck = _named(spec.geoms, "object0")
        assert puck.type == mujoco.mjtGeom.mjGEOM_CYLINDER
        radius, half_height = float(puck.size[0]), float(puck.size[1])
        spec.add_mesh(
            name="object0_prism",
            uservert=_puck_prism_vertices(radius, half_height, PUCK_PRISM_SIDES).ravel().tolist(),
        )
        puck.contype = 0
        puck.conaffinity = 0
        # MJX implements no margin for box-mesh pairs: the finger boxes' 0.001 m margin goes to 0
        # here (only in Slide, the one task with a mesh collider).
        for finger in ("robot0:r_gripper_finger_link", "robot0:l_gripper_finger_link"):
            _named(spec.geoms, finger).margin = 0.0
        _named(spec.bodies, "object0").add_geom(
            name="object0_collision",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname="object0_prism",
            condim=puck.condim,
            friction=list(puck.friction),
            solimp=list(puck.solimp),
            solref=list(puck.solref),
            mass=0.0,
            rgba=[0.0, 0.0, 0.0, 0.0],
            group=3,
        )
    return spec


def reset_mocap_welds(model: mujoco.MjModel) -> None:
    """gymnasium-robotics' ``reset_mocap_welds``: overwrite eq_data[:7] of every weld.

    It writes ``[0, 0, 0, 0, 0, 0, 1]`` over the anchor and the first four relpose numbers, which
    is a model edit, so it is applied to every model we build, whatever the backend.
    """
    for i in range(model.neq):
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            model.eq_data[i, :7] = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


@dataclasses.dataclass(frozen=True)
class ModelIndex:
    """Ids and addresses the env needs, resolved once per model."""

    grip_site: int
    object_site: int  # -1 without an object
    gripper_body: int
    object_qpos_adr: int  # -1 without an object
    finger_qpos_adr: tuple[int, int]  # the last two "robot*" joints, as robot_get_obs orders them
    finger_dof_adr: tuple[int, int]
    actuator_qpos_adr: tuple[int, ...]  # qpos address each actuator's joint (ctrl = qpos + a)
    mocap_id: int
    grip_site_body: int
    object_site_body: int


def model_index(model: mujoco.MjModel, task: TaskSpec) -> ModelIndex:
    def nid(obj: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(model, obj, name)
        if i < 0:
            raise KeyError(f"{name!r} not found in the {task.name} model")
        return int(i)

    robot_joints = [
        j
        for j in range(model.njnt)
        if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or "").startswith("robot")
    ]
    fingers = robot_joints[-2:]
    grip = nid(mujoco.mjtObj.mjOBJ_SITE, "robot0:grip")
    obj_site = nid(mujoco.mjtObj.mjOBJ_SITE, "object0") if task.has_object else -1
    mocap_body = nid(mujoco.mjtObj.mjOBJ_BODY, "robot0:mocap")
    return ModelIndex(
        grip_site=grip,
        object_site=obj_site,
        gripper_body=nid(mujoco.mjtObj.mjOBJ_BODY, "robot0:gripper_link"),
        object_qpos_adr=(
            int(model.jnt_qposadr[nid(mujoco.mjtObj.mjOBJ_JOINT, "object0:joint")]) if task.has_object else -1
        ),
        finger_qpos_adr=(int(model.jnt_qposadr[fingers[0]]), int(model.jnt_qposadr[fingers[1]])),
        finger_dof_adr=(int(model.jnt_dofadr[fingers[0]]), int(model.jnt_dofadr[fingers[1]])),
        actuator_qpos_adr=tuple(int(model.jnt_qposadr[model.actuator_trnid[i, 0]]) for i in range(model.nu)),
        mocap_id=int(model.body_mocapid[mocap_body]),
        grip_site_body=int(model.site_bodyid[grip]),
        object_site_body=int(model.site_bodyid[obj_site]) if task.has_object else -1,
    )


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """gymnasium's post-``_env_setup`` state: what every reset starts from."""

    time: float
    qpos: np.ndarray
    qvel: np.ndarray  # non-zero: the 10 warm-up steps leave the arm moving
    initial_gripper_xpos: np.ndarray
    height_offset: float  # object site z after setup (0.0 for Reach)


def _set_joint_qpos(model: mujoco.MjModel, data: mujoco.MjData, name: str, value) -> None:
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    adr = model.jnt_qposadr[j]
    value = np.atleast_1d(np.asarray(value, dtype=np.float64))
    data.qpos[adr : adr + value.shape[0]] = value


def env_setup_snapshot(model: mujoco.MjModel, task: TaskSpec) -> Snapshot:
    """Replays gymnasium's ``MujocoFetchEnv._env_setup`` in C MuJoCo and records the result.

    ``model`` must already have had :func:`reset_mocap_welds` applied.
    """
    data = mujoco.MjData(model)
    for name, value in task.initial_qpos.items():
        _set_joint_qpos(model, data, name, value)
    mujoco.mj_forward(model, data)  # reset_mocap_welds ends with a forward
    mujoco.mj_forward(model, data)
    idx = model_index(model, task)
    target = np.array([-0.498, 0.005, -0.431 + task.gripper_extra_height]) + data.site_xpos[idx.grip_site]
    data.mocap_pos[idx.mocap_id] = target
    data.mocap_quat[idx.mocap_id] = np.array([1.0, 0.0, 1.0, 0.0])
    for _ in range(10):
        mujoco.mj_step(model, data, nstep=task.n_substeps)
    return Snapshot(
        time=float(data.time),
        qpos=data.qpos.copy(),
        qvel=data.qvel.copy(),
        initial_gripper_xpos=data.site_xpos[idx.grip_site].copy(),
        height_offset=float(data.site_xpos[idx.object_site][2]) if task.has_object else 0.0,
    )


def zero_contact_margins(spec: mujoco.MjSpec) -> None:
    """Set every geom's margin to 0 (MuJoCo Warp's box-box and multi-CCD box/mesh collisions
    implement no margin, and ``put_model`` refuses a model that has one there).

    In the trimmed Fetch models the only non-zero margins are the finger boxes' and the base
    box's 1 mm; docs/PARITY.md ("MuJoCo Warp") reports what zeroing them costs against C MuJoCo.
    Disabling multi-CCD and native CCD instead would change every box-box contact's algorithm,
    a larger departure than a 1 mm detection margin.
    """
    for geom in spec.geoms:
        geom.margin = 0.0


@functools.cache
def load_model(
    task_name: str, collision: CollisionModel = "trimmed", zero_margins: bool = False
) -> mujoco.MjModel:
    """Compiled model with gymnasium's weld edit applied (and every geom margin zeroed where
    ``zero_margins``, as the warp backend needs). Cached: treat the result as read-only."""
    if task_name not in TASKS:
        raise ValueError(f"unknown Fetch task {task_name!r}; valid: {', '.join(TASKS)}")
    spec = build_spec(TASKS[task_name], collision)
    if zero_margins:
        zero_contact_margins(spec)
    model = spec.compile()
    reset_mocap_welds(model)
    return model


@functools.cache
def load_snapshot(
    task_name: str, collision: CollisionModel = "trimmed", zero_margins: bool = False
) -> Snapshot:
    return env_setup_snapshot(load_model(task_name, collision, zero_margins), TASKS[task_name])
