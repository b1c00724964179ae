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


def sample_goal_steps(
    rng: jax.Array, t: jax.Array, horizon: int, config: HERConfig
) -> tuple[jax.Array, jax.Array]:
    """Which achieved-goal index (in [t+1, T]) replaces the goal, and where relabelling applies."""
    k_p, k_f = jax.random.split(rng)
    relabel = jax.random.uniform(k_p, t.shape) < config.relabel_probability
    if config.strategy == "future":
        # Uniform over the achieved goals of the steps after t: indices t+1 .. T of the T+1 array.
        offset = jax.random.uniform(k_f, t.shape) * (horizon - t)
        goal_step = t + 1 + jnp.floor(offset).astype(jnp.int32)
        goal_step = jnp.minimum(goal_step, horizon)
    else:
        goal_step = jnp.full_like(t, horizon)
    return relabel, goal_step


def make_batch(
    rng: jax.Array,
    state: ReplayState,
    ep: jax.Array,
    t: jax.Array,
    compute_reward: Callable[[jax.Array, jax.Array], jax.Array],
    config: HERConfig,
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
