"""ToyReach: a point-mass goal env with :class:`envs.base.FetchEnv`'s API and FetchReach's shapes,
in a few lines of pure JAX.

Why it exists: the program, trainer and grid tests need an env to drive, not Fetch's physics.
Every Fetch backend costs a test something the test does not check: MJX compiles its step for
minutes on a CPU, and C MuJoCo's host callbacks keep a program out of JAX's persistent
compilation cache, so every test process compiles it again. ToyReach's step is a clip and an add:
its programs compile in seconds and are cached across processes (grid workers, CLI subprocesses,
the next test run). The idea is brax's ``fast`` env, shaped as a goal env.

What it shares with FetchReach, so code written against one runs on the other: the
:class:`envs.base.State` fields, ``observation`` [10] / ``achieved_goal`` [3] / ``desired_goal``
[3], ``action`` [4] in [-1, 1] (the 4th, the gripper, is ignored as Reach's blocked gripper is),
the 50-step horizon, the sparse reward ``-(d > 0.05)`` and ``reset / step / snapshot / fork /
compute_reward``. The "gripper" moves ``0.05 * action[:3]`` per step inside a
box around its start, so a policy can learn to reach in a few hundred updates. It is not a Fetch
task: no gymnasium id, no rendering, no scripted controller (the counterfactual methods' oracle
needs one), and no parity claim.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.base import GoalEnv, State
from envs.tasks import TOY_TASKS, TaskSpec

INITIAL_GRIPPER_XPOS = (1.3419, 0.7491, 0.5556)
"""FetchReach's gripper position after env setup (m), so goals land where Reach's do."""
WORKSPACE_HALF_WIDTH = 0.3
"""The gripper stays inside this half-width box around its start (m)."""
POS_SCALE = 0.05
"""Metres per unit action per step, as Fetch's mocap control."""
DT = 0.04
"""Seconds per env step, as Fetch's 20 substeps of 2 ms."""


@struct.dataclass
class ToyPhysics:
    """The whole physical state: where the gripper is and its last velocity."""

    pos: jax.Array  # [3] gripper position (m)
    vel: jax.Array  # [3] gripper velocity (m/s) of the last step


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    """How a ToyReach env was built; the Fetch-only fields of ``envs.make`` are accepted and unused."""

    task: str = "ToyReach"
    backend: str = "toy"
    """Always 'toy': there is no physics backend to choose."""


class ToyPointMass:
    """The physics half (reset / step / snapshot / restore on :class:`ToyPhysics`), the shape of
    :class:`envs.physics.Physics` without MuJoCo's data conversions."""

    name = "toy"

    def __init__(self) -> None:
        self.start = jnp.asarray(INITIAL_GRIPPER_XPOS, jnp.float32)

    def reset(self) -> ToyPhysics:
        return ToyPhysics(pos=self.start, vel=jnp.zeros(3, jnp.float32))

    def step(self, physics: ToyPhysics, action: jax.Array) -> ToyPhysics:
        lo, hi = self.start - WORKSPACE_HALF_WIDTH, self.start + WORKSPACE_HALF_WIDTH
        pos = jnp.clip(physics.pos + POS_SCALE * action[:3], lo, hi)
        return ToyPhysics(pos=pos, vel=(pos - physics.pos) / DT)

    def snapshot(self, physics: ToyPhysics) -> ToyPhysics:
        return physics

    def restore(self, snapshot: ToyPhysics) -> ToyPhysics:
        return snapshot


class ToyReachEnv(GoalEnv):
    """ToyReach as pure functions over :class:`envs.base.State` (``physics`` a :class:`ToyPhysics`).

    >>> env = ToyReachEnv()
    >>> state = jax.jit(env.step)(jax.jit(env.reset)(jax.random.key(0)), jnp.zeros(4))
    """

    action_size = 4
    goal_size = 3

    def __init__(self, config: ToyConfig = ToyConfig()):
        if config.task not in TOY_TASKS:
            raise ValueError(f"unknown toy task {config.task!r}; valid: {', '.join(TOY_TASKS)}")
        self.config = config
        self.task: TaskSpec = TOY_TASKS[config.task]
        self.physics = ToyPointMass()
        self.dt = DT

    def observe(self, physics: ToyPhysics, goal: jax.Array) -> dict[str, jax.Array]:
        """FetchReach's layout: grip_pos [3], finger qpos [2], grip_velp * dt [3], finger qvel [2]."""
        zeros2 = jnp.zeros(2, jnp.float32)
        observation = jnp.concatenate([physics.pos, zeros2, physics.vel * DT, zeros2])
        return {
            "observation": observation.astype(jnp.float32),
            "achieved_goal": physics.pos.astype(jnp.float32),
            "desired_goal": goal.astype(jnp.float32),
        }

    def sample_goal(self, rng: jax.Array) -> jax.Array:
        """Uniform in the target_range cube around the start, as FetchReach's."""
        tr = self.task.target_range
        return self.physics.start + jax.random.uniform(rng, (3,), jnp.float32, -tr, tr)

    def reset(self, rng: jax.Array) -> State:
        k_goal, k_next = jax.random.split(rng)
        return self._initial_state(self.physics.reset(), self.sample_goal(k_goal), k_next)

    def fork(
        self,
        snapshot: ToyPhysics,
        goal: jax.Array,
        step_count: jax.Array | int = 0,
        observation: jax.Array | None = None,
    ) -> State:
        """A State continuing from ``snapshot`` with ``goal`` (FetchEnv.fork's contract; the
        recorded ``observation`` is the recomputed one here, so it is accepted and not needed)."""
        del observation
        state = self._initial_state(self.physics.restore(snapshot), jnp.asarray(goal, jnp.float32), None)
        return state.replace(step_count=jnp.asarray(step_count, jnp.int32))

    def snapshot(self, state: State) -> ToyPhysics:
        """The storable fork point of a State: its whole physics, six floats."""
        return self.physics.snapshot(state.physics)

    def _initial_state(self, physics: ToyPhysics, goal: jax.Array, rng: jax.Array | None) -> State:
        obs = self.observe(physics, goal)
        return State(
            physics=physics,
            sensors=(),
            obs=obs,
            reward=jnp.float32(0.0),
            done=jnp.bool_(False),
            truncated=jnp.bool_(False),
            step_count=jnp.int32(0),
            info={"is_success": self.is_success(obs["achieved_goal"], goal)},
            rng=rng if rng is not None else jax.random.key(0),
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One env step. Does not reset: the program resets every ``max_episode_steps``."""
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        physics = self.physics.step(state.physics, action)
        goal = state.obs["desired_goal"]
        obs = self.observe(physics, goal)
        step_count = state.step_count + 1
        truncated = step_count >= self.task.max_episode_steps
        return state.replace(
            physics=physics,
            obs=obs,
            reward=self.compute_reward(obs["achieved_goal"], goal),
            done=truncated,
            truncated=truncated,
            step_count=step_count,
            info={"is_success": self.is_success(obs["achieved_goal"], goal)},
        )


def make(name: str, **fetch_config: Any) -> ToyReachEnv:
    """A toy env by registry name; ``fetch_config`` (backend, collision, solver settings, threads,
    max_worlds: what the program passes every env) has nothing to set here and is ignored."""
    del fetch_config
    return ToyReachEnv(ToyConfig(task=name))
