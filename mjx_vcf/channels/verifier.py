"""The batched verifier: roll many proposed action sequences out in parallel on forked states.

A *fork* is a failed episode's physics at its localised failure step (or its start), kept on
device with the episode's desired goal. :func:`verify` rolls every candidate of every fork out
with the env's own ``step`` — unmodified dynamics, reward and 0.05 m threshold — in one vmapped
computation, and accepts a candidate only if the env's sparse reward fires. Accepted rollouts come
back as replay episodes (desired goal = the original goal), so HER and the samplers treat them
like any episode. Rejected proposals cost only their rollout.

Two kinds of proposer feed it:

* open-loop action sequences ``[forks, P, n, 4]`` (VLM ACTION answers, the geometric-rules
  baseline), padded to the rollout horizon by :func:`pad_proposals`;
* closed-loop controllers (the privileged oracle: a scripted controller run from the fork), via
  :func:`verify_policy`; the actions it took are recorded, so replaying them through :func:`verify`
  gives the same rollout.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_vcf.config.counterfactual import PAD_RULES, VerifierConfig
from mjx_vcf.learner.replay.buffer import EpisodeBatch


@struct.dataclass
class Forks:
    """E fork points (leading axis E)."""

    snapshot: Any  # env.snapshot(...) per fork
    observation: jax.Array  # [E, obs] the observation recorded at the fork step
    goal: jax.Array  # [E, 3] the original episode's desired goal
    step: jax.Array  # [E] int32 fork step within the original episode
    valid: jax.Array  # [E] bool (padding rows are False and never accepted)


@struct.dataclass
class VerifyResult:
    accepted: jax.Array  # [E, P] bool
    first_success: jax.Array  # [E, P] int32, first step (1-based env step) the reward fired, -1 never
    final_distance: jax.Array  # [E, P] achieved-goal to goal distance after the last step
    min_distance: jax.Array  # [E, P]
    actions: jax.Array  # [E, P, H, 4] the actions rolled out (padded / recorded)
    best: jax.Array  # [E] int32 index of the best accepted candidate, -1 when none
    episodes: EpisodeBatch  # [E] the best candidate's rollout (arbitrary where best == -1)
    rewards: jax.Array  # [E, H] env rewards of that rollout

    @property
    def any_accepted(self) -> jax.Array:
        return self.best >= 0


def pad_proposals(
    actions: jax.Array, lengths: jax.Array | None, horizon: int, rule: str = "hold"
) -> jax.Array:
    """Bring ``actions [..., n, 4]`` (valid up to ``lengths [...]``, all n when None) to
    ``[..., horizon, 4]`` by ``rule`` (see VerifierConfig.pad_rule); longer ones are cut."""
    if rule not in PAD_RULES:
        raise ValueError(f"unknown pad rule {rule!r}; valid: {', '.join(PAD_RULES)}")
    n = actions.shape[-2]
    if n >= horizon:
        actions = actions[..., :horizon, :]
        n = horizon
    else:
        actions = jnp.concatenate(
            [actions, jnp.zeros((*actions.shape[:-2], horizon - n, 4), actions.dtype)], axis=-2
        )
    if lengths is None:
        lengths = jnp.full(actions.shape[:-2], n, jnp.int32)
    lengths = jnp.clip(lengths, 0, horizon)
    t = jnp.arange(horizon)
    inside = t[None] < lengths[..., None] if lengths.ndim else t < lengths
    inside = jnp.broadcast_to(inside, actions.shape[:-1])
    if rule == "hold":
        last_index = jnp.maximum(lengths - 1, 0)
        last_gripper = jnp.take_along_axis(actions[..., 3], last_index[..., None], axis=-1)
        last_gripper = jnp.where(lengths[..., None] > 0, last_gripper, 0.0)
        filler = jnp.concatenate(
            [
                jnp.zeros((*actions.shape[:-1], 3), actions.dtype),
                jnp.broadcast_to(last_gripper[..., None], (*actions.shape[:-1], 1)),
            ],
            axis=-1,
        )
    else:
        filler = jnp.zeros_like(actions)
    return jnp.where(inside[..., None], jnp.clip(actions, -1.0, 1.0), filler)


def _rollout(env: Any, state: Any, actor: Callable, carry: Any, horizon: int):
    """Scan ``actor(obs, t, carry) -> (action, carry)`` for ``horizon`` env steps."""

    def body(c, t):
        s, ac = c
        action, ac = actor(s.obs, t, ac)
        s = env.step(s, action)
        out = (action, s.obs["observation"], s.obs["achieved_goal"], s.reward, s.info["is_success"])
        return (s, ac), out

    (final, _), (actions, obs, ag, rewards, success) = jax.lax.scan(body, (state, carry), jnp.arange(horizon))
    return final, actions, obs, ag, rewards, success


def _results(forks: Forks, start: Any, actions, obs, ag, rewards, config: VerifierConfig) -> VerifyResult:
    """Summarise rollouts [E, P, H, ...] into acceptance flags and the best accepted episode."""
    fired = rewards > -0.5  # sparse reward: 0 when d <= threshold, -1 otherwise
    horizon = config.horizon
    first = jnp.where(jnp.any(fired, axis=-1), jnp.argmax(fired, axis=-1) + 1, -1).astype(jnp.int32)
    dist = jnp.linalg.norm(ag - forks.goal[:, None, None, :], axis=-1)  # [E, P, H]
    accepted = (fired[..., -1] if config.accept == "final" else jnp.any(fired, axis=-1)) & forks.valid[
        :, None
    ]
    # Best accepted: earliest success, ties broken by the smaller final distance.
    key = jnp.where(accepted, first.astype(jnp.float32) + dist[..., -1], jnp.inf)
    best = jnp.where(jnp.any(accepted, axis=-1), jnp.argmin(key, axis=-1), -1).astype(jnp.int32)
    pick = jnp.maximum(best, 0)

    def choose(x):  # [E, P, ...] -> [E, ...]
        return jnp.take_along_axis(x, pick.reshape(-1, *([1] * (x.ndim - 1))), axis=1)[:, 0]

    obs0 = start.obs["observation"]  # [E, obs]
    ag0 = start.obs["achieved_goal"]
    episodes = EpisodeBatch(
        obs=jnp.concatenate([obs0[:, None], choose(obs)], axis=1),
        achieved_goal=jnp.concatenate([ag0[:, None], choose(ag)], axis=1),
        desired_goal=forks.goal,
        action=choose(actions),
    )
    assert episodes.action.shape[1] == horizon
    return VerifyResult(
        accepted=accepted,
        first_success=first,
        final_distance=dist[..., -1],
        min_distance=jnp.min(dist, axis=-1),
        actions=actions,
        best=best,
        episodes=episodes,
        rewards=choose(rewards),
    )


def forks_of(env: Any, states: Any, valid: jax.Array | None = None) -> Forks:
    """Forks at the current step of a batch of live env States ([E]), keeping their goals."""
    e = states.step_count.shape[0]
    return Forks(
        snapshot=jax.vmap(env.snapshot)(states),
        observation=states.obs["observation"],
        goal=states.obs["desired_goal"],
        step=states.step_count.astype(jnp.int32),
        valid=jnp.ones((e,), bool) if valid is None else valid,
    )


def fork_states(env: Any, forks: Forks) -> Any:
    """Env States at the fork points ([E])."""
    return jax.vmap(env.fork)(forks.snapshot, forks.goal, forks.step, forks.observation)


def _verify_rollouts(
    env: Any,
    forks: Forks,
    seqs: jax.Array,
    config: VerifierConfig,
    policy: Any = None,
    closed_loop: jax.Array | None = None,
) -> VerifyResult:
    """Roll ``seqs [E, P, H, 4]`` out from ``forks``, all E x P candidates in one vmapped program.

    Without ``policy`` the candidates are open-loop action sequences. With one, fork ``e`` runs
    closed loop where ``closed_loop[e]`` (the policy's action plus ``seqs`` as action noise,
    clipped to the box) and open loop elsewhere, so candidates of both kinds share one rollout."""
    e, _, h, _ = seqs.shape
    start = fork_states(env, forks)
    if policy is None:

        def actor(obs, t, seq):
            return seq[t], seq

        def per_fork(s, seq_p, closed):
            return jax.vmap(lambda q: _rollout(env, s, actor, q, h))(seq_p)
    else:

        def actor(obs, t, c):
            pc, seq, closed = c
            action, pc = policy.act(obs, pc)
            return jnp.where(closed, jnp.clip(action + seq[t], -1.0, 1.0), seq[t]), (pc, seq, closed)

        def per_fork(s, seq_p, closed):
            return jax.vmap(lambda q: _rollout(env, s, actor, (policy.init(s.obs), q, closed), h))(seq_p)

    closed = jnp.ones((e,), bool) if closed_loop is None else closed_loop
    _, actions, obs, ag, rewards, _ = jax.vmap(per_fork)(start, seqs, closed)
    return _results(forks, start, actions, obs, ag, rewards, config)


def verify(
    env: Any, forks: Forks, proposals: jax.Array, config: VerifierConfig = VerifierConfig()
) -> VerifyResult:
    """Roll ``proposals [E, P, H, 4]`` (already padded to ``config.horizon``) out from ``forks``.

    All E x P candidates run in one vmapped program. Jit it with ``env`` and ``config`` static
    (e.g. ``jax.jit(functools.partial(verify, env, config=cfg))``).
    """
    if proposals.shape[2] != config.horizon:
        raise ValueError(
            f"proposals have {proposals.shape[2]} steps; pad them to the verifier horizon {config.horizon} (pad_proposals)"
        )
    return _verify_rollouts(env, forks, proposals, config)


def policy_noise(rng: jax.Array, forks: int, candidates: int, horizon: int, scale: float) -> jax.Array:
    """``[E, P, H, 4]`` Gaussian action noise of std ``scale`` for closed-loop best-of-P, zero for
    candidate 0 (the noise-free policy)."""
    noise = scale * jax.random.normal(rng, (forks, candidates, horizon, 4))
    return noise.at[:, 0].set(0.0)


def verify_policy(
    env: Any,
    forks: Forks,
    policy: Any,
    candidates: int,
    rng: jax.Array,
    noise_scale: float = 0.0,
    config: VerifierConfig = VerifierConfig(),
) -> VerifyResult:
    """Closed-loop proposer: run ``policy`` (``init(obs) -> carry``, ``act(obs, carry) ->
    (action, carry)``, e.g. a scripted controller) from every fork, ``candidates`` times, the
    first candidate noise-free and the others with Gaussian action noise of ``noise_scale``
    (best-of-P); the actions taken are recorded in the result."""
    noise = policy_noise(rng, forks.goal.shape[0], candidates, config.horizon, noise_scale)
    return _verify_rollouts(env, forks, noise, config, policy)


def verify_mixed(
    env: Any, forks: Forks, seqs: jax.Array, closed_loop: jax.Array, policy: Any, config: VerifierConfig
) -> VerifyResult:
    """Open-loop and closed-loop candidates in ONE rollout (a packed training program verifies
    the oracle's and the geometric proposer's candidates together): fork ``e`` runs ``policy``
    plus ``seqs[e]`` as noise where ``closed_loop[e]``, else ``seqs[e]`` as actions. Each
    candidate's result equals :func:`verify_policy`'s or :func:`verify`'s for it."""
    return _verify_rollouts(env, forks, seqs, config, policy, closed_loop)


def teleport_gate(proposed_goal: jax.Array, desired_goal: jax.Array, rho: float) -> jax.Array:
    """True where a position-emitting answer passes: farther than ``rho`` from the desired goal
    (an answer that copies the goal it was shown carries no corrective information)."""
    return jnp.linalg.norm(proposed_goal - desired_goal, axis=-1) >= rho


def perturb(actions: jax.Array, candidates: int, rng: jax.Array, scale: float) -> jax.Array:
    """Best-of-P from one proposal ``[E, H, 4]``: ``[E, P, H, 4]`` with candidate 0 unchanged and
    the rest perturbed by Gaussian noise of std ``scale`` (clipped to the action box)."""
    noise = scale * jax.random.normal(rng, (actions.shape[0], candidates, *actions.shape[1:]))
    noise = noise.at[:, 0].set(0.0)
    return jnp.clip(actions[:, None] + noise, -1.0, 1.0)
