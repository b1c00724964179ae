"""Soft Actor-Critic (Haarnoja et al., 2018): losses and one jitted update step.

Pure functions over :class:`SACState`; inputs are already-normalised ``x = [obs, goal]`` vectors,
so the learner knows nothing about goals, HER or replay. The networks (:class:`SACNets`) carry only
shapes; every number of the update (learning rates, gamma, tau, the entropy target, ...) is data,
:class:`SACParams`, so learners that differ only in numbers run as one vmapped update.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mjx_vcf.config.train import SACConfig
from mjx_vcf.learner.networks import Actor, TwinCritic, sample_action


@struct.dataclass
class SACState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState


class SACNets(NamedTuple):
    """The networks of a learner: shapes only (hidden widths, action size)."""

    actor: Actor
    critic: TwinCritic
    action_size: int


@struct.dataclass
class SACParams:
    """The numbers of a SAC update as arrays (scalars per learner; a leading learner axis when
    vmapped). Built on the host from a :class:`SACConfig` (:meth:`of`): what the config computes
    in Python doubles (1 - tau, the clip bound) is computed there too, so a learner fed these
    arrays does the arithmetic of one that closed over the config's floats."""

    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array
    keep: jax.Array  # 1 - tau
    target_entropy: jax.Array
    init_alpha: jax.Array
    clip_target_q: jax.Array  # bool
    clip_low: jax.Array  # -1 / (1 - gamma)
    td_max: jax.Array  # bool: td_reduce == 'max'

    @classmethod
    def of(cls, config: SACConfig, action_size: int) -> SACParams:
        entropy = -float(action_size) if config.target_entropy is None else float(config.target_entropy)
        f32 = np.float32
        return cls(
            actor_lr=f32(config.actor_lr),
            critic_lr=f32(config.critic_lr),
            alpha_lr=f32(config.alpha_lr),
            gamma=f32(config.gamma),
            tau=f32(config.tau),
            keep=f32(1.0 - config.tau),
            target_entropy=f32(entropy),
            init_alpha=f32(config.init_alpha),
            clip_target_q=np.bool_(config.clip_target_q),
            clip_low=f32(-1.0 / (1.0 - config.gamma)),
            td_max=np.bool_(config.td_reduce == "max"),
        )


def _params(config: SACConfig | SACParams, nets: SACNets) -> SACParams:
    return SACParams.of(config, nets.action_size) if isinstance(config, SACConfig) else config


def adam(learning_rate: jax.Array) -> optax.GradientTransformation:
    """The optimiser of every SAC parameter set. Built inside the update from the learner's own
    rate (a traced value when vmapped); its state does not depend on the rate."""
    return optax.adam(learning_rate)


class Batch(NamedTuple):
    x: jax.Array  # [B, in] normalised obs+goal
    action: jax.Array  # [B, A]
    reward: jax.Array  # [B]
    next_x: jax.Array  # [B, in]
    weight: jax.Array  # [B] importance weights (1 for uniform replay)


def make_nets(config: SACConfig, action_size: int) -> SACNets:
    return SACNets(
        actor=Actor(tuple(config.hidden), action_size),
        critic=TwinCritic(tuple(config.hidden)),
        action_size=action_size,
    )


def init(
    nets: SACNets, rng: jax.Array, input_size: int, action_size: int, config: SACConfig | SACParams
) -> SACState:
    hp = _params(config, nets)
    k_actor, k_critic = jax.random.split(rng)
    x = jnp.zeros((1, input_size), jnp.float32)
    a = jnp.zeros((1, action_size), jnp.float32)
    actor_params = nets.actor.init(k_actor, x)
    critic_params = nets.critic.init(k_critic, x, a)
    log_alpha = jnp.log(jnp.asarray(hp.init_alpha, jnp.float32))
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        log_alpha=log_alpha,
        actor_opt=adam(hp.actor_lr).init(actor_params),
        critic_opt=adam(hp.critic_lr).init(critic_params),
        alpha_opt=adam(hp.alpha_lr).init(log_alpha),
    )


def policy_action(nets: SACNets, params: dict, x: jax.Array, rng: jax.Array | None) -> jax.Array:
    """Stochastic action when ``rng`` is given, else the deterministic tanh(mean)."""
    mean, log_std = nets.actor.apply(params, x)
    if rng is None:
        return jnp.tanh(mean)
    return sample_action(mean, log_std, rng)[0]


def critic_loss(
    critic_params: dict,
    nets: SACNets,
    state: SACState,
    batch: Batch,
    rng: jax.Array,
    hp: SACParams,
) -> tuple[jax.Array, dict]:
    alpha = jnp.exp(state.log_alpha)
    mean, log_std = nets.actor.apply(state.actor_params, batch.next_x)
    next_action, next_logp = sample_action(mean, log_std, rng)
    next_q = nets.critic.apply(state.target_critic_params, batch.next_x, next_action)  # [2, B]
    next_v = jnp.min(next_q, axis=0) - alpha * next_logp
    # Fetch never terminates (time-limit truncation only), so every transition bootstraps.
    target = batch.reward + hp.gamma * next_v
    target = jnp.where(hp.clip_target_q, jnp.clip(target, hp.clip_low, 0.0), target)
    target = jax.lax.stop_gradient(target)
    q = nets.critic.apply(critic_params, batch.x, batch.action)  # [2, B]
    td = q - target[None]
    loss = 0.5 * jnp.mean(batch.weight[None] * jnp.square(td), axis=1).sum()
    return loss, {"td": td, "q": q}


def actor_loss(
    actor_params: dict, nets: SACNets, state: SACState, critic_params: dict, batch: Batch, rng: jax.Array
) -> tuple[jax.Array, jax.Array]:
    alpha = jnp.exp(state.log_alpha)
    mean, log_std = nets.actor.apply(actor_params, batch.x)
    action, logp = sample_action(mean, log_std, rng)
    q = jnp.min(nets.critic.apply(critic_params, batch.x, action), axis=0)
    return jnp.mean(alpha * logp - q), logp


def alpha_loss(log_alpha: jax.Array, logp: jax.Array, target_entropy: jax.Array) -> jax.Array:
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + target_entropy))


def update(
    nets: SACNets, state: SACState, batch: Batch, rng: jax.Array, config: SACConfig | SACParams
) -> tuple[SACState, dict, jax.Array]:
    """One gradient step on critic, actor and alpha, then Polyak averaging of the target critic.

    Returns ``(state, metrics, td_abs [B])``; ``td_abs`` (reduced over the twin critics by
    ``config.td_reduce``) is what prioritised replay turns into new priorities.
    """
    hp = _params(config, nets)
    k_critic, k_actor = jax.random.split(rng)
    (c_loss, aux), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic_params, nets, state, batch, k_critic, hp
    )
    c_updates, critic_opt = adam(hp.critic_lr).update(c_grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_updates)

    (a_loss, logp), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
        state.actor_params, nets, state, critic_params, batch, k_actor
    )
    a_updates, actor_opt = adam(hp.actor_lr).update(a_grads, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, a_updates)

    al_loss, al_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, logp, hp.target_entropy)
    al_update, alpha_opt = adam(hp.alpha_lr).update(al_grad, state.alpha_opt, state.log_alpha)
    log_alpha = optax.apply_updates(state.log_alpha, al_update)

    target = jax.tree.map(lambda t, p: hp.keep * t + hp.tau * p, state.target_critic_params, critic_params)
    td_abs = jnp.abs(aux["td"])
    td_abs = jnp.where(hp.td_max, jnp.max(td_abs, axis=0), jnp.mean(td_abs, axis=0))
    metrics = {
        "critic_loss": c_loss,
        "actor_loss": a_loss,
        "alpha_loss": al_loss,
        "alpha": jnp.exp(log_alpha),
        "q_mean": jnp.mean(aux["q"]),
        "entropy": -jnp.mean(logp),
        "td_abs_mean": jnp.mean(td_abs),
    }
    new = SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=target,
        log_alpha=log_alpha,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        alpha_opt=alpha_opt,
    )
    return new, metrics, td_abs
