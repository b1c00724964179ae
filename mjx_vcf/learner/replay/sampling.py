"""Which stored transitions a gradient step sees, and with what importance weight.

One sampler for every method (``SamplerConfig.kind``; the config and the kinds are described in
the JAX-free :mod:`mjx_vcf.config.sampler`): the kinds are numbers of one parameter space
(:class:`~mjx_vcf.learner.replay.per.SamplerParams`: PER exponent, beta schedule, semantic boost,
VLM-RB mixture weight, uniform or prioritised draws) over one priority layout
(:data:`~mjx_vcf.learner.replay.per.LAYOUT`), so the trainer never branches on the kind and
learners of different kinds run as one vmapped sampler.

:func:`make_sampler` binds a config (or a learner axis of params) once, flashbax-style, and
returns the bound functions the trainer calls:

1. ``state = state.replace(priority=sampler.init(E, T))`` once;
2. after ``state, slots, _ = buffer.add(...)``: ``state = sampler.on_insert(state, slots)``;
3. per gradient step: ``ep, t, w = sampler.sample(state, rng, B, env_step)``, HER relabels the
   gathered batch (``her.make_batch``), the critic loss uses ``w``, then
   ``state = sampler.update(state, ep, t, td_abs)`` with ``td_abs`` the twin critics' |TD|
   reduced per ``SACConfig.td_reduce``;
4. after ``state, applied, _ = buffer.set_localisation(state, slots, ...)``:
   ``state = sampler.on_localisation(state, slots, applied)``.

The module-level functions are the same with the config (or params) as last argument. All are
pure (state in, state out), jit-, vmap- and scan-able.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import buffer, per
from mjx_vcf.learner.replay.buffer import ReplayState
from mjx_vcf.learner.replay.per import SamplerParams, as_params


class Branches(NamedTuple):
    """Which draws a program's learners need (static): skipping one that no learner uses leaves
    every learner's draws unchanged, it only saves its work."""

    uniform: bool = True
    """Some learner draws uniformly over stored transitions ('uniform')."""
    tree: bool = True
    """Some learner descends the priority tree (PER, Semantic PER, VLM-RB)."""
    mixture: bool = True
    """Some learner mixes in the VLM-score channel (VLM-RB, lambda > 0)."""

    @classmethod
    def of(cls, configs: Sequence[SamplerConfig]) -> Branches:
        return cls(
            uniform=any(not c.prioritized for c in configs),
            tree=any(c.prioritized for c in configs),
            mixture=any(c.kind == "vlm-rb" and c.vlm_mix > 0 for c in configs),
        )


def _branches(config: SamplerConfig | SamplerParams, branches: Branches | None) -> Branches:
    if branches is not None:
        return branches
    return Branches.of([config]) if isinstance(config, SamplerConfig) else Branches()


def init_priority(
    config: SamplerConfig | SamplerParams, capacity_episodes: int, horizon: int
) -> per.PriorityState:
    """Priority state to store in ``ReplayState.priority`` (every kind keeps one, so every
    learner's state has one layout; a uniform learner's is written but never read)."""
    return per.init(config, capacity_episodes, horizon)


def on_insert(state: ReplayState, slots: jax.Array, config: SamplerConfig | SamplerParams) -> ReplayState:
    """Give freshly written episodes their initial priority (slots of -1 are ignored).

    All T leaves of a written slot are reset, so an episode that the ring overwrote leaves none of
    its priorities, boosts or scores behind.
    """
    return per.on_insert(state, slots, config)


def on_localisation(
    state: ReplayState, slots: jax.Array, applied: jax.Array, config: SamplerConfig | SamplerParams
) -> ReplayState:
    """Apply late localiser results to the sampler: call right after ``buffer.set_localisation``.

    ``slots [K]`` and ``applied [K]`` are that call's ``slots`` argument and ``applied`` result, so
    stale results (the slot was overwritten meanwhile) are already excluded. The new
    ``state.t_fail`` / ``state.score`` of the applied slots become Semantic PER boosts or VLM-RB
    masses; the TD priorities are kept. No draw of 'uniform' or 'per' changes.
    """
    return per.on_localisation(state, slots, applied, config)


def sample(
    state: ReplayState,
    rng: jax.Array,
    batch_size: int,
    step: jax.Array,
    config: SamplerConfig | SamplerParams,
    branches: Branches | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(episode slot [B], step [B], importance weight [B]); ``step`` is the env step (annealing).
    Uniform learners draw ``buffer.sample_uniform``'s transitions with weight 1."""
    hp, branches = as_params(config), _branches(config, branches)
    if branches.uniform:
        ep_u, t_u = buffer.sample_uniform(state, rng, batch_size)
        if not branches.tree:
            return ep_u, t_u, jnp.ones((batch_size,), jnp.float32)
    ep, t, w = per.sample(state, rng, batch_size, step, hp, branches.mixture)
    if not branches.uniform:
        return ep, t, w
    return (
        jnp.where(hp.prioritized, ep, ep_u),
        jnp.where(hp.prioritized, t, t_u),
        jnp.where(hp.prioritized, w, jnp.float32(1.0)),
    )


def update(
    state: ReplayState,
    ep: jax.Array,
    t: jax.Array,
    td_abs: jax.Array,
    config: SamplerConfig | SamplerParams,
    valid: jax.Array | None = None,
    branches: Branches | None = None,
) -> ReplayState:
    """New priorities from the critic's |TD error| of the sampled transitions (``td_abs [B]``,
    already reduced over the twin critics by the trainer, ``SACConfig.td_reduce``).

    ``valid [B]`` (optional) masks rows out; rows of empty slots are always ignored, and so is
    every row of a uniform learner. Rows with an unusable ``td_abs`` (NaN, inf, negative; counted
    by :func:`rejected_td`) get the insertion priority (``per.update``), so no NaN or negative
    value ever reaches the tree.
    """
    hp, branches = as_params(config), _branches(config, branches)
    if not branches.tree:
        return state
    keep = jnp.broadcast_to(hp.prioritized, ep.shape)
    return per.update(state, ep, t, td_abs, hp, keep if valid is None else keep & valid.astype(bool))


def rejected_td(td_abs: jax.Array, config: SamplerConfig | SamplerParams) -> jax.Array:
    """How many rows of ``td_abs`` :func:`update` finds unusable (NaN, inf or negative |TD|;
    ``per.usable_td``): an int32 count, always 0 for 'uniform' (which keeps no priorities)."""
    hp = as_params(config)
    return jnp.where(hp.prioritized, jnp.sum(~per.usable_td(td_abs, hp), dtype=jnp.int32), 0)


class Sampler(NamedTuple):
    """A sampler bound to its params (:func:`make_sampler`): the trainer's calls without a config."""

    init: Callable[[int, int], per.PriorityState]
    on_insert: Callable[[ReplayState, jax.Array], ReplayState]
    on_localisation: Callable[[ReplayState, jax.Array, jax.Array], ReplayState]
    sample: Callable[..., tuple[jax.Array, jax.Array, jax.Array]]
    update: Callable[..., ReplayState]
    rejected_td: Callable[[jax.Array], jax.Array]


def make_sampler(config: SamplerConfig | SamplerParams, branches: Branches | None = None) -> Sampler:
    """The sampler of ``config`` (a SamplerConfig, or SamplerParams -- traced ones inside a vmap
    over learners, with ``branches`` the draws any of them needs) with its params bound once."""
    hp, branches = as_params(config), _branches(config, branches)
    return Sampler(
        init=lambda capacity_episodes, horizon: per.init(
            config if isinstance(config, SamplerConfig) else hp, capacity_episodes, horizon
        ),
        on_insert=lambda state, slots: per.on_insert(state, slots, hp),
        on_localisation=lambda state, slots, applied: per.on_localisation(state, slots, applied, hp),
        sample=lambda state, rng, batch_size, step: sample(state, rng, batch_size, step, hp, branches),
        update=lambda state, ep, t, td_abs, valid=None: update(state, ep, t, td_abs, hp, valid, branches),
        rejected_td=lambda td_abs: rejected_td(td_abs, hp),
    )
