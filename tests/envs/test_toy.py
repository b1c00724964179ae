"""The toy goal env keeps FetchReach's contract: the same State fields, shapes and dtypes, the same
reward rule, a fork that continues a snapshot exactly, and a place in the registry that configs
accept but the gymnasium ids and the Fetch task list do not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.tasks import REGISTRY, TASKS, TOY_TASKS
from mjx_vcf.config.train import TrainConfig


@pytest.fixture(scope="module")
def toy():
    return envs.make("ToyReach", backend="mujoco", threads=1, max_worlds=8)


def _shapes(tree) -> list[tuple]:
    return [(jnp.shape(x), jnp.asarray(x).dtype) for x in jax.tree.leaves(tree)]


def test_reset_and_step_match_fetch_reachs_shapes(toy, make_env):
    reach = make_env("FetchReach", backend="mujoco")
    key = jax.random.key(0)
    a, b = jax.jit(toy.reset)(key), jax.jit(reach.reset)(key)
    assert {
        f: _shapes(getattr(a, f)) for f in ("obs", "reward", "done", "truncated", "step_count", "info")
    } == {f: _shapes(getattr(b, f)) for f in ("obs", "reward", "done", "truncated", "step_count", "info")}
    assert (toy.observation_size, toy.goal_size, toy.action_size, toy.max_episode_steps) == (
        reach.observation_size,
        reach.goal_size,
        reach.action_size,
        reach.max_episode_steps,
    )
    stepped = jax.jit(toy.step)(a, jnp.array([1.0, 0.0, -1.0, 1.0]))
    moved = np.asarray(stepped.obs["achieved_goal"] - a.obs["achieved_goal"])
    np.testing.assert_allclose(moved, [0.05, 0.0, -0.05], atol=1e-6)
    assert int(stepped.step_count) == 1 and not bool(stepped.done)


def test_episodes_end_by_truncation_at_the_horizon(toy):
    state = toy.reset(jax.random.key(1))
    step = jax.jit(toy.step)
    for _ in range(toy.max_episode_steps):
        assert not bool(state.done)
        state = step(state, jnp.zeros(4))
    assert bool(state.done) and bool(state.truncated)


def test_the_reward_is_fetchs_sparse_rule(toy, make_env):
    reach = make_env("FetchReach", backend="mujoco")
    goal = jnp.zeros((5, 3))
    achieved = jnp.array([[0.0, 0, 0], [0.049, 0, 0], [0.051, 0, 0], [0, 0.2, 0], [0, 0, -0.03]])
    np.testing.assert_array_equal(toy.compute_reward(achieved, goal), reach.compute_reward(achieved, goal))
    np.testing.assert_array_equal(toy.compute_reward(achieved, goal), [0, 0, -1, -1, 0])
    state = toy.reset(jax.random.key(2))
    goal = state.obs["desired_goal"]
    for _ in range(60):  # drive straight at the goal: success, reward 0
        state = toy.step(state, jnp.append(jnp.clip((goal - state.obs["achieved_goal"]) / 0.05, -1, 1), 0.0))
    assert float(state.info["is_success"]) == 1.0 and float(state.reward) == 0.0


def test_a_fork_continues_its_snapshot_exactly(toy):
    state = toy.reset(jax.random.key(3))
    actions = jax.random.uniform(jax.random.key(4), (6, 4), minval=-1, maxval=1)
    for a in actions[:3]:
        state = toy.step(state, a)
    forked = toy.fork(toy.snapshot(state), state.obs["desired_goal"], state.step_count)
    for a in actions[3:]:
        state, forked = toy.step(state, a), toy.step(forked, a)
    for x, y in zip(jax.tree.leaves(state.obs), jax.tree.leaves(forked.obs), strict=True):
        np.testing.assert_array_equal(x, y)
    assert int(forked.step_count) == int(state.step_count) == 6


def test_the_gripper_stays_in_its_workspace(toy):
    state = toy.reset(jax.random.key(5))
    for _ in range(20):
        state = toy.step(state, jnp.array([1.0, 1.0, 1.0, 0.0]))
    start = np.asarray(toy.physics.start)
    np.testing.assert_allclose(np.asarray(state.obs["achieved_goal"]), start + 0.3, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(state.obs["observation"])))


def test_the_registry_knows_the_toy_env_as_a_config_env_only():
    assert "ToyReach" in REGISTRY and "ToyReach" in TOY_TASKS and "ToyReach" not in TASKS
    assert envs.names() == list(TASKS)  # the gymnasium ids and the parity suite stay Fetch's
    assert TrainConfig.for_method("her", env="ToyReach").validate().horizon == 50
    with pytest.raises(ValueError, match="unknown env 'ToyPush'"):
        envs.make("ToyPush")
