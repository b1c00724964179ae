"""The task facts of the four Fetch tasks: the JAX-free registry every layer reads them from.

:data:`TASKS` holds the per-task constants, copied from gymnasium-robotics 1.4.2 (`Fetch*-v4`):
every number is the value the corresponding `MujocoFetch*Env.__init__` passes to
`MujocoFetchEnv`; `mjx_vcf/experiments/parity/suite.py` checks them against the installed package
at run time, so a drift between this table and gymnasium-robotics is a test failure, not a silent
change. Beside it, the facts shared by every task: the action's mocap scale
(:data:`ACTION_POS_SCALE`) and the workspace box (:data:`WORKSPACE_LOW`, :data:`WORKSPACE_HIGH`)
that corrective goals are clipped to and VLM positions are checked against.
"""

from __future__ import annotations

import dataclasses

import numpy as np

ACTION_POS_SCALE = 0.05
"""Metres the mocap target moves per unit of action per env step (gymnasium's ``_set_action``)."""

WORKSPACE_LOW = (0.9, 0.2, 0.35)
"""Lower corner (m, world frame) of the box every corrective position must lie in: generously
around the Fetch tables (Slide's long table included) and above the table top."""
WORKSPACE_HIGH = (2.3, 1.3, 1.2)
"""Upper corner of the corrective-position box (PickAndPlace goals reach ~0.87 m)."""


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static description of one Fetch task (all fields mirror gymnasium-robotics names)."""

    name: str
    """Registry name, e.g. ``"FetchPush"``; the gymnasium id is ``name + "-v4"``."""
    xml_file: str
    """Model file inside ``gymnasium_robotics/envs/assets/fetch``."""
    has_object: bool
    """Whether the scene holds ``object0`` (False only for Reach)."""
    block_gripper: bool
    """Fingers are held closed: gripper command ignored, finger qpos zeroed after every step."""
    gripper_extra_height: float
    """Added to the mocap target height during env setup."""
    target_in_the_air: bool
    """PickAndPlace: half of the goals are lifted by U(0, 0.45) m."""
    target_offset: tuple[float, float, float]
    """Added to sampled goals (Slide puts the goal 0.4 m further along x)."""
    obj_range: float
    """Half-width of the uniform object-xy distribution around the initial gripper xy."""
    target_range: float
    """Half-width of the uniform goal distribution around the initial gripper position."""
    distance_threshold: float
    """Success radius (m); sparse reward is -(d > threshold), is_success is d < threshold."""
    initial_qpos: dict[str, tuple[float, ...]]
    """Joint values set before the 10 warm-up steps of env setup."""
    n_substeps: int = 20
    """MuJoCo steps per env step (timestep 0.002 s -> dt 0.04 s)."""
    max_episode_steps: int = 50
    """Time limit; episodes end by truncation only."""

    @property
    def gym_id(self) -> str:
        return f"{self.name}-v4"

    @property
    def observation_size(self) -> int:
        return 25 if self.has_object else 10

    @property
    def target_offset_array(self) -> np.ndarray:
        return np.asarray(self.target_offset, dtype=np.float64)


_ROBOT_QPOS_PUSH_LIKE = {
    "robot0:slide0": (0.405,),
    "robot0:slide1": (0.48,),
    "robot0:slide2": (0.0,),
}

FETCH_REACH = TaskSpec(
    name="FetchReach",
    xml_file="reach.xml",
    has_object=False,
    block_gripper=True,
    gripper_extra_height=0.2,
    target_in_the_air=True,
    target_offset=(0.0, 0.0, 0.0),
    obj_range=0.15,
    target_range=0.15,
    distance_threshold=0.05,
    initial_qpos={
        "robot0:slide0": (0.4049,),
        "robot0:slide1": (0.48,),
        "robot0:slide2": (0.0,),
    },
)

FETCH_PUSH = TaskSpec(
    name="FetchPush",
    xml_file="push.xml",
    has_object=True,
    block_gripper=True,
    gripper_extra_height=0.0,
    target_in_the_air=False,
    target_offset=(0.0, 0.0, 0.0),
    obj_range=0.15,
    target_range=0.15,
    distance_threshold=0.05,
    initial_qpos={**_ROBOT_QPOS_PUSH_LIKE, "object0:joint": (1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0)},
)

FETCH_PICK_AND_PLACE = TaskSpec(
    name="FetchPickAndPlace",
    xml_file="pick_and_place.xml",
    has_object=True,
    block_gripper=False,
    gripper_extra_height=0.2,
    target_in_the_air=True,
    target_offset=(0.0, 0.0, 0.0),
    obj_range=0.15,
    target_range=0.15,
    distance_threshold=0.05,
    initial_qpos={**_ROBOT_QPOS_PUSH_LIKE, "object0:joint": (1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0)},
)

FETCH_SLIDE = TaskSpec(
    name="FetchSlide",
    xml_file="slide.xml",
    has_object=True,
    block_gripper=True,
    gripper_extra_height=-0.02,
    target_in_the_air=False,
    target_offset=(0.4, 0.0, 0.0),
    obj_range=0.1,
    target_range=0.3,
    distance_threshold=0.05,
    initial_qpos={
        "robot0:slide0": (0.05,),
        "robot0:slide1": (0.48,),
        "robot0:slide2": (0.0,),
        "object0:joint": (1.7, 1.1, 0.41, 1.0, 0.0, 0.0, 0.0),
    },
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in (FETCH_REACH, FETCH_PUSH, FETCH_PICK_AND_PLACE, FETCH_SLIDE)}

TOY_REACH = TaskSpec(
    name="ToyReach",
    xml_file="",
    has_object=False,
    block_gripper=True,
    gripper_extra_height=0.0,
    target_in_the_air=True,
    target_offset=(0.0, 0.0, 0.0),
    obj_range=0.0,
    target_range=0.15,
    distance_threshold=0.05,
    initial_qpos={},
)
"""ToyReach (:mod:`envs.toy`): FetchReach's shapes, goal range, threshold and horizon on a point
mass; no model file."""

TOY_TASKS: dict[str, TaskSpec] = {TOY_REACH.name: TOY_REACH}
"""The toy goal envs: fast stand-ins for program, trainer and grid tests, never gymnasium ids."""

REGISTRY: dict[str, TaskSpec] = {**TASKS, **TOY_TASKS}
"""Every env ``envs.make`` and a TrainConfig's ``env`` accept: the Fetch tasks and the toy envs."""
