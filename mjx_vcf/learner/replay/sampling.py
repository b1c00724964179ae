"""Which stored transitions a gradient step sees, and with what importance weight.

One entry point for every sampler the methods use, so the trainer never branches on the sampler
kind (``SamplerConfig.kind``; the config and the kinds are described in the JAX-free
:mod:`mjx_vcf.config.sampler`).

All functions are pure (state in, state out), jit-, vmap- and scan-able. ``config`` is static: close
over it or mark it ``static_argnums``; it is a frozen, hashable dataclass. The trainer's calls:

1. ``state = state.replace(priority=init_priority(config, E, T))`` once;
2. after ``state, slots, _ = buffer.add(...)``: ``state = on_insert(state, slots, config)``;
3. per gradient step: ``ep, t, w = sample(state, rng, B, env_step, config)``, HER relabels the
   gathered batch (``her.make_batch``), the critic loss uses ``w``, then
   ``state = update(state, ep, t, td_abs, config)`` with ``td_abs`` the twin critics' |TD|
   reduced per ``SACConfig.td_reduce`` (the trainer's choice; 'mean' by default);
4. after ``state, applied, _ = buffer.set_localisation(state, slots, ...)``:
   ``state = on_localisation(state, slots, applied, config)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import buffer, per
from mjx_vcf.learner.replay.buffer import ReplayState


def init_priority(config: SamplerConfig, capacity_episodes: int, horizon: int) -> per.PriorityState | None:
    """Priority state to store in ``ReplayState.priority`` (None for uniform)."""
    if not config.prioritized:
        return None
    return per.init(config, capacity_episodes, horizon)


def on_insert(state: ReplayState, slots: jax.Array, config: SamplerConfig) -> ReplayState:
    """Give freshly written episodes their initial priority (slots of -1 are ignored).

    All T leaves of a written slot are reset, so an episode that the ring overwrote leaves none of
    its priorities, boosts or scores behind.
    """
    return per.on_insert(state, slots, config) if config.prioritized else state


def on_localisation(
    state: ReplayState, slots: jax.Array, applied: jax.Array, config: SamplerConfig
) -> ReplayState:
    """Apply late localiser results to the sampler: call right after ``buffer.set_localisation``.

    ``slots [K]`` and ``applied [K]`` are that call's ``slots`` argument and ``applied`` result, so
    stale results (the slot was overwritten meanwhile) are already excluded. The new
    ``state.t_fail`` / ``state.score`` of the applied slots become Semantic PER boosts or VLM-RB
    masses; the TD priorities are kept. A no-op for 'uniform' and 'per'.
    """
    return per.on_localisation(state, slots, applied, config) if config.prioritized else state


def sample(
    state: ReplayState, rng: jax.Array, batch_size: int, step: jax.Array, config: SamplerConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(episode slot [B], step [B], importance weight [B]); ``step`` is the env step (annealing)."""
    if config.prioritized:
        return per.sample(state, rng, batch_size, step, config)
    ep, t = buffer.sample_uniform(state, rng, batch_size)
    return ep, t, jnp.ones((batch_size,), jnp.float32)


def update(
    state: ReplayState,
    ep: jax.Array,
    t: jax.Array,
    td_abs: jax.Array,
    config: SamplerConfig,
    valid: jax.Array | None = None,
) -> ReplayState:
    """New priorities from the critic's |TD error| of the sampled transitions (``td_abs [B]``,
    already reduced over the twin critics by the trainer, ``SACConfig.td_reduce``).

    ``valid [B]`` (optional) masks rows out; rows of empty slots are always ignored. Rows with an
    unusable ``td_abs`` (NaN, inf, negative; counted by :func:`rejected_td`) get the insertion
    priority (``per.update``), so no NaN or negative value ever reaches the tree.
    """
    return per.update(state, ep, t, td_abs, config, valid) if config.prioritized else state


def rejected_td(td_abs: jax.Array, config: SamplerConfig) -> jax.Array:
    """How many rows of ``td_abs`` :func:`update` finds unusable (NaN, inf or negative |TD|;
    ``per.usable_td``): an int32 count, always 0 for 'uniform' (which keeps no priorities)."""
    if not config.prioritized:
        return jnp.int32(0)
    return jnp.sum(~per.usable_td(td_abs, config), dtype=jnp.int32)
