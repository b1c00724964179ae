"""Episode-structured ring buffer on device: pure ``init`` / ``add`` / ``sample`` / ``gather``.

Storage is ``[episodes, horizon(+1), ...]`` so HER can find the same episode's future achieved
goals by index arithmetic. Episodes enter whole, at a ring index (no full-buffer copies), with an
optional mask so a variable number of them (e.g. accepted counterfactuals) can be written from a
fixed-shape batch. Every slot carries an ``episode_id`` that is never reused, so results that
arrive late (a VLM's failure step, a verifier's verdict) can check the slot still holds the
episode they were computed for.

Prioritised sampling lives in :mod:`mjx_vcf.learner.replay.sampling` and stores its state in
``ReplayState.priority``; this module only knows uniform sampling.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

SOURCE_ENV = 0
SOURCE_COUNTERFACTUAL = 1


@struct.dataclass
class EpisodeBatch:
    """B complete episodes of ``horizon`` steps."""

    obs: jax.Array  # [B, T+1, obs_size]
    achieved_goal: jax.Array  # [B, T+1, goal_size]
    desired_goal: jax.Array  # [B, goal_size]
    action: jax.Array  # [B, T, action_size]


@struct.dataclass
class ReplayState:
    obs: jax.Array  # [E, T+1, obs_size]
    achieved_goal: jax.Array  # [E, T+1, goal_size]
    desired_goal: jax.Array  # [E, goal_size]
    action: jax.Array  # [E, T, action_size]
    episode_id: jax.Array  # [E] int32, -1 where empty; unique over the run
    source: jax.Array  # [E] int32, SOURCE_ENV or SOURCE_COUNTERFACTUAL
    t_fail: jax.Array  # [E] int32, localised failure step, -1 when none (Semantic PER)
    score: jax.Array  # [E] float32, episode-level localiser/VLM score (VLM-RB), 0 when none
    insert_pos: jax.Array  # () int32, next slot to write
    num_episodes: jax.Array  # () int32, slots filled (<= E)
    next_episode_id: jax.Array  # () int32
    priority: Any = None  # prioritised-sampling state (sampling.py), None for uniform

    @property
    def capacity_episodes(self) -> int:
        return self.obs.shape[0]

    @property
    def horizon(self) -> int:
        return self.action.shape[1]


def init(
    capacity_transitions: int, horizon: int, obs_size: int, goal_size: int, action_size: int
) -> ReplayState:
    """An empty buffer holding ``capacity_transitions // horizon`` episodes."""
    episodes = capacity_transitions // horizon
    if episodes < 1:
        raise ValueError(f"replay capacity {capacity_transitions} is smaller than one episode ({horizon})")
    f32, i32 = jnp.float32, jnp.int32
    return ReplayState(
        obs=jnp.zeros((episodes, horizon + 1, obs_size), f32),
        achieved_goal=jnp.zeros((episodes, horizon + 1, goal_size), f32),
        desired_goal=jnp.zeros((episodes, goal_size), f32),
        action=jnp.zeros((episodes, horizon, action_size), f32),
        episode_id=jnp.full((episodes,), -1, i32),
        source=jnp.zeros((episodes,), i32),
        t_fail=jnp.full((episodes,), -1, i32),
        score=jnp.zeros((episodes,), f32),
        insert_pos=jnp.int32(0),
        num_episodes=jnp.int32(0),
        next_episode_id=jnp.int32(0),
    )


def add(
    state: ReplayState, batch: EpisodeBatch, mask: jax.Array | None = None, source: int = SOURCE_ENV
) -> tuple[ReplayState, jax.Array, jax.Array]:
    """Write the masked-in episodes of ``batch`` at the ring position.

    Returns ``(state, slots, ids)``: per batch row the slot written and the episode id given, -1
    for rows masked out. Masked-in rows are packed in order, so the ring advances by their count.
    """
    b = batch.obs.shape[0]
    e = state.capacity_episodes
    chex.assert_shape(batch.obs, (b, state.horizon + 1, state.obs.shape[-1]))
    chex.assert_shape(batch.action, (b, state.horizon, state.action.shape[-1]))
    if b > e:
        raise ValueError(f"cannot add {b} episodes to a buffer of {e} episodes")
    mask = jnp.ones((b,), bool) if mask is None else mask.astype(bool)
    rank = jnp.cumsum(mask) - 1  # position among the masked-in rows
    count = jnp.sum(mask, dtype=jnp.int32)
    slots = jnp.where(mask, (state.insert_pos + rank) % e, -1).astype(jnp.int32)
    ids = jnp.where(mask, state.next_episode_id + rank, -1).astype(jnp.int32)
    # Masked-out rows scatter to index e: out of bounds, dropped.
    target = jnp.where(mask, slots, e)

    def put(dst, src):
        return dst.at[target].set(src.astype(dst.dtype), mode="drop")

    new = state.replace(
        obs=put(state.obs, batch.obs),
        achieved_goal=put(state.achieved_goal, batch.achieved_goal),
        desired_goal=put(state.desired_goal, batch.desired_goal),
        action=put(state.action, batch.action),
        episode_id=put(state.episode_id, ids),
        source=put(state.source, jnp.full((b,), source, jnp.int32)),
        t_fail=put(state.t_fail, jnp.full((b,), -1, jnp.int32)),
        score=put(state.score, jnp.zeros((b,), jnp.float32)),
        insert_pos=(state.insert_pos + count) % e,
        num_episodes=jnp.minimum(state.num_episodes + count, e),
        next_episode_id=state.next_episode_id + count,
    )
    return new, slots, ids


def sample_uniform(state: ReplayState, rng: jax.Array, batch_size: int) -> tuple[jax.Array, jax.Array]:
    """Uniform over stored transitions: (episode slot [B], step [B]).

    Every stored episode has exactly ``horizon`` transitions, so a uniform slot and a uniform step
    give a uniform transition. An empty buffer yields slot 0 (callers gate on num_episodes).
    """
    k_ep, k_t = jax.random.split(rng)
    ep = jax.random.randint(k_ep, (batch_size,), 0, jnp.maximum(state.num_episodes, 1))
    t = jax.random.randint(k_t, (batch_size,), 0, state.horizon)
    return ep.astype(jnp.int32), t.astype(jnp.int32)


def transition_index(state: ReplayState, ep: jax.Array, t: jax.Array) -> jax.Array:
    """Flat transition index ``ep * horizon + t`` (the priority-leaf index)."""
    return ep * state.horizon + t


def set_localisation(
    state: ReplayState,
    slots: jax.Array,
    episode_ids: jax.Array,
    t_fail: jax.Array,
    score: jax.Array,
    valid: jax.Array,
) -> tuple[ReplayState, jax.Array, jax.Array]:
    """Record late-arriving localiser results where the slot still holds that episode.

    Returns ``(state, applied [K] bool, stale [K] bool)``. ``stale`` counts results whose slot was
    overwritten (or emptied) since the query; they change nothing.
    """
    e = state.capacity_episodes
    safe = jnp.clip(slots, 0, e - 1)
    current = (slots >= 0) & (episode_ids >= 0) & (state.episode_id[safe] == episode_ids)
    applied = valid & current
    stale = valid & ~current
    target = jnp.where(applied, safe, e)
    t_fail = jnp.clip(t_fail, 0, state.horizon - 1).astype(jnp.int32)
    new = state.replace(
        t_fail=state.t_fail.at[target].set(t_fail, mode="drop"),
        score=state.score.at[target].set(score.astype(jnp.float32), mode="drop"),
    )
    return new, applied, stale
