"""The batched verifier and the on-device counterfactual channels (C-MuJoCo backend on CPU)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import scripted
from mjx_vcf.channels import counterfactual, verifier
from mjx_vcf.config.counterfactual import CFConfig
from mjx_vcf.config.her import HERConfig
from mjx_vcf.learner.replay import buffer, her

E = 4


@pytest.fixture(scope="module")
def push(make_env):
    env = make_env("FetchPush", backend="mujoco")
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(11), E))
    forks = verifier.forks_of(env, states)
    run_policy = jax.jit(
        lambda f, k: verifier.verify_policy(env, f, scripted.scripted_policy("FetchPush"), 2, k, 0.1)
    )
    run_open = jax.jit(lambda f, p: verifier.verify(env, f, p))
    oracle = run_policy(forks, jax.random.key(0))
    return env, states, forks, oracle, run_open


def test_scripted_proposal_from_the_fork_is_accepted(push):
    env, states, forks, oracle, _ = push
    d0 = np.linalg.norm(np.asarray(states.obs["achieved_goal"] - states.obs["desired_goal"]), axis=-1)
    accepted = np.asarray(oracle.accepted[:, 0])  # the noise-free candidate
    assert accepted.mean() >= 0.75, (accepted, d0)
    best = np.asarray(oracle.best)
    assert np.all(best[np.asarray(oracle.any_accepted)] >= 0)
    fs = np.asarray(oracle.first_success)
    assert np.all((fs == -1) | ((fs >= 1) & (fs <= 50)))


def test_null_and_opposite_proposals_are_rejected(push):
    env, states, forks, oracle, run_open = push
    d0 = np.linalg.norm(np.asarray(states.obs["achieved_goal"] - states.obs["desired_goal"]), axis=-1)
    far = d0 > 0.05  # episodes not already solved at reset
    null = jnp.zeros((E, 1, 50, 4))
    opposite = -oracle.actions[:, :1]
    res = run_open(forks, jnp.concatenate([null, opposite], axis=1))
    assert not np.asarray(res.accepted)[far].any()
    # An invalid fork is never accepted, even with a winning proposal.
    res_invalid = run_open(forks.replace(valid=jnp.zeros(E, bool)), oracle.actions)
    assert not np.asarray(res_invalid.accepted).any()


def test_batched_results_equal_a_sequential_rollout(push):
    env, states, forks, oracle, run_open = push
    replay = run_open(forks, oracle.actions)  # recorded closed-loop actions, replayed open loop
    np.testing.assert_array_equal(np.asarray(replay.accepted), np.asarray(oracle.accepted))
    np.testing.assert_array_equal(np.asarray(replay.first_success), np.asarray(oracle.first_success))
    step = jax.jit(env.step)
    for e in range(2):
        for p in range(2):
            s = jax.tree.map(lambda x, e=e: x[e], states)
            acts = np.asarray(oracle.actions[e, p])
            ags, rewards = [], []
            for t in range(50):
                s = step(s, acts[t])
                ags.append(np.asarray(s.obs["achieved_goal"]))
                rewards.append(float(s.reward))
            d = np.linalg.norm(np.asarray(ags) - np.asarray(forks.goal[e]), axis=-1)
            np.testing.assert_allclose(float(oracle.final_distance[e, p]), d[-1], atol=1e-6)
            fired = np.asarray(rewards) > -0.5
            first = int(np.argmax(fired)) + 1 if fired.any() else -1
            assert first == int(oracle.first_success[e, p])


def test_accepted_episodes_reproduce_env_rewards_in_the_buffer(push):
    env, _, forks, oracle, _ = push
    replay = buffer.init(10 * 50, 50, 25, 3, 4)
    replay, slots, _ = buffer.add(replay, oracle.episodes, oracle.any_accepted, buffer.SOURCE_COUNTERFACTUAL)
    written = np.asarray(slots) >= 0
    assert written.sum() == int(np.asarray(oracle.any_accepted).sum()) > 0
    # Stored with the original goal; HER 'none' sampling recomputes exactly the rollout's rewards.
    for row in np.nonzero(written)[0]:
        slot = int(slots[row])
        ep = jnp.full((50,), slot)
        t = jnp.arange(50)
        batch = her.make_batch(jax.random.key(0), replay, ep, t, env.compute_reward, HERConfig("none"))
        np.testing.assert_array_equal(np.asarray(batch.reward), np.asarray(oracle.rewards[row]))
        np.testing.assert_allclose(np.asarray(replay.desired_goal[slot]), np.asarray(forks.goal[row]))
        assert int(replay.source[slot]) == buffer.SOURCE_COUNTERFACTUAL
        assert (np.asarray(batch.reward) == 0).any()  # the sparse reward fires in the stored episode


def test_teleport_gate_and_padding():
    goal = jnp.array([[1.3, 0.7, 0.42], [1.3, 0.7, 0.42]])
    proposed = jnp.array([[1.31, 0.71, 0.42], [1.2, 0.7, 0.42]])  # 1.4 cm (teleport) vs 10 cm
    np.testing.assert_array_equal(np.asarray(verifier.teleport_gate(proposed, goal, 0.05)), [False, True])
    seq = jnp.ones((2, 3, 4)) * jnp.array([0.5, -0.5, 0.2, -1.0])
    padded = verifier.pad_proposals(seq, jnp.array([3, 2]), 6, "hold")
    assert padded.shape == (2, 6, 4)
    np.testing.assert_array_equal(np.asarray(padded[0, 3:]), [[0, 0, 0, -1.0]] * 3)
    np.testing.assert_array_equal(np.asarray(padded[1, 2:]), [[0, 0, 0, -1.0]] * 4)
    zeros = verifier.pad_proposals(seq * 3, None, 5, "zeros")
    assert float(jnp.max(jnp.abs(zeros[:, :3]))) == 1.0  # clipped to the action box
    np.testing.assert_array_equal(np.asarray(zeros[:, 3:]), 0.0)


def test_on_device_channels(push, make_env):
    env = make_env("FetchPush", backend="mujoco")
    n = 6
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(5), n))
    # A failed round: the arm does nothing for 50 steps.
    step = jax.jit(jax.vmap(env.step))
    obs, ags, snaps, acts = (
        [states.obs["observation"]],
        [states.obs["achieved_goal"]],
        [jax.vmap(env.snapshot)(states)],
        [],
    )
    s = states
    for _ in range(50):
        a = jnp.zeros((n, 4))
        s = step(s, a)
        obs.append(s.obs["observation"])
        ags.append(s.obs["achieved_goal"])
        snaps.append(jax.vmap(env.snapshot)(s))
        acts.append(a)
    episodes = buffer.EpisodeBatch(
        obs=jnp.stack(obs, 1),
        achieved_goal=jnp.stack(ags, 1),
        desired_goal=s.obs["desired_goal"],
        action=jnp.stack(acts, 1),
    )
    rnd = counterfactual.Round(
        episodes=episodes,
        snapshots=jax.tree.map(lambda *x: jnp.stack(x, 1), *snaps),
        success=s.info["is_success"],
        slots=jnp.arange(n),
        episode_ids=jnp.arange(n),
    )
    t_fail, score = counterfactual.localise("FetchPush", episodes)
    assert np.all((np.asarray(t_fail) >= 0) & (np.asarray(t_fail) <= 50))
    assert np.all((np.asarray(score) >= 0) & (np.asarray(score) <= 1))
    failed = int((np.asarray(rnd.success) < 0.5).sum())
    for channel, proposer in (
        ("verified", "oracle"),
        ("verified", "geometric"),
        ("action-unverified", "geometric"),
        ("goal", "geometric"),
    ):
        cfg = CFConfig(channel=channel, proposer=proposer, forks_per_round=4, candidates=2)
        run = jax.jit(functools.partial(counterfactual.on_device_channel, env, config=cfg))
        out = run(jax.random.key(1), rnd, t_fail, active=jnp.bool_(True))
        assert int(out.proposals) == min(4, failed)
        mask = np.asarray(out.mask)
        if channel == "verified":
            assert mask.sum() == int(out.accepted)
        elif channel == "action-unverified":
            assert mask.sum() == int(out.proposals)  # written whether accepted or not
        else:
            g = np.asarray(out.episodes.desired_goal)[mask]
            d = np.linalg.norm(g - np.asarray(episodes.desired_goal)[:, None][0], axis=-1)
            assert np.all(np.isfinite(d))
        if proposer == "oracle":
            assert int(out.accepted) >= int(out.proposals) - 1  # the privileged oracle nearly always succeeds
    # Inactive (cold start): no proposals at all.
    cfg = CFConfig(channel="verified", proposer="geometric", forks_per_round=2, candidates=1)
    out = jax.jit(functools.partial(counterfactual.on_device_channel, env, config=cfg))(
        jax.random.key(1), rnd, t_fail, active=jnp.bool_(False)
    )
    assert int(out.proposals) == 0 and not np.asarray(out.mask).any()
