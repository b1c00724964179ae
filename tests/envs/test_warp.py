"""The warp backend (MJX's MuJoCo Warp implementation) on CPU at tiny batch: agreement with C
MuJoCo on the same zero-margin model, exact fork/restore, contact-buffer overflow detection, and a
training program that traces and runs. Skipped where warp-lang is not installed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("warp", reason="the warp backend needs warp-lang (pip install -e '.[warp]')")

import envs
from envs.physics import WarpPhysics

pytestmark = pytest.mark.mjx

ACTIONS = jnp.array([[0.5, -0.3, -0.4, 1.0], [-0.4, 0.6, -0.5, -1.0]], jnp.float32)


def _run(env, keys, steps):
    s = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    for _ in range(steps):
        s = step(s, ACTIONS)
    return s


@pytest.mark.parametrize("task", ["FetchReach", "FetchPickAndPlace"])
def test_warp_matches_c_mujoco_on_the_zero_margin_model(make_env, task):
    """Same resets, same actions: the gripper agrees with float64 C MuJoCo to well under a mm
    over 3 env steps (float32 kernels), goals are identical (sampled in JAX)."""
    warp_env = make_env(task, backend="warp", max_worlds=4)
    c_env = make_env(task, backend="mujoco", zero_margins=True)
    assert isinstance(warp_env.physics, WarpPhysics)
    assert float(np.abs(warp_env.model.geom_margin).max()) == 0.0
    keys = jax.random.split(jax.random.key(3), 2)
    sw, sc = _run(warp_env, keys, 3), _run(c_env, keys, 3)
    np.testing.assert_array_equal(np.asarray(sw.obs["desired_goal"]), np.asarray(sc.obs["desired_goal"]))
    grip_err = np.abs(np.asarray(sw.sensors.grip_pos) - np.asarray(sc.sensors.grip_pos)).max()
    assert grip_err < 5e-4, grip_err
    # The gripper moved (the comparison is not of two resting arms).
    moved = np.abs(np.asarray(sc.sensors.grip_pos) - np.asarray(_run(c_env, keys, 0).sensors.grip_pos)).max()
    assert moved > 0.01
    if warp_env.task.has_object:
        obj_err = np.abs(np.asarray(sw.sensors.object_pos) - np.asarray(sc.sensors.object_pos)).max()
        assert obj_err < 1e-3, obj_err
    assert not np.asarray(warp_env.physics.overflowed(sw.physics)).any()


def test_warp_fork_restores_exactly(make_env):
    """A fork from a snapshot continues exactly as the original state does (the compact state
    holds everything the next step reads, the gripper pose included)."""
    env = make_env("FetchPickAndPlace", backend="warp", max_worlds=4)
    keys = jax.random.split(jax.random.key(5), 2)
    s = _run(env, keys, 2)
    fork = jax.jit(jax.vmap(lambda st: env.fork(env.snapshot(st), st.obs["desired_goal"], st.step_count)))(s)
    step = jax.jit(jax.vmap(env.step))
    a, b = step(s, ACTIONS), step(fork, ACTIONS)
    for k in ("qpos", "qvel", "grip_xpos"):
        np.testing.assert_array_equal(np.asarray(a.physics[k]), np.asarray(b.physics[k]))
    np.testing.assert_array_equal(np.asarray(a.obs["observation"]), np.asarray(b.obs["observation"]))


def test_warp_contact_overflow_is_flagged():
    """A batch stepped with more worlds than the contact buffer was sized for sets the overflow
    bits instead of passing silently (MuJoCo Warp then drops contacts)."""
    env = envs.make("FetchPush", backend="warp", max_worlds=1)
    batch = 8
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    s = jax.jit(jax.vmap(env.step))(s, jnp.zeros((batch, 4)))
    assert np.asarray(env.physics.overflowed(s.physics)).all()


def test_warp_backend_config_errors():
    with pytest.raises(ValueError, match="original Fetch collision meshes"):
        envs.make("FetchPush", backend="warp", collision="original")
    with pytest.raises(ValueError, match="zero geom margins"):
        envs.make("FetchPush", backend="warp", zero_margins=False)
    with pytest.raises(ValueError, match="max_worlds"):
        envs.make("FetchPush", backend="warp", max_worlds=0)


def test_a_physics_overflow_stops_training_before_saving():
    """The trainer's health check refuses a round whose warp physics overflowed."""
    from mjx_vcf.program.health import TrainingDiverged, check_health

    clean = {
        k: np.full((1, 2), -1) for k in ("observation", "reward", "critic_loss", "actor_loss", "alpha_loss")
    }
    check_health({**clean, "physics_overflow": np.zeros((1, 2))}, (1, 2), "kept")
    with pytest.raises(TrainingDiverged, match="overflowed its shared contact"):
        check_health({**clean, "physics_overflow": np.array([[0, 3]])}, (1, 2), "kept")


def test_max_worlds_covers_every_batch_of_a_program():
    from mjx_vcf.config.train import TrainConfig
    from mjx_vcf.program.packing import max_worlds

    c = TrainConfig.for_method("oracle-cf", num_envs=8, eval_episodes=20, seeds=(1, 2, 3))
    assert max_worlds((c,)) == 3 * max(8, 20, 2 * c.cf.forks_per_round * c.cf.candidates)
    assert max_worlds((c, c)) == 2 * max_worlds((c,))
