"""Hindsight Experience Replay relabelling at sampling time (Andrychowicz et al., 2017).

Priorities and IS weights belong to stored transitions; relabelling happens after a transition is
chosen, so HER composes with any sampler. Rewards are recomputed with the env's own reward
function on the relabelled goal. The config, :class:`~mjx_vcf.config.her.HERConfig`, lives
in a JAX-free module of its own.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_vcf.config.her import HERConfig
from mjx_vcf.learner.replay.buffer import ReplayState


@struct.dataclass
class TransitionBatch:
    obs: jax.Array  # [B, obs_size]
    goal: jax.Array  # [B, goal_size] (relabelled where HER applied)
    action: jax.Array  # [B, action_size]
    reward: jax.Array  # [B] env reward for (achieved_goal_{t+1}, goal)
    next_obs: jax.Array  # [B, obs_size]
    relabelled: jax.Array  # [B] bool
    goal_step: jax.Array  # [B] int32, the achieved-goal index the goal came from (-1: original)


@struct.dataclass
class HERParams:
    """A learner's relabelling as data (scalars; a learner axis when vmapped): strategy 'none' is
    a relabel probability of 0, so learners with and without HER share one code path."""

    relabel_probability: jax.Array  # 1 - 1/(1+k), 0 for 'none'
    final: jax.Array  # bool: the episode's last achieved goal instead of a future one

    @classmethod
    def of(cls, config: HERConfig) -> HERParams:
        return cls(np.float32(config.relabel_probability), np.bool_(config.strategy == "final"))


def _params(config: HERConfig | HERParams) -> HERParams:
    return HERParams.of(config) if isinstance(config, HERConfig) else config


def sample_goal_steps(
    rng: jax.Array, t: jax.Array, horizon: int, config: HERConfig | HERParams
) -> tuple[jax.Array, jax.Array]:
    """Which achieved-goal index (in [t+1, T]) replaces the goal, and where relabelling applies."""
    hp = _params(config)
    k_p, k_f = jax.random.split(rng)
    relabel = jax.random.uniform(k_p, t.shape) < hp.relabel_probability
    # 'future': uniform over the achieved goals of the steps after t, indices t+1 .. T of the T+1 array.
    offset = jax.random.uniform(k_f, t.shape) * (horizon - t)
    future = jnp.minimum(t + 1 + jnp.floor(offset).astype(jnp.int32), horizon)
    return relabel, jnp.where(hp.final, jnp.full_like(t, horizon), future)


def make_batch(
    rng: jax.Array,
    state: ReplayState,
    ep: jax.Array,
    t: jax.Array,
    compute_reward: Callable[[jax.Array, jax.Array], jax.Array],
    config: HERConfig | HERParams,
) -> TransitionBatch:
    """Gather transitions (ep, t) and relabel their goals per ``config``."""
    horizon = state.horizon
    relabel, goal_step = sample_goal_steps(rng, t, horizon, config)
    original = state.desired_goal[ep]
    hindsight = state.achieved_goal[ep, goal_step]
    goal = jnp.where(relabel[:, None], hindsight, original)
    next_ag = state.achieved_goal[ep, t + 1]
    return TransitionBatch(
        obs=state.obs[ep, t],
        goal=goal,
        action=state.action[ep, t],
        reward=compute_reward(next_ag, goal),
        next_obs=state.obs[ep, t + 1],
        relabelled=relabel,
        goal_step=jnp.where(relabel, goal_step, -1),
    )
