"""The gymnasium side of the parity suite (:mod:`mjx_vcf.experiments.parity.suite`): the real
gymnasium-robotics env made with ``gym.make``, stepped through its public API, and what it
reports recorded per episode. gymnasium is never re-implemented here; its ``MjData`` is only read.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import mujoco
import numpy as np

from envs.model import model_index
from envs.physics import host_sensors
from envs.tasks import TASKS, TaskSpec

INTEGRATION_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
"""The MuJoCo state both sides exchange (qpos, qvel, warmstart, mocap, ctrl, time, ...)."""


def make_gym(task: str):
    """The real gymnasium-robotics env (``gym.make``, all default wrappers)."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(TASKS[task].gym_id)


def get_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The float64 integration state (qpos, qvel, warmstart, mocap, ctrl, time, ...)."""
    out = np.empty(mujoco.mj_stateSize(model, INTEGRATION_STATE))
    mujoco.mj_getState(model, data, out, INTEGRATION_STATE)
    return out


@dataclasses.dataclass
class GymEpisode:
    """One gymnasium episode: its start, the actions taken and what gymnasium reported."""

    state0: np.ndarray  # integration state right after reset
    goal: np.ndarray  # [3]
    actions: np.ndarray  # [T, 4]
    qpos: np.ndarray  # [T, nq] after each step
    qvel: np.ndarray  # [T, nv]
    success: np.ndarray  # [T] info["is_success"]
    contacts: list[list[tuple[str, str]]]  # per step: geom pairs in contact
    obs_pairs: list[tuple[np.ndarray, tuple[np.ndarray, ...], dict[str, np.ndarray], float, float]]


def geom_label(model: mujoco.MjModel, g: int) -> str:
    """Geom name, or ``<body>`` for unnamed geoms (the Fetch tables are unnamed in some XMLs)."""
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    return name or f"<{mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g])}>"


def contact_pairs(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[str, str]]:
    """Distinct geom pairs with an active contact in ``data`` (sorted labels)."""
    pairs = set()
    for i in range(data.ncon):
        c = data.contact[i]
        pairs.add(tuple(sorted((geom_label(model, c.geom1), geom_label(model, c.geom2)))))
    return sorted(pairs)


def run_gym_episode(
    gym_env,
    task: TaskSpec,
    seed: int,
    policy: Callable[[dict[str, np.ndarray]], np.ndarray],
    reset_policy: Callable[[dict[str, np.ndarray]], None] | None = None,
    record_obs: bool = False,
) -> GymEpisode:
    """Reset gymnasium with ``seed`` and step it 50 times with ``policy(obs)``.

    With ``record_obs`` every visited state's gymnasium obs/reward/success is kept together with
    our :class:`Sensors` readings of the same ``MjData`` (for the obs section).
    """
    u = gym_env.unwrapped
    model, data = u.model, u.data
    index = model_index(model, task)
    obs, _ = gym_env.reset(seed=seed)
    if reset_policy is not None:
        reset_policy(obs)
    state0 = get_state(model, data)
    goal = u.goal.copy()
    actions, qpos, qvel, success, contacts, obs_pairs = [], [], [], [], [], []

    def record(o, reward, is_success):
        if record_obs:
            sensors = host_sensors(model, index, task.has_object, data)
            obs_pairs.append(
                (u.goal.copy(), sensors, {k: v.copy() for k, v in o.items()}, reward, is_success)
            )

    record(
        obs,
        float(u.compute_reward(obs["achieved_goal"], u.goal, {})),
        float(u._is_success(obs["achieved_goal"], u.goal)),
    )
    for _ in range(task.max_episode_steps):
        action = np.asarray(policy(obs), dtype=np.float32)
        obs, reward, _, _, info = gym_env.step(action)
        actions.append(action)
        qpos.append(data.qpos.copy())
        qvel.append(data.qvel.copy())
        success.append(float(info["is_success"]))
        contacts.append(contact_pairs(model, data))
        record(obs, float(reward), float(info["is_success"]))
    return GymEpisode(
        state0,
        goal,
        np.array(actions),
        np.array(qpos),
        np.array(qvel),
        np.array(success),
        contacts,
        obs_pairs,
    )


def random_policy(seed: int) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """Uniform actions in float32, the dtype of gymnasium's Fetch action space (and of ours)."""
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, size=4).astype(np.float32)
