"""The learner's pieces on hand-made data: the episode buffer's ring, HER's relabelling, the
running normaliser and SAC's losses against formulas computed by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_vcf.config.her import HERConfig
from mjx_vcf.config.train import SACConfig
from mjx_vcf.learner import normalizer, sac
from mjx_vcf.learner.networks import sample_action
from mjx_vcf.learner.replay import buffer, her

T = 50


def _episodes(rng: np.random.Generator, b: int, obs_size: int = 25) -> buffer.EpisodeBatch:
    return buffer.EpisodeBatch(
        obs=jnp.asarray(rng.normal(size=(b, T + 1, obs_size)), jnp.float32),
        achieved_goal=jnp.asarray(rng.normal(size=(b, T + 1, 3)), jnp.float32),
        desired_goal=jnp.asarray(rng.normal(size=(b, 3)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, size=(b, T, 4)), jnp.float32),
    )


# -- replay buffer ---------------------------------------------------------------------------------


def test_buffer_ring_mask_and_ids():
    rng = np.random.default_rng(0)
    state = buffer.init(5 * T, T, 25, 3, 4)  # 5 episodes
    b1 = _episodes(rng, 3)
    state, slots, ids = buffer.add(state, b1)
    np.testing.assert_array_equal(slots, [0, 1, 2])
    np.testing.assert_array_equal(ids, [0, 1, 2])
    b2 = _episodes(rng, 4)
    mask = jnp.array([True, False, True, True])
    state, slots, ids = buffer.add(state, b2, mask, source=buffer.SOURCE_COUNTERFACTUAL)
    # Masked-in rows are packed: slots 3, 4 then the ring wraps to 0.
    np.testing.assert_array_equal(slots, [3, -1, 4, 0])
    np.testing.assert_array_equal(ids, [3, -1, 4, 5])
    assert int(state.num_episodes) == 5 and int(state.insert_pos) == 1
    np.testing.assert_array_equal(state.obs[0], b2.obs[3])  # overwritten by the wrap
    np.testing.assert_array_equal(state.obs[1], b1.obs[1])
    np.testing.assert_array_equal(state.source, [1, 0, 0, 1, 1])
    np.testing.assert_array_equal(state.episode_id, [5, 1, 2, 3, 4])


def test_localisation_results_respect_episode_ids():
    rng = np.random.default_rng(1)
    state = buffer.init(3 * T, T, 25, 3, 4)
    state, slots, ids = buffer.add(state, _episodes(rng, 3))
    # A result for slot 0's old episode arrives after slot 0 was overwritten: stale.
    state, _, _ = buffer.add(state, _episodes(rng, 1))
    state, applied, stale = buffer.set_localisation(
        state,
        slots=jnp.array([0, 1, 2]),
        episode_ids=jnp.array([0, 1, 2]),
        t_fail=jnp.array([10, 20, 99]),
        score=jnp.array([0.5, 0.7, 0.9]),
        valid=jnp.array([True, True, False]),
    )
    np.testing.assert_array_equal(applied, [False, True, False])
    np.testing.assert_array_equal(stale, [True, False, False])
    np.testing.assert_array_equal(state.t_fail, [-1, 20, -1])
    np.testing.assert_allclose(state.score, [0.0, 0.7, 0.0])


# -- HER ---------------------------------------------------------------------------------------------


def test_her_future_goals_come_from_the_same_episode_future():
    rng = np.random.default_rng(2)
    state = buffer.init(8 * T, T, 25, 3, 4)
    state, _, _ = buffer.add(state, _episodes(rng, 8))
    ep, t = buffer.sample_uniform(state, jax.random.key(0), 4096)

    def reward(ag, g):
        return -(jnp.linalg.norm(ag - g, axis=-1) > 0.05).astype(jnp.float32)

    batch = her.make_batch(jax.random.key(1), state, ep, t, reward, HERConfig("future", 4))
    ep, t = np.asarray(ep), np.asarray(t)
    relabelled = np.asarray(batch.relabelled)
    goal_step = np.asarray(batch.goal_step)
    ag = np.asarray(state.achieved_goal)
    assert abs(relabelled.mean() - 0.8) < 0.03
    r = relabelled
    assert np.all(goal_step[r] > t[r]) and np.all(goal_step[r] <= T)
    np.testing.assert_array_equal(np.asarray(batch.goal)[r], ag[ep[r], goal_step[r]])
    np.testing.assert_array_equal(np.asarray(batch.goal)[~r], np.asarray(state.desired_goal)[ep[~r]])
    # Rewards are the env's function of (next achieved goal, goal); relabelling with the very next
    # achieved goal must give reward 0.
    expected = -(np.linalg.norm(ag[ep, t + 1] - np.asarray(batch.goal), axis=-1) > 0.05).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(batch.reward), expected.astype(np.float32))
    nxt = r & (goal_step == t + 1)
    assert nxt.sum() > 0 and np.all(np.asarray(batch.reward)[nxt] == 0.0)
    # Future offsets cover the whole remaining episode (not just the next step).
    assert (goal_step[r] - t[r]).max() > 25
    np.testing.assert_array_equal(np.asarray(batch.next_obs), np.asarray(state.obs)[ep, t + 1])


def test_her_final_and_none():
    rng = np.random.default_rng(3)
    state = buffer.init(4 * T, T, 25, 3, 4)
    state, _, _ = buffer.add(state, _episodes(rng, 4))
    ep, t = buffer.sample_uniform(state, jax.random.key(0), 512)
    zero = lambda ag, g: jnp.zeros(ag.shape[:-1])  # noqa: E731
    final = her.make_batch(jax.random.key(1), state, ep, t, zero, HERConfig("final", 4))
    r = np.asarray(final.relabelled)
    np.testing.assert_array_equal(
        np.asarray(final.goal)[r], np.asarray(state.achieved_goal)[np.asarray(ep)[r], T]
    )
    none = her.make_batch(jax.random.key(1), state, ep, t, zero, HERConfig("none", 4))
    assert not np.asarray(none.relabelled).any()
    with pytest.raises(ValueError, match="unknown HER strategy"):
        HERConfig("past")


# -- normaliser and SAC pieces --------------------------------------------------------------------------


def test_running_stats_match_numpy():
    rng = np.random.default_rng(4)
    stats = normalizer.init(3)
    chunks = [rng.normal(loc=[1, -2, 5], scale=[0.1, 3, 10], size=(n, 3)) for n in (1, 7, 100, 1000)]
    for c in chunks:
        stats = normalizer.update(stats, jnp.asarray(c))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats.std, allx.std(0), rtol=1e-4)
    z = normalizer.normalize(stats, jnp.asarray(allx[:5]), clip=5.0)
    np.testing.assert_allclose(
        z, np.clip((allx[:5] - allx.mean(0)) / allx.std(0), -5, 5), rtol=1e-3, atol=1e-3
    )


def test_tanh_gaussian_log_prob_matches_formula():
    mean = jnp.array([[0.3, -1.2], [2.0, 0.0]])
    log_std = jnp.array([[-0.5, 0.1], [0.0, -2.0]])
    action, logp = sample_action(mean, log_std, jax.random.key(0))
    pre = np.arctanh(np.clip(np.asarray(action, np.float64), -1 + 1e-7, 1 - 1e-7))
    std = np.exp(np.asarray(log_std, np.float64))
    gauss = -0.5 * ((pre - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = (gauss - np.log(1 - np.tanh(pre) ** 2)).sum(-1)
    np.testing.assert_allclose(logp, expected, rtol=1e-3, atol=1e-3)


def test_sac_losses_match_hand_computation():
    cfg = SACConfig(hidden=(8, 8), init_alpha=0.5, gamma=0.9)
    nets = sac.make_nets(cfg, 2)
    state = sac.init(nets, jax.random.key(0), 3, 2, cfg)
    rng = np.random.default_rng(5)
    b = 16
    batch = sac.Batch(
        x=jnp.asarray(rng.normal(size=(b, 3)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (b, 2)), jnp.float32),
        reward=jnp.asarray(-rng.integers(0, 2, b), jnp.float32),
        next_x=jnp.asarray(rng.normal(size=(b, 3)), jnp.float32),
        weight=jnp.asarray(rng.uniform(0.2, 1.0, b), jnp.float32),
    )
    key = jax.random.key(9)
    # Jitted: op by op, the loss and the update dispatch hundreds of tiny compiles (5 s on the 2-core CPU).
    critic_loss = jax.jit(lambda p, s, bt, k: sac.critic_loss(p, nets, s, bt, k, sac.SACParams.of(cfg, 2)))
    loss, _ = critic_loss(state.critic_params, state, batch, key)
    # By hand: sample a' from the actor at x', target = r + gamma (min Q'(x', a') - alpha log pi(a'|x')).
    mean, log_std = nets.actor.apply(state.actor_params, batch.next_x)
    a2, logp2 = sample_action(mean, log_std, key)
    q_next = np.asarray(nets.critic.apply(state.target_critic_params, batch.next_x, a2))
    target = np.asarray(batch.reward) + 0.9 * (q_next.min(0) - 0.5 * np.asarray(logp2))
    q = np.asarray(nets.critic.apply(state.critic_params, batch.x, batch.action))
    w = np.asarray(batch.weight)
    expected = sum(0.5 * np.mean(w * (q[i] - target) ** 2) for i in range(2))
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    # Alpha loss: -E[log_alpha * (logp + target_entropy)] with target entropy -action_size.
    logp = jnp.array([0.5, -1.0, 2.0])
    np.testing.assert_allclose(
        float(sac.alpha_loss(jnp.log(0.5), logp, -2.0)),
        -np.log(0.5) * np.mean(np.asarray(logp) - 2.0),
        rtol=1e-6,
    )
    # One update changes all parameters, keeps everything finite, moves the target by tau.
    new, metrics, td = jax.jit(lambda s, bt, k: sac.update(nets, s, bt, k, cfg))(state, batch, key)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert td.shape == (b,)
    leaf_old = jax.tree.leaves(state.target_critic_params)[0]
    leaf_new_critic = jax.tree.leaves(new.critic_params)[0]
    leaf_new_target = jax.tree.leaves(new.target_critic_params)[0]
    np.testing.assert_allclose(
        leaf_new_target, 0.995 * leaf_old + 0.005 * leaf_new_critic, rtol=1e-5, atol=1e-7
    )


# -- config --------------------------------------------------------------------------------------------
