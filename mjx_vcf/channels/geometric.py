"""Geometric (non-VLM) failure localisation and counterfactual proposals, in pure JAX.

These are the paper's *geometric baseline* and the heuristic localiser its keyframe-agreement
metric compares against. They are written over arrays only (no host callbacks) so that
:mod:`mjx_vcf.channels.counterfactual` can ``jit``/``vmap`` them inside the training program on device (the
``geometric`` localizer and proposer); the host ``geometric`` provider
(:mod:`mjx_vcf.vlm.providers.local`) calls the same functions. ``task`` and ``config`` are static
(Python values), so each task compiles its own rule set::

    loc = jax.vmap(functools.partial(geometric_localise, task="FetchPush"))   # over episodes
    t_fail = loc(obs, achieved_goal, desired_goal)                             # [B] int32

Observation layout (gymnasium Fetch, object tasks, 25 dims): grip_pos 0:3, object_pos 3:6,
object_rel_pos 6:9, finger qpos 9:11, ...; Reach (10 dims): grip_pos 0:3, fingers 3:5, ...

**Localiser rules** (per task; ``t_best`` = the latest step at which the object was within 1 mm of
its closest approach to the goal; ``t_contact`` = the last step with gripper-object distance under
``contact_radius``; ``t_near`` = the gripper's closest approach to the object):

=================  ==========================================================================
Reach              latest closest approach of the gripper to the goal
Push               object never moved: ``t_near`` (approach missed);
                   else ``min(t_best, t_contact)`` (contact lost short of the goal, or the push
                   started going the wrong way / overshot)
Slide              object never moved: ``t_near``; else ``t_contact`` (the strike: once the puck
                   is released its flight is ballistic)
PickAndPlace       object lifted: ``min(t_best, t_grasp)`` with ``t_grasp`` the last lifted step
                   inside ``grasp_radius`` (dropped, or carried past); moved but never lifted:
                   the Push rule; never moved: ``t_near`` (grasp missed)
=================  ==========================================================================

**Action proposer**: an open-loop waypoint plan from the fork-step observation, turned into
actions by a kinematic follower (``pos += 0.6 * 0.05 * action`` per step, the measured tracking
of Fetch's mocap, each axis clipped to the waypoint's speed). Push: lift, go behind the object on the object->goal line, descend, push
through to the goal. Slide: lift, back off behind the puck, descend, strike along the line with a
speed growing with the distance to cover, stop. PickAndPlace: above the object with the fingers
open, descend, close, lift, carry to the goal. Reach: go to the goal. The plan ignores gripper lag
and contact dynamics; that is the point of a geometric baseline, and the verifier rejects what
fails.

**Goal proposer**: an intermediate goal ``reach`` metres from the fork-step achieved goal towards
the desired goal (the desired goal itself when closer), clipped to the workspace box.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from envs.tasks import ACTION_POS_SCALE, TASKS, WORKSPACE_HIGH, WORKSPACE_LOW


@dataclasses.dataclass(frozen=True)
class GeometricConfig:
    """Thresholds and plan geometry of the geometric rules (hashable: a static jit argument)."""

    contact_radius: float = 0.05
    """Gripper-object centre distance counted as contact (cube half-size 0.025 + finger + margin)."""
    grasp_radius: float = 0.03
    """Gripper-object centre distance counted as a grasp (PickAndPlace)."""
    moved_eps: float = 0.01
    """Object displacement (m) below which it "never moved"."""
    lift_eps: float = 0.01
    """Object height gain (m) above which it was lifted."""
    best_tol: float = 0.001
    """Distances within this of the minimum count as the closest approach (latest one wins)."""
    clearance: float = 0.08
    """Height above the object at which the gripper travels to the pre-push / strike point."""
    push_backoff: float = 0.06
    """Distance behind the object (along object->goal) where the push starts."""
    push_stop: float = 0.03
    """The push ends this far short of the goal (gripper centre behind the object centre)."""
    strike_backoff: float = 0.12
    """Distance behind the puck where the strike run-up starts."""
    strike_gain: float = 1.2
    """Strike speed (action units) per sqrt(metre) of distance the puck must slide."""
    lift_height: float = 0.10
    """PickAndPlace: approach / lift height above the object."""
    reach: float = 0.10
    """Goal proposer: how far (m) the intermediate goal lies from the fork-step achieved goal."""
    tol: float = 0.01
    """Waypoint reached when the kinematic estimate is this close (m)."""
    track_gain: float = 0.6
    """Fraction of the commanded 5 cm/step the gripper actually moves (measured on Fetch: ~0.6 at
    full speed), used by the open-loop position estimate."""


DEFAULT_CONFIG = GeometricConfig()


def _norm(x: jax.Array) -> jax.Array:
    return jnp.linalg.norm(x, axis=-1)


def _last_true(mask: jax.Array, default: jax.Array) -> jax.Array:
    n = mask.shape[0]
    last = n - 1 - jnp.argmax(mask[::-1])
    return jnp.where(jnp.any(mask), last, default).astype(jnp.int32)


def _latest_min(d: jax.Array, tol: float) -> jax.Array:
    return _last_true(d <= jnp.min(d) + tol, jnp.argmin(d))


def geometric_localise(
    obs: jax.Array,
    achieved_goal: jax.Array,
    desired_goal: jax.Array,
    task: str,
    config: GeometricConfig = DEFAULT_CONFIG,
) -> jax.Array:
    """The env step (int32 in 0..T) at which the episode's failure became inevitable.

    ``obs`` [T+1, obs_dim], ``achieved_goal`` [T+1, 3], ``desired_goal`` [3]; see the module
    docstring for the per-task rules.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}")
    c = config
    if task == "FetchReach":
        return _latest_min(_norm(obs[:, 0:3] - desired_goal), c.best_tol)
    obj = obs[:, 3:6]
    d_grip_obj = _norm(obs[:, 6:9])
    d_obj_goal = _norm(achieved_goal - desired_goal)
    moved = jnp.any(_norm(obj - obj[0]) > c.moved_eps)
    t_near = jnp.argmin(d_grip_obj).astype(jnp.int32)
    t_best = _latest_min(d_obj_goal, c.best_tol)
    t_contact = _last_true(d_grip_obj < c.contact_radius, t_near)
    push_rule = jnp.minimum(t_best, t_contact)
    if task == "FetchPush":
        moved_rule = push_rule
    elif task == "FetchSlide":
        moved_rule = t_contact
    else:  # FetchPickAndPlace
        lifted = obj[:, 2] - obj[0, 2] > c.lift_eps
        t_grasp = _last_true(lifted & (d_grip_obj < c.grasp_radius), t_best)
        moved_rule = jnp.where(jnp.any(lifted), jnp.minimum(t_best, t_grasp), push_rule)
    return jnp.where(moved, moved_rule, t_near).astype(jnp.int32)


def follow_waypoints(
    start: jax.Array,
    waypoints: jax.Array,
    gripper: jax.Array,
    speed: jax.Array,
    dwell: jax.Array,
    horizon: int,
    tol: float = DEFAULT_CONFIG.tol,
    gain: float = DEFAULT_CONFIG.track_gain,
) -> jax.Array:
    """Open-loop actions [horizon, 4] visiting ``waypoints`` [W, 3] from ``start`` [3].

    The gripper estimate moves by ``gain * 0.05 * action`` per step, each action axis clipped to
    ``speed[k]``, towards waypoint ``k``; once within ``tol`` it stays ``dwell[k]`` more steps,
    then moves on.
    The last waypoint is held. ``gripper[k]`` is the gripper command while heading to ``k``.
    """
    n = waypoints.shape[0]

    def step(
        carry: tuple[jax.Array, jax.Array, jax.Array], _: None
    ) -> tuple[tuple[jax.Array, jax.Array, jax.Array], jax.Array]:
        pos, k, wait = carry
        target = waypoints[k]
        v = speed[k]
        a = jnp.clip((target - pos) / (gain * ACTION_POS_SCALE), -v, v)
        pos = pos + gain * ACTION_POS_SCALE * a
        at = _norm(target - pos) < tol
        wait = jnp.where(at, wait - 1, wait)
        advance = at & (wait < 0) & (k < n - 1)
        k_next = jnp.where(advance, k + 1, k)
        wait = jnp.where(advance, dwell[jnp.minimum(k + 1, n - 1)], wait)
        action = jnp.concatenate([a, gripper[k][None]])
        return (pos, k_next, wait), action

    init = (start.astype(jnp.float32), jnp.int32(0), dwell[0].astype(jnp.int32))
    _, actions = jax.lax.scan(step, init, None, length=horizon)
    return jnp.clip(actions, -1.0, 1.0).astype(jnp.float32)


def _unit_xy(v: jax.Array) -> jax.Array:
    xy = v.at[2].set(0.0)
    n = _norm(xy)
    return jnp.where(n > 1e-6, xy / jnp.maximum(n, 1e-6), jnp.array([1.0, 0.0, 0.0], v.dtype))


def _plan(
    obs_t: jax.Array, desired_goal: jax.Array, task: str, c: GeometricConfig
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(waypoints [W,3], gripper [W], speed [W], dwell [W]) for one task."""
    grip = obs_t[0:3]
    g = desired_goal
    if task == "FetchReach":
        wp = jnp.stack([g, g])
        return wp, jnp.zeros(2), jnp.ones(2), jnp.array([0, 100])
    obj = obs_t[3:6]
    up = jnp.array([0.0, 0.0, 1.0])
    lift = jnp.array([grip[0], grip[1], jnp.maximum(grip[2], obj[2] + c.clearance)])
    if task == "FetchPickAndPlace":
        above = obj + c.lift_height * up
        wp = jnp.stack([lift, above, obj, obj, above, g, g])
        grip_cmd = jnp.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])
        return wp, grip_cmd, jnp.ones(7), jnp.array([0, 0, 1, 4, 0, 0, 100])
    u = _unit_xy(g - obj)
    closed = -jnp.ones(6)
    if task == "FetchPush":
        behind = obj - c.push_backoff * u
        through = g - c.push_stop * u
        through = through.at[2].set(obj[2])
        wp = jnp.stack([lift, behind + c.clearance * up, behind, through, through, through])
        return wp, closed, jnp.ones(6), jnp.array([0, 0, 1, 3, 0, 100])
    # FetchSlide: strike speed grows with the distance the puck must slide
    behind = obj - c.strike_backoff * u
    dist = _norm((g - obj).at[2].set(0.0))
    strike = jnp.clip(c.strike_gain * jnp.sqrt(dist), 0.3, 1.0)
    follow_through = obj + 0.05 * u
    wp = jnp.stack([lift, behind + c.clearance * up, behind, follow_through, follow_through, follow_through])
    speed = jnp.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.0]).at[3].set(strike)
    return wp, closed, speed, jnp.array([0, 0, 1, 0, 0, 100])


def geometric_actions(
    obs_t: jax.Array,
    desired_goal: jax.Array,
    task: str,
    horizon: int = 50,
    config: GeometricConfig = DEFAULT_CONFIG,
) -> jax.Array:
    """Hand-designed open-loop corrective actions [horizon, 4] from the fork-step observation."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}")
    wp, grip_cmd, speed, dwell = _plan(obs_t, desired_goal, task, config)
    return follow_waypoints(
        obs_t[0:3], wp, grip_cmd, speed.astype(jnp.float32), dwell, horizon, config.tol, config.track_gain
    )


def geometric_goal(
    achieved_goal_t: jax.Array,
    desired_goal: jax.Array,
    config: GeometricConfig = DEFAULT_CONFIG,
) -> jax.Array:
    """An intermediate goal ``config.reach`` m from the fork-step achieved goal towards the desired
    goal (the desired goal when it is closer), inside the workspace box."""
    d = desired_goal - achieved_goal_t
    n = _norm(d)
    step = jnp.minimum(n, config.reach)
    goal = achieved_goal_t + jnp.where(n > 1e-6, d / jnp.maximum(n, 1e-6), 0.0) * step
    return jnp.clip(goal, jnp.asarray(WORKSPACE_LOW), jnp.asarray(WORKSPACE_HIGH)).astype(jnp.float32)
