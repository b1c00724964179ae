"""Soft Actor-Critic (Haarnoja et al., 2018): losses and one jitted update step.

Pure functions over :class:`SACState`; inputs are already-normalised ``x = [obs, goal]`` vectors,
so the learner knows nothing about goals, HER or replay.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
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
    actor: Actor
    critic: TwinCritic
    actor_tx: optax.GradientTransformation
    critic_tx: optax.GradientTransformation
    alpha_tx: optax.GradientTransformation
    target_entropy: float


class Batch(NamedTuple):
    x: jax.Array  # [B, in] normalised obs+goal
    action: jax.Array  # [B, A]
    reward: jax.Array  # [B]
    next_x: jax.Array  # [B, in]
    weight: jax.Array  # [B] importance weights (1 for uniform replay)


def make_nets(config: SACConfig, action_size: int) -> SACNets:
    target_entropy = -float(action_size) if config.target_entropy is None else float(config.target_entropy)
    return SACNets(
        actor=Actor(tuple(config.hidden), action_size),
        critic=TwinCritic(tuple(config.hidden)),
        actor_tx=optax.adam(config.actor_lr),
        critic_tx=optax.adam(config.critic_lr),
        alpha_tx=optax.adam(config.alpha_lr),
        target_entropy=target_entropy,
    )


def init(nets: SACNets, rng: jax.Array, input_size: int, action_size: int, config: SACConfig) -> SACState:
    k_actor, k_critic = jax.random.split(rng)
    x = jnp.zeros((1, input_size), jnp.float32)
    a = jnp.zeros((1, action_size), jnp.float32)
    actor_params = nets.actor.init(k_actor, x)
    critic_params = nets.critic.init(k_critic, x, a)
    log_alpha = jnp.log(jnp.float32(config.init_alpha))
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        log_alpha=log_alpha,
        actor_opt=nets.actor_tx.init(actor_params),
        critic_opt=nets.critic_tx.init(critic_params),
        alpha_opt=nets.alpha_tx.init(log_alpha),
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
    config: SACConfig,
) -> tuple[jax.Array, dict]:
    alpha = jnp.exp(state.log_alpha)
    mean, log_std = nets.actor.apply(state.actor_params, batch.next_x)
    next_action, next_logp = sample_action(mean, log_std, rng)
    next_q = nets.critic.apply(state.target_critic_params, batch.next_x, next_action)  # [2, B]
    next_v = jnp.min(next_q, axis=0) - alpha * next_logp
    # Fetch never terminates (time-limit truncation only), so every transition bootstraps.
    target = batch.reward + config.gamma * next_v
    if config.clip_target_q:
        target = jnp.clip(target, -1.0 / (1.0 - config.gamma), 0.0)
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


def alpha_loss(log_alpha: jax.Array, logp: jax.Array, target_entropy: float) -> jax.Array:
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + target_entropy))


def update(
    nets: SACNets, state: SACState, batch: Batch, rng: jax.Array, config: SACConfig
) -> tuple[SACState, dict, jax.Array]:
    """One gradient step on critic, actor and alpha, then Polyak averaging of the target critic.

    Returns ``(state, metrics, td_abs [B])``; ``td_abs`` (reduced over the twin critics by
    ``config.td_reduce``) is what prioritised replay turns into new priorities.
    """
    k_critic, k_actor = jax.random.split(rng)
    (c_loss, aux), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic_params, nets, state, batch, k_critic, config
    )
    c_updates, critic_opt = nets.critic_tx.update(c_grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_updates)

    (a_loss, logp), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
        state.actor_params, nets, state, critic_params, batch, k_actor
    )
    a_updates, actor_opt = nets.actor_tx.update(a_grads, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, a_updates)

    al_loss, al_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, logp, nets.target_entropy)
    al_update, alpha_opt = nets.alpha_tx.update(al_grad, state.alpha_opt, state.log_alpha)
    log_alpha = optax.apply_updates(state.log_alpha, al_update)

    target = jax.tree.map(
        lambda t, p: (1.0 - config.tau) * t + config.tau * p, state.target_critic_params, critic_params
    )
    td_abs = jnp.abs(aux["td"])
    td_abs = jnp.mean(td_abs, axis=0) if config.td_reduce == "mean" else jnp.max(td_abs, axis=0)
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
