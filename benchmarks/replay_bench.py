"""Replay sampler cost at the paper's capacity (1e6 transitions = 20000 episodes x 50 steps).

    python benchmarks/replay_bench.py --out benchmarks/results           # full run
    python benchmarks/replay_bench.py --out benchmarks/results --quick   # fewer repetitions

Two parts, both timed as the trainer runs them: inside one jitted ``lax.fori_loop`` whose carry
(the buffer, donated) is updated in place, so no call copies the 1e6-leaf tree; compile apart; a
warm-up call; then the median (and quartiles) over repetitions, per step.

* ``sampler``: one ``sample(256)`` + ``update(256)`` (random |TD|), for the uniform buffer, our
  PER / Semantic PER / VLM-RB samplers, and flashbax's prioritised-buffer sum tree (its
  ``stratified_sample`` + ``get_probability`` + the ``set_batch`` flashbax picks for the backend,
  IS weights normalised over the batch since it keeps no minimum).
* ``share``: one SAC update (``mjx_vcf.learner.sac``: 2x256 twin critic and actor, batch 256, obs 25 + goal
  3, action 4; or, where that package cannot be imported, a same-size stand-in, see
  ``--learner``) with HER relabelling, with each sampler; the share of a training step that the
  prioritised sampler costs is ``(t_kind - t_uniform) / t_kind``.

Results: a table on stdout and ``<out>/replay_<machine>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable
from importlib import metadata
from typing import Any, NamedTuple

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import block, machine, write_result
from mjx_vcf.config.her import HERConfig
from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.learner.replay import buffer, her, sampling, sum_tree

OBS, GOAL, ACTION = 25, 3, 4
SAMPLERS = {
    "uniform": SamplerConfig("uniform"),
    "per": SamplerConfig("per"),
    "semantic": SamplerConfig("semantic"),
    "semantic-full": SamplerConfig("semantic", is_correction="full"),
    "vlm-rb": SamplerConfig("vlm-rb", vlm_mix_steps=0),
}
STEP = 250_000  # env step passed to the samplers: beta mid-anneal, VLM-RB lambda at its maximum


def log(message: str) -> None:
    print(f"[replay_bench] {message}", flush=True)


# --- a full buffer ---------------------------------------------------------------------------------


def filled_replay(config: SamplerConfig, episodes: int, horizon: int, seed: int = 0) -> buffer.ReplayState:
    """A full ring with random data, random priorities, and a localisation for every episode."""
    rng = np.random.default_rng(seed)
    state = buffer.init(episodes * horizon, horizon, OBS, GOAL, ACTION)
    state = state.replace(
        obs=jnp.asarray(rng.normal(size=state.obs.shape), jnp.float32),
        achieved_goal=jnp.asarray(rng.normal(size=state.achieved_goal.shape), jnp.float32),
        desired_goal=jnp.asarray(rng.normal(size=state.desired_goal.shape), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, size=state.action.shape), jnp.float32),
        episode_id=jnp.arange(episodes, dtype=jnp.int32),
        num_episodes=jnp.int32(episodes),
        next_episode_id=jnp.int32(episodes),
        priority=sampling.init_priority(config, episodes, horizon),
    )
    if not config.prioritized:
        return state

    @jax.jit
    def prioritise(state):
        slots = jnp.arange(episodes, dtype=jnp.int32)
        state = sampling.on_insert(state, slots, config)
        ep = jnp.repeat(slots, horizon)
        t = jnp.tile(jnp.arange(horizon, dtype=jnp.int32), episodes)
        td = jax.random.exponential(jax.random.key(seed), (episodes * horizon,))
        state = sampling.update(state, ep, t, td, config)
        t_fail = jax.random.randint(jax.random.key(seed + 1), (episodes,), 0, horizon)
        score = jax.random.uniform(jax.random.key(seed + 2), (episodes,))
        valid = jnp.ones((episodes,), bool)
        state, applied, _ = buffer.set_localisation(state, slots, state.episode_id, t_fail, score, valid)
        return sampling.on_localisation(state, slots, applied, config)

    return block(prioritise(state))


# --- timing ----------------------------------------------------------------------------------------


def time_cases(
    cases: dict[str, tuple[Callable[[Any, jax.Array], Any], Any]], inner: int, reps: int, seeds: int = 1
) -> dict[str, dict[str, float]]:
    """Per-step wall time of each ``step_fn(carry, key) -> carry``, run ``inner`` times in one
    jitted, donated fori_loop (vmapped over ``seeds`` copies of the carry when > 1). Repetitions
    are interleaved across the cases, so load from other processes hits them alike and their
    differences (the sampler's share) stay meaningful on a shared machine."""
    runs, results = {}, {}
    for name, (step_fn, carry) in cases.items():
        step = jax.vmap(step_fn) if seeds > 1 else step_fn

        def run(carry, key, step=step):
            def body(i, c):
                k = jax.random.fold_in(key, i)
                return step(c, jax.random.split(k, seeds) if seeds > 1 else k)

            return jax.lax.fori_loop(0, inner, body, carry)

        # Own copies of every leaf: donation refuses aliased inputs (SAC's target starts as the critic).
        if seeds > 1:
            carry = jax.tree.map(lambda x: jnp.broadcast_to(x, (seeds, *x.shape)).copy(), carry)
        else:
            carry = jax.tree.map(jnp.copy, carry)
        t0 = time.perf_counter()
        compiled = jax.jit(run, donate_argnums=0).lower(carry, jax.random.key(0)).compile()
        results[name] = {"compile_s": time.perf_counter() - t0, "inner": inner, "reps": reps, "seeds": seeds}
        runs[name] = [compiled, block(compiled(carry, jax.random.key(0))), []]  # warm-up
        log(f"  compiled {name} in {results[name]['compile_s']:.1f} s")
    for rep in range(reps):
        for entry in runs.values():
            compiled, carry, times = entry
            t0 = time.perf_counter()
            entry[1] = block(compiled(carry, jax.random.key(rep + 1)))
            times.append((time.perf_counter() - t0) / inner)
    for name, (_, _, times) in runs.items():
        us = np.asarray(times) * 1e6
        results[name] |= {
            "us_per_step": float(np.median(us)),
            "us_p25": float(np.percentile(us, 25)),
            "us_p75": float(np.percentile(us, 75)),
        }
    return results


def sampler_step(config: SamplerConfig, batch: int) -> Callable:
    def step(carry, key):
        state, checksum = carry
        k_s, k_td = jax.random.split(key)
        ep, t, w = sampling.sample(state, k_s, batch, STEP, config)
        td = jax.random.exponential(k_td, (batch,))
        # The checksum keeps the draws live for 'uniform', whose update is a no-op.
        return sampling.update(state, ep, t, td, config), checksum + jnp.sum(ep + t) + jnp.sum(w)

    return step


def flashbax_case(capacity: int, batch: int) -> tuple[Callable, Any, str] | None:
    """flashbax's prioritised sum tree, filled with the same kind of priorities, or None."""
    try:
        import flashbax  # noqa: F401
        from flashbax.buffers import sum_tree as fbx_tree
        from flashbax.buffers.prioritised_trajectory_buffer import SET_BATCH_FN
    except ImportError as err:
        log(f"flashbax unavailable ({err}); skipping it (pip install flashbax)")
        return None
    device = "gpu" if jax.default_backend() == "gpu" else "tpu" if jax.default_backend() == "tpu" else "cpu"
    set_batch = SET_BATCH_FN[device]
    per = SAMPLERS["per"]

    @jax.jit
    def fill():
        td = jax.random.exponential(jax.random.key(0), (capacity,))
        return set_batch(fbx_tree.init(capacity), jnp.arange(capacity), (td + per.eps) ** per.alpha)

    def step(carry, key):
        state, checksum = carry
        k_s, k_td = jax.random.split(key)
        idx = fbx_tree.stratified_sample(state, batch, k_s)
        prob = fbx_tree.get_probability(state, idx)
        w = (capacity * prob) ** -0.7
        w = w / jnp.max(w)
        td = jax.random.exponential(k_td, (batch,))
        return set_batch(state, idx, (td + per.eps) ** per.alpha), checksum + jnp.sum(idx) + jnp.sum(w)

    return step, (block(fill()), jnp.float32(0)), f"{set_batch.__name__} ({device})"


# --- one SAC training step ----------------------------------------------------------------------


class Data(NamedTuple):
    """One learner batch (the fields ``mjx_vcf.learner.sac.Batch`` has)."""

    x: jax.Array  # [B, obs + goal]
    action: jax.Array  # [B, A]
    reward: jax.Array  # [B]
    next_x: jax.Array  # [B, obs + goal]
    weight: jax.Array  # [B] IS weights


def project_learner(batch: int) -> tuple[Callable, Any, str]:
    """``(update(learner, data, key) -> (learner, td_abs), learner, name)`` from ``mjx_vcf.learner.sac``."""
    from mjx_vcf.config.train import SACConfig
    from mjx_vcf.learner import sac

    config = dataclasses.replace(SACConfig(), batch_size=batch)
    nets = sac.make_nets(config, ACTION)

    def update(learner, data: Data, key):
        learner, _, td_abs = sac.update(nets, learner, sac.Batch(*data), key, config)
        return learner, td_abs

    return update, sac.init(nets, jax.random.key(0), OBS + GOAL, ACTION, config), "mjx_vcf.learner.sac"


def standin_learner(batch: int) -> tuple[Callable, Any, str]:
    """A timing stand-in of the same size as the project's SAC (twin 2x256 ReLU critics, 2x256
    tanh-Gaussian actor, Adam, gamma 0.98, Polyak 0.005, learned alpha), for machines where
    ``mjx_vcf.learner.sac`` cannot be imported (its package imports the VLM clients' dependencies)."""
    import optax

    def dense(key, sizes):
        keys = jax.random.split(key, len(sizes) - 1)
        return [
            (jax.random.normal(k, (i, o)) * jnp.sqrt(2.0 / i), jnp.zeros(o))
            for k, i, o in zip(keys, sizes[:-1], sizes[1:], strict=True)
        ]

    def mlp(params, x):
        for w, b in params[:-1]:
            x = jax.nn.relu(x @ w + b)
        return x @ params[-1][0] + params[-1][1]

    def act(actor, x, key):
        mean, log_std = jnp.split(mlp(actor, x), 2, axis=-1)
        std = jnp.exp(jnp.clip(log_std, -20.0, 2.0))
        u = mean + std * jax.random.normal(key, mean.shape)
        logp = jnp.sum(-0.5 * ((u - mean) / std) ** 2 - jnp.log(std) - 2 * jax.nn.softplus(-2 * u), -1)
        return jnp.tanh(u), logp

    def q_values(critic, x, a):
        xa = jnp.concatenate([x, a], -1)
        return jnp.stack([mlp(critic[0], xa)[:, 0], mlp(critic[1], xa)[:, 0]])  # [2, B]

    k_a, k_q1, k_q2 = jax.random.split(jax.random.key(0), 3)
    critic = (
        dense(k_q1, [OBS + GOAL + ACTION, 256, 256, 1]),
        dense(k_q2, [OBS + GOAL + ACTION, 256, 256, 1]),
    )
    params = {
        "actor": dense(k_a, [OBS + GOAL, 256, 256, 2 * ACTION]),
        "critic": critic,
        "log_alpha": jnp.zeros(()),
    }
    tx = optax.adam(3e-4)
    learner = (params, jax.tree.map(jnp.copy, critic), tx.init(params))

    def losses(params, target, data: Data, key):
        k_next, k_pi = jax.random.split(key)
        alpha = jnp.exp(params["log_alpha"])
        next_a, next_logp = act(params["actor"], data.next_x, k_next)
        next_v = jnp.min(q_values(target, data.next_x, next_a), 0) - alpha * next_logp
        y = jax.lax.stop_gradient(data.reward + 0.98 * next_v)
        td = q_values(params["critic"], data.x, data.action) - y
        critic_loss = 0.5 * jnp.sum(jnp.mean(data.weight * td**2, -1))
        a, logp = act(params["actor"], data.x, k_pi)
        q_pi = jnp.min(q_values(jax.lax.stop_gradient(params["critic"]), data.x, a), 0)
        actor_loss = jnp.mean(jax.lax.stop_gradient(alpha) * logp - q_pi)
        alpha_loss = -jnp.mean(params["log_alpha"] * jax.lax.stop_gradient(logp - ACTION))
        return critic_loss + actor_loss + alpha_loss, jnp.mean(jnp.abs(td), 0)

    def update(learner, data: Data, key):
        params, target, opt = learner
        grads, td_abs = jax.grad(losses, has_aux=True)(params, target, data, key)
        updates, opt = tx.update(grads, opt, params)
        params = optax.apply_updates(params, updates)
        target = jax.tree.map(lambda t, p: 0.995 * t + 0.005 * p, target, params["critic"])
        return (params, target, opt), td_abs

    return update, learner, "stand-in (mjx_vcf.learner.sac not importable here)"


def make_learner(batch: int, which: str) -> tuple[Callable, Any, str]:
    """The project's SAC if importable (or ``which == 'project'``), else the stand-in."""
    if which == "standin":
        return standin_learner(batch)
    try:
        return project_learner(batch)
    except ImportError as err:
        if which == "project":
            raise
        log(f"mjx_vcf.learner.sac not importable ({err}); timing the same-size stand-in learner")
        return standin_learner(batch)


def train_case(
    config: SamplerConfig, episodes: int, horizon: int, batch: int, learner: tuple[Callable, Any, str]
) -> tuple[Callable, Any]:
    """(step, carry) of one HER-relabelled SAC update drawing its batch with ``config``."""
    update, params, _ = learner
    her_config = HERConfig()

    def reward(achieved, goal):
        return -(jnp.linalg.norm(achieved - goal, axis=-1) > 0.05).astype(jnp.float32)

    def step(carry, key):
        replay, learner = carry
        k_s, k_her, k_sac = jax.random.split(key, 3)
        ep, t, w = sampling.sample(replay, k_s, batch, STEP, config)
        tb = her.make_batch(k_her, replay, ep, t, reward, her_config)
        data = Data(
            x=jnp.concatenate([tb.obs, tb.goal], -1),
            action=tb.action,
            reward=tb.reward,
            next_x=jnp.concatenate([tb.next_obs, tb.goal], -1),
            weight=w,
        )
        learner, td_abs = update(learner, data, k_sac)
        return sampling.update(replay, ep, t, td_abs, config), learner

    return step, (filled_replay(config, episodes, horizon), params)


# --- main ------------------------------------------------------------------------------------------


def table(rows: dict[str, dict[str, float]], title: str, extra: Callable[[str], str] = lambda _: "") -> None:
    print(f"\n{title}")
    print(f"{'case':<34} {'us/step':>10} {'p25':>9} {'p75':>9} {'compile s':>10}  {''}")
    for name, r in rows.items():
        print(
            f"{name:<34} {r['us_per_step']:>10.1f} {r['us_p25']:>9.1f} {r['us_p75']:>9.1f} "
            f"{r['compile_s']:>10.2f}  {extra(name)}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="benchmarks/results", help="folder for replay_<machine>.json")
    parser.add_argument("--quick", action="store_true", help="fewer steps and repetitions")
    parser.add_argument("--episodes", type=int, default=20_000, help="capacity in episodes (x horizon)")
    parser.add_argument("--horizon", type=int, default=50)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--parts", default="sampler,share", help="comma list of: sampler, share")
    parser.add_argument("--kinds", default=",".join(SAMPLERS), help=f"comma list of {', '.join(SAMPLERS)}")
    parser.add_argument("--seeds", type=int, default=1, help="vmapped seeds in 'share' (the trainer uses 3)")
    parser.add_argument(
        "--tree-loop",
        choices=("auto", "rolled", "unrolled"),
        default="auto",
        help="sum-tree level loop (auto: unrolled off the CPU); the JSON records the choice",
    )
    parser.add_argument(
        "--learner",
        choices=("auto", "project", "standin"),
        default="auto",
        help="'share' learner: mjx_vcf.learner.sac (auto: when importable) or the same-size stand-in",
    )
    args = parser.parse_args()
    sum_tree.UNROLL_LEVELS = {"auto": None, "rolled": False, "unrolled": True}[args.tree_loop]
    inner, reps = (20, 5) if args.quick else (100, 15)
    kinds = [k for k in args.kinds.split(",") if k]
    parts = set(args.parts.split(","))
    info = machine()
    log(f"{info['backend']} / {info['device']} / {info['cpu']}; capacity {args.episodes * args.horizon:,}")
    payload: dict[str, Any] = {
        "machine": info,
        "capacity_transitions": args.episodes * args.horizon,
        "episodes": args.episodes,
        "horizon": args.horizon,
        "batch": args.batch,
        "quick": args.quick,
        "env_step": STEP,
        "tree_loop": args.tree_loop,
        "tree_loop_unrolled": sum_tree.levels_unrolled(None),
    }

    if "sampler" in parts:
        cases = {}
        for kind in kinds:
            log(f"sampler: filling a {kind} buffer")
            state = filled_replay(SAMPLERS[kind], args.episodes, args.horizon)
            cases[kind] = (sampler_step(SAMPLERS[kind], args.batch), (state, jnp.float32(0)))
        fbx = flashbax_case(args.episodes * args.horizon, args.batch)
        if fbx is not None:
            cases["flashbax"] = fbx[:2]
        log(f"sampler: compiling, then {reps} x {inner} steps per case, interleaved")
        rows = time_cases(cases, inner, reps)
        del cases
        if fbx is not None:
            rows["flashbax"] |= {"set_batch": fbx[2], "version": metadata.version("flashbax")}
        capacity = f"{args.episodes * args.horizon:,}"
        table(rows, f"sample({args.batch}) + update({args.batch}) at {capacity} transitions")
        payload["sampler"] = rows
        if "share" in parts:  # recorded now too: a run cut by a time limit keeps the sampler figures
            write_result(args.out, "replay", payload)

    if "share" in parts:
        learner = make_learner(args.batch, args.learner)
        payload["learner"] = learner[2]
        cases = {}
        for kind in kinds:
            log(f"share: SAC+HER update with {kind}: filling")
            cases[kind] = train_case(SAMPLERS[kind], args.episodes, args.horizon, args.batch, learner)
        log(f"share: compiling, then {reps} x {inner} steps per case ({args.seeds} seed(s)), interleaved")
        rows = time_cases(cases, inner, reps, seeds=args.seeds)
        del cases
        if "uniform" in rows:
            base = rows["uniform"]["us_per_step"]
            for r in rows.values():
                r["share_of_step"] = (r["us_per_step"] - base) / r["us_per_step"]

        def share(name: str) -> str:
            value = rows[name].get("share_of_step")
            return "" if value is None else f"sampler share {100 * value:5.1f}%"

        title = f"one SAC+HER training step (batch {args.batch}, {args.seeds} seed(s), {learner[2]})"
        table(rows, title, share)
        payload["share"] = rows

    write_result(args.out, "replay", payload)


if __name__ == "__main__":
    main()
