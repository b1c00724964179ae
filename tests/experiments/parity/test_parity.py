"""Parity of our Fetch envs with the real gymnasium-robotics ``Fetch*-v4`` (small versions of the
sections of ``python -m mjx_vcf.experiments.parity.suite``; docs/PARITY.md has the full-size numbers)."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tasks import TASKS
from mjx_vcf.experiments.parity import gym as parity_gym
from mjx_vcf.experiments.parity import replay as parity_replay
from mjx_vcf.experiments.parity import suite as parity
from mjx_vcf.experiments.parity import text as parity_text
from mjx_vcf.experiments.report import stats

TASK_NAMES = list(TASKS)


@pytest.fixture(scope="module")
def gym_envs():
    cache: dict[str, object] = {}

    def get(task: str):
        if task not in cache:
            cache[task] = parity_gym.make_gym(task)
        return cache[task]

    yield get
    for env in cache.values():
        env.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_constants_and_setup_snapshot_match_gymnasium(gym_envs, task):
    out = parity.section_constants(TASKS[task], gym_envs(task))
    assert out["mismatched_fields"] == []
    # gymnasium's _env_setup replayed in C MuJoCo on the original model: the identical state.
    assert all(v == 0 for v in out["snapshot_original_max_abs_diff"].values())


@pytest.mark.parametrize("task", TASK_NAMES)
def test_observation_matches_gymnasium(gym_envs, task):
    cfg = parity.Config(obs_states=60, seed=3)
    out = parity.section_obs(TASKS[task], gym_envs(task), cfg)
    assert out["states"] == 60
    assert max(out["max_abs_error"].values()) < 1e-5
    assert out["reward_mismatches"] == 0 and out["success_mismatches"] == 0


@pytest.mark.parametrize("task", TASK_NAMES)
def test_c_backend_reproduces_gymnasium_bit_for_bit(make_env, gym_envs, task):
    """From gymnasium's reset state, our C backend on the original model steps to exactly the
    same physics state and (float32) observation for the same float32 actions."""
    gym_env = gym_envs(task)
    env = make_env(task, backend="mujoco", collision="original")
    steps = 8
    ep = parity_gym.run_gym_episode(gym_env, TASKS[task], 5, parity_gym.random_policy(5))
    state = env.reset_to(parity_replay.transfer(env.physics, env.model, ep.state0), ep.goal)
    step = jax.jit(env.step)
    gym_env.reset(seed=5)
    for t in range(steps):
        state = step(state, jnp.asarray(ep.actions[t]))
        obs, reward, _, _, info = gym_env.step(ep.actions[t])
        data = env.physics.to_mjdata(state.physics)
        np.testing.assert_array_equal(data.qpos, ep.qpos[t])
        np.testing.assert_array_equal(data.qvel, ep.qvel[t])
        np.testing.assert_allclose(
            np.asarray(state.obs["observation"]), obs["observation"], rtol=0, atol=2e-7
        )
        assert float(state.reward) == reward and float(state.info["is_success"]) == info["is_success"]


@pytest.mark.parametrize("task", TASK_NAMES)
def test_reset_distribution_matches_gymnasium(gym_envs, task):
    cfg = parity.Config(resets=500, seed=1)
    out = parity.section_reset(TASKS[task], gym_envs(task), cfg)
    assert out["min_ks_p"] > 1e-3, out["ks_p"]
    # The same test has the power to see a 3 cm shift of our sample: it must reject it.
    assert out["shifted_ks_p"]["3cm"] < 1e-3
    if "in_the_air" in out:
        assert out["in_the_air"]["fisher_p"] > 1e-3
    # gymnasium's reset state, for its object xy, is ours to the bit (the xy itself is float32).
    assert out["reset_state_max_abs_diff"] == 0
    assert out["reset_object_xy_float32_rounding"] < 1e-7


def test_replay_is_exact_on_original_and_not_on_trimmed(gym_envs):
    """The dynamics section's replay: zero error against gymnasium on the original model (so any
    error it reports for a variant is that variant's), non-zero on the trimmed one."""
    task = TASKS["FetchPush"]
    gym_env = gym_envs("FetchPush")
    cfg = parity.Config(dyn_episodes=1, seed=2)
    episodes = {"random": [parity_gym.run_gym_episode(gym_env, task, 7, parity_gym.random_policy(7))]}
    variants = {v.label: v for v in parity._our_variants(task, cfg)}
    for label, exact in (("mujoco-original", True), ("mujoco-trimmed", False)):
        ep = episodes["random"][0]
        qpos, qvel = parity_replay.Replayer(variants[label])([ep.state0], ep.actions[None])
        diff = max(np.max(np.abs(qpos[0] - ep.qpos)), np.max(np.abs(qvel[0] - ep.qvel)))
        assert (diff == 0) == exact, (label, diff)


def test_contact_pair_classification(make_env):
    push = make_env("FetchPush", backend="mujoco", collision="trimmed").model
    slide = make_env("FetchSlide", backend="mujoco", collision="trimmed").model
    assert parity.classify_pair(push, ("floor0", "robot0:base_link")) == "replaced"
    assert parity.classify_pair(push, ("<table0>", "object0")) == "kept"
    assert parity.classify_pair(push, ("object0", "robot0:l_gripper_finger_link")) == "kept"
    assert parity.classify_pair(push, ("robot0:head_pan_link", "robot0:upperarm_roll_link")) == "dropped"
    assert parity.classify_pair(slide, ("object0", "table0")) == "replaced"


def test_statistics_helpers():
    lo, hi = stats.wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)
    assert stats.wilson_interval(0, 20)[0] == 0.0 and stats.wilson_interval(20, 20)[1] == 1.0
    assert stats.fisher_p(50, 100, 50, 100) == pytest.approx(1.0)
    assert stats.fisher_p(90, 100, 50, 100) < 1e-6
    assert stats.mcnemar_p(0, 0) == 1.0 and stats.mcnemar_p(0, 12) < 1e-3


def test_report_formats(gym_envs):
    """The CLI's printing on a tiny report (text and markdown) and its JSON round trip."""
    cfg = dataclasses.replace(
        parity.Config(), obs_states=10, resets=50, sections=("constants", "obs", "reset")
    )
    report = parity.run_task("FetchReach", cfg)
    text, md = parity_text.format_report(report), parity_text.format_report(report, markdown=True)
    assert "observation" in text and "KS p" in text
    assert md.startswith("## FetchReach") and "| coordinate | KS p |" in md
    assert json.loads(json.dumps(report))["obs"]["states"] == 10
