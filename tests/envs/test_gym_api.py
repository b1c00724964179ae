"""The gymnasium front door (envs/gym_api.py): registration, gymnasium's own env checker, spaces
identical to gymnasium-robotics', seeding, the batched VectorEnv against a SyncVectorEnv of single
envs (autoreset, truncation, infos), vectorised compute_reward, and SB3's HerReplayBuffer."""

from __future__ import annotations

import importlib.util
import warnings

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import envs
from envs.gym_api import FetchGymEnv, FetchVectorEnv, seed_keys
from envs.gym_registration import gym_id, register_gymnasium

PUSH = "mjx_vcf/FetchPush-v4"
N_ENVS = 3


def assert_obs_close(actual, desired, err_msg: str = "") -> None:
    """Equal up to float32 rounding (a few ulp)."""
    np.testing.assert_allclose(actual, desired, rtol=1e-6, atol=1e-7, err_msg=err_msg)


@pytest.fixture(scope="module")
def single_env():
    env = gym.make(PUSH)
    yield env
    env.close()


@pytest.fixture(scope="module")
def rollouts():
    """The same seeded, action-for-action rollout (55 steps: across one autoreset) through our
    batched VectorEnv and through gymnasium's SyncVectorEnv of our single env."""
    vec = gym.make_vec(PUSH, num_envs=N_ENVS, backend="mujoco")
    sync = gym.make_vec(PUSH, num_envs=N_ENVS, vectorization_mode="sync")
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (55, N_ENVS, 4)).astype(np.float32)
    out = {}
    for name, env in (("vec", vec), ("sync", sync)):
        obs, _ = env.reset(seed=7)
        steps = [env.step(a) for a in actions]
        out[name] = (obs, steps)
        env.close()
    return out


def test_registration_ids_and_specs():
    ids = register_gymnasium()  # idempotent: registering again warns about nothing
    assert ids == [gym_id(t) for t in envs.names()]
    for env_id in ids:
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == 50
        assert spec.entry_point == "envs.gym_api:FetchGymEnv"
        assert spec.vector_entry_point == "envs.gym_api:FetchVectorEnv"


def test_check_env_passes(single_env):
    env = gym.make(PUSH, render_mode="rgb_array", width=64, height=64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # The only complaint is about the unbounded Boxes, which gymnasium-robotics declares too.
    assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()


def test_spaces_and_types_match_gymnasium_robotics(single_env):
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    theirs = gym.make("FetchPush-v4")
    assert single_env.observation_space == theirs.observation_space
    assert single_env.action_space == theirs.action_space
    assert single_env.spec.max_episode_steps == theirs.spec.max_episode_steps
    assert set(single_env.metadata["render_modes"]) <= set(theirs.metadata["render_modes"])
    assert single_env.metadata["render_fps"] == theirs.metadata["render_fps"]
    for env in (single_env, theirs):
        obs, info = env.reset(seed=1)
        assert info == {}
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert all(v.dtype == np.float64 for v in obs.values())
        assert type(reward) is np.float32 and type(info["is_success"]) is np.float32
        assert terminated is False and truncated is False
    theirs.close()
    reach = gym.make("mjx_vcf/FetchReach-v4")
    assert reach.observation_space["observation"].shape == (10,)
    reach.close()


def test_seeded_reset_is_the_functional_reset(single_env):
    fetch = single_env.unwrapped.fetch
    for seed in (0, 12345):
        obs, _ = single_env.reset(seed=seed)
        state = jax.jit(fetch.reset)(jax.random.key(seed))
        np.testing.assert_array_equal(obs["observation"], np.asarray(state.obs["observation"], np.float64))
        np.testing.assert_array_equal(obs["desired_goal"], np.asarray(state.obs["desired_goal"], np.float64))
    # A second, unseeded reset continues step_autoreset's key chain: a different episode.
    again, _ = single_env.reset()
    assert not np.array_equal(again["desired_goal"], obs["desired_goal"])
    # 64-bit seeds differing only in the high word give different episodes (jax.random.key would not).
    lo, hi = seed_keys([5, 5 + 2**40])
    assert not np.array_equal(jax.random.key_data(lo), jax.random.key_data(hi))


def test_time_limit_truncates_at_50_never_terminates(single_env):
    single_env.reset(seed=3)
    flags = [single_env.step(np.zeros(4, np.float32))[2:4] for _ in range(50)]
    assert not any(term for term, _ in flags)
    assert [trunc for _, trunc in flags] == [False] * 49 + [True]


def test_vector_env_contract():
    vec = gym.make_vec(PUSH, num_envs=N_ENVS, backend="mujoco")
    assert isinstance(vec.unwrapped, FetchVectorEnv)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vec.observation_space["observation"].shape == (N_ENVS, 25)
    assert vec.action_space.shape == (N_ENVS, 4) and vec.action_space.dtype == np.float32
    obs, info = vec.reset(seed=0)
    assert obs["observation"].shape == (N_ENVS, 25) and obs["observation"].dtype == np.float64
    assert info == {}
    with pytest.raises(ValueError):
        vec.step(np.zeros((N_ENVS + 1, 4), np.float32))
    vec.close()


def test_vector_env_equals_sync_vector_env_of_single_envs(rollouts):
    """Same as SyncVectorEnv over FetchGymEnv + TimeLimit: rewards, flags and infos exactly,
    through the truncation at step 50 and the NEXT_STEP autoreset at step 51; observations to
    float32 rounding (the physics is the same C MuJoCo, bit for bit, but XLA's vectorised float32
    arctan2 in the batched mat2euler can differ from the scalar one by an ulp)."""
    (obs_v, steps_v), (obs_s, steps_s) = rollouts["vec"], rollouts["sync"]
    for k in obs_v:
        assert_obs_close(obs_v[k], obs_s[k])
    for t, (sv, ss) in enumerate(zip(steps_v, steps_s, strict=True)):
        for k in sv[0]:
            assert_obs_close(sv[0][k], ss[0][k], err_msg=f"step {t} obs {k}")
        for i in (1, 2, 3):
            np.testing.assert_array_equal(sv[i], ss[i], err_msg=f"step {t} output {i}")
            assert sv[i].dtype == ss[i].dtype
        assert sv[4].keys() == ss[4].keys()
        for k in sv[4]:
            np.testing.assert_array_equal(sv[4][k], ss[4][k], err_msg=f"step {t} info {k}")
    truncated = np.array([s[3] for s in steps_v])
    assert truncated[49].all() and truncated.sum() == N_ENVS
    reset_step = steps_v[50]
    assert (reset_step[1] == 0).all() and reset_step[4] == {}  # every sub-env reset: no info keys


def test_vector_sub_env_replays_single_env_seed_plus_i(rollouts, single_env):
    _, steps_v = rollouts["vec"]
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (55, N_ENVS, 4)).astype(np.float32)
    single_env.reset(seed=7 + 2)
    for t in range(10):
        obs, *_ = single_env.step(actions[t, 2])
        assert_obs_close(obs["observation"], steps_v[t][0]["observation"][2])


def test_unseeded_reset_continues_the_autoreset_key_chain(rollouts, single_env):
    """reset() after reset(seed=7) starts the episodes the NEXT_STEP autoreset would have."""
    autoreset_obs = rollouts["vec"][1][50][0]
    vec = gym.make_vec(PUSH, num_envs=N_ENVS, backend="mujoco")
    vec.reset(seed=7)
    obs, _ = vec.reset()
    np.testing.assert_array_equal(obs["desired_goal"], autoreset_obs["desired_goal"])
    assert_obs_close(obs["observation"], autoreset_obs["observation"])
    vec.close()
    single_env.reset(seed=7 + 1)
    obs, _ = single_env.reset()
    np.testing.assert_array_equal(obs["desired_goal"], autoreset_obs["desired_goal"][1])


def test_compute_reward_matches_env_rewards_batched(rollouts, single_env):
    _, steps = rollouts["vec"]
    none = np.zeros(N_ENVS, bool)
    stepped = np.array([s[4].get("_is_success", none) for s in steps])  # [T, N]; False on resets
    ag = np.array([s[0]["achieved_goal"] for s in steps])
    dg = np.array([s[0]["desired_goal"] for s in steps])
    rewards = np.array([s[1] for s in steps])
    success = np.array([s[4].get("is_success", none) for s in steps])
    for env in (single_env.unwrapped, gym.make_vec(PUSH, num_envs=N_ENVS, backend="mujoco").unwrapped):
        recomputed = env.compute_reward(ag, dg, None)  # [T, N] in one call, as HER does
        assert recomputed.shape == rewards.shape and recomputed.dtype == np.float32
        np.testing.assert_array_equal(recomputed[stepped], rewards[stepped])
        one = env.compute_reward(ag[0, 0], dg[0, 0], {})
        assert type(one) is np.float32 and one == rewards[0, 0]
        assert env.compute_terminated(ag[0, 0], dg[0, 0], {}) is False
        assert env.compute_truncated(ag, dg, {}).shape == rewards.shape
    np.testing.assert_array_equal(success[stepped], (rewards[stepped] == 0).astype(np.float32))


def test_vector_render_gives_one_frame_per_env():
    vec = FetchVectorEnv(2, "FetchReach", backend="mujoco", render_mode="rgb_array", width=32, height=32)
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2 and frames[0].shape == (32, 32, 3)
    vec.close()


def test_invalid_arguments():
    with pytest.raises(ValueError, match="render_mode"):
        FetchGymEnv("FetchPush", render_mode="human")
    with pytest.raises(ValueError, match="unknown Fetch task"):
        FetchGymEnv("FetchDance")
    env = FetchGymEnv("FetchReach")
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(4, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Action dimension"):
        env.step(np.zeros(3, np.float32))


@pytest.mark.skipif(
    importlib.util.find_spec("stable_baselines3") is None,
    reason="stable-baselines3 not installed (optional extra: pip install -e '.[sb3]')",
)
def test_sb3_her_replay_buffer_runs_unchanged():
    """SB3's SAC + HerReplayBuffer on gymnasium.make(...) as-is: relabelled rewards come from our
    compute_reward, episodes end through the TimeLimit."""
    from stable_baselines3 import SAC, HerReplayBuffer

    env = gym.make(PUSH)
    model = SAC(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        buffer_size=1000,  # SB3's 1e6 default would allocate ~0.5 GB
        learning_starts=100,
        batch_size=32,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        device="cpu",
    )
    model.learn(total_timesteps=150)
    buffer = model.replay_buffer
    assert buffer.size() == 150 and buffer.observations["observation"].dtype == np.float64
    assert (buffer.ep_length[:150, 0] == 50).all()  # three finished episodes of 50 steps
    sample = buffer.sample(64)
    assert set(np.unique(sample.rewards.numpy())) <= {-1.0, 0.0}
    env.close()


def test_functional_envs_import_without_gymnasium(tmp_path):
    """GPU images ship without gymnasium: ``import envs`` and the functional envs must still work
    there (the gymnasium front door is optional)."""
    import os
    import subprocess
    import sys

    blocker = tmp_path / "sitecustomize.py"
    blocker.write_text(
        "import sys\n"
        "class _Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'gymnasium' or name.startswith('gymnasium.'):\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, _Block())\n"
    )
    code = (
        "import envs, jax\n"
        "assert not hasattr(envs, 'register_gymnasium')\n"
        "env = envs.make('FetchReach', backend='mujoco')\n"
        "s = env.reset(jax.random.PRNGKey(0))\n"
        "print('ok', s.obs['observation'].shape)\n"
    )
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{os.getcwd()}", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "ok (10,)" in out.stdout
