"""Credit assignment on finished episodes, on device: failure localisation and the counterfactual
channels that turn failed episodes into extra replay episodes.

Channels (``CFConfig.channel``; the config lives in the JAX-free :mod:`mjx_vcf.config.counterfactual`):

* ``verified``: action proposals -> :func:`verifier.verify` on forks -> only accepted rollouts
  enter replay (verified-CF, oracle-CF, geometric-CF differ only in the proposer).
* ``action-unverified``: the same proposals' rollouts enter replay whether or not the reward
  fired (the ablation that isolates what verification buys).
* ``goal``: a proposed corrective goal relabels the failed episode itself (reward recomputed by
  the sampler from the env's reward function), after the teleport gate only (VLM-CF).

Proposers that run here, inside the jitted training program: ``oracle`` (the task's scripted
controller run closed-loop from the fork: privileged state) and ``geometric`` (hand-designed
rules from the fork-step observation). VLM proposers run on host threads
(:mod:`mjx_vcf.host.vlm_channel`); their answers are written on device by
:mod:`mjx_vcf.channels.vlm_device` through the same rules as here (:func:`verified_output`,
:func:`relabel_output`, :func:`write`), so an accepted counterfactual enters the buffer one way
whoever proposed it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_vcf.channels import geometric, verifier
from mjx_vcf.config.counterfactual import CFConfig, VerifierConfig
from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import buffer, sampling


@struct.dataclass
class Round:
    """A finished episode round of one seed (leading axis N envs)."""

    episodes: buffer.EpisodeBatch  # [N] T+1 obs/ag, T actions
    snapshots: Any  # [N, T+1, ...] physics snapshots at every obs step
    success: jax.Array  # [N] final-step is_success
    slots: jax.Array  # [N] replay slots the episodes went to
    episode_ids: jax.Array  # [N]


def geometric_score(achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
    """Episode-level score in [0, 1] from geometry alone: the fraction of the initial
    achieved-to-desired distance the episode closed at its best (the stand-in for a VLM's
    trajectory score that the VLM-RB baseline mixes in)."""
    d = jnp.linalg.norm(achieved_goal - desired_goal, axis=-1)
    return jnp.clip(1.0 - jnp.min(d) / jnp.maximum(d[0], 1e-6), 0.0, 1.0)


def localise(task: str, episodes: buffer.EpisodeBatch) -> tuple[jax.Array, jax.Array]:
    """Geometric (t_fail [N] in 0..T, score [N]) of a batch of episodes."""
    loc = functools.partial(geometric.geometric_localise, task=task)
    t_fail = jax.vmap(loc)(episodes.obs, episodes.achieved_goal, episodes.desired_goal)
    score = jax.vmap(geometric_score)(episodes.achieved_goal, episodes.desired_goal)
    return t_fail, score


def pick_failed(rng: jax.Array, failed: jax.Array, k: int) -> jax.Array:
    """Indices of up to ``k`` of the ``failed`` [N] episodes in random order, padded with the
    others (which the caller marks invalid): the one selection rule of every channel, on device
    or on the host's VLM."""
    n = failed.shape[0]
    # Random order among failed episodes first; the rest sort last.
    key = jnp.where(failed, jax.random.uniform(rng, (n,)), 2.0)
    return jnp.argsort(key)[: min(k, n)]


def select_forks(
    rng: jax.Array, rnd: Round, t_fail: jax.Array, config: CFConfig, active: jax.Array
) -> tuple[verifier.Forks, jax.Array]:
    """Up to ``forks_per_round`` failed episodes, chosen at random; returns (forks, episode index)."""
    failed = (rnd.success < 0.5) & active
    idx = pick_failed(rng, failed, config.forks_per_round)
    k = idx.shape[0]
    step = (
        jnp.zeros((k,), jnp.int32)
        if config.fork_at == "start"
        else jnp.clip(t_fail[idx], 0, rnd.episodes.action.shape[1] - 1)
    )
    snapshot = jax.tree.map(lambda x: x[idx, step], rnd.snapshots)
    forks = verifier.Forks(
        snapshot=snapshot,
        observation=rnd.episodes.obs[idx, step],
        goal=rnd.episodes.desired_goal[idx],
        step=step,
        valid=failed[idx],
    )
    return forks, idx


@struct.dataclass
class Candidates:
    """One seed's verifier input for a round: best-of-P candidates for each selected fork."""

    forks: verifier.Forks  # [K]
    seqs: jax.Array  # [K, P, H, 4] open-loop actions, or the closed-loop policy's action noise
    closed_loop: jax.Array  # [K] bool: run the env's scripted controller (plus seqs as noise)


def verifies(config: CFConfig) -> bool:
    """Whether the channel rolls proposals out on device (not the 'goal' channel, not host VLMs)."""
    return config.on_device and config.channel != "goal"


def propose(env: Any, rng: jax.Array, forks: verifier.Forks, config: CFConfig) -> Candidates:
    """On-device proposals for ``forks`` (the oracle: the scripted controller closed loop; the
    geometric rules: an open-loop plan), each with its P-1 perturbed siblings."""
    vc = config.verifier
    k_noise, k_pert = jax.random.split(rng)
    k = forks.goal.shape[0]
    if config.proposer == "oracle":
        noise = verifier.policy_noise(k_noise, k, config.candidates, vc.horizon, config.perturbation)
        return Candidates(forks, noise, jnp.ones((k,), bool))
    if config.proposer == "geometric":
        plan = functools.partial(geometric.geometric_actions, task=env.name, horizon=vc.horizon)
        base = jax.vmap(plan)(forks.observation, forks.goal)
        seqs = verifier.perturb(base, config.candidates, k_pert, config.perturbation)
        return Candidates(forks, seqs, jnp.zeros((k,), bool))
    raise ValueError(f"proposer {config.proposer!r} does not run on device")


def verify_candidates(
    env: Any, candidates: Candidates, config: VerifierConfig, closed_loop: bool
) -> verifier.VerifyResult:
    """Roll one seed's candidates out; ``closed_loop`` (static): whether any fork may run the
    scripted controller (False keeps it out of the program)."""
    if not closed_loop:
        return verifier.verify(env, candidates.forks, candidates.seqs, config)
    from envs import scripted

    policy = scripted.scripted_policy(env.name)
    return verifier.verify_mixed(
        env, candidates.forks, candidates.seqs, candidates.closed_loop, policy, config
    )


@struct.dataclass
class ChannelOutput:
    """Counterfactual episodes a channel proposes to write, and which of them pass its gate."""

    episodes: buffer.EpisodeBatch  # [K] counterfactual episodes to write
    mask: jax.Array  # [K] which to write
    proposals: jax.Array  # () forks that got proposals
    accepted: jax.Array  # () forks whose proposal passed the gate (verifier or teleport)


def verified_output(config: CFConfig, forks: verifier.Forks, result: verifier.VerifyResult) -> ChannelOutput:
    """What a verified round writes: 'verified' writes only accepted rollouts; 'action-unverified'
    writes the rollout whatever happened (the best accepted candidate where there is one, else
    candidate 0)."""
    mask = result.any_accepted if config.channel == "verified" else forks.valid
    return ChannelOutput(result.episodes, mask, jnp.sum(forks.valid), jnp.sum(result.any_accepted))


def relabel_output(
    episodes: buffer.EpisodeBatch, goal: jax.Array, valid: jax.Array, teleport_rho: float
) -> ChannelOutput:
    """The 'goal' channel's write: each ``valid`` failed episode relabelled with its corrective
    ``goal`` [K, 3], kept only where the teleport gate passes (a goal within ``teleport_rho`` of
    the desired goal carries no corrective information)."""
    passes = verifier.teleport_gate(goal, episodes.desired_goal, teleport_rho) & valid
    return ChannelOutput(episodes.replace(desired_goal=goal), passes, jnp.sum(valid), jnp.sum(passes))


def write(
    replay: buffer.ReplayState, out: ChannelOutput, sampler: SamplerConfig
) -> tuple[buffer.ReplayState, jax.Array]:
    """Write a channel's gated episodes into the replay as counterfactual episodes (the sampler
    gives them their insertion priority); returns (replay, how many were written)."""
    replay, slots, _ = buffer.add(replay, out.episodes, out.mask, buffer.SOURCE_COUNTERFACTUAL)
    return sampling.on_insert(replay, slots, sampler), jnp.sum(out.mask)


def channel_candidates(
    env: Any, rng: jax.Array, rnd: Round, t_fail: jax.Array, config: CFConfig, active: jax.Array
) -> Candidates:
    """A verifying channel's candidates for one seed's finished round."""
    k_sel, k_prop = jax.random.split(rng)
    forks, _ = select_forks(k_sel, rnd, t_fail, config, active)
    return propose(env, k_prop, forks, config)


def goal_channel(
    rng: jax.Array, rnd: Round, t_fail: jax.Array, config: CFConfig, active: jax.Array
) -> ChannelOutput:
    """The unverified 'goal' channel: a corrective goal relabels the failed episode directly,
    after the teleport gate only."""
    k_sel, _ = jax.random.split(rng)
    forks, idx = select_forks(k_sel, rnd, t_fail, config, active)
    ag_t = rnd.episodes.achieved_goal[idx, forks.step]
    cfg = dataclasses.replace(geometric.DEFAULT_CONFIG, reach=config.goal_reach)
    goal = jax.vmap(lambda a, g: geometric.geometric_goal(a, g, cfg))(ag_t, forks.goal)
    failed_eps = jax.tree.map(lambda x: x[idx], rnd.episodes)
    return relabel_output(failed_eps, goal, forks.valid, config.verifier.teleport_rho)


def on_device_channel(
    env: Any, rng: jax.Array, rnd: Round, t_fail: jax.Array, config: CFConfig, active: jax.Array
) -> ChannelOutput:
    """The configured channel for one seed's finished round (on-device proposers only). The
    trainer runs the same three steps -- candidates, one verifier rollout, output -- with the
    rollout batched over every seed and every method of a packed program."""
    if config.channel == "goal":
        return goal_channel(rng, rnd, t_fail, config, active)
    cands = channel_candidates(env, rng, rnd, t_fail, config, active)
    result = verify_candidates(env, cands, config.verifier, config.proposer == "oracle")
    return verified_output(config, cands.forks, result)
