"""Prioritised samplers over the episode buffer: PER, Semantic PER and the VLM-RB mixture.

One leaf per stored transition (flat index ``ep * T + t``), all kinds in one multi-channel
:class:`~mjx_vcf.learner.replay.sum_tree.SumTree`. The channels per kind (``_Layout``):

* ``per``:      [p, p]                  sum (sampling), min (IS normaliser)
* ``semantic``: [p*w, p*w, p, p]        sum (sampling), min ('full' normaliser), sum (base total
  Z_P, kept for diagnostics), min ('under' normaliser); the raw base priority p is stored apart
  from the boost, so a late t_fail can re-boost (or a new episode un-boost) without losing it.
* ``vlm-rb``:   [p, p, s]               sum (TD sampling), min (IS normaliser), sum (VLM mass)

with p = (|delta| + eps)^alpha the base PER priority, w = w_sem(t; t_fail) the window boost (paper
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

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import sum_tree
from mjx_vcf.learner.replay.buffer import ReplayState
from mjx_vcf.learner.replay.sum_tree import MIN, SUM, SumTree


class _Layout(NamedTuple):
    ops: tuple[str, ...]
    sample: int  # sum channel the TD/semantic draws descend
    base: int  # sum channel whose leaves are the raw base priority p
    weight: int  # leaf channel defining the IS-corrected distribution
    weight_min: int  # min channel of ``weight`` (the IS normaliser)
    vlm: int  # VLM-RB score-mass channel, -1 when absent


def _layout(config: SamplerConfig) -> _Layout:
    if config.kind == "semantic":
        full = config.is_correction == "full"
        return _Layout(
            (SUM, MIN, SUM, MIN),
            sample=0,
            base=2,
            weight=0 if full else 2,
            weight_min=1 if full else 3,
            vlm=-1,
        )
    if config.kind == "vlm-rb":
        return _Layout((SUM, MIN, SUM), sample=0, base=0, weight=0, weight_min=1, vlm=2)
    if config.kind == "per":
        return _Layout((SUM, MIN), sample=0, base=0, weight=0, weight_min=1, vlm=-1)
    raise ValueError(f"sampler kind {config.kind!r} has no priorities")


@struct.dataclass
class PriorityState:
    """What ``ReplayState.priority`` holds for a prioritised sampler."""

    tree: SumTree  # leaves: one per stored transition, channels per ``_layout``
    max_priority: jax.Array  # () float32, running max of base priorities (insertion priority)


def init(config: SamplerConfig, capacity_episodes: int, horizon: int) -> PriorityState:
    """Empty priorities for ``capacity_episodes * horizon`` transitions."""
    if config.kind == "semantic" and 2 * config.window + 1 > horizon:
        raise ValueError(f"Semantic PER window 2W+1 = {2 * config.window + 1} exceeds the horizon {horizon}")
    tree = sum_tree.init(capacity_episodes * horizon, _layout(config).ops)
    return PriorityState(tree=tree, max_priority=jnp.float32(config.initial_priority))


# --- schedules and per-transition factors ------------------------------------------------------


def _ramp(step: jax.Array, steps: int) -> jax.Array:
    """Linear 0 -> 1 over ``steps`` env steps (1 at once when steps == 0)."""
    if steps == 0:
        return jnp.float32(1.0)
    return jnp.clip(jnp.asarray(step, jnp.float32) / steps, 0.0, 1.0)


def beta_at(step: jax.Array, config: SamplerConfig) -> jax.Array:
    """IS exponent at env step ``step``: linear beta0 -> beta_end over ``beta_steps``."""
    return config.beta0 + (config.beta_end - config.beta0) * _ramp(step, config.beta_steps)


def mix_at(step: jax.Array, config: SamplerConfig) -> jax.Array:
    """VLM-RB mixture weight lambda at env step ``step``: linear 0 -> vlm_mix over vlm_mix_steps."""
    return config.vlm_mix * _ramp(step, config.vlm_mix_steps)


def base_priority(td_abs: jax.Array, config: SamplerConfig) -> jax.Array:
    """p = (|delta| + eps)^alpha."""
    return (jnp.abs(td_abs) + config.eps) ** config.alpha


def usable_td(td_abs: jax.Array, config: SamplerConfig) -> jax.Array:
    """True where ``td_abs`` can become a priority: finite, >= 0, and a finite base priority."""
    td_abs = td_abs.astype(jnp.float32)
    return jnp.isfinite(td_abs) & (td_abs >= 0) & jnp.isfinite(base_priority(td_abs, config))


def semantic_weight(t: jax.Array, t_fail: jax.Array, config: SamplerConfig) -> jax.Array:
    """w_sem: w_max where |t - t_fail| <= W (only steps inside the episode exist, so the window is
    clipped to [0, T-1]), 1 elsewhere and for episodes without a localisation (t_fail < 0)."""
    inside = (t_fail >= 0) & (jnp.abs(t - t_fail) <= config.window)
    return jnp.where(inside, jnp.float32(config.w_max), jnp.float32(1.0))


def vlm_mass(score: jax.Array, horizon: int, config: SamplerConfig) -> jax.Array:
    """Per-transition VLM-RB mass of an episode with ``score``: (max(score, 0) + floor) / T."""
    return (jnp.maximum(score, 0.0) + config.vlm_floor) / horizon


# --- writes --------------------------------------------------------------------------------------


def _write(
    state: ReplayState, leaf: jax.Array, valid: jax.Array, p: jax.Array, config: SamplerConfig
) -> ReplayState:
    """Set base priority ``p`` at ``leaf`` and every derived channel from the episode's current
    ``t_fail`` / ``score``. The one place leaf rows are built, for inserts, updates and
    localisations alike."""
    horizon = state.horizon
    ep, t = leaf // horizon, leaf % horizon
    safe_ep = jnp.clip(ep, 0, state.capacity_episodes - 1)
    if config.kind == "semantic":
        m = p * semantic_weight(t, state.t_fail[safe_ep], config)
        rows = jnp.stack([m, m, p, p], axis=-1)
    elif config.kind == "vlm-rb":
        rows = jnp.stack([p, p, vlm_mass(state.score[safe_ep], horizon, config)], axis=-1)
    else:
        rows = jnp.stack([p, p], axis=-1)
    ps = state.priority
    return state.replace(priority=ps.replace(tree=sum_tree.set_leaves(ps.tree, leaf, rows, valid)))


def _episode_leaves(state: ReplayState, slots: jax.Array) -> tuple[jax.Array, jax.Array]:
    """All T leaves of each slot, flattened ``[K*T]``, and whether the slot is a real one (>= 0)."""
    horizon = state.horizon
    leaf = (slots[:, None] * horizon + jnp.arange(horizon, dtype=jnp.int32)[None, :]).reshape(-1)
    valid = jnp.repeat(slots >= 0, horizon)
    return leaf, valid


def on_insert(state: ReplayState, slots: jax.Array, config: SamplerConfig) -> ReplayState:
    """All T leaves of every written slot get the running max base priority and the slot's (fresh)
    t_fail / score, i.e. w_sem = 1 and the VLM floor: nothing of the overwritten episode remains."""
    chex.assert_rank(slots, 1)
    leaf, valid = _episode_leaves(state, slots.astype(jnp.int32))
    p = jnp.broadcast_to(state.priority.max_priority, leaf.shape)
    return _write(state, leaf, valid, p, config)


def on_localisation(
    state: ReplayState, slots: jax.Array, applied: jax.Array, config: SamplerConfig
) -> ReplayState:
    """Re-derive the boost / VLM mass of the applied slots from their new t_fail / score, keeping
    each transition's base priority. Duplicate slots write identical rows (they read the same,
    already resolved, t_fail), so the result is deterministic."""
    if config.kind == "per":
        return state
    chex.assert_rank(slots, 1)
    chex.assert_equal_shape([slots, applied])
    slots = jnp.where(applied, slots, -1).astype(jnp.int32)
    leaf, valid = _episode_leaves(state, slots)
    layout = _layout(config)
    safe = jnp.clip(leaf, 0, state.priority.tree.num_leaves - 1)
    p = sum_tree.get_leaves(state.priority.tree, safe)[:, layout.base]
    return _write(state, leaf, valid, p, config)


def update(
    state: ReplayState,
    ep: jax.Array,
    t: jax.Array,
    td_abs: jax.Array,
    config: SamplerConfig,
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
    p = base_priority(td_abs.astype(jnp.float32), config)
    p = jnp.where(usable_td(td_abs, config), p, state.priority.max_priority)
    state = _write(state, ep * state.horizon + t, ok, p, config)
    ps = state.priority
    new_max = jnp.max(jnp.where(ok, p, 0.0), initial=0.0)
    return state.replace(priority=ps.replace(max_priority=jnp.maximum(ps.max_priority, new_max)))


# --- sampling ------------------------------------------------------------------------------------


def _weights(rows: jax.Array, roots: jax.Array, step: jax.Array, config: SamplerConfig) -> jax.Array:
    """(v_min / v)^beta from leaf rows ``[B, C]`` and the root row ``[C]``."""
    layout = _layout(config)
    return jnp.exp(
        beta_at(step, config) * (jnp.log(roots[layout.weight_min]) - jnp.log(rows[:, layout.weight]))
    )


def importance_weights(
    state: ReplayState, leaf: jax.Array, step: jax.Array, config: SamplerConfig
) -> jax.Array:
    """(v_min / v_leaf)^beta for stored leaves (see the module docstring for v per kind).

    For diagnostics and tests: ``sample`` returns the same weights from the descent itself. Calling
    this on freshly drawn leaves inside a training step would make XLA copy the whole tree before
    the step's ``update`` (see ``sum_tree.find_rows``).
    """
    tree = state.priority.tree
    return _weights(sum_tree.get_leaves(tree, leaf), tree.roots, step, config)


def sample(
    state: ReplayState, rng: jax.Array, batch_size: int, step: jax.Array, config: SamplerConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Stratified draws: (episode slot [B], step [B], IS weight [B]).

    For VLM-RB the B strata span the mixture's CDF, the TD channel's mass scaled to ``1 - lambda``
    followed by the VLM channel's scaled to ``lambda``, so one descent per draw samples
    P = (1 - lambda) P_TD + lambda P_VLM exactly and stays stratified. An empty buffer gives slot 0,
    step 0, weight 1 (the trainer gates on num_episodes, as for uniform sampling). The tree is
    read only through the descent and ``tree.roots``, so the step's later ``update`` writes it in
    place (tested: ``test_sample_then_update_writes_the_tree_in_place``).
    """
    tree = state.priority.tree
    layout = _layout(config)
    roots = tree.roots  # [C]: the totals and the IS normalisers
    fraction = sum_tree.stratified_uniforms(rng, batch_size)
    td_total = roots[layout.sample]
    if config.kind == "vlm-rb":
        vlm_total = roots[layout.vlm]
        lam = jnp.where(vlm_total > 0, mix_at(step, config), 0.0)
        use_vlm = fraction >= 1.0 - lam
        tiny = jnp.finfo(jnp.float32).tiny
        fraction = jnp.where(
            use_vlm,
            (fraction - (1.0 - lam)) / jnp.maximum(lam, tiny),
            fraction / jnp.maximum(1.0 - lam, tiny),
        )
        channel = jnp.where(use_vlm, layout.vlm, layout.sample)
        total = jnp.where(use_vlm, vlm_total, td_total)
    else:
        channel, total = jnp.full((batch_size,), layout.sample, jnp.int32), td_total
    leaf, rows = sum_tree.find_rows(tree, sum_tree.scale_to_mass(fraction, total), channel)
    empty = td_total <= 0
    weights = jnp.where(empty, 1.0, _weights(rows, roots, step, config))
    leaf = jnp.where(empty, 0, leaf)
    chex.assert_shape([leaf, weights], (batch_size,))
    return leaf // state.horizon, leaf % state.horizon, weights


def probabilities(state: ReplayState, step: jax.Array, config: SamplerConfig) -> jax.Array:
    """Exact sampling probability of every transition ``[E*T]`` (O(N): diagnostics and tests)."""
    tree = state.priority.tree
    layout = _layout(config)
    rows = sum_tree.all_leaves(tree)
    prob = rows[:, layout.sample] / sum_tree.root(tree, layout.sample)
    if config.kind == "vlm-rb":
        vlm_total = sum_tree.root(tree, layout.vlm)
        lam = jnp.where(vlm_total > 0, mix_at(step, config), 0.0)
        prob = (1.0 - lam) * prob + lam * rows[:, layout.vlm] / jnp.where(vlm_total > 0, vlm_total, 1.0)
    return prob
