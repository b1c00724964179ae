"""Prioritised samplers over the episode buffer: PER, Semantic PER and the VLM-RB mixture.

One leaf per stored transition (flat index ``ep * T + t``), every kind in one five-channel
:class:`~mjx_vcf.learner.replay.sum_tree.SumTree` of the same layout (:data:`LAYOUT`):

    [p*w, p*w, p, p, s]    sum (sampling), min ('full' normaliser), sum (base total Z_P),
                           min (PER / 'under' / VLM-RB normaliser), sum (VLM mass)

The kinds differ only in numbers (:class:`SamplerParams`): w = 1 outside Semantic PER (w_max = 1),
the VLM mixture weight lambda = 0 outside VLM-RB, and 'uniform' draws uniformly over stored
transitions instead of descending the tree (``prioritized`` False). So learners of every kind
share one state layout and one code path, and a pack of them is one vmapped sampler; the raw base
priority p is stored apart from the boost, so a late t_fail can re-boost (or a new episode
un-boost) without losing it. Here p = (|delta| + eps)^alpha the base PER priority, w = w_sem(t; t_fail) the window boost (paper
eq. 1) and s = (max(score, 0) + floor) / T the episode score spread evenly over its T transitions.

Choices (the trainer and README rely on these):

* **New priorities** enter at the running maximum of *base* priorities ever assigned (starts at
  ``initial_priority``, never decreases: Schaul et al.'s rule, as in OpenAI baselines / dopamine).
  Base, not boosted: the boost is a property of an episode's localisation, and letting it raise
  every later insertion would feed the VLM signal into unrelated episodes.
* **Duplicates** in one ``update`` batch: the leaf takes the maximum of the duplicates'
  priorities (deterministic; the conservative choice, since the largest |TD| is the one the
  replay should not forget).
* **IS normaliser**: w_i = (N P(i))^-beta / max_j (N P(j))^-beta with j over the *whole* buffer
  (Schaul et al.), i.e. w_i = (v_min / v_i)^beta, where v is the leaf value that defines the
  corrected distribution and v_min comes from a min channel. N and the normalising total cancel,
  so weights are in (0, 1] and do not depend on the batch. 'under' and VLM-RB use v = p (the
  standard PER weight, ignoring the boost / the mixture); Semantic 'full' uses v = p*w.
* **Unusable |TD|**: a row of ``update`` whose td_abs is NaN, +-inf or negative (or whose
  priority would overflow float32; :func:`usable_td`) gets the running maximum base priority, as
  a transition never trained on, so the tree never stores a NaN, infinite or negative value and
  the transition stays sampleable. (Keeping its old priority instead would need a read of the
  tree inside the step, which makes XLA copy the whole tree: see ``sum_tree``.) The trainer
  counts such rows (``td_rejected``) and stops separately on a non-finite loss.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import sum_tree
from mjx_vcf.learner.replay.buffer import ReplayState
from mjx_vcf.learner.replay.sum_tree import MIN, SUM, SumTree

LAYOUT = (SUM, MIN, SUM, MIN, SUM)
"""The channels of every prioritised sampler's tree (module docstring)."""
BOOSTED, BOOSTED_MIN, BASE, BASE_MIN, VLM = range(5)


@struct.dataclass
class SamplerParams:
    """A learner's sampler as data: scalars, or a leading learner axis when vmapped. Built on the
    host from a :class:`SamplerConfig` (:meth:`of`); differences the config computes in Python
    doubles (beta_end - beta0) are computed there too, so the device does the arithmetic a sampler
    closed over the config's floats would."""

    prioritized: jax.Array  # bool: False draws uniformly over stored transitions ('uniform')
    alpha: jax.Array
    eps: jax.Array
    initial_priority: jax.Array
    beta0: jax.Array
    beta_span: jax.Array  # beta_end - beta0
    beta_steps: jax.Array  # float32
    window: jax.Array  # int32, Semantic PER half-width W
    w_max: jax.Array  # the boost inside the window; 1 outside Semantic PER
    full: jax.Array  # bool: Semantic 'full' IS correction (v = p*w)
    vlm_mix: jax.Array  # final lambda; 0 outside VLM-RB
    vlm_mix_steps: jax.Array  # float32
    vlm_floor: jax.Array

    @classmethod
    def of(cls, config: SamplerConfig) -> SamplerParams:
        f32 = np.float32
        return cls(
            prioritized=np.bool_(config.prioritized),
            alpha=f32(config.alpha),
            eps=f32(config.eps),
            initial_priority=f32(config.initial_priority),
            beta0=f32(config.beta0),
            beta_span=f32(config.beta_end - config.beta0),
            beta_steps=f32(config.beta_steps),
            window=np.int32(config.window),
            w_max=f32(config.w_max if config.kind == "semantic" else 1.0),
            full=np.bool_(config.kind == "semantic" and config.is_correction == "full"),
            vlm_mix=f32(config.vlm_mix if config.kind == "vlm-rb" else 0.0),
            vlm_mix_steps=f32(config.vlm_mix_steps),
            vlm_floor=f32(config.vlm_floor),
        )


def as_params(config: SamplerConfig | SamplerParams) -> SamplerParams:
    """``config``'s :class:`SamplerParams` (a SamplerParams is returned as it is)."""
    return SamplerParams.of(config) if isinstance(config, SamplerConfig) else config


@struct.dataclass
class PriorityState:
    """What ``ReplayState.priority`` holds for a prioritised sampler."""

    tree: SumTree  # leaves: one per stored transition, channels per :data:`LAYOUT`
    max_priority: jax.Array  # () float32, running max of base priorities (insertion priority)


def init(config: SamplerConfig | SamplerParams, capacity_episodes: int, horizon: int) -> PriorityState:
    """Empty priorities for ``capacity_episodes * horizon`` transitions."""
    if isinstance(config, SamplerConfig) and config.kind == "semantic" and 2 * config.window + 1 > horizon:
        raise ValueError(f"Semantic PER window 2W+1 = {2 * config.window + 1} exceeds the horizon {horizon}")
    tree = sum_tree.init(capacity_episodes * horizon, LAYOUT)
    return PriorityState(tree=tree, max_priority=jnp.asarray(as_params(config).initial_priority, jnp.float32))


# --- schedules and per-transition factors ------------------------------------------------------


def _ramp(step: jax.Array, steps: jax.Array) -> jax.Array:
    """Linear 0 -> 1 over ``steps`` env steps (1 at once when steps == 0)."""
    ramp = jnp.clip(jnp.asarray(step, jnp.float32) / jnp.maximum(steps, 1), 0.0, 1.0)
    return jnp.where(steps > 0, ramp, jnp.float32(1.0))


def beta_at(step: jax.Array, config: SamplerConfig | SamplerParams) -> jax.Array:
    """IS exponent at env step ``step``: linear beta0 -> beta_end over ``beta_steps``."""
    hp = as_params(config)
    return hp.beta0 + hp.beta_span * _ramp(step, hp.beta_steps)


def mix_at(step: jax.Array, config: SamplerConfig | SamplerParams) -> jax.Array:
    """VLM-RB mixture weight lambda at env step ``step``: linear 0 -> vlm_mix over vlm_mix_steps."""
    hp = as_params(config)
    return hp.vlm_mix * _ramp(step, hp.vlm_mix_steps)


def base_priority(td_abs: jax.Array, config: SamplerConfig | SamplerParams) -> jax.Array:
    """p = (|delta| + eps)^alpha."""
    hp = as_params(config)
    return (jnp.abs(td_abs) + hp.eps) ** hp.alpha


def usable_td(td_abs: jax.Array, config: SamplerConfig | SamplerParams) -> jax.Array:
    """True where ``td_abs`` can become a priority: finite, >= 0, and a finite base priority."""
    td_abs = td_abs.astype(jnp.float32)
    return jnp.isfinite(td_abs) & (td_abs >= 0) & jnp.isfinite(base_priority(td_abs, config))


def semantic_weight(t: jax.Array, t_fail: jax.Array, config: SamplerConfig | SamplerParams) -> jax.Array:
    """w_sem: w_max where |t - t_fail| <= W (only steps inside the episode exist, so the window is
    clipped to [0, T-1]), 1 elsewhere and for episodes without a localisation (t_fail < 0)."""
    hp = as_params(config)
    inside = (t_fail >= 0) & (jnp.abs(t - t_fail) <= hp.window)
    return jnp.where(inside, jnp.asarray(hp.w_max, jnp.float32), jnp.float32(1.0))


def vlm_mass(score: jax.Array, horizon: int, config: SamplerConfig | SamplerParams) -> jax.Array:
    """Per-transition VLM-RB mass of an episode with ``score``: (max(score, 0) + floor) / T."""
    return (jnp.maximum(score, 0.0) + as_params(config).vlm_floor) / horizon


# --- writes --------------------------------------------------------------------------------------


def _write(
    state: ReplayState, leaf: jax.Array, valid: jax.Array, p: jax.Array, hp: SamplerParams
) -> ReplayState:
    """Set base priority ``p`` at ``leaf`` and every derived channel from the episode's current
    ``t_fail`` / ``score``. The one place leaf rows are built, for inserts, updates and
    localisations alike."""
    horizon = state.horizon
    ep, t = leaf // horizon, leaf % horizon
    safe_ep = jnp.clip(ep, 0, state.capacity_episodes - 1)
    m = p * semantic_weight(t, state.t_fail[safe_ep], hp)
    rows = jnp.stack([m, m, p, p, vlm_mass(state.score[safe_ep], horizon, hp)], axis=-1)
    ps = state.priority
    return state.replace(priority=ps.replace(tree=sum_tree.set_leaves(ps.tree, leaf, rows, valid)))


def _episode_leaves(state: ReplayState, slots: jax.Array) -> tuple[jax.Array, jax.Array]:
    """All T leaves of each slot, flattened ``[K*T]``, and whether the slot is a real one (>= 0)."""
    horizon = state.horizon
    leaf = (slots[:, None] * horizon + jnp.arange(horizon, dtype=jnp.int32)[None, :]).reshape(-1)
    valid = jnp.repeat(slots >= 0, horizon)
    return leaf, valid


def on_insert(state: ReplayState, slots: jax.Array, config: SamplerConfig | SamplerParams) -> ReplayState:
    """All T leaves of every written slot get the running max base priority and the slot's (fresh)
    t_fail / score, i.e. w_sem = 1 and the VLM floor: nothing of the overwritten episode remains."""
    chex.assert_rank(slots, 1)
    leaf, valid = _episode_leaves(state, slots.astype(jnp.int32))
    p = jnp.broadcast_to(state.priority.max_priority, leaf.shape)
    return _write(state, leaf, valid, p, as_params(config))


def on_localisation(
    state: ReplayState, slots: jax.Array, applied: jax.Array, config: SamplerConfig | SamplerParams
) -> ReplayState:
    """Re-derive the boost / VLM mass of the applied slots from their new t_fail / score, keeping
    each transition's base priority (for plain PER, w = 1, only the unused VLM channel changes).
    Duplicate slots write identical rows (they read the same, already resolved, t_fail), so the
    result is deterministic."""
    chex.assert_rank(slots, 1)
    chex.assert_equal_shape([slots, applied])
    slots = jnp.where(applied, slots, -1).astype(jnp.int32)
    leaf, valid = _episode_leaves(state, slots)
    safe = jnp.clip(leaf, 0, state.priority.tree.num_leaves - 1)
    p = sum_tree.get_leaves(state.priority.tree, safe)[:, BASE]
    return _write(state, leaf, valid, p, as_params(config))


def update(
    state: ReplayState,
    ep: jax.Array,
    t: jax.Array,
    td_abs: jax.Array,
    config: SamplerConfig | SamplerParams,
    valid: jax.Array | None = None,
) -> ReplayState:
    """Base priorities of the sampled transitions from their |TD| (duplicates: their max).

    Rows whose slot holds no episode (e.g. a batch drawn from a still-empty buffer) or with
    ``valid`` False are ignored, so a gated-off step can call this unconditionally. Rows with an
    unusable ``td_abs`` (NaN, inf, negative: :func:`usable_td`) get the running max priority.
    """
    chex.assert_rank(ep, 1)
    chex.assert_equal_shape([ep, t, td_abs])
    ep, t = ep.astype(jnp.int32), t.astype(jnp.int32)
    ok = state.episode_id[jnp.clip(ep, 0, state.capacity_episodes - 1)] >= 0
    if valid is not None:
        chex.assert_equal_shape([ep, valid])
        ok = ok & valid.astype(bool)
    hp = as_params(config)
    p = base_priority(td_abs.astype(jnp.float32), hp)
    p = jnp.where(usable_td(td_abs, hp), p, state.priority.max_priority)
    state = _write(state, ep * state.horizon + t, ok, p, hp)
    ps = state.priority
    new_max = jnp.max(jnp.where(ok, p, 0.0), initial=0.0)
    return state.replace(priority=ps.replace(max_priority=jnp.maximum(ps.max_priority, new_max)))


# --- sampling ------------------------------------------------------------------------------------


def _weight_channels(hp: SamplerParams) -> tuple[jax.Array, jax.Array]:
    """(leaf channel v defining the IS-corrected distribution, its min channel)."""
    return jnp.where(hp.full, BOOSTED, BASE), jnp.where(hp.full, BOOSTED_MIN, BASE_MIN)


def _weights(rows: jax.Array, roots: jax.Array, step: jax.Array, hp: SamplerParams) -> jax.Array:
    """(v_min / v)^beta from leaf rows ``[B, C]`` and the root row ``[C]``."""
    weight, weight_min = _weight_channels(hp)
    return jnp.exp(beta_at(step, hp) * (jnp.log(roots[weight_min]) - jnp.log(rows[:, weight])))


def importance_weights(
    state: ReplayState, leaf: jax.Array, step: jax.Array, config: SamplerConfig | SamplerParams
) -> jax.Array:
    """(v_min / v_leaf)^beta for stored leaves (see the module docstring for v per kind).

    For diagnostics and tests: ``sample`` returns the same weights from the descent itself. Calling
    this on freshly drawn leaves inside a training step would make XLA copy the whole tree before
    the step's ``update`` (see ``sum_tree.find_rows``).
    """
    tree = state.priority.tree
    return _weights(sum_tree.get_leaves(tree, leaf), tree.roots, step, as_params(config))


def _mixture(fraction: jax.Array, lam: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The strata of the mixture's CDF: the first ``1 - lambda`` of [0, 1) descend the TD channel,
    the rest the VLM channel; each draw's fraction rescaled to its channel. With lambda = 0 every
    draw keeps its fraction exactly (x / 1) on the TD channel."""
    use_vlm = fraction >= 1.0 - lam
    tiny = jnp.finfo(jnp.float32).tiny
    fraction = jnp.where(
        use_vlm,
        (fraction - (1.0 - lam)) / jnp.maximum(lam, tiny),
        fraction / jnp.maximum(1.0 - lam, tiny),
    )
    return use_vlm, fraction


def sample(
    state: ReplayState,
    rng: jax.Array,
    batch_size: int,
    step: jax.Array,
    config: SamplerConfig | SamplerParams,
    mixture: bool = True,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Stratified draws: (episode slot [B], step [B], IS weight [B]).

    For VLM-RB the B strata span the mixture's CDF, the TD channel's mass scaled to ``1 - lambda``
    followed by the VLM channel's scaled to ``lambda``, so one descent per draw samples
    P = (1 - lambda) P_TD + lambda P_VLM exactly and stays stratified. ``mixture`` False (static)
    leaves that out, for samplers known to have lambda = 0 (the same draws). An empty buffer gives
    slot 0, step 0, weight 1 (the trainer gates on num_episodes, as for uniform sampling). The tree
    is read only through the descent and ``tree.roots``, so the step's later ``update`` writes it in
    place (tested: ``test_sample_then_update_writes_the_tree_in_place``).
    """
    hp = as_params(config)
    tree = state.priority.tree
    roots = tree.roots  # [C]: the totals and the IS normalisers
    fraction = sum_tree.stratified_uniforms(rng, batch_size)
    td_total = roots[BOOSTED]  # p * w: p itself outside Semantic PER (w = 1)
    channel, total = jnp.full((batch_size,), BOOSTED, jnp.int32), td_total
    if mixture:
        vlm_total = roots[VLM]
        lam = jnp.where(vlm_total > 0, mix_at(step, hp), 0.0)
        use_vlm, fraction = _mixture(fraction, lam)
        channel = jnp.where(use_vlm, VLM, channel)
        total = jnp.where(use_vlm, vlm_total, td_total)
    leaf, rows = sum_tree.find_rows(tree, sum_tree.scale_to_mass(fraction, total), channel)
    empty = td_total <= 0
    weights = jnp.where(empty, 1.0, _weights(rows, roots, step, hp))
    leaf = jnp.where(empty, 0, leaf)
    chex.assert_shape([leaf, weights], (batch_size,))
    return leaf // state.horizon, leaf % state.horizon, weights


def probabilities(state: ReplayState, step: jax.Array, config: SamplerConfig | SamplerParams) -> jax.Array:
    """Exact sampling probability of every transition ``[E*T]`` (O(N): diagnostics and tests)."""
    hp = as_params(config)
    tree = state.priority.tree
    rows = sum_tree.all_leaves(tree)
    prob = rows[:, BOOSTED] / sum_tree.root(tree, BOOSTED)
    vlm_total = sum_tree.root(tree, VLM)
    lam = jnp.where(vlm_total > 0, mix_at(step, hp), 0.0)
    return (1.0 - lam) * prob + lam * rows[:, VLM] / jnp.where(vlm_total > 0, vlm_total, 1.0)
