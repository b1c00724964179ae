"""The geometric rules: per-task localisation, jit/vmap, and the open-loop plans in the real sim."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_vcf.channels.geometric import geometric_actions, geometric_goal, geometric_localise
from mjx_vcf.vlm.core.types import EpisodeRecord
from mjx_vcf.vlm.providers.local import GeometricProvider

T = 50


def _episode(grip: np.ndarray, obj: np.ndarray) -> np.ndarray:
    obs = np.zeros((T + 1, 25), np.float32)
    obs[:, 0:3], obs[:, 3:6], obs[:, 6:9] = grip, obj, obj - grip
    return obs


def _path(a, b, t0: int, t1: int) -> np.ndarray:
    """Position over 0..T: at a until t0, linear to b at t1, then at b."""
    s = np.clip((np.arange(T + 1) - t0) / max(t1 - t0, 1), 0.0, 1.0)[:, None]
    return np.asarray(a) + s * (np.asarray(b) - np.asarray(a))


GOAL = np.array([1.20, 0.80, 0.425])
CUBE = np.array([1.40, 0.70, 0.425])


@functools.cache
def _jit_loc(task: str) -> Callable[..., jax.Array]:
    return jax.jit(functools.partial(geometric_localise, task=task))


def _loc(task: str, obs: np.ndarray, goal: np.ndarray = GOAL) -> int:
    return int(_jit_loc(task)(obs, obs[:, 3:6], goal))


def test_push_rules() -> None:
    # never touched: the closest approach is the failure
    grip = CUBE + [0.06, 0.0, 0.0] + (np.arange(T + 1)[:, None] - 20) * [0.0, 0.01, 0.0]
    assert _loc("FetchPush", _episode(grip, np.tile(CUBE, (T + 1, 1)))) == 20
    # pushed towards the goal, contact lost at 30, cube stops short
    u = (GOAL - CUBE) / np.linalg.norm(GOAL - CUBE)
    obj = _path(CUBE, CUBE + 0.12 * u, 10, 30)
    grip = obj - 0.04 * u + _path([0, 0, 0], [0, 0, 0.3], 30, 40)
    assert _loc("FetchPush", _episode(grip, obj)) in (30, 31)
    # pushed the wrong way from step 10: the failure is where it started moving
    obj = _path(CUBE, CUBE - 0.12 * u, 10, 40)
    assert _loc("FetchPush", _episode(obj + 0.04 * u, obj)) == 10


def test_slide_pickandplace_reach_rules() -> None:
    u = np.array([1.0, 0.0, 0.0])
    puck = _path(CUBE, CUBE + 0.3 * u, 12, 25)  # struck at 8-12, then flies
    grip = _path(CUBE - 0.1 * u, CUBE - 0.03 * u, 0, 8) + _path([0, 0, 0], [0.03, 0, 0], 8, 12)
    grip[13:] = grip[12] - np.array([0.1, 0.0, 0.0])
    assert _loc("FetchSlide", _episode(grip, puck), CUBE + 0.6 * u) == 12
    # lifted, carried, dropped at 25
    lift = _path(CUBE, CUBE + np.array([-0.1, 0.05, 0.2]), 10, 25)
    obj = lift.copy()
    obj[26:] = lift[25] * [1, 1, 0] + [0, 0, 0.425]
    grip = lift.copy()
    grip[26:] = lift[25] + np.array([0, 0, 0.05])
    goal = CUBE + np.array([-0.2, 0.1, 0.3])
    assert _loc("FetchPickAndPlace", _episode(grip, obj), goal) == 25
    # reach: closest to the goal at 17
    grip = _path([1.34, 0.75, 0.53], [1.25, 0.8, 0.6], 0, 17) + _path([0, 0, 0], [0.2, 0, 0], 17, 50)
    obs = np.zeros((T + 1, 10), np.float32)
    obs[:, 0:3] = grip
    t = jax.jit(functools.partial(geometric_localise, task="FetchReach"))(
        obs, grip, np.array([1.25, 0.8, 0.6])
    )
    assert int(t) == 17


def test_vmap_and_jit_over_episodes() -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(1.0, 0.1, (6, T + 1, 25)).astype(np.float32)
    goals = rng.normal(1.0, 0.1, (6, 3)).astype(np.float32)
    loc = jax.jit(jax.vmap(functools.partial(geometric_localise, task="FetchPush")))
    batched = np.asarray(loc(obs, obs[:, :, 3:6], goals))
    single = [_loc("FetchPush", obs[i], goals[i]) for i in range(6)]
    assert batched.dtype == np.int32 and batched.tolist() == single
    acts = jax.jit(jax.vmap(functools.partial(geometric_actions, task="FetchSlide")))(obs[:, 0], goals)
    assert (
        acts.shape == (6, 50, 4) and bool(jnp.all(jnp.isfinite(acts))) and float(jnp.abs(acts).max()) <= 1.0
    )
    g = jax.vmap(geometric_goal)(jnp.asarray(obs[:, -1, 3:6]), jnp.asarray(goals))
    assert g.shape == (6, 3)


def test_goal_proposer() -> None:
    ag, goal = np.array([1.40, 0.70, 0.425]), np.array([1.10, 0.70, 0.425])
    np.testing.assert_allclose(geometric_goal(ag, goal), [1.30, 0.70, 0.425], atol=1e-6)
    np.testing.assert_allclose(geometric_goal(goal + np.array([0.03, 0.0, 0.0]), goal), goal, atol=1e-6)


@pytest.mark.parametrize("task", ["FetchPickAndPlace"])
def test_plan_solves_fresh_episodes_in_the_simulator(make_env, task: str) -> None:
    env = make_env(task, backend="mujoco")
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    plan = jax.jit(functools.partial(geometric_actions, task=task))
    s = reset(jax.random.key(0))
    for a in plan(s.obs["observation"], s.obs["desired_goal"]):
        s = step(s, a)
    assert bool(s.info["is_success"])  # grasp, lift and carry, open loop


def test_host_provider_labels_itself() -> None:
    obs = _episode(np.tile([1.34, 0.75, 0.53], (T + 1, 1)), np.tile(CUBE, (T + 1, 1)))
    rec = EpisodeRecord("FetchPush", obs, obs[:, 3:6], GOAL, np.zeros((T, 4)), episode_id=1, slot=2)
    p = GeometricProvider()
    loc = p.localise(rec)
    assert (
        loc.ok
        and loc.provider == "geometric"
        and loc.served_by == "local"
        and loc.provenance.startswith("geometric")
    )
    assert loc.localisation.frame_index == 0 and loc.keyframe_steps == (0, 12, 25, 38, 50)
    for variant in ("ACTION", "ACHIEVED_GOAL", "ALL"):
        r = p.propose(rec, 5, variant)
        assert r.ok and r.provider == "geometric" and r.proposal.variant == variant
    assert p.propose(rec, 5, "ACTION").proposal.actions.shape == (50, 4)
    assert p.propose(rec, 5, "NARRATIVE").failure.value == "unsupported"
    assert p.judge(rec, p.propose(rec, 5, "ACTION").proposal).failure.value == "unsupported"
