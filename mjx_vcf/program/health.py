"""Non-finite values in training: found on device, reported on the host.

The training program records, per vector step and seed, which sources (:data:`HEALTH_SOURCES`)
are non-finite (:func:`nonfinite`) and reduces a round to the first env step each went bad
(:func:`first_nonfinite`). The host loop checks every chunk before it logs or saves anything
(:func:`check_health`, :func:`check_finite`) and stops with :class:`TrainingDiverged`, which names
the earliest source, the step and the seeds, so the last checkpoint stays a good one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class TrainingDiverged(RuntimeError):
    """A non-finite value appeared; the message names where. The last checkpoint is kept."""


HEALTH_SOURCES = ("observation", "reward", "critic_loss", "actor_loss", "alpha_loss")
"""Where non-finite values are looked for at every vector step, upstream first (a NaN observation
becomes a NaN reward and loss later, so the earliest step and the first source name the cause)."""


def rows_bad(x: jax.Array) -> jax.Array:
    """``[S]``: whether each seed's part of ``x`` (seed axis first) holds a NaN or inf."""
    return ~jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=-1)


def nonfinite(obs: dict, metrics: dict) -> dict[str, jax.Array]:
    """Per seed ``[S]`` bool: which sources are non-finite at this vector step."""
    bad = {"observation": rows_bad(obs["observation"]) | rows_bad(obs["achieved_goal"])}
    bad["observation"] = bad["observation"] | rows_bad(obs["desired_goal"])
    bad["reward"] = ~jnp.isfinite(metrics["reward_mean"])
    for name in HEALTH_SOURCES[2:]:
        bad[name] = ~jnp.isfinite(metrics[name])
    return bad


def first_nonfinite(bad: dict, final_obs: dict, start: jax.Array, n_envs: int) -> dict[str, jax.Array]:
    """``bad [T, S]`` (``T``: the round's vector steps) -> per seed the env step (counted after
    the vector step) at which each source was first non-finite in the round, -1 if never; the
    round's final observations count as its last step."""
    horizon = bad["observation"].shape[0]
    ends = start + n_envs * (jnp.arange(horizon, dtype=jnp.int32) + 1)
    final = rows_bad(final_obs["observation"]) | rows_bad(final_obs["achieved_goal"])
    bad = {**bad, "observation": bad["observation"].at[-1].set(bad["observation"][-1] | final)}
    return {k: jnp.where(jnp.any(b, axis=0), ends[jnp.argmax(b, axis=0)], -1) for k, b in bad.items()}


def check_health(health: dict[str, np.ndarray], seeds: tuple[int, ...], kept: str, where: str = "") -> None:
    """Raise TrainingDiverged naming the earliest non-finite source of a chunk (``health``:
    ``[rounds, S]`` first-step arrays from the training program; ``where`` prefixes the message,
    e.g. the method of a packed run)."""
    overflow = np.asarray(health.get("physics_overflow", 0))
    if np.any(overflow > 0):
        raise TrainingDiverged(
            f"{where}the warp physics overflowed its shared contact/constraint buffers in a training "
            f"round (MuJoCo Warp drops contacts then, so the physics is not trustworthy); training "
            f"stopped before saving, {kept}"
        )
    found = []
    for order, source in enumerate(HEALTH_SOURCES):
        first = np.asarray(health[source])
        if np.any(first >= 0):
            step = int(first[first >= 0].min())
            hit = [seeds[i] for i in np.nonzero(np.any(first == step, axis=0))[0]]
            found.append((step, order, source, hit))
    if not found:
        return
    found.sort()
    step, _, source, hit = found[0]
    also = [f"{s} (step {t})" for t, _, s, _ in found[1:]]
    raise TrainingDiverged(
        f"{where}non-finite {source} at env step {step} (seed{'s' if len(hit) > 1 else ''} "
        f"{', '.join(map(str, hit))}){'; also non-finite: ' + ', '.join(also) if also else ''}; "
        f"training stopped before saving, {kept}"
    )


def check_finite(metrics: dict[str, np.ndarray], env_steps: int) -> None:
    """Raise TrainingDiverged if any of a chunk's logged metrics is non-finite."""
    for name, value in metrics.items():
        arr = np.asarray(value, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise TrainingDiverged(
                f"non-finite {name} in the training round ending at env step {env_steps} "
                f"(values {arr.ravel()[:6]}); the last checkpoint is kept"
            )
