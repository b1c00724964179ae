"""The device half of the VLM channel: which failed episodes the training program hands the host,
and how the host's VLM answers are written back into a seed's replay state.

The VLM itself runs on host threads between chunks (:mod:`mjx_vcf.host.vlm_channel`: provider,
cost guard, call gate, worker pool); everything here is pure JAX and runs inside jitted code:

* :func:`select_for_host`: per round, up to ``vlm.max_per_round`` failed episodes with their
  physics snapshots (:class:`VLMOut`), picked by the same rule as the on-device channels' forks;
* :func:`apply_answers`: one seed's finished answers (:class:`VLMInputs`, padded on the host)
  written on device. The localised failure step becomes the episode's Semantic-PER window (dropped,
  and counted, if the slot has been overwritten meanwhile); ACTION proposals are perturbed into
  best-of-P candidates and verified from the kept fork, and written by the verified channel's
  rule; corrective positions (VLM-CF, 'goal') are written by the 'goal' channel's rule. Both
  rules, and the write itself, are :mod:`mjx_vcf.channels.counterfactual`'s, so nothing the
  verifier did not accept reaches the buffer on the verified channel, whatever the VLM answered.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_vcf.channels import counterfactual, verifier
from mjx_vcf.config.counterfactual import CFConfig
from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import buffer, sampling

if TYPE_CHECKING:
    from envs.base import FetchEnv


@struct.dataclass
class VLMOut:
    """What one round hands the host, per seed (leading axis K failed-episode candidates)."""

    obs: jax.Array  # [K, T+1, obs]
    achieved_goal: jax.Array  # [K, T+1, 3]
    desired_goal: jax.Array  # [K, 3]
    action: jax.Array  # [K, T, 4]
    snapshots: Any  # [K, T+1, ...]
    slots: jax.Array  # [K]
    episode_ids: jax.Array  # [K]
    valid: jax.Array  # [K] failed episodes (others are padding)
    index: jax.Array  # [K] each candidate's env index in the round
    success: jax.Array  # [N] every episode's final success (for the call gate's rolling rate)


def select_for_host(
    rng: jax.Array,
    episodes: buffer.EpisodeBatch,
    snapshots: Any,
    success: jax.Array,
    slots: jax.Array,
    ids: jax.Array,
    k: int,
) -> VLMOut:
    """Up to ``k`` failed episodes of a round, in random order."""
    failed = success < 0.5
    idx = counterfactual.pick_failed(rng, failed, k)
    return VLMOut(
        obs=episodes.obs[idx],
        achieved_goal=episodes.achieved_goal[idx],
        desired_goal=episodes.desired_goal[idx],
        action=episodes.action[idx],
        snapshots=jax.tree.map(lambda x: x[idx], snapshots),
        slots=slots[idx],
        episode_ids=ids[idx],
        valid=failed[idx],
        index=idx.astype(jnp.int32),
        success=success,
    )


@struct.dataclass
class VLMInputs:
    """One seed's batch of finished answers (leading axis Q, padded; ``*_valid`` mark real rows)."""

    loc_slots: jax.Array  # [Q]
    loc_ids: jax.Array  # [Q]
    loc_t_fail: jax.Array  # [Q]
    loc_score: jax.Array  # [Q]
    loc_valid: jax.Array  # [Q]
    forks: verifier.Forks  # [Q]
    proposals: jax.Array  # [Q, H, 4] padded action proposals
    goal_episodes: buffer.EpisodeBatch  # [Q] failed episodes to relabel (goal channel)
    corrective_goal: jax.Array  # [Q, 3]
    goal_valid: jax.Array  # [Q]


def _apply_localisations(
    replay: buffer.ReplayState, inputs: VLMInputs, sampler: SamplerConfig
) -> tuple[buffer.ReplayState, dict[str, jax.Array]]:
    """The answers' failure steps as Semantic-PER windows (stale slots dropped and counted)."""
    replay, applied, stale = buffer.set_localisation(
        replay, inputs.loc_slots, inputs.loc_ids, inputs.loc_t_fail, inputs.loc_score, inputs.loc_valid
    )
    replay = sampling.on_localisation(replay, inputs.loc_slots, applied, sampler)
    return replay, {"vlm_localised": jnp.sum(applied), "vlm_stale": jnp.sum(stale)}


def _action_output(
    cf: CFConfig, env: FetchEnv, inputs: VLMInputs, key: jax.Array
) -> tuple[counterfactual.ChannelOutput, dict[str, jax.Array]]:
    """ACTION proposals, best-of-P perturbed and verified from their forks."""
    candidates = verifier.perturb(inputs.proposals, cf.candidates, key, cf.perturbation)
    result = verifier.verify(env, inputs.forks, candidates, cf.verifier)
    out = counterfactual.verified_output(cf, inputs.forks, result)
    return out, {"vlm_verified": out.proposals, "vlm_accepted": out.accepted}


def _goal_output(
    cf: CFConfig, inputs: VLMInputs
) -> tuple[counterfactual.ChannelOutput, dict[str, jax.Array]]:
    """Corrective positions relabelling copies of their failed episodes, after the teleport gate."""
    out = counterfactual.relabel_output(
        inputs.goal_episodes, inputs.corrective_goal, inputs.goal_valid, cf.verifier.teleport_rho
    )
    return out, {"vlm_goal_proposals": out.proposals, "vlm_teleport_rejected": out.proposals - out.accepted}


def apply_answers(
    cf: CFConfig,
    sampler: SamplerConfig,
    env: FetchEnv,
    replay: buffer.ReplayState,
    inputs: VLMInputs,
    key: jax.Array,
) -> tuple[buffer.ReplayState, dict[str, jax.Array]]:
    """Write one seed's VLM answers into its replay state; returns (replay, float32 counts)."""
    replay, metrics = _apply_localisations(replay, inputs, sampler)
    out = None
    if cf.proposer == "vlm" and cf.channel in ("verified", "action-unverified"):
        out, counts = _action_output(cf, env, inputs, key)
    elif cf.proposer == "vlm" and cf.channel == "goal":
        out, counts = _goal_output(cf, inputs)
    if out is not None:
        replay, written = counterfactual.write(replay, out, sampler)
        metrics.update(counts, vlm_written=written)
    return replay, {k: v.astype(jnp.float32) for k, v in metrics.items()}
