"""The scripted controllers: they jit, vmap and scan, solve the tasks in our env, and run
unchanged in gymnasium through the numpy adapter."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.scripted import (
    GymnasiumController,
    launch_velocity,
    rollout,
    scripted_policy,
    slide_displacement,
)
from envs.tasks import TASKS
from mjx_vcf.experiments.parity import gym as parity_gym
from mjx_vcf.experiments.parity import replay as parity_replay

# Final-step success over 20 episodes of our mujoco-trimmed env (docs/PARITY.md: Reach, Push and
# PickAndPlace ~100%, Slide ~35-45% over 100 episodes).
THRESHOLDS = {"FetchReach": 1.0, "FetchPush": 0.9, "FetchPickAndPlace": 0.9, "FetchSlide": 0.15}


@pytest.mark.parametrize("task", list(TASKS))
def test_scripted_success_in_our_env(make_env, task):
    env = make_env(task, backend="mujoco")
    policy = scripted_policy(task)

    @jax.jit
    def run(keys):
        states = jax.vmap(env.reset)(keys)
        return jax.vmap(lambda s: rollout(env, s, policy, env.max_episode_steps))(states)

    actions, final, success = run(jax.random.split(jax.random.key(123), 20))
    assert actions.shape == (20, 50, 4) and success.shape == (20, 50)
    assert np.all(np.abs(np.asarray(actions)) <= 1.0)
    np.testing.assert_array_equal(np.asarray(final.step_count), 50)
    np.testing.assert_array_equal(np.asarray(success[:, -1]), np.asarray(final.info["is_success"]))
    assert float(success[:, -1].mean()) >= THRESHOLDS[task]


@pytest.mark.parametrize("task", list(TASKS))
def test_policy_is_pure_jittable_and_vmappable(task):
    policy = scripted_policy(task)
    size = TASKS[task].observation_size
    obs = {
        "observation": jax.random.uniform(jax.random.key(0), (5, size), minval=0.3, maxval=1.5),
        "achieved_goal": jnp.zeros((5, 3)),
        "desired_goal": jax.random.uniform(jax.random.key(1), (5, 3), minval=0.4, maxval=1.2),
    }
    carry = jax.vmap(policy.init)(obs)
    act = jax.jit(jax.vmap(policy.act))
    a1, c1 = act(obs, carry)
    a2, c2 = act(obs, carry)
    assert a1.shape == (5, 4) and a1.dtype == jnp.float32
    assert np.all(np.abs(np.asarray(a1)) <= 1.0)
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    assert jax.tree.structure(c1) == jax.tree.structure(carry)
    # Unbatched and batched calls agree (no cross-talk between batch entries).
    one, _ = jax.jit(policy.act)(jax.tree.map(lambda x: x[2], obs), jax.tree.map(lambda x: x[2], carry))
    np.testing.assert_allclose(np.asarray(one), np.asarray(a1[2]), atol=1e-6)


def test_gymnasium_adapter_drives_gymnasium_like_our_rollout(make_env):
    """The numpy adapter runs the same jitted controller: from gymnasium's initial state, on the
    original model (bit-exact physics), gymnasium and our scan take the same actions."""
    task = TASKS["FetchPush"]
    gym_env = parity_gym.make_gym("FetchPush")
    controller = GymnasiumController("FetchPush")
    ep = parity_gym.run_gym_episode(gym_env, task, 11, controller, controller.reset)
    gym_env.close()
    env = make_env("FetchPush", backend="mujoco", collision="original")
    state = env.reset_to(parity_replay.transfer(env.physics, env.model, ep.state0), ep.goal)
    actions, final, success = jax.jit(lambda s: rollout(env, s, scripted_policy("FetchPush"), 50))(state)
    assert ep.actions.dtype == np.float32
    np.testing.assert_allclose(np.asarray(actions), ep.actions, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(success), ep.success)


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 120.0])
def test_slide_displacement_matches_mujoco_free_slide(angle_deg):
    """The Slide controller's model of a free puck (pyramidal friction cone: diagonal slides
    curve towards 45 degrees) against C MuJoCo on gymnasium's own Slide model."""
    from envs.model import load_model, load_snapshot, model_index

    model, setup = load_model("FetchSlide", "original"), load_snapshot("FetchSlide", "original")
    idx = model_index(model, TASKS["FetchSlide"])
    data = mujoco.MjData(model)
    data.qpos[:] = setup.qpos
    adr = idx.object_qpos_adr
    data.qpos[adr : adr + 2] = [1.45, 0.55]  # clear of the arm (which swings away: no mocap target)
    mujoco.mj_forward(model, data)
    velocity = 0.8 * np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    dof = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object0:joint")]
    data.qvel[dof : dof + 2] = velocity
    start = data.qpos[adr : adr + 2].copy()
    mujoco.mj_step(model, data, nstep=1500)  # 3 s: the puck has stopped
    moved = data.qpos[adr : adr + 2] - start
    predicted = np.asarray(slide_displacement(jnp.asarray(velocity, jnp.float32)))
    assert np.linalg.norm(moved - predicted) < 0.03 * np.linalg.norm(moved)


def test_launch_velocity_inverts_slide_displacement():
    d = jax.random.uniform(jax.random.key(4), (64, 2), minval=-0.7, maxval=0.7)
    back = jax.vmap(slide_displacement)(jax.vmap(launch_velocity)(d))
    np.testing.assert_allclose(np.asarray(back), np.asarray(d), atol=2e-5)


def test_unknown_task_is_rejected():
    assert scripted_policy("FetchPush-v4").task == "FetchPush"
    with pytest.raises(ValueError, match="unknown Fetch task"):
        scripted_policy("FetchDance")
