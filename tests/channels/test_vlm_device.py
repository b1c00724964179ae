"""The device half of the VLM channel (mjx_vcf.channels.vlm_device) against the on-device
channels: the same selection rule, and one counterfactual write rule for both."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_vcf.channels import counterfactual, geometric, verifier, vlm_device
from mjx_vcf.config.counterfactual import CFConfig
from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import buffer, sampling

T, OBS, N = 5, 25, 6


def _episodes(key: jax.Array, n: int = N) -> buffer.EpisodeBatch:
    k_obs, k_ag, k_dg, k_act = jax.random.split(key, 4)
    return buffer.EpisodeBatch(
        obs=jax.random.normal(k_obs, (n, T + 1, OBS)),
        achieved_goal=1.3 + 0.1 * jax.random.normal(k_ag, (n, T + 1, 3)),
        desired_goal=1.3 + 0.1 * jax.random.normal(k_dg, (n, 3)),
        action=jax.random.uniform(k_act, (n, T, 4), minval=-1, maxval=1),
    )


def _replay(sampler: SamplerConfig, episodes: buffer.EpisodeBatch):
    replay = buffer.init(20 * T, T, OBS, 3, 4)
    replay = replay.replace(priority=sampling.init_priority(sampler, replay.capacity_episodes, T))
    replay, slots, ids = buffer.add(replay, episodes)
    return sampling.on_insert(replay, slots, sampler), slots, ids


def _inputs(goal_episodes: buffer.EpisodeBatch, goal: jax.Array, goal_valid: jax.Array, **loc):
    q = goal.shape[0]
    none = {
        "loc_slots": jnp.full((q,), -1, jnp.int32),
        "loc_ids": jnp.full((q,), -1, jnp.int32),
        "loc_t_fail": jnp.zeros((q,), jnp.int32),
        "loc_score": jnp.zeros((q,), jnp.float32),
        "loc_valid": jnp.zeros((q,), bool),
    }
    forks = verifier.Forks(
        snapshot=jnp.zeros((q, 1)),
        observation=jnp.zeros((q, OBS)),
        goal=jnp.zeros((q, 3)),
        step=jnp.zeros((q,), jnp.int32),
        valid=jnp.zeros((q,), bool),
    )
    return vlm_device.VLMInputs(
        **{**none, **loc},
        forks=forks,
        proposals=jnp.zeros((q, T, 4)),
        goal_episodes=goal_episodes,
        corrective_goal=goal,
        goal_valid=goal_valid,
    )


def test_pick_failed_orders_failed_episodes_first_at_random():
    failed = jnp.array([True, False, True, True, False, False])
    for seed in range(5):
        idx = np.asarray(counterfactual.pick_failed(jax.random.key(seed), failed, 4))
        assert len(idx) == 4 and len(set(idx)) == 4
        assert set(idx[:3]) == {0, 2, 3} and idx[3] in (1, 4, 5)
    orders = {tuple(np.asarray(counterfactual.pick_failed(jax.random.key(s), failed, 3))) for s in range(20)}
    assert len(orders) > 1, "the order among failed episodes is random"
    assert counterfactual.pick_failed(jax.random.key(0), failed, 99).shape == (6,)


def test_host_selection_is_the_fork_selection():
    episodes = _episodes(jax.random.key(0))
    success = jnp.array([0.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    rnd = counterfactual.Round(
        episodes=episodes,
        snapshots=jnp.zeros((N, T + 1, 2)),
        success=success,
        slots=jnp.arange(N),
        episode_ids=jnp.arange(N) + 100,
    )
    key = jax.random.key(3)
    cfg = CFConfig(forks_per_round=3, fork_at="start")
    forks, idx = counterfactual.select_forks(key, rnd, jnp.zeros((N,), jnp.int32), cfg, jnp.bool_(True))
    out = vlm_device.select_for_host(key, episodes, rnd.snapshots, success, rnd.slots, rnd.episode_ids, 3)
    np.testing.assert_array_equal(np.asarray(out.index), np.asarray(idx))
    np.testing.assert_array_equal(np.asarray(out.valid), np.asarray(forks.valid))
    np.testing.assert_array_equal(np.asarray(out.episode_ids), np.asarray(idx) + 100)
    np.testing.assert_array_equal(np.asarray(out.obs), np.asarray(episodes.obs)[np.asarray(idx)])
    assert np.asarray(out.valid).all() and out.success.shape == (N,)


@pytest.mark.parametrize("kind", ["uniform", "per"])
def test_vlm_goal_answers_are_written_by_the_goal_channel_rule(kind):
    """A VLM's corrective goals leave the replay exactly as the on-device 'goal' channel's rule
    (:func:`counterfactual.relabel_output` then :func:`counterfactual.write`: teleport gate,
    relabel, insert as counterfactual, insertion priority) does for the same goals."""
    sampler = SamplerConfig(kind=kind)
    cf = CFConfig(channel="goal", proposer="vlm")
    episodes = _episodes(jax.random.key(1))
    replay, _, _ = _replay(sampler, episodes)
    failed = jax.tree.map(lambda x: x[:4], episodes)
    goal = jax.vmap(geometric.geometric_goal)(failed.achieved_goal[:, 2], failed.desired_goal)
    # One answer copies the desired goal it was shown: the teleport gate must drop it.
    goal = goal.at[0].set(failed.desired_goal[0])
    valid = jnp.array([True, True, True, False])  # the last row is padding
    expected = counterfactual.relabel_output(failed, goal, valid, cf.verifier.teleport_rho)
    want, written = counterfactual.write(replay, expected, sampler)

    apply = jax.jit(vlm_device.apply_answers, static_argnums=(0, 1, 2))
    got, metrics = apply(cf, sampler, None, replay, _inputs(failed, goal, valid), jax.random.key(9))
    jax.tree.map(np.testing.assert_array_equal, got, want)
    assert int(written) == float(metrics["vlm_written"]) == 2
    assert float(metrics["vlm_goal_proposals"]) == 3 and float(metrics["vlm_teleport_rejected"]) == 1
    new = np.asarray(got.source) == buffer.SOURCE_COUNTERFACTUAL
    assert new.sum() == 2
    np.testing.assert_array_equal(np.asarray(got.desired_goal)[new], np.asarray(goal)[1:3])
    np.testing.assert_array_equal(np.asarray(got.obs)[new], np.asarray(failed.obs)[1:3])


def test_vlm_localisations_set_windows_and_count_stale_slots():
    sampler = SamplerConfig(kind="semantic", window=2)
    cf = CFConfig(channel="verified", proposer="oracle")  # no VLM proposals: localisation only
    episodes = _episodes(jax.random.key(4))
    replay, slots, ids = _replay(sampler, episodes)
    q = 3
    inputs = _inputs(
        jax.tree.map(lambda x: x[:q], episodes),
        jnp.zeros((q, 3)),
        jnp.zeros((q,), bool),
        loc_slots=slots[:q],
        loc_ids=ids[:q].at[2].set(999),  # the slot holds another episode now
        loc_t_fail=jnp.array([1, 3, 2], jnp.int32),
        loc_score=jnp.ones((q,)),
        loc_valid=jnp.ones((q,), bool),
    )
    got, metrics = vlm_device.apply_answers(cf, sampler, None, replay, inputs, jax.random.key(0))
    assert float(metrics["vlm_localised"]) == 2 and float(metrics["vlm_stale"]) == 1
    assert "vlm_written" not in metrics
    np.testing.assert_array_equal(np.asarray(got.t_fail)[np.asarray(slots[:q])], [1, 3, -1])
    np.testing.assert_array_equal(np.asarray(got.source), np.asarray(replay.source))
