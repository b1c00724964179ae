"""The env API on the mjx and mujoco backends (warp: test_warp.py): jit + vmap for all four tasks, reset/step semantics, rendering."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.render import Renderer, take

TASKS = ["FetchReach", "FetchPush", "FetchPickAndPlace", "FetchSlide"]


@pytest.mark.parametrize("task", TASKS)
def test_mujoco_backend_jit_vmap(make_env, task):
    env = make_env(task, backend="mujoco")
    batch = 3
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.key(0), batch))
    assert state.obs["observation"].shape == (batch, env.observation_size)
    assert state.obs["achieved_goal"].shape == (batch, 3)
    actions = jax.random.uniform(jax.random.key(1), (batch, 4), minval=-1.0, maxval=1.0)
    for _ in range(3):
        state = step(state, actions)
    assert np.all(np.isfinite(np.asarray(state.obs["observation"])))
    np.testing.assert_array_equal(np.asarray(state.step_count), 3)
    # Different reset keys give different goals (sampling is per env, not shared).
    goals = np.asarray(state.obs["desired_goal"])
    assert len({tuple(g) for g in goals.round(6)}) == batch
    # Reward and success are the env's sparse functions of the observation.
    d = np.linalg.norm(np.asarray(state.obs["achieved_goal"] - state.obs["desired_goal"]), axis=-1)
    np.testing.assert_array_equal(np.asarray(state.reward), -(d > 0.05).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(state.info["is_success"]), (d < 0.05).astype(np.float32))


MJX_COMPILE = {"xla_backend_optimization_level": 0}
"""LLVM -O0 for the MJX programs here: FetchPush's reset and step compiled in 23.4 s against 30.7 s
at the test processes' -O1 (2-core CPU, 2026-12-24); the comparison's millimetre bound is far
above anything the optimisation level changes in float32 rounding."""


@pytest.mark.mjx
@pytest.mark.parametrize("task", TASKS)
def test_mjx_backend_jit_vmap_matches_c_backend(make_env, task):
    """MJX steps under jit+vmap on CPU (batch 2, 2 steps) and agrees with C MuJoCo on the same
    trimmed model to within a few mm (the two engines' weld solutions differ slightly)."""
    mjx_env = make_env(task, backend="mjx")
    c_env = make_env(task, backend="mujoco")
    keys = jax.random.split(jax.random.key(7), 2)
    actions = jnp.array([[0.5, -0.3, 0.2, 1.0], [-0.4, 0.6, -0.5, -1.0]], jnp.float32)

    def run(env, options=None):
        s = jax.jit(jax.vmap(env.reset)).lower(keys).compile(compiler_options=options)(keys)
        step = jax.jit(jax.vmap(env.step)).lower(s, actions).compile(compiler_options=options)
        for _ in range(2):
            s = step(s, actions)
        return s

    sm, sc = run(mjx_env, MJX_COMPILE), run(c_env)
    np.testing.assert_allclose(
        np.asarray(sm.obs["desired_goal"]), np.asarray(sc.obs["desired_goal"]), atol=1e-6
    )
    grip_m, grip_c = np.asarray(sm.obs["observation"][:, :3]), np.asarray(sc.obs["observation"][:, :3])
    assert np.max(np.linalg.norm(grip_m - grip_c, axis=-1)) < 5e-3
    assert np.all(np.isfinite(np.asarray(sm.obs["observation"])))


def test_episode_truncates_at_50_and_autoreset(make_env):
    env = make_env("FetchReach", backend="mujoco")
    step = jax.jit(env.step_autoreset)
    state = jax.jit(env.reset)(jax.random.key(3))
    first_goal = np.asarray(state.obs["desired_goal"])
    dones = []
    for _ in range(50):
        state, final = step(state, jnp.zeros(4))
        dones.append(bool(final.done))
        assert not bool(final.done) or bool(final.truncated)
    assert dones == [False] * 49 + [True]
    # The returned state is a fresh episode with a new goal; `final` kept the last observation.
    assert int(state.step_count) == 0
    assert int(final.step_count) == 50
    assert not np.allclose(np.asarray(state.obs["desired_goal"]), first_goal)


def test_action_is_clipped(make_env):
    env = make_env("FetchReach", backend="mujoco")
    s0 = jax.jit(env.reset)(jax.random.key(0))
    big = jax.jit(env.step)(s0, jnp.array([5.0, 0.0, 0.0, 0.0]))
    one = jax.jit(env.step)(s0, jnp.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(big.obs["observation"]), np.asarray(one.obs["observation"]))


def test_registry_and_errors():
    assert envs.names() == TASKS
    with pytest.raises(ValueError, match="unknown env .FetchDance."):
        envs.make("FetchDance")
    with pytest.raises(ValueError, match="do not run in MJX"):
        envs.make("FetchPush", backend="mjx", collision="original")
    with pytest.raises(ValueError, match="unknown physics backend"):
        envs.make("FetchPush", backend="warp-drive")


def test_render_frame_is_not_blank(make_env):
    env = make_env("FetchPush", backend="mujoco")
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 2))
    renderer = Renderer(env, 224, 224)
    frame = renderer.render(take(states, 1))
    frame_other = renderer.render(take(states, 0))
    renderer.close()
    assert frame.shape == (224, 224, 3) and frame.dtype == np.uint8
    assert frame.std() > 10.0  # a real scene, not a constant image
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 100
    # Different object/goal placements give different pictures.
    assert np.abs(frame.astype(int) - frame_other.astype(int)).mean() > 0.1


def test_xla_cpu_defaults_respect_the_users_flags():
    from envs.xla_cpu import FLAG, use_cpu_defaults

    environ = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    assert use_cpu_defaults(environ, "0.10.2") and environ["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {FLAG}"
    assert not use_cpu_defaults(environ, "0.10.2")  # already there: added once
    mine = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert use_cpu_defaults(mine, "0.10.2")  # the user's choice stays; only the other option is added
    assert mine["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true --xla_cpu_experimental_ynn_fusion_type="
    both = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true --xla_cpu_experimental_ynn_fusion_type=reduce"}
    assert not use_cpu_defaults(both, "0.10.2") and "=reduce" in both["XLA_FLAGS"]
    empty: dict[str, str] = {}
    assert use_cpu_defaults(empty, "0.10.2") and empty["XLA_FLAGS"] == FLAG
    # A jaxlib it was not measured on may not know the flag (XLA aborts on unknown flags).
    other: dict[str, str] = {}
    assert not use_cpu_defaults(other, "0.11.2") and "XLA_FLAGS" not in other
    # This test process: conftest imports envs before JAX starts, so the flags are in force here.
    assert FLAG in os.environ.get("XLA_FLAGS", "") or not use_cpu_defaults({}, None)
