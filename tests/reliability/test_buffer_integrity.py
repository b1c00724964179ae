"""Long-run integrity of the trainer's replay ring and prioritised sampler together.

``tests/learner/replay/test_sum_tree.py::test_no_drift_after_a_million_updates`` covers the bare sum
tree under 1e6 random leaf writes. This drives what the trainer drives (buffer.add with masks and
both sources, sampling.on_insert / sample / update / on_localisation with the Semantic PER
config of the verified-CF methods) through more than 1e6 priority writes on a small ring that
wraps thousands of times, with garbage |TD| (NaN, inf, negative) mixed in, then checks the ring's
bookkeeping, that no overwritten episode left priorities or boosts behind, that the tree totals
equal its leaves, and that sampling still follows the priorities.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import buffer, per, sampling, sum_tree

E, T = 16, 50  # 16 episodes of 50 steps: 800 leaves
OBS, GOAL, ACT = 3, 2, 1
ROWS = 512  # priority rows per iteration (the trainer's batch of |TD|s)
STEPS = 2048  # iterations: 2048 x 512 = 1.05e6 priority writes, plus 2048 x <=3 inserted episodes
CONFIG = SamplerConfig("semantic", window=3)


def _episodes(ids: jax.Array, horizon: int) -> buffer.EpisodeBatch:
    """Episodes whose every stored number is their id (so content can be checked against ids)."""
    b = ids.shape[0]
    fill = ids.astype(jnp.float32)[:, None, None]
    return buffer.EpisodeBatch(
        obs=jnp.broadcast_to(fill, (b, horizon + 1, OBS)),
        achieved_goal=jnp.broadcast_to(fill, (b, horizon + 1, GOAL)),
        desired_goal=jnp.broadcast_to(fill[:, 0], (b, GOAL)),
        action=jnp.broadcast_to(fill, (b, horizon, ACT)),
    )


@functools.partial(jax.jit, static_argnames=("steps", "episodes", "horizon", "rows", "inserts", "config"))
def drive(
    key: jax.Array,
    steps: int = STEPS,
    episodes: int = E,
    horizon: int = T,
    rows: int = ROWS,
    inserts: int = 3,
    config: SamplerConfig = CONFIG,
) -> tuple[buffer.ReplayState, jax.Array]:
    """``steps`` iterations of what a training round does to one seed's buffer: up to ``inserts``
    new episodes (each with probability 0.4; either source), a late (possibly stale)
    localisation, ``rows`` draws and new priorities with 1% garbage |TD|. Returns the state and
    how many |TD| rows were unusable."""
    state = buffer.init(episodes * horizon, horizon, OBS, GOAL, ACT)
    state = state.replace(priority=sampling.init_priority(config, episodes, horizon))

    def body(i, carry):
        state, rejected = carry
        k = jax.random.split(jax.random.fold_in(key, i), 7)
        mask = jax.random.uniform(k[0], (inserts,)) < 0.4
        ids = state.next_episode_id + jnp.cumsum(mask) - 1
        source = jnp.where(jax.random.uniform(k[1]) < 0.5, buffer.SOURCE_ENV, buffer.SOURCE_COUNTERFACTUAL)
        state, slots, _ = buffer.add(state, _episodes(ids, horizon), mask, source)
        state = sampling.on_insert(state, slots, config)
        # A late localisation for a random earlier episode (stale if its slot was overwritten).
        slot = jax.random.randint(k[2], (1,), 0, episodes)
        stale_id = state.episode_id[slot] - jax.random.randint(k[3], (1,), 0, 2) * episodes
        valid = state.episode_id[slot] >= 0
        t_fail = jax.random.randint(k[4], (1,), 0, horizon)
        state, applied, _ = buffer.set_localisation(state, slot, stale_id, t_fail, jnp.ones(1), valid)
        state = sampling.on_localisation(state, slot, applied, config)
        ep, t, _ = sampling.sample(state, k[5], rows, i * 100, config)
        td = 10.0 ** jax.random.uniform(k[6], (rows,), minval=-6.0, maxval=2.0)  # 8 decades, like |TD|^alpha
        garbage = jnp.array([jnp.nan, jnp.inf, -1.0, -jnp.inf])
        bad = jax.random.uniform(jax.random.fold_in(k[6], 1), (rows,)) < 0.01
        td = jnp.where(bad, garbage[jnp.arange(rows) % 4], td)
        rejected = rejected + sampling.rejected_td(td, config)
        return sampling.update(state, ep, t, td, config), rejected

    return jax.lax.fori_loop(0, steps, body, (state, jnp.int32(0)))


def check_integrity(
    state: buffer.ReplayState, rejected: jax.Array, writes: int, config: SamplerConfig = CONFIG
) -> dict[str, float]:
    """Assert the ring's bookkeeping, that every leaf belongs to its current episode, that the tree
    totals equal its leaves and that sampling follows them; returns the figures checked."""
    e, horizon = state.capacity_episodes, state.horizon
    ids = np.asarray(state.episode_id)
    n = int(state.next_episode_id)
    assert int(rejected) > 0.005 * writes  # garbage was fed, and counted
    # Ring bookkeeping: the newest E ids, each in slot id % E, holding its own content.
    assert int(state.num_episodes) == e and int(state.insert_pos) == n % e
    np.testing.assert_array_equal(np.sort(ids), np.arange(n - e, n))
    np.testing.assert_array_equal(ids % e, np.arange(e))
    np.testing.assert_array_equal(np.asarray(state.obs)[:, :, 0], np.repeat(ids[:, None], horizon + 1, 1))
    np.testing.assert_array_equal(np.asarray(state.desired_goal)[:, 0], ids)
    # Every leaf is finite and positive, and its boost is the one its *current* episode's t_fail
    # gives: nothing of an overwritten episode (or of a stale localisation) remains.
    tree = state.priority.tree
    leaves = np.asarray(sum_tree.all_leaves(tree), np.float64)  # [E*T, (p*w, p*w, p, p)]
    assert np.isfinite(leaves).all() and (leaves > 0).all()
    t = np.tile(np.arange(horizon), e)
    w = np.asarray(per.semantic_weight(jnp.asarray(t), jnp.repeat(state.t_fail, horizon), config))
    np.testing.assert_allclose(leaves[:, 0], leaves[:, 2] * w, rtol=1e-6)
    np.testing.assert_array_equal(leaves[:, 0], leaves[:, 1])
    assert leaves[:, 2].max() <= float(state.priority.max_priority) < np.inf
    # Totals equal the leaves: exactly node by node, and within float32 rounding of a float64 sum.
    assert float(jax.jit(sum_tree.consistency_error)(tree)) == 0.0
    total_err = abs(float(sum_tree.root(tree, 0)) - leaves[:, 0].sum()) / leaves[:, 0].sum()
    assert total_err < 1e-5
    np.testing.assert_allclose(float(sum_tree.root(tree, 2)), leaves[:, 2].sum(), rtol=1e-5)
    assert float(sum_tree.root(tree, 1)) == leaves[:, 1].min()
    assert float(sum_tree.root(tree, 3)) == leaves[:, 3].min()
    # Sampling follows the priorities: chi-square over (at most 50 groups of) episodes.
    draws = jax.jit(jax.vmap(lambda k: sampling.sample(state, k, 256, 10**6, config)[0]))(
        jax.random.split(jax.random.key(1), 100)
    )
    group = -(-e // min(e, 50))  # episodes per bin
    counts = np.bincount(np.asarray(draws).ravel() // group, minlength=-(-e // group))
    prob = np.asarray(per.probabilities(state, 10**6, config), np.float64).reshape(e, horizon).sum(1)
    prob = np.bincount(np.arange(e) // group, weights=prob)
    pvalue = float(scipy.stats.chisquare(counts, prob / prob.sum() * counts.sum()).pvalue)
    assert pvalue > 1e-3
    return {
        "priority_writes": float(writes),
        "episodes_inserted": float(n),
        "ring_wraps": n / e,
        "td_rejected": float(rejected),
        "root_rel_error": total_err,
        "chi2_pvalue": pvalue,
    }


def test_ring_and_priorities_stay_consistent_over_a_million_writes():
    state, rejected = drive(jax.random.key(0))
    figures = check_integrity(state, rejected, STEPS * ROWS)
    assert figures["priority_writes"] >= 1_000_000 and figures["ring_wraps"] > 100
    print(f"[figures] {figures}")
