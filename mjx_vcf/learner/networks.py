"""Actor and twin-critic networks (flax.linen): 2x256 ReLU MLPs, tanh-Gaussian actor."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class Actor(nn.Module):
    """Gaussian policy head; squashing by tanh happens in :func:`sample_action`."""

    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_size)(x)
        mean, log_std = jnp.split(out, 2, axis=-1)
        # Smoothly bounded log-std (as in CleanRL/Brax SAC) rather than a hard clip, so the
        # gradient never dies at the bound.
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
        return mean, log_std


class TwinCritic(nn.Module):
    """Two independent Q networks evaluated as one vmapped module (one batched matmul each layer)."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array, action: jax.Array) -> jax.Array:
        q = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )(self.hidden, 1)
        return q(jnp.concatenate([x, action], axis=-1))[..., 0]  # [2, B]


def sample_action(mean: jax.Array, log_std: jax.Array, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised tanh-Gaussian sample and its log-probability (with the tanh Jacobian)."""
    std = jnp.exp(log_std)
    eps = jax.random.normal(rng, mean.shape, mean.dtype)
    pre = mean + std * eps
    action = jnp.tanh(pre)
    log_prob = -0.5 * (eps**2 + 2.0 * log_std + jnp.log(2.0 * jnp.pi))
    # log(1 - tanh(x)^2) written stably: 2 * (log 2 - x - softplus(-2x)).
    log_prob = log_prob - 2.0 * (jnp.log(2.0) - pre - jax.nn.softplus(-2.0 * pre))
    return action, jnp.sum(log_prob, axis=-1)
