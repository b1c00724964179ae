"""The shared Fetch environment: functional ``reset(rng)`` / ``step(state, action)`` over a physics
backend, matching gymnasium-robotics ``Fetch*-v4`` in every user-visible detail.

Only the physics step differs between backends (:mod:`envs.physics`); observation, reward, goal
and object sampling, truncation and auto-reset are written once here, in JAX, so they jit and vmap.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs import backends
from envs.model import CollisionModel, load_model, load_snapshot, model_index
from envs.physics import Physics, Sensors, host_sensors, resolve_threads
from envs.tasks import TASKS, TaskSpec

_EPS4 = np.finfo(np.float64).eps * 4.0


@struct.dataclass
class State:
    """One env's state (or a batch of them, with leading axes). A pytree: jit/vmap/scan it."""

    physics: Any
    """Backend physics: ``mjx.Data`` (mjx) or the bits of the C state vector (mujoco)."""
    sensors: Sensors | tuple[()]
    """The backend's raw readings (:class:`envs.physics.Sensors`); ``()`` for the toy env, whose
    observation is its physics."""
    obs: dict[str, jax.Array]
    """``observation`` [25] (10 for Reach), ``achieved_goal`` [3], ``desired_goal`` [3]."""
    reward: jax.Array
    """Sparse reward of the last step, -(d > threshold) as float32 (0 after reset)."""
    done: jax.Array
    """True when the episode ended (always by truncation at max_episode_steps)."""
    truncated: jax.Array
    """True when the time limit ended the episode (Fetch never terminates)."""
    step_count: jax.Array
    """Env steps taken in this episode."""
    info: dict[str, jax.Array]
    """``is_success`` (float32, d < threshold, as gymnasium reports it)."""
    rng: jax.Array
    """Key used for the next auto-reset."""


def mat2euler(mat: jax.Array) -> jax.Array:
    """gymnasium_robotics.utils.rotations.mat2euler for one 3x3 matrix."""
    cy = jnp.sqrt(mat[2, 2] * mat[2, 2] + mat[1, 2] * mat[1, 2])
    cond = cy > _EPS4
    z = jnp.where(cond, -jnp.arctan2(mat[0, 1], mat[0, 0]), -jnp.arctan2(-mat[1, 0], mat[1, 1]))
    y = -jnp.arctan2(-mat[0, 2], cy)
    x = jnp.where(cond, -jnp.arctan2(mat[1, 2], mat[2, 2]), 0.0)
    return jnp.stack([x, y, z])


def goal_distance(goal_a: jax.Array, goal_b: jax.Array) -> jax.Array:
    return jnp.linalg.norm(goal_a - goal_b, axis=-1)


def sparse_reward(achieved_goal: jax.Array, desired_goal: jax.Array, threshold: float) -> jax.Array:
    """The goal envs' reward -(d > threshold) in {-1, 0}; broadcasts over leading axes."""
    return -(goal_distance(achieved_goal, desired_goal) > threshold).astype(jnp.float32)


def goal_reached(achieved_goal: jax.Array, desired_goal: jax.Array, threshold: float) -> jax.Array:
    """gymnasium's ``is_success``, d < threshold, as float32; broadcasts over leading axes."""
    return (goal_distance(achieved_goal, desired_goal) < threshold).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """How to build one Fetch env. Everything except the task has a sensible default."""

    task: str = "FetchPush"
    """Registry name: FetchReach, FetchPush, FetchPickAndPlace or FetchSlide."""
    backend: str = "auto"
    """A name of :data:`envs.backends.BACKENDS` -- 'mjx' (MJX's JAX implementation, on device),
    'warp' (MJX's MuJoCo Warp implementation, on device; needs warp-lang), 'mujoco' (C MuJoCo host
    callback) -- or 'auto' (warp on an NVIDIA GPU where warp-lang 1.14.0 is installed, else mjx on
    GPU/TPU, else mujoco: envs.backends.AUTO)."""
    collision: CollisionModel = "trimmed"
    """'trimmed' (every backend) or 'original' (gymnasium's XML, mujoco backend only)."""
    solver_iterations: int | None = None
    """Override of opt.iterations (Fetch XML: Newton, 100). None keeps the XML's value."""
    ls_iterations: int | None = None
    """Override of opt.ls_iterations (Fetch XML: 50). None keeps the XML's value."""
    tolerance: float | None = None
    """Override of opt.tolerance (Fetch XML: 1e-8). None keeps the XML's value."""
    zero_margins: bool | None = None
    """Zero every geom margin (envs.model.zero_contact_margins). None: as the backend needs
    (warp: yes, others: no); True on the other backends gives warp's model, for parity."""
    max_worlds: int = 1024
    """warp only: the most envs stepped in one vmapped batch. MuJoCo Warp shares one contact
    buffer across the batch, sized per-world default x max_worlds; more contacts overflow it."""
    warp_graph_mode: str = "warp"
    """warp only: CUDA graph capture of the Warp FFI calls, one of WARP_GRAPH_MODES ('warp' is
    MJX's default: Warp captures and replays a graph per call site)."""
    threads: int | None = None
    """mujoco backend only: native threads a batch's host callback is split over (MuJoCo releases
    the GIL inside mj_step, so the batch steps on several cores at once). None: the cores this
    process may use, ``len(os.sched_getaffinity(0))``; 1: one core, the envs one after another.
    Never changes a number: every env is stepped on its own, bit-for-bit as on one thread."""


def resolve_backend(backend: str) -> str:
    """The backend name ``backend`` selects here ('auto' resolved on this JAX platform)."""
    return backends.resolve(backend, jax.default_backend()).name


class GoalEnv:
    """What every goal-conditioned env here (:class:`FetchEnv`, ``envs.toy.ToyReachEnv``) reads off its
    task: the gymnasium-compatible name, sizes and the sparse reward."""

    task: TaskSpec

    @property
    def name(self) -> str:
        return self.task.name

    @property
    def observation_size(self) -> int:
        return self.task.observation_size

    @property
    def max_episode_steps(self) -> int:
        return self.task.max_episode_steps

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        """Sparse reward -(d > threshold) in {-1, 0}; broadcasts over leading axes."""
        return sparse_reward(achieved_goal, desired_goal, self.task.distance_threshold)

    def is_success(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        return goal_reached(achieved_goal, desired_goal, self.task.distance_threshold)


class FetchEnv(GoalEnv):
    """A Fetch task as pure functions over :class:`State`.

    >>> env = FetchEnv(EnvConfig(task="FetchPush", backend="mujoco"))
    >>> state = jax.jit(env.reset)(jax.random.key(0))
    >>> state = jax.jit(env.step)(state, jnp.zeros(4))
    """

    action_size = 4
    goal_size = 3

    def __init__(self, config: EnvConfig = EnvConfig()):
        if config.task not in TASKS:
            raise ValueError(f"unknown Fetch task {config.task!r}; valid: {', '.join(TASKS)}")
        spec = backends.resolve(config.backend, jax.default_backend())
        backend = spec.name
        if not spec.original_collision and config.collision == "original":
            raise ValueError(
                "the original Fetch collision meshes do not run in MJX; use collision='trimmed' "
                "or backend='mujoco'"
            )
        if config.max_worlds < 1:
            raise ValueError(f"max_worlds must be >= 1, got {config.max_worlds}")
        resolve_threads(config.threads)  # a bad value fails here on every backend, not only mujoco's
        # MuJoCo Warp implements no margin for its box-box / multi-CCD collisions (envs.model).
        zero_margins = spec.zero_margins if config.zero_margins is None else config.zero_margins
        if spec.zero_margins and not zero_margins:
            raise ValueError(f"the {backend} backend needs zero geom margins; leave zero_margins unset")
        self.config = dataclasses.replace(config, backend=backend)
        self.task: TaskSpec = TASKS[config.task]
        model = load_model(config.task, config.collision, zero_margins)
        if (
            config.solver_iterations is not None
            or config.ls_iterations is not None
            or config.tolerance is not None
        ):
            model = _copy_model(model)
            if config.solver_iterations is not None:
                model.opt.iterations = config.solver_iterations
            if config.ls_iterations is not None:
                model.opt.ls_iterations = config.ls_iterations
            if config.tolerance is not None:
                model.opt.tolerance = config.tolerance
        self.model: mujoco.MjModel = model
        self.index = model_index(model, self.task)
        self.setup = load_snapshot(config.task, config.collision, zero_margins)
        physics_class = spec.physics_class()
        self.physics: Physics = physics_class(
            model, self.task, self.index, self.setup, **spec.physics_options(config)
        )
        self.dt = float(model.opt.timestep * self.task.n_substeps)
        self._initial_gripper_xpos = jnp.asarray(self.setup.initial_gripper_xpos, jnp.float32)
        self._height_offset = jnp.float32(self.setup.height_offset)

    # -- observation ----------------------------------------------------------------------------
    def observe(self, sensors: Sensors, goal: jax.Array) -> dict[str, jax.Array]:
        """gymnasium's ``_get_obs`` from the backend's raw readings."""
        dt = jnp.float32(self.dt)
        grip_velp = sensors.grip_velp * dt
        gripper_state = sensors.finger_qpos
        gripper_vel = sensors.finger_qvel * dt
        if self.task.has_object:
            object_pos = sensors.object_pos
            object_rel_pos = object_pos - sensors.grip_pos
            object_rot = mat2euler(sensors.object_xmat)
            object_velp = sensors.object_velp * dt - grip_velp
            object_velr = sensors.object_velr * dt
            observation = jnp.concatenate(
                [
                    sensors.grip_pos,
                    object_pos,
                    object_rel_pos,
                    gripper_state,
                    object_rot,
                    object_velp,
                    object_velr,
                    grip_velp,
                    gripper_vel,
                ]
            )
            achieved_goal = object_pos
        else:
            observation = jnp.concatenate([sensors.grip_pos, gripper_state, grip_velp, gripper_vel])
            achieved_goal = sensors.grip_pos
        return {
            "observation": observation.astype(jnp.float32),
            "achieved_goal": achieved_goal.astype(jnp.float32),
            "desired_goal": goal.astype(jnp.float32),
        }

    # -- sampling -------------------------------------------------------------------------------
    def sample_object_xy(self, rng: jax.Array) -> jax.Array:
        """Uniform in the obj_range square around the gripper, resampled while < 0.1 m from it."""
        center = self._initial_gripper_xpos[:2]
        r = self.task.obj_range

        def draw(key):
            return center + jax.random.uniform(key, (2,), jnp.float32, -r, r)

        def cond(carry):
            _, xy = carry
            return jnp.linalg.norm(xy - center) < 0.1

        def body(carry):
            key, _ = carry
            key, sub = jax.random.split(key)
            return key, draw(sub)

        key, sub = jax.random.split(rng)
        _, xy = jax.lax.while_loop(cond, body, (key, draw(sub)))
        return xy

    def sample_goal(self, rng: jax.Array) -> jax.Array:
        """gymnasium's ``_sample_goal`` (including PickAndPlace's 50% in-the-air goals)."""
        k_xyz, k_air, k_h = jax.random.split(rng, 3)
        tr = self.task.target_range
        goal = self._initial_gripper_xpos + jax.random.uniform(k_xyz, (3,), jnp.float32, -tr, tr)
        if self.task.has_object:
            goal = goal + jnp.asarray(self.task.target_offset, jnp.float32)
            goal = goal.at[2].set(self._height_offset)
            if self.task.target_in_the_air:
                lift = jax.random.uniform(k_h, (), jnp.float32, 0.0, 0.45)
                goal = goal.at[2].add(jnp.where(jax.random.uniform(k_air) < 0.5, lift, 0.0))
        return goal

    # -- the functional API ---------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        k_obj, k_goal, k_next = jax.random.split(rng, 3)
        object_xy = self.sample_object_xy(k_obj) if self.task.has_object else jnp.zeros(2, jnp.float32)
        physics, sensors = self.physics.reset(object_xy)
        goal = self.sample_goal(k_goal)
        return self._initial_state(physics, sensors, goal, k_next)

    def reset_to(self, physics: Any, goal: jax.Array, rng: jax.Array | None = None) -> State:
        """A state at step 0 from given physics (e.g. copied from a gymnasium env) and goal."""
        sensors = self.sensors_of(physics)
        return self._initial_state(physics, sensors, jnp.asarray(goal, jnp.float32), rng)

    def fork(
        self,
        snapshot: Any,
        goal: jax.Array,
        step_count: jax.Array | int = 0,
        observation: jax.Array | None = None,
    ) -> State:
        """A State continuing from a physics snapshot (see ``Physics.snapshot``) with ``goal``.

        The verifier's fork point. ``step_count`` is where in the original episode it was taken
        (the caller bounds the fork's own rollout). ``observation``, when given (the one recorded
        at that step), replaces the observation recomputed from the restored physics: they differ
        only where gymnasium reads stale kinematics (PickAndPlace, ~5e-4).
        """
        physics, sensors = self.physics.restore(snapshot)
        state = self._initial_state(physics, sensors, jnp.asarray(goal, jnp.float32), None)
        if observation is not None:
            obs = dict(state.obs, observation=jnp.asarray(observation, jnp.float32))
            if self.task.has_object:
                obs["achieved_goal"] = obs["observation"][3:6]
            else:
                obs["achieved_goal"] = obs["observation"][:3]
            state = state.replace(
                obs=obs, info={"is_success": self.is_success(obs["achieved_goal"], state.obs["desired_goal"])}
            )
        return state.replace(step_count=jnp.asarray(step_count, jnp.int32))

    def snapshot(self, state: State) -> Any:
        """Compact, storable fork point of a State's physics."""
        return self.physics.snapshot(state.physics)

    def sensors_of(self, physics: Any) -> Sensors:
        """Sensors of an existing physics value without stepping it (host round trip for mujoco)."""
        data = self.physics.to_mjdata(physics)
        return _sensors_from_mjdata(self, data)

    def _initial_state(self, physics, sensors, goal, rng) -> State:
        obs = self.observe(sensors, goal)
        return State(
            physics=physics,
            sensors=sensors,
            obs=obs,
            reward=jnp.float32(0.0),
            done=jnp.bool_(False),
            truncated=jnp.bool_(False),
            step_count=jnp.int32(0),
            info={"is_success": self.is_success(obs["achieved_goal"], goal)},
            rng=rng if rng is not None else jax.random.key(0),
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One env step (20 physics substeps). Does not reset; see :meth:`step_autoreset`."""
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        physics, sensors = self.physics.step(state.physics, action)
        goal = state.obs["desired_goal"]
        obs = self.observe(sensors, goal)
        step_count = state.step_count + 1
        truncated = step_count >= self.task.max_episode_steps
        return state.replace(
            physics=physics,
            sensors=sensors,
            obs=obs,
            reward=self.compute_reward(obs["achieved_goal"], goal),
            done=truncated,
            truncated=truncated,
            step_count=step_count,
            info={"is_success": self.is_success(obs["achieved_goal"], goal)},
        )

    def step_autoreset(self, state: State, action: jax.Array) -> tuple[State, State]:
        """Step, and start a fresh episode where the episode ended.

        Returns ``(next_state, final_state)``: ``final_state`` is the stepped state before any
        reset (its obs is the true last observation, as gymnasium's ``final_obs``);
        ``next_state`` is that state, or a freshly reset one where ``done``. Under vmap the reset
        is computed for every env and selected, so prefer an explicit reset every
        ``max_episode_steps`` in loops that know the episode boundary (the trainer does).
        """
        stepped = self.step(state, action)
        key, sub = jax.random.split(state.rng)
        fresh = self.reset(sub).replace(rng=key)
        stepped = stepped.replace(rng=key)
        nxt = jax.tree.map(lambda f, s: jnp.where(stepped.done, f, s), fresh, stepped)
        return nxt, stepped


def _copy_model(model: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.copy(model)


def _sensors_from_mjdata(env: FetchEnv, data: mujoco.MjData) -> Sensors:
    arrays = host_sensors(env.model, env.index, env.task.has_object, data)
    return Sensors(*[jnp.asarray(a, jnp.float32) for a in arrays])
