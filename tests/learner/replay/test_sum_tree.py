"""Sum/min tree against brute-force numpy: totals, minima, descent, duplicates, drift."""

from __future__ import annotations

import functools

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mjx_vcf.learner.replay import sum_tree
from mjx_vcf.learner.replay.sum_tree import MIN, SUM
from tests.strategies import float32_choices

SETTINGS = settings(
    max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
LEAVES = 37  # not a power of two: padding leaves must stay empty
OPS = (SUM, MIN)
BATCH = 16

set_leaves = jax.jit(sum_tree.set_leaves)
find = jax.jit(sum_tree.find)
consistency_error = jax.jit(sum_tree.consistency_error)


def reference_leaves(writes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Leaf values after sequential batched writes, duplicates resolved to their max (float64)."""
    leaves = np.zeros(LEAVES)
    for idx, val in writes:
        for i in np.unique(idx):
            leaves[i] = val[idx == i].max()
    return leaves


def write(tree, idx: np.ndarray, val: np.ndarray):
    return set_leaves(tree, jnp.asarray(idx), jnp.stack([val, val], axis=-1).astype(np.float32))


batches = st.lists(
    st.tuples(
        hnp.arrays(np.int32, BATCH, elements=st.integers(0, LEAVES - 1)),
        hnp.arrays(np.float32, BATCH, elements=float32_choices(0.0, 1e-6, 0.3, 1.0, 7.5, 1e3)),
    ),
    min_size=1,
    max_size=4,
)


@SETTINGS
@given(writes=batches)
def test_totals_minima_and_duplicates_match_reference(writes):
    tree = sum_tree.init(LEAVES, OPS)
    for idx, val in writes:
        tree = write(tree, idx, val)
    ref = reference_leaves(writes)
    leaves = np.asarray(sum_tree.all_leaves(tree))
    np.testing.assert_allclose(leaves[:, 0], ref, rtol=1e-6)
    stored = ref > 0
    np.testing.assert_array_equal(np.isinf(leaves[:, 1]), ~stored)  # min channel: +inf = empty
    np.testing.assert_allclose(float(sum_tree.root(tree, 0)), ref.sum(), rtol=1e-5)
    expected_min = ref[stored].min() if stored.any() else np.inf
    np.testing.assert_allclose(float(sum_tree.root(tree, 1)), expected_min, rtol=1e-6)
    assert float(consistency_error(tree)) == 0.0
    padding = np.asarray(tree.nodes[tree.padded + LEAVES :])
    assert (padding[:, 0] == 0).all() and np.isinf(padding[:, 1]).all()


def test_duplicates_resolve_to_max_regardless_of_order():
    idx = np.array([3, 3, 3, 5, 5, 0, 3, 5, 1, 2, 2, 2, 4, 4, 6, 6], np.int32)
    val = np.linspace(0.1, 1.6, BATCH).astype(np.float32)
    results = []
    for perm in np.random.default_rng(0).permutation(np.tile(np.arange(BATCH), (5, 1)), axis=1):
        tree = write(sum_tree.init(LEAVES, OPS), idx[perm], val[perm])
        results.append(np.asarray(tree.nodes))
    for r in results[1:]:
        np.testing.assert_array_equal(r, results[0])
    np.testing.assert_allclose(results[0][tree.padded + 3, 0], val[idx == 3].max())


def test_masked_and_out_of_range_writes_change_nothing():
    tree = write(sum_tree.init(LEAVES, OPS), np.arange(BATCH, dtype=np.int32), np.ones(BATCH, np.float32))
    # Rows 0-3 are valid but out of range; the rest are in range but masked out.
    idx = jnp.array([-1, -5, LEAVES, 10**6, *range(4, BATCH)], jnp.int32)
    valid = jnp.arange(BATCH) < 4
    same = set_leaves(tree, idx, jnp.full((BATCH, 2), 9.0), valid)
    np.testing.assert_array_equal(np.asarray(same.nodes[1:]), np.asarray(tree.nodes[1:]))


@SETTINGS
@given(
    leaves=hnp.arrays(np.float32, LEAVES, elements=float32_choices(0.0, 0.0, 1e-7, 0.5, 2.0, 1e4)),
    fractions=hnp.arrays(np.float64, BATCH, elements=st.floats(0.0, 1.0)),
)
def test_descent_never_returns_zero_mass_and_matches_cumsum(leaves, fractions):
    if leaves.sum() == 0:
        leaves[LEAVES // 2] = 1.0
    tree = write(sum_tree.init(LEAVES, OPS), np.arange(LEAVES, dtype=np.int32), leaves)
    stored = np.asarray(sum_tree.all_leaves(tree))[:, 0].astype(np.float64)
    total = float(sum_tree.root(tree, 0))
    # u exactly at 0 and at the total (clamped or not) are the edge cases the guard is for.
    u = np.concatenate([fractions * total, [0.0, total, np.nextafter(np.float32(total), 0)]]).astype(
        np.float32
    )
    got = np.asarray(find(tree, jnp.asarray(u), 0))
    assert (got >= 0).all() and (got < LEAVES).all()
    assert (stored[got] > 0).all(), "descended into a zero-mass leaf"
    cum = np.concatenate([[0.0], np.cumsum(stored)])
    tol = 1e-5 * total
    inside = (u >= cum[got] - tol) & (u <= cum[got + 1] + tol)
    assert inside[: len(fractions)].all(), "leaf interval does not contain u"


def test_empty_tree_descent_stays_in_range():
    tree = sum_tree.init(LEAVES, OPS)
    got = np.asarray(find(tree, jnp.zeros(4), 0))
    assert ((got >= 0) & (got < tree.padded)).all()


def test_rebuild_recovers_edited_leaves():
    tree = write(
        sum_tree.init(LEAVES, OPS),
        np.arange(BATCH, dtype=np.int32),
        np.arange(1, BATCH + 1, dtype=np.float32),
    )
    broken = tree.replace(nodes=tree.nodes.at[tree.padded + 2].set(jnp.array([100.0, 100.0])))
    assert float(consistency_error(broken)) > 0
    fixed = sum_tree.rebuild(broken)
    assert float(consistency_error(fixed)) == 0.0
    assert float(sum_tree.root(fixed, 0)) == pytest.approx(np.arange(1, BATCH + 1).sum() - 3 + 100)


@functools.partial(jax.jit, static_argnames=("num_leaves", "steps", "batch"))
def _random_updates(rng, num_leaves: int, steps: int, batch: int):
    """``steps * batch`` random leaf writes (with duplicates), in one compiled loop."""

    def body(i, carry):
        tree, key = carry
        key, k_i, k_v = jax.random.split(key, 3)
        idx = jax.random.randint(k_i, (batch,), 0, num_leaves)
        # Heavy-tailed values over 8 decades, like |TD|^alpha as training goes on.
        val = 10.0 ** jax.random.uniform(k_v, (batch,), minval=-6.0, maxval=2.0)
        return sum_tree.set_leaves(tree, idx, jnp.stack([val, val], -1)), key

    return jax.lax.fori_loop(0, steps, body, (sum_tree.init(num_leaves, OPS), rng))[0]


def test_no_drift_after_a_million_updates():
    num_leaves, steps, batch = 5000, 4096, 256  # 1.05e6 leaf writes
    tree = _random_updates(jax.random.key(0), num_leaves, steps, batch)
    assert float(consistency_error(tree)) == 0.0  # every node is exactly its children's sum/min
    leaves = np.asarray(sum_tree.all_leaves(tree), np.float64)
    assert (leaves[:, 0] > 0).all()
    np.testing.assert_allclose(float(sum_tree.root(tree, 0)), leaves[:, 0].sum(), rtol=2e-6)
    assert float(sum_tree.root(tree, 1)) == leaves[:, 1].min()
    # Sampling still follows the leaves: chi-square over 50 bins of 100 leaves each.
    draws = jax.jit(jax.vmap(lambda k: sum_tree.stratified_sample(tree, k, 256, 0)))(
        jax.random.split(jax.random.key(1), 200)
    )
    bins = 50
    counts = np.bincount(np.asarray(draws).reshape(-1) // (num_leaves // bins), minlength=bins)
    mass = leaves[:, 0].reshape(bins, -1).sum(1)
    expected = mass / mass.sum() * counts.sum()
    assert scipy.stats.chisquare(counts, expected).pvalue > 1e-3


def test_init_validates():
    with pytest.raises(ValueError, match="channel ops"):
        sum_tree.init(4, ("sum", "max"))
    with pytest.raises(ValueError, match="at least one leaf"):
        sum_tree.init(0)
    assert sum_tree.init(1).depth == 0 and sum_tree.init(5).padded == 8
