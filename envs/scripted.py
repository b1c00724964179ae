"""Scripted closed-loop controllers for the four Fetch tasks (the privileged "oracle" proposer).

Each controller is a pure JAX function of the observation dict plus a small carried pytree (the
phase of a finite-state machine and a step timer), so it jits, vmaps and runs inside
``jax.lax.scan`` next to the env step, i.e. inside a jitted training program::

    policy = scripted_policy("FetchPush")
    carry = policy.init(state.obs)
    action, carry = policy.act(state.obs, carry)

:func:`rollout` scans a policy through an env; :class:`GymnasiumController` runs the very same
jitted ``act`` on the numpy observations of a gymnasium-robotics env (that is how
``mjx_vcf/experiments/parity/suite.py`` compares success rates without writing the controller twice).

Controllers only read what the policy could see (the observation dict; layout of
``FetchEnv.observe``), never the physics state. Positions are targets for the grip site: with
``a = (target - grip_pos) / 0.05`` gymnasium puts the mocap exactly where the gripper body would
be with the site on target, so every controller is "move the site towards a target point, capped
at a per-step distance". Every constant below was tuned on FetchPush/PickAndPlace/Slide rollouts in
the ``mujoco`` backend; docs/PARITY.md reports the resulting success rates in gymnasium and in our env.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.tasks import ACTION_POS_SCALE, TASKS

Obs = dict[str, jax.Array]
Carry = dict[str, jax.Array]

# Env step of every Fetch task (20 substeps x 0.002 s); obs velocities are per env step.
DT = 0.04

# Block/puck geometry seen from the grip site (finger boxes are 0.0135 m half-wide, the block
# 0.025 m half-wide, the puck 0.025 m in radius): grip-site-to-object-centre distance in contact.
CONTACT_DIST = 0.04
# A low grip whose straight path passes closer than this to the object centre lifts first.
TRAVEL_CLEARANCE = 0.07


class ObsView(NamedTuple):
    """Named slices of the flat observation (``FetchEnv.observe`` / gymnasium ``_get_obs``)."""

    grip_pos: jax.Array  # [3]
    object_pos: jax.Array  # [3] (zeros for Reach)
    gripper_state: jax.Array  # [2] finger joint positions
    object_vel: jax.Array  # [3] object displacement per env step, world frame (not relative)
    grip_vel: jax.Array  # [3] grip displacement per env step
    goal: jax.Array  # [3]


def parse_obs(obs: Obs) -> ObsView:
    """Split the observation by its gymnasium layout (25 entries with an object, 10 without)."""
    o = obs["observation"]
    goal = obs["desired_goal"]
    if o.shape[-1] == 25:
        grip_vel = o[..., 20:23]
        # obs[14:17] is the object's velocity relative to the grip (gymnasium subtracts it).
        return ObsView(o[..., 0:3], o[..., 3:6], o[..., 9:11], o[..., 14:17] + grip_vel, grip_vel, goal)
    zeros = jnp.zeros_like(o[..., 0:3])
    return ObsView(o[..., 0:3], zeros, o[..., 3:5], zeros, o[..., 5:8], goal)


@dataclasses.dataclass(frozen=True)
class ScriptedPolicy:
    """A controller as two pure functions. ``init(obs)`` and ``act(obs, carry)`` are unbatched;
    vmap them for batches (``carry`` is a dict of scalars, so it vmaps like the obs)."""

    task: str
    init: Callable[[Obs], Carry]
    act: Callable[[Obs, Carry], tuple[jax.Array, Carry]]


# --------------------------------------------------------------------------------------------
# small geometric helpers
# --------------------------------------------------------------------------------------------


def move_toward(grip_pos: jax.Array, target: jax.Array, max_step: float) -> jax.Array:
    """Action [3] that moves the grip site to ``target``, capped at ``max_step`` m per step.

    The cap is on the Euclidean norm (keeps the direction), and the result lies in [-1, 1].
    """
    delta = target - grip_pos
    norm = jnp.linalg.norm(delta)
    delta = delta * jnp.minimum(1.0, max_step / jnp.maximum(norm, 1e-9))
    return jnp.clip(delta / ACTION_POS_SCALE, -1.0, 1.0)


def _unit_xy(v: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(unit vector [2], length) of the xy part of ``v``; a zero vector stays (1, 0)."""
    n = jnp.linalg.norm(v[:2])
    u = jnp.where(n > 1e-6, v[:2] / jnp.maximum(n, 1e-6), jnp.array([1.0, 0.0], v.dtype))
    return u, n


def _with_z(xy: jax.Array, z: jax.Array) -> jax.Array:
    return jnp.concatenate([xy, jnp.reshape(z, (1,))])


def _action(xyz: jax.Array, gripper: jax.Array | float) -> jax.Array:
    return jnp.concatenate([xyz, jnp.reshape(jnp.asarray(gripper, xyz.dtype), (1,))]).astype(jnp.float32)


def _select(phase: jax.Array, options: list[jax.Array]) -> jax.Array:
    """``options[phase]`` for a traced integer phase (all options are computed; cheap here)."""
    return jnp.stack(options)[phase]


def _init_carry(obs: Obs) -> Carry:
    del obs
    return {"phase": jnp.int32(0), "timer": jnp.int32(0)}


def _advance(carry: Carry, phase: jax.Array) -> Carry:
    """New carry: the timer counts steps spent in the current phase (reset on a change)."""
    phase = phase.astype(jnp.int32)
    timer = jnp.where(phase == carry["phase"], carry["timer"] + 1, 0).astype(jnp.int32)
    return {"phase": phase, "timer": timer}


def _segment_distance(a: jax.Array, b: jax.Array, p: jax.Array) -> jax.Array:
    """Distance from point ``p`` to the segment ``a``-``b`` (all xy)."""
    ab = b - a
    t = jnp.clip(jnp.dot(p - a, ab) / jnp.maximum(jnp.dot(ab, ab), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(a + t * ab - p)


def _travel(view: ObsView, dest_xy: jax.Array, hover: float) -> jax.Array:
    """Target for getting to ``dest_xy`` at hover height without sweeping the object off.

    A low grip whose straight xy path passes near the object first rises in place; once above
    ``0.6 * hover`` over the object it flies straight to the destination at hover height.
    """
    low = view.grip_pos[2] < view.object_pos[2] + 0.6 * hover
    blocked = _segment_distance(view.grip_pos[:2], dest_xy, view.object_pos[:2]) < TRAVEL_CLEARANCE
    hover_z = view.object_pos[2] + hover
    return jnp.where(low & blocked, _with_z(view.grip_pos[:2], hover_z), _with_z(dest_xy, hover_z))


# --------------------------------------------------------------------------------------------
# Reach
# --------------------------------------------------------------------------------------------


def _reach_act(obs: Obs, carry: Carry) -> tuple[jax.Array, Carry]:
    """Straight to the goal (one step moves at most 0.05 m, so this is a saturated P-controller)."""
    v = parse_obs(obs)
    return _action(move_toward(v.grip_pos, v.goal, ACTION_POS_SCALE), 0.0), carry


# --------------------------------------------------------------------------------------------
# Push
# --------------------------------------------------------------------------------------------

PUSH_BACKOFF = 0.06  # approach point behind the block, along the block-to-goal line
PUSH_HOVER = 0.05  # travel height above the block centre while repositioning
PUSH_LEAD = 0.03  # how far ahead of the contact point the push target sits (sets the speed)
PUSH_LATERAL_ABORT = 0.02  # re-approach once the grip is this far off the push line
PUSH_DONE = 0.015  # stop pushing once the block is this close to the goal

_APPROACH, _DESCEND, _PUSH = 0, 1, 2


def _push_act(obs: Obs, carry: Carry) -> tuple[jax.Array, Carry]:
    """Approach behind the block (from above), descend, push along the block-to-goal line.

    The push target is a point on the goal-to-block line, ``PUSH_LEAD`` ahead of where the grip
    touches the block (less when the goal is nearer), recomputed from the block position every
    step: the grip keeps pushing through the block's centre, which corrects sideways drift, and
    stops when the block reaches the goal. If the grip ends up off the line or in front of the
    block, the machine goes back to the approach.
    """
    v = parse_obs(obs)
    u, dist = _unit_xy(v.goal - v.object_pos)
    rel = v.grip_pos[:2] - v.object_pos[:2]
    along = jnp.dot(rel, u)  # negative: behind the block
    lateral = jnp.abs(u[0] * rel[1] - u[1] * rel[0])
    approach_xy = v.object_pos[:2] - u * PUSH_BACKOFF
    push_z = v.object_pos[2] - 0.005
    off_approach = jnp.linalg.norm(v.grip_pos[:2] - approach_xy)

    phase = carry["phase"]
    phase = jnp.where((phase == _APPROACH) & (off_approach < 0.012), _DESCEND, phase)
    phase = jnp.where((phase == _DESCEND) & (off_approach > 0.03), _APPROACH, phase)
    phase = jnp.where((phase == _DESCEND) & (v.grip_pos[2] < push_z + 0.01), _PUSH, phase)
    misaligned = (lateral > PUSH_LATERAL_ABORT) | (along > -0.02) | (v.grip_pos[2] > push_z + 0.025)
    phase = jnp.where((phase == _PUSH) & misaligned & (dist > PUSH_DONE), _APPROACH, phase)

    approach = _travel(v, approach_xy, PUSH_HOVER)
    descend = _with_z(approach_xy, push_z)
    lead = jnp.minimum(dist, PUSH_LEAD)
    push = _with_z(v.object_pos[:2] - u * (CONTACT_DIST - lead), push_z)
    target = _select(phase, [approach, descend, push])
    xyz = move_toward(v.grip_pos, target, ACTION_POS_SCALE)
    xyz = jnp.where((phase == _PUSH) & (dist < PUSH_DONE), jnp.zeros_like(xyz), xyz)
    return _action(xyz, 0.0), _advance(carry, phase)


# --------------------------------------------------------------------------------------------
# PickAndPlace
# --------------------------------------------------------------------------------------------

PICK_HOVER = 0.05  # above the block centre before descending
PICK_GRASP_STEPS = 4  # closing steps before lifting
PICK_MAX_STEP = 0.03  # m per env step while carrying
PICK_DROPPED = 0.03  # block this far from the grip site: lost it, start over

_ABOVE, _LOWER, _GRASP, _CARRY = 0, 1, 2, 3


def _pick_act(obs: Obs, carry: Carry) -> tuple[jax.Array, Carry]:
    """Open above the block, descend, close for a few steps, carry the block to the goal.

    While carrying, the target is ``goal + (grip - block)`` so the block (not the grip site)
    lands on the goal; a dropped block sends the machine back to the start.
    """
    v = parse_obs(obs)
    rel = v.object_pos - v.grip_pos
    xy_err = jnp.linalg.norm(rel[:2])

    phase = carry["phase"]
    phase = jnp.where((phase == _ABOVE) & (xy_err < 0.01), _LOWER, phase)
    phase = jnp.where((phase == _LOWER) & (xy_err > 0.02), _ABOVE, phase)
    phase = jnp.where((phase == _LOWER) & (jnp.linalg.norm(rel) < 0.01), _GRASP, phase)
    phase = jnp.where((phase == _GRASP) & (carry["timer"] >= PICK_GRASP_STEPS - 1), _CARRY, phase)
    dropped = jnp.linalg.norm(rel) > PICK_DROPPED
    phase = jnp.where(((phase == _GRASP) | (phase == _CARRY)) & dropped, _ABOVE, phase)

    above = _travel(v, v.object_pos[:2], PICK_HOVER)
    carry_target = v.goal - rel
    target = _select(phase, [above, v.object_pos, v.object_pos, carry_target])
    max_step = jnp.where(phase == _CARRY, PICK_MAX_STEP, ACTION_POS_SCALE)
    gripper = jnp.where((phase == _GRASP) | (phase == _CARRY), -1.0, 1.0)
    return _action(move_toward(v.grip_pos, target, max_step), gripper), _advance(carry, phase)


# --------------------------------------------------------------------------------------------
# Slide
# --------------------------------------------------------------------------------------------

# Coulomb friction of the free puck on the table: mu = 0.1 (both geoms), so mu * g per axis.
SLIDE_DECEL = 0.1 * 9.81
# The closed fingers' footprint around the grip site in the world frame (x_lo, x_hi, y_lo, y_hi),
# from the finger boxes (half-extents 0.0154 x 0.0072, centres at x -0.001, y +0.008 / -0.0094).
FINGER_FOOTPRINT = (-0.0164, 0.0144, -0.0166, 0.0152)
PUCK_RADIUS = 0.025
SLIDE_HOVER = 0.05


class SlideParams(NamedTuple):
    """Tunable constants of the Slide controller (a pytree, so a sweep can vmap over them)."""

    backoff: float = 0.08
    """Start of the push: this far behind the puck along the launch direction."""
    strike_dz: float = 0.0
    """Grip-site height above the puck centre while pushing (the fingers just clear the table)."""
    creep: float = 1.0
    """Mocap lead per metre of gap while closing in on the puck (touch it gently)."""
    min_creep: float = 0.008
    ramp: float = 0.008
    """Mocap lead added per step once in contact: the push accelerates smoothly."""
    lookahead: float = 0.25
    """Weight of the recent speed gain in the one-step-ahead landing prediction."""
    early: float = 0.015
    """Let go once the predicted landing is within this distance short of the goal."""
    steer: float = 2.0
    """Sideways offset of the push point, in puck radii per radian of heading error."""
    max_offset: float = 0.01
    lateral_abort: float = 0.02


_SAPPROACH, _SDESCEND, _SPUSH, _SRELEASED = 0, 1, 2, 3


def slide_displacement(velocity: jax.Array) -> jax.Array:
    """Where a free puck launched at ``velocity`` [2] (m/s) comes to rest, relative to launch.

    MuJoCo's default pyramidal friction cone bounds friction by ``|fx| + |fy| <= mu N`` (an L1
    ball in the contact's x/y tangent frame), and sliding friction sits at a vertex of it: only
    the faster axis is braked (at ``mu g``) until both axis speeds are equal, after which both
    brake at ``mu g / 2``. A diagonal slide therefore curves towards 45 degrees and goes further
    than a Coulomb disc would; integrating the two stages gives, for ``|vx| >= |vy|``,
    ``dx = sign(vx) (vx^2 + vy^2) / (2a)`` and ``dy = sign(vy) |vx vy| / a`` (symmetric otherwise).
    """
    a = SLIDE_DECEL
    ax, ay = jnp.abs(velocity[0]), jnp.abs(velocity[1])
    big = (velocity[0] ** 2 + velocity[1] ** 2) / (2 * a)
    small = ax * ay / a
    dx = jnp.where(ax >= ay, big, small)
    dy = jnp.where(ax >= ay, small, big)
    return jnp.stack([jnp.sign(velocity[0]) * dx, jnp.sign(velocity[1]) * dy])


def launch_velocity(displacement: jax.Array) -> jax.Array:
    """Inverse of :func:`slide_displacement`: the launch velocity (m/s) that stops the puck at
    ``displacement`` [2]. With ``D = max(|dx|, |dy|)``, ``d = min``: ``vx^2 + vy^2 = 2aD`` and
    ``|vx vy| = a d``, so ``|vx| +- |vy| = sqrt(2a (D +- d))``."""
    a = SLIDE_DECEL
    dx, dy = jnp.abs(displacement[0]), jnp.abs(displacement[1])
    big_d, small_d = jnp.maximum(dx, dy), jnp.minimum(dx, dy)
    s_plus = jnp.sqrt(2 * a * (big_d + small_d))
    s_minus = jnp.sqrt(2 * a * jnp.maximum(big_d - small_d, 0.0))
    fast, slow = (s_plus + s_minus) / 2, (s_plus - s_minus) / 2
    vx = jnp.where(dx >= dy, fast, slow)
    vy = jnp.where(dx >= dy, slow, fast)
    return jnp.stack([jnp.sign(displacement[0]) * vx, jnp.sign(displacement[1]) * vy])


def _slide_init(obs: Obs) -> Carry:
    zeros = jnp.zeros(2, jnp.float32)
    return {**_init_carry(obs), "lead": jnp.float32(0.0), "vel1": zeros, "vel2": zeros}


def make_slide_act(p: SlideParams = SlideParams()) -> Callable[[Obs, Carry], tuple[jax.Array, Carry]]:
    """The Slide controller with the given constants (:data:`_slide_act` uses the defaults)."""

    def act(obs: Obs, carry: Carry) -> tuple[jax.Array, Carry]:
        return _slide_step(p, obs, carry)

    return act


def _slide_step(p: SlideParams, obs: Obs, carry: Carry) -> tuple[jax.Array, Carry]:
    """Push the puck, accelerating, until its predicted resting point reaches the goal; let go.

    The push direction ``w`` is that of :func:`launch_velocity` for the puck-to-goal offset (not
    the straight line: the friction cone bends diagonal slides). Approach behind the puck (from
    above) with the fingers' leading corner on the puck's centre line along ``w`` (pushed by a
    flat face a disc rolls off along the face normal; pushed by a corner it moves along the
    corner-to-centre line), descend, close the gap slowly (an impact would launch the puck at an
    uncontrolled speed), then push with a mocap lead that grows by ``ramp`` per step, shifting
    the corner sideways against the puck's heading error. The push is in fact a train of small
    impacts, so the puck's speed rises in steps; each step predicts where the puck would stop if
    let go now and if let go one step later (:func:`slide_displacement`), and the grip brakes and
    backs off at whichever is closer to the goal. If the puck stops short and time remains, the
    machine starts over. The achievable accuracy is limited by those speed steps (~0.01 m per
    env step each, i.e. landing distances ~10-20 cm apart) and by the arm's top speed, which
    leaves the farthest goals out of reach; docs/PARITY.md reports the success rate.
    """
    v = parse_obs(obs)
    offset = v.goal[:2] - v.object_pos[:2]
    w, _ = _unit_xy(launch_velocity(offset))
    normal = jnp.array([-w[1], w[0]])
    x_lo, x_hi, y_lo, y_hi = FINGER_FOOTPRINT
    corner = jnp.stack([jnp.where(w[0] >= 0, x_hi, x_lo), jnp.where(w[1] >= 0, y_hi, y_lo)])
    rel = v.grip_pos[:2] + corner - v.object_pos[:2]
    along = jnp.dot(rel, w)
    lateral = jnp.dot(rel, normal)
    approach_xy = v.object_pos[:2] - w * p.backoff - corner
    strike_z = v.object_pos[2] + p.strike_dz
    off_approach = jnp.linalg.norm(v.grip_pos[:2] - approach_xy)
    vel = v.object_vel[:2]
    puck_moving = jnp.linalg.norm(vel) > 0.002
    # Predicted miss along w if let go now, and if let go one step later (the speed gain per step
    # averaged over two steps: the push is a train of small impacts and alternates).
    miss_along = jnp.dot(offset - slide_displacement(vel / DT), w)
    vel_next = vel + p.lookahead * (vel - carry["vel2"])
    miss_next = jnp.dot(offset - slide_displacement(vel_next / DT), w)
    let_go = puck_moving & ((miss_along <= p.early) | (miss_along - p.early < p.early - miss_next))

    phase = carry["phase"]
    phase = jnp.where((phase == _SAPPROACH) & (off_approach < 0.008), _SDESCEND, phase)
    phase = jnp.where((phase == _SDESCEND) & (off_approach > 0.03), _SAPPROACH, phase)
    phase = jnp.where((phase == _SDESCEND) & (jnp.abs(v.grip_pos[2] - strike_z) < 0.006), _SPUSH, phase)
    phase = jnp.where((phase == _SPUSH) & let_go, _SRELEASED, phase)
    misaligned = (jnp.abs(lateral) > p.lateral_abort) | (along > 0.0)
    phase = jnp.where((phase == _SPUSH) & misaligned, _SAPPROACH, phase)
    retry = (phase == _SRELEASED) & ~puck_moving & (carry["timer"] > 3) & (jnp.linalg.norm(offset) > 0.04)
    phase = jnp.where(retry, _SAPPROACH, phase)

    approach = move_toward(v.grip_pos, _travel(v, approach_xy, SLIDE_HOVER), ACTION_POS_SCALE)
    descend = move_toward(v.grip_pos, _with_z(approach_xy, strike_z), ACTION_POS_SCALE)
    gap = -along - PUCK_RADIUS
    touching = (gap < 0.002) | puck_moving
    creep = jnp.clip(gap * p.creep, p.min_creep, 0.02)
    lead = jnp.where(
        phase == _SPUSH,
        jnp.where(touching, jnp.minimum(carry["lead"] + p.ramp, ACTION_POS_SCALE), creep),
        0.0,
    )
    # Heading error of the puck (positive: it goes left of w). A corner on the left of the
    # centre line pushes the puck to the right, so shift the corner towards the error's side.
    heading_err = jnp.arctan2(jnp.dot(vel, normal), jnp.maximum(jnp.dot(vel, w), 1e-6))
    want_lateral = jnp.where(
        puck_moving,
        jnp.clip(heading_err * p.steer * PUCK_RADIUS, -p.max_offset, p.max_offset),
        0.0,
    )
    push_xy = w * lead + normal * (want_lateral - lateral) * 0.5
    push = jnp.clip(_with_z(push_xy, (strike_z - v.grip_pos[2]) * 0.5) / ACTION_POS_SCALE, -1.0, 1.0)
    # Released: brake and back away along the line (up as well, so the puck is never touched).
    back = jnp.clip(_with_z(-w * 0.01, 0.01) / ACTION_POS_SCALE, -1.0, 1.0)
    xyz = _select(phase, [approach, descend, push, back])
    new_carry = {
        **_advance(carry, phase),
        "lead": lead.astype(jnp.float32),
        "vel1": vel.astype(jnp.float32),
        "vel2": carry["vel1"],
    }
    return _action(xyz, 0.0), new_carry


# --------------------------------------------------------------------------------------------
# registry, rollout, gymnasium adapter
# --------------------------------------------------------------------------------------------

_slide_act = make_slide_act()

_ACTS: dict[str, Callable[[Obs, Carry], tuple[jax.Array, Carry]]] = {
    "FetchReach": _reach_act,
    "FetchPush": _push_act,
    "FetchPickAndPlace": _pick_act,
    "FetchSlide": _slide_act,
}


def scripted_policy(task: str) -> ScriptedPolicy:
    """The scripted controller of a task (registry name or gymnasium id)."""
    if task.endswith("-v4"):
        task = task[: -len("-v4")]
    if task not in TASKS:
        raise ValueError(f"unknown Fetch task {task!r}; valid: {', '.join(TASKS)}")
    init = _slide_init if task == "FetchSlide" else _init_carry
    return ScriptedPolicy(task=task, init=init, act=_ACTS[task])


def rollout(env: Any, state: Any, policy: ScriptedPolicy, num_steps: int) -> tuple[jax.Array, Any, jax.Array]:
    """Run ``policy`` closed-loop in ``env`` from ``state`` for ``num_steps`` steps.

    Returns ``(actions [N, 4], final_state, success [N])`` where ``success[t]`` is the
    ``is_success`` flag after step ``t`` (gymnasium's ``info["is_success"]``). Unbatched; vmap it
    for many envs (``jax.vmap(lambda s: rollout(env, s, policy, 50))``). Jit-able with
    ``num_steps`` static.
    """

    def body(c, _):
        s, pc = c
        action, pc = policy.act(s.obs, pc)
        s = env.step(s, action)
        return (s, pc), (action, s.info["is_success"])

    (final, _), (actions, success) = jax.lax.scan(
        body, (state, policy.init(state.obs)), None, length=num_steps
    )
    return actions, final, success


class GymnasiumController:
    """The same jitted controller on a gymnasium-robotics env's numpy observations.

    Call :meth:`reset` with the obs returned by ``env.reset()``, then ``controller(obs)`` each
    step. The observation is cast to float32, exactly the dtype our env produces, so both sides
    run the identical XLA computation; the action comes back as float32, the dtype of
    gymnasium's Fetch action space (gymnasium's ``_set_action`` then scales it in float32, as
    our env does).
    """

    def __init__(self, task: str):
        self.policy = scripted_policy(task)
        self._init = jax.jit(self.policy.init)
        self._act = jax.jit(self.policy.act)
        self._carry: Carry | None = None

    @staticmethod
    def _to_jax(obs: dict[str, np.ndarray]) -> Obs:
        return {
            k: jnp.asarray(np.asarray(obs[k], dtype=np.float32))
            for k in ("observation", "achieved_goal", "desired_goal")
        }

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        self._carry = self._init(self._to_jax(obs))

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._carry is None:
            self.reset(obs)
        action, self._carry = self._act(self._to_jax(obs), self._carry)
        return np.asarray(action, dtype=np.float32)
