"""PER, Semantic PER and VLM-RB samplers against a brute-force numpy model of the paper's formulas.

The reference below is written from the definitions (eq. 1, Schaul et al.'s IS weight, the VLM-RB
mixture) with explicit loops and float64, independent of the tree.
"""

from __future__ import annotations

import dataclasses
import functools

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mjx_vcf.config.sampler import SamplerConfig, sampler_for_method
from mjx_vcf.learner.replay import buffer, per, sampling, sum_tree
from mjx_vcf.learner.replay.buffer import EpisodeBatch
from tests.strategies import float32_choices

SETTINGS = settings(
    max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
E, T = 8, 12  # episodes, horizon: N = 96 transitions, P = 128 leaves
W = 2  # 2W+1 = 5 of 12 steps boosted
BATCH = 256

CONFIGS = {
    "per": SamplerConfig("per"),
    "semantic": SamplerConfig("semantic", window=W),
    "semantic-full": SamplerConfig("semantic", window=W, is_correction="full"),
    "vlm-rb": SamplerConfig("vlm-rb", vlm_mix_steps=100_000),
}
STEPS = (0, 250_000, 10**6)


def episodes(n: int = E, horizon: int = T) -> EpisodeBatch:
    return EpisodeBatch(
        obs=jnp.zeros((n, horizon + 1, 3)),
        achieved_goal=jnp.zeros((n, horizon + 1, 2)),
        desired_goal=jnp.zeros((n, 2)),
        action=jnp.zeros((n, horizon, 1)),
    )


def empty_state(config: SamplerConfig, e: int = E, horizon: int = T) -> buffer.ReplayState:
    state = buffer.init(e * horizon, horizon, 3, 2, 1)
    return state.replace(priority=sampling.init_priority(config, e, horizon))


# Jitted once per (config, shape): eager dispatch of the unrolled tree loops is what makes small
# tests slow on CPU, not the arithmetic.
sample = jax.jit(sampling.sample, static_argnames=("batch_size", "config"))
update = jax.jit(sampling.update, static_argnames=("config",))
probabilities = jax.jit(per.probabilities, static_argnames=("config",))
importance_weights = jax.jit(per.importance_weights, static_argnames=("config",))


@functools.partial(jax.jit, static_argnames=("n", "config"))
def insert(state, n, config):
    """Add ``n`` episodes at the ring position and give them their initial priorities."""
    state, slots, ids = buffer.add(state, episodes(n))
    return sampling.on_insert(state, slots, config), slots, ids


@functools.partial(jax.jit, static_argnames=("config",))
def localise(state, slots, ids, t_fail, score, config):
    """Late localiser results for ``slots`` as the trainer applies them: (state, applied, stale)."""
    valid = jnp.ones(slots.shape, bool)
    state, applied, stale = buffer.set_localisation(state, slots, ids, t_fail, score, valid)
    return sampling.on_localisation(state, slots, applied, config), applied, stale


@functools.partial(jax.jit, static_argnames=("config",))
def filled_state(config, n_stored, td, t_fail, score, localised):
    """A buffer with ``n_stored`` episodes, priorities from ``td [E*T]`` (one update over every
    transition, unstored rows ignored by ``update``) and localisations where ``localised``."""
    e = t_fail.shape[0]
    horizon = td.shape[0] // e
    state = empty_state(config, e, horizon)
    state, slots, ids = buffer.add(state, episodes(e, horizon), jnp.arange(e) < n_stored)
    state = sampling.on_insert(state, slots, config)
    ep, t = jnp.repeat(jnp.arange(e), horizon), jnp.tile(jnp.arange(horizon), e)
    state = sampling.update(state, ep, t, td, config)
    state, applied, _ = buffer.set_localisation(state, slots, ids, t_fail, score, localised)
    return sampling.on_localisation(state, slots, applied, config)


def reference(config, n_stored, td, t_fail, score, localised, step, horizon=T):
    """(sampling probabilities [N], IS weights [N]) straight from the definitions."""
    e = len(t_fail)
    stored = np.repeat(np.arange(e) < n_stored, horizon)
    p = np.where(stored, (np.abs(td.astype(np.float64)) + config.eps) ** config.alpha, 0.0)
    w_sem = np.ones(e * horizon)
    score_mass = np.zeros(e * horizon)
    for ep in range(n_stored):
        s = max(float(score[ep]), 0.0) if localised[ep] else 0.0
        for t in range(horizon):
            i = ep * horizon + t
            score_mass[i] = (s + config.vlm_floor) / horizon
            if localised[ep] and abs(t - int(t_fail[ep])) <= config.window:
                w_sem[i] = config.w_max
    mass = p * w_sem if config.kind == "semantic" else p
    prob = mass / mass.sum()
    if config.kind == "vlm-rb":
        lam = config.vlm_mix * min(step / config.vlm_mix_steps, 1.0)
        prob = (1 - lam) * prob + lam * score_mass / score_mass.sum()
    corrected = mass if config.is_correction == "full" else p  # the distribution the weight undoes
    beta = config.beta0 + (config.beta_end - config.beta0) * min(step / config.beta_steps, 1.0)
    n = stored.sum()
    raw = np.zeros(e * horizon)
    raw[stored] = (n * corrected[stored] / corrected.sum()) ** -beta
    return prob, raw / raw.max()


def all_leaves_weights(state, step, config):
    leaf = jnp.arange(state.priority.tree.num_leaves)
    return np.asarray(importance_weights(state, leaf, step, config))


cases = st.fixed_dictionaries(
    {
        "n_stored": st.integers(1, E),
        "td": hnp.arrays(np.float32, E * T, elements=float32_choices(0.0, 1e-3, 0.1, 0.5, 1.0, 3.0, 40.0)),
        "t_fail": hnp.arrays(np.int32, E, elements=st.integers(0, T - 1)),
        "score": hnp.arrays(np.float32, E, elements=float32_choices(-1.0, 0.0, 0.2, 1.0, 5.0)),
        "localised": hnp.arrays(np.bool_, E),
        "step": st.sampled_from(STEPS),
    }
)


@pytest.mark.parametrize("name", list(CONFIGS))
@SETTINGS
@given(case=cases)
def test_probabilities_and_weights_match_brute_force(name, case):
    config = CONFIGS[name]
    step = case.pop("step")
    state = filled_state(config, **{k: jnp.asarray(v) for k, v in case.items()})
    prob, weights = reference(config, step=step, **case)
    np.testing.assert_allclose(np.asarray(probabilities(state, step, config)), prob, rtol=2e-5, atol=1e-9)
    stored = prob > 0
    np.testing.assert_allclose(all_leaves_weights(state, step, config)[stored], weights[stored], rtol=2e-4)
    assert float(sum_tree.consistency_error(state.priority.tree)) == 0.0


@functools.partial(jax.jit, static_argnames=("config",))
def draw(state, keys, step, config):
    """One stratified batch per key."""
    return jax.vmap(lambda k: sampling.sample(state, k, BATCH, step, config))(keys)


def draw_counts(state, config, step, batches=400, seed=0) -> np.ndarray:
    """Counts per transition over ``batches * BATCH`` stratified draws; asserts the weights are
    what ``importance_weights`` gives for the drawn leaves."""

    ep, t, w = draw(state, jax.random.split(jax.random.key(seed), batches), step, config)
    leaf = np.asarray(ep * T + t).reshape(-1)
    expected_w = all_leaves_weights(state, step, config)[leaf]
    np.testing.assert_allclose(np.asarray(w).reshape(-1), expected_w, rtol=1e-6)
    return np.bincount(leaf, minlength=state.priority.tree.num_leaves)


def chi_square_p(counts: np.ndarray, prob: np.ndarray) -> float:
    """Pearson chi-square p-value of ``counts`` against ``prob``; cells with an expected count < 5
    are pooled. Stratified draws are less variable than multinomial ones, so this is conservative
    for the true distribution and still sharp against a wrong one (the negative controls)."""
    assert counts[prob == 0].sum() == 0, "drew a transition of probability 0"
    expected = prob[prob > 0] * counts.sum()
    observed = counts[prob > 0]
    small = expected < 5
    if small.any():
        expected = np.append(expected[~small], expected[small].sum())
        observed = np.append(observed[~small], observed[small].sum())
    return scipy.stats.chisquare(observed, expected * observed.sum() / expected.sum()).pvalue


FIXED = {
    "n_stored": 6,
    "td": np.random.default_rng(0).gamma(0.5, 1.0, E * T).astype(np.float32),
    "t_fail": np.array([0, 5, 11, 3, 8, 1, 2, 2], np.int32),
    "score": np.array([0.0, 1.0, 3.0, 0.0, 0.5, 2.0, 9.0, 9.0], np.float32),
    "localised": np.array([1, 1, 1, 0, 1, 1, 1, 0], bool),
}


@pytest.mark.parametrize(
    ("name", "step", "wrong"),
    [
        ("per", 0, dataclasses.replace(CONFIGS["per"], alpha=1.0)),
        ("semantic", 0, CONFIGS["per"]),  # ignoring the boost
        ("vlm-rb", 50_000, CONFIGS["per"]),  # ignoring the VLM channel (lambda = 0.25 here)
    ],
)
def test_sampling_distribution_chi_square(name, step, wrong):
    config = CONFIGS[name]
    state = filled_state(config, **{k: jnp.asarray(v) for k, v in FIXED.items()})
    counts = draw_counts(state, config, step)
    prob, _ = reference(config, step=step, **FIXED)
    assert chi_square_p(counts, prob) > 1e-3
    wrong_prob, _ = reference(wrong, step=step, **FIXED)
    assert chi_square_p(counts, wrong_prob) < 1e-3, "negative control: the test must see a wrong distribution"


def test_never_samples_empty_slots_or_past_the_stored_episodes():
    for name in ("per", "semantic", "vlm-rb"):
        config = CONFIGS[name]
        case = dict(FIXED, n_stored=3)
        state = filled_state(config, **{k: jnp.asarray(v) for k, v in case.items()})
        counts = draw_counts(state, config, 10**6, batches=50)
        assert counts[3 * T :].sum() == 0 and counts.sum() == 50 * BATCH


def test_empty_buffer_samples_slot_zero_with_unit_weight():
    for config in CONFIGS.values():
        ep, t, w = sample(empty_state(config), jax.random.key(0), BATCH, 0, config)
        assert (np.asarray(ep) == 0).all() and (np.asarray(t) == 0).all() and (np.asarray(w) == 1).all()


def test_update_ignores_empty_slots_and_duplicates_take_the_max():
    config = CONFIGS["semantic"]
    state, _, _ = insert(empty_state(config), 2, config)
    ep = jnp.array([1, 1, 1, 0, 5, 5])  # slot 5 is empty
    t = jnp.array([4, 4, 4, 0, 0, 1])
    td = jnp.array([0.5, 3.0, 0.1, 0.2, 100.0, 100.0])
    new = update(state, ep, t, td, config)
    leaves = np.asarray(sum_tree.all_leaves(new.priority.tree))
    p = (np.abs(np.asarray(td, np.float64)) + config.eps) ** config.alpha
    assert leaves[1 * T + 4, 2] == pytest.approx(p[1])  # max of the three duplicates
    assert leaves[0, 2] == pytest.approx(p[3])
    assert (leaves[5 * T :, 0] == 0).all()  # the empty slot got nothing
    assert float(new.priority.max_priority) == pytest.approx(max(1.0, p[1]))  # not the 100s


def test_ring_overwrite_resets_priorities_boosts_and_scores():
    for name in ("semantic", "vlm-rb"):
        config = CONFIGS[name]
        state = filled_state(config, **{k: jnp.asarray(v) for k, v in dict(FIXED, n_stored=E).items()})
        before = np.asarray(sum_tree.all_leaves(state.priority.tree))
        state, slots, _ = insert(state, 3, config)  # ring wraps: slots 0, 1, 2
        assert np.asarray(slots).tolist() == [0, 1, 2]
        after = np.asarray(sum_tree.all_leaves(state.priority.tree))
        max_p = float(state.priority.max_priority)
        fresh = after[: 3 * T]
        np.testing.assert_allclose(fresh[:, :4], max_p)  # p * w_sem with w_sem = 1, and p
        np.testing.assert_allclose(fresh[:, 4], config.vlm_floor / T)  # the VLM mass: the floor
        np.testing.assert_array_equal(after[3 * T :], before[3 * T :])
        assert float(sum_tree.consistency_error(state.priority.tree)) == 0.0


def test_semantic_window_is_clipped_at_the_episode_ends():
    config = SamplerConfig("semantic", window=W, w_max=4.0)
    t_fail = np.array([0, 1, T - 1, 6, 2, 9, 3, 0], np.int32)
    localised = np.array([1, 1, 1, 1, 1, 1, 1, 0], bool)
    case = dict(n_stored=E, td=np.ones(E * T, np.float32), t_fail=t_fail, score=np.zeros(E, np.float32))
    state = filled_state(
        config, localised=jnp.asarray(localised), **{k: jnp.asarray(v) for k, v in case.items()}
    )
    rows = np.asarray(sum_tree.all_leaves(state.priority.tree))
    boost = (rows[:, 0] / rows[:, 2]).reshape(E, T)
    for ep in range(E):
        lo, hi = max(t_fail[ep] - W, 0), min(t_fail[ep] + W, T - 1)
        expected = np.ones(T)
        if localised[ep]:
            expected[lo : hi + 1] = 4.0
        np.testing.assert_allclose(boost[ep], expected, rtol=1e-6)
    assert (boost[0] > 1).sum() == W + 1 and (boost[3] > 1).sum() == 2 * W + 1


def test_stale_localisation_changes_nothing():
    config = CONFIGS["semantic"]
    state = filled_state(config, **{k: jnp.asarray(v) for k, v in dict(FIXED, n_stored=E).items()})
    old_ids = state.episode_id[:3]
    state, slots, _ = insert(state, 3, config)  # overwrites slots 0, 1 and 2
    nodes = np.asarray(state.priority.tree.nodes)
    late, applied, stale = localise(state, slots, old_ids, jnp.array([5, 5, 5]), jnp.ones(3), config)
    assert not np.asarray(applied).any() and np.asarray(stale).all()
    np.testing.assert_array_equal(np.asarray(late.priority.tree.nodes), nodes)


def test_localisation_keeps_td_priorities_and_is_idempotent():
    config = CONFIGS["semantic"]
    state = filled_state(config, **{k: jnp.asarray(v) for k, v in FIXED.items()})
    base = np.asarray(sum_tree.all_leaves(state.priority.tree))[:, 2]
    slots = jnp.array([1, 1, 4])  # a duplicate slot: both rows carry the same, resolved t_fail
    again, _, _ = localise(state, slots, state.episode_id[slots], jnp.array([7, 7, 0]), jnp.ones(3), config)
    rows = np.asarray(sum_tree.all_leaves(again.priority.tree))
    np.testing.assert_array_equal(rows[:, 2], base)
    assert (rows[T + 5 : T + 10, 0] / rows[T + 5 : T + 10, 2] == config.w_max).all()
    twice, _, _ = localise(
        again, slots, again.episode_id[slots], again.t_fail[slots], again.score[slots], config
    )
    np.testing.assert_array_equal(
        np.asarray(twice.priority.tree.nodes), np.asarray(again.priority.tree.nodes)
    )


def test_vmap_over_seeds_inside_scan_matches_per_seed_runs():
    """The trainer's shape of use: vmap over 3 seeds of a lax.scan of insert / sample / update /
    localise. Each vmapped seed must equal the same seed run alone."""
    config = CONFIGS["semantic"]
    batch = 32

    def run(key):
        def body(state, k):
            k_s, k_td, k_loc = jax.random.split(k, 3)
            state, slots, ids = buffer.add(state, episodes(2))
            state = sampling.on_insert(state, slots, config)
            ep, t, w = sampling.sample(state, k_s, batch, 1000, config)
            state = sampling.update(state, ep, t, jax.random.exponential(k_td, (batch,)), config)
            t_fail = jax.random.randint(k_loc, (2,), 0, T)
            state, applied, _ = buffer.set_localisation(
                state, slots, ids, t_fail, jnp.ones(2), jnp.ones(2, bool)
            )
            return sampling.on_localisation(state, slots, applied, config), (ep, w)

        return jax.lax.scan(body, empty_state(config), jax.random.split(key, 6))

    keys = jax.random.split(jax.random.key(7), 3)
    states, (eps, ws) = jax.jit(jax.vmap(run))(keys)
    assert eps.shape == (3, 6, batch) and ws.shape == (3, 6, batch)
    alone, (ep1, w1) = jax.jit(run)(keys[1])
    np.testing.assert_array_equal(np.asarray(eps[1]), np.asarray(ep1))
    np.testing.assert_allclose(np.asarray(ws[1]), np.asarray(w1), rtol=1e-6)
    np.testing.assert_array_equal(
        np.asarray(states.priority.tree.nodes[1]), np.asarray(alone.priority.tree.nodes)
    )
    assert not np.array_equal(np.asarray(eps[0]), np.asarray(eps[1]))


# --- config, method map, schedules -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "rank"}, "unknown sampler"),
        ({"alpha": -0.1}, "alpha"),
        ({"eps": 0.0}, "eps"),
        ({"beta0": 1.5}, "beta0"),
        ({"beta_steps": 0}, "beta_steps"),
        ({"window": -1}, "window"),
        ({"w_max": 0.5}, "w_max"),
        ({"kind": "semantic", "is_correction": "half"}, "is_correction"),
        ({"kind": "per", "is_correction": "full"}, "only exists for kind 'semantic'"),
        ({"vlm_mix": 1.5}, "vlm_mix"),
        ({"vlm_floor": -1.0}, "vlm_floor"),
        ({"initial_priority": 0.0}, "initial_priority"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SamplerConfig(**kwargs)


def test_window_wider_than_horizon_is_rejected():
    with pytest.raises(ValueError, match="exceeds the horizon"):
        sampling.init_priority(SamplerConfig("semantic", window=5), 4, 10)


def test_method_map():
    assert sampler_for_method("per").kind == "per"
    assert sampler_for_method("her+per").kind == "per"
    assert sampler_for_method("semantic-per") == SamplerConfig("semantic", is_correction="under")
    assert sampler_for_method("semantic-per-full").is_correction == "full"
    assert sampler_for_method("vlm-rb", vlm_mix=0.3).vlm_mix == 0.3
    with pytest.raises(KeyError, match="known"):
        sampler_for_method("rank-per")


def test_schedules():
    config = SamplerConfig("vlm-rb")
    assert [float(per.beta_at(s, config)) for s in (0, 250_000, 500_000, 10**7)] == pytest.approx(
        [0.4, 0.7, 1.0, 1.0]
    )
    assert [float(per.mix_at(s, config)) for s in (0, 250_000, 10**7)] == pytest.approx([0.0, 0.25, 0.5])
    assert float(per.mix_at(0, dataclasses.replace(config, vlm_mix_steps=0))) == 0.5


def test_uniform_kind_draws_the_plain_buffer_and_never_reprioritises():
    """A uniform learner keeps the priority layout every learner has (so learners of every kind
    stack), but draws ``buffer.sample_uniform``'s transitions with weight 1 and no update writes
    its tree -- whether its params are bound alone or sit among prioritised ones."""
    config = SamplerConfig()
    state = empty_state(config)
    state, slots, _ = buffer.add(state, episodes(3))
    state = sampling.on_insert(state, slots, config)
    key = jax.random.key(0)
    ep, t, w = sample(state, key, BATCH, 0, config)
    ep_u, t_u = buffer.sample_uniform(state, key, BATCH)
    np.testing.assert_array_equal(np.asarray(ep), np.asarray(ep_u))
    np.testing.assert_array_equal(np.asarray(t), np.asarray(t_u))
    assert (np.asarray(ep) < 3).all() and (np.asarray(w) == 1).all()
    assert sampling.update(state, ep, t, jnp.ones(BATCH), config) is state  # statically nothing to do
    every_draw = sampling.Branches()  # as inside a pack with prioritised learners
    ep_all, _, w_all = sampling.sample(state, key, BATCH, 0, config, every_draw)
    np.testing.assert_array_equal(np.asarray(ep_all), np.asarray(ep_u))
    assert (np.asarray(w_all) == 1).all()
    new = sampling.update(state, ep, t, 5 * jnp.ones(BATCH), config, branches=every_draw)
    np.testing.assert_array_equal(np.asarray(new.priority.tree.nodes), np.asarray(state.priority.tree.nodes))
    assert int(sampling.rejected_td(jnp.full((BATCH,), jnp.nan), config)) == 0


# --- Appendix B, eq. (2): the under-correction's bias ---------------------------------------------
#
# Self-normalised estimators over the exact sampling distribution mu (no Monte Carlo):
#   L_hat = sum_i mu(i) w(i) l_i / sum_i mu(i) w(i),   L_U = mean_i l_i.
# Under-correction at beta = 1: mu_Sem(i) w_IS,P(i) ∝ (p_i w_i)(1 / p_i) = w_i (the TD priorities
# cancel), so L_under = sum_i w_i l_i / sum_i w_i. With k of N slots boosted (f = k / N <= (2W+1)/T,
# equality when no window is clipped) and 0 <= l <= ||l||,
#   |L_under - L_U| <= f (1 - f) (w_max - 1) / (1 + f (w_max - 1)) ||l||  <=  1 * (w_max - 1) f ||l||,
# attained by l = ||l|| on the boosted slots, 0 elsewhere. So C = 1 holds for non-negative losses
# (the paper's l is a loss). For signed l the worst case doubles: sup = 2 (1 - f) (w_max - 1) f /
# (1 + f (w_max - 1)) ||l||, so C = 2 is needed (C = 1 fails as w_max -> 1). The bound's
# w_max^beta form does not hold against L_U for beta < 1 (see the last test): there PER's own beta
# bias enters, and the boost is not corrected at all by w_IS,P whatever beta is; what does hold
# is |L_under - L_full| <= (w_max^beta - 1) r(B) ||l|| with r(B) the mass that L_full's target
# puts on the boosted slots (r(B) = f only at beta = 1).

BIAS_E, BIAS_T, BIAS_W = 20, 50, 5  # the paper's T and W
F_BOOSTED = (2 * BIAS_W + 1) / BIAS_T
W_MAX_GRID = (1.0, 1.5, 3.0, 10.0)


def bias_case(interior: bool = True, uniform_p: bool = False):
    rng = np.random.default_rng(3)
    lo, hi = (BIAS_W, BIAS_T - 1 - BIAS_W) if interior else (0, BIAS_T - 1)
    td = np.ones(BIAS_E * BIAS_T) if uniform_p else rng.gamma(0.5, 1.0, BIAS_E * BIAS_T)
    return {
        "n_stored": BIAS_E,
        "td": jnp.asarray(td, jnp.float32),
        "t_fail": jnp.asarray(rng.integers(lo, hi + 1, BIAS_E), jnp.int32),
        "score": jnp.zeros(BIAS_E),
        "localised": jnp.ones(BIAS_E, bool),
    }


def estimator(state, config, loss: np.ndarray, step=10**7) -> float:
    mu = np.asarray(probabilities(state, step, config), np.float64)
    w = all_leaves_weights(state, step, config).astype(np.float64)
    return float((mu * w * loss).sum() / (mu * w).sum())


def boosted_mask(case) -> np.ndarray:
    t = np.arange(BIAS_T)
    return (np.abs(t[None, :] - np.asarray(case["t_fail"])[:, None]) <= BIAS_W).reshape(-1)


def test_under_correction_bias_bound_at_beta_one():
    case = bias_case()
    boosted = boosted_mask(case)
    assert boosted.mean() == pytest.approx(F_BOOSTED)
    rng = np.random.default_rng(4)
    losses = {
        "random": rng.uniform(0, 1, boosted.size),
        "worst": boosted.astype(float),  # the maximiser for l >= 0
        "signed worst": np.where(boosted, 1.0, -1.0),
    }
    biases = {name: [] for name in losses}
    for w_max in W_MAX_GRID:
        under = SamplerConfig("semantic", w_max=w_max)
        full = SamplerConfig("semantic", w_max=w_max, is_correction="full")
        s_under = s_full = filled_state(under, **case)  # same tree: the kinds differ in weights only
        x = w_max - 1
        for name, loss in losses.items():
            l_u = loss.mean()
            bias = abs(estimator(s_under, under, loss) - l_u)
            biases[name].append(bias)
            c = 2.0 if name == "signed worst" else 1.0
            assert bias <= c * x * F_BOOSTED * np.abs(loss).max() + 1e-6, (name, w_max)
            assert abs(estimator(s_full, full, loss) - l_u) < 1e-5  # the full correction is unbiased
        worst = F_BOOSTED * (1 - F_BOOSTED) * x / (1 + F_BOOSTED * x)
        assert biases["worst"][-1] == pytest.approx(worst, rel=1e-4, abs=1e-7)
        assert biases["signed worst"][-1] == pytest.approx(2 * worst, rel=1e-4, abs=1e-7)
    for name, values in biases.items():
        assert values[0] < 1e-6, name  # w_max = 1 is plain PER: unbiased at beta = 1
        assert np.all(np.diff(values) > 0), name  # grows monotonically with the boost
    # At the paper's defaults the true worst case is ~0.52 ||l||, a quarter of the bound's 1.98.
    assert biases["worst"][-1] == pytest.approx(0.5183, abs=1e-3)
    # C = 1 is not enough for signed losses: near w_max = 1 the ratio tends to 2 (1 - f).
    signed_ratio = biases["signed worst"][1] / ((W_MAX_GRID[1] - 1) * F_BOOSTED)
    assert 1.0 < signed_ratio < 2.0


def test_under_correction_bias_with_clipped_windows_stays_inside_the_bound():
    case = bias_case(interior=False)
    boosted = boosted_mask(case)
    assert boosted.mean() < F_BOOSTED  # windows cut at the episode ends boost fewer slots
    config = SamplerConfig("semantic")
    bias = abs(estimator(filled_state(config, **case), config, boosted.astype(float)) - boosted.mean())
    assert bias <= (config.w_max - 1) * F_BOOSTED


def test_bias_bound_form_below_beta_one():
    """At beta = 0.5 the w_max^beta form fails against L_U even with uniform TD priorities (C
    would have to exceed 1, and grows without bound as beta -> 0), while the comparison with the
    fully-corrected estimator at the same beta holds with C = 1 and r(B) in place of f."""
    case = bias_case(uniform_p=True)
    loss = boosted_mask(case).astype(float)
    beta = 0.5
    under = SamplerConfig("semantic", beta0=beta, beta_end=beta)
    full = dataclasses.replace(under, is_correction="full")
    s_under, s_full = filled_state(under, **case), filled_state(full, **case)
    l_under, l_full = estimator(s_under, under, loss), estimator(s_full, full, loss)
    paper_form = (under.w_max**beta - 1) * F_BOOSTED
    assert abs(l_under - loss.mean()) > paper_form  # C = 1 fails against L_U
    mu = np.asarray(probabilities(s_full, 0, full), np.float64)
    target = mu * all_leaves_weights(s_full, 0, full)
    r_boosted = target[loss > 0].sum() / target.sum()
    assert r_boosted > F_BOOSTED
    assert abs(l_under - l_full) <= (under.w_max**beta - 1) * r_boosted + 1e-6


def _tree_copies(config: SamplerConfig, td_from) -> int:
    """Whole-tree copies XLA:CPU puts in a jitted loop of ``sample`` then ``update`` whose
    priorities come from ``td_from(state, ep, t, w)``."""
    state = empty_state(config)
    shape = "f32[{},{}]".format(*state.priority.tree.nodes.shape)

    def body(i, state):
        ep, t, w = sampling.sample(state, jax.random.fold_in(jax.random.key(0), i), BATCH, 1000, config)
        return sampling.update(state, ep, t, td_from(state, ep, t, w), config)

    run = jax.jit(lambda s: jax.lax.fori_loop(0, 3, body, s), donate_argnums=0)
    hlo = run.lower(state).compile().as_text()
    return sum(1 for line in hlo.splitlines() if " copy(" in line and shape in line)


def test_sample_then_update_writes_the_tree_in_place():
    """A training step's sample -> weights -> loss -> |TD| -> update chain must not make XLA copy
    the tree (16-32 MB per step at 1e6 leaves: 3.6 ms instead of 0.2 ms on CPU). The negative
    control, a gather from the tree that depends on the draw (``importance_weights`` after
    ``sample``), shows the check sees such copies."""
    for name in ("per", "semantic", "vlm-rb"):
        assert _tree_copies(CONFIGS[name], lambda s, ep, t, w: w) == 0, name
    regather = lambda s, ep, t, w: per.importance_weights(s, ep * T + t, 1000, CONFIGS["per"])  # noqa: E731
    assert _tree_copies(CONFIGS["per"], regather) > 0
