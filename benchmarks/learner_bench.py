"""Where a learning vector step's update time goes: the SAC update against what surrounds it.

    python benchmarks/learner_bench.py --env FetchPush --num-envs 512 --seeds 42,123,999 --methods her,her+per

For each method it builds the real training Program, fills the replay with warm-up rounds of the
real program, then times jitted scans of ``updates_per_step`` (= num_envs at UTD 1) updates of every
seed, all seeds vmapped as in training:

* ``updates``: the trainer's own ``Learners.updates`` (sample -> HER relabel -> inputs -> SAC
  update -> new priorities), i.e. the learning part of one vector step;
* ``sequential``: the same updates written out here, each drawing its own batch inside the scan,
  the whole seed state (replay included) in the scan's carry -- since a pack is one learner, what
  ``Learners.updates`` does for every sampler (before, priority-free samplers drew their batches
  up front);
* ``draw``: sampling + HER relabelling + normalised inputs alone (what the update is fed);
* ``sac``: ``sac.update`` alone on one fixed batch per seed: the floor, the paper's update
  (batch 256, twin Q + actor + alpha);
* ``priorities``: ``sampling.update`` alone (PER-type samplers only).

Every figure is the median of ``--repeats`` calls after compiling, divided by the number of
updates (microseconds per update of all seeds together); ``ratio`` is updates / sac, the number
the learner-step target (<= 1.5) is about. The components are built from the library's functions
rather than Group internals, so the script times any version of the trainer the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import write_result
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.learner import sac
from mjx_vcf.learner.replay import her, sampling
from mjx_vcf.program.program import Program


def timed(fn: Any, arg: Any, repeats: int, chained: bool = False) -> tuple[float, float]:
    """(compile seconds, median call seconds) of ``jax.jit(fn)(arg)``. ``chained``: ``fn`` returns
    ``(new arg, ...)`` and its input is donated, each call feeding the next, as the training
    program's carry is (a non-donated replay buffer would be copied once per call)."""
    jitted = jax.jit(fn, donate_argnums=(0,) if chained else ())
    t0 = time.perf_counter()
    compiled = jitted.lower(arg).compile()
    compile_s = time.perf_counter() - t0
    if chained:
        arg = jax.tree.map(jnp.copy, arg)  # the caller's value stays alive
    times = []
    for i in range(repeats + 1):  # the first call allocates
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(arg))
        if i:
            times.append(time.perf_counter() - t0)
        if chained:
            arg = out[0]
    return compile_s, float(np.median(times))


def bench_method(args: argparse.Namespace, method: str) -> dict[str, Any]:
    seeds = tuple(int(s) for s in args.seeds.split(","))
    base = TrainConfig.for_method(
        method, env=args.env, num_envs=args.num_envs, seeds=seeds, backend=args.backend,
        tensorboard=False, progress=False,
    )  # fmt: skip
    config = dataclasses.replace(
        base, warmup_steps=args.fill_rounds * args.num_envs * base.horizon
    ).validate()
    program = Program((config,))
    g, run = program.learners, program.groups[0]
    (states,), progress = program.init_states(program.seed_keys())
    fill = program.run_rounds.lower((states,), progress, args.fill_rounds).compile()
    (states,), progress, _ = fill((states,), progress)
    env_steps = progress.env_steps
    c, n_updates = config, g.updates_per_step
    keys = jax.random.split(jax.random.PRNGKey(7), n_updates * g.n_members).reshape(n_updates, g.n_members, 2)

    def updates(st):
        return g.updates(st, g.update_keys((jax.random.PRNGKey(7),)), env_steps)

    def sequential(st):  # every update draws its own batch, the whole seed state in the carry
        def body(s2, k):
            return g._vmap(g._update_one, (0, 0, None))(s2, k, env_steps)

        return jax.lax.scan(body, st, keys)

    def draw_one(s, key):
        k_sample, k_her, _ = jax.random.split(key, 3)
        ep, t, weight = sampling.sample(s.replay, k_sample, c.sac.batch_size, env_steps, c.sampler)
        tb = her.make_batch(k_her, s.replay, ep, t, g.env.compute_reward, c.her)
        batch = sac.Batch(
            x=run.inputs(s, tb.obs, tb.goal), action=tb.action, reward=tb.reward,
            next_x=run.inputs(s, tb.next_obs, tb.goal), weight=weight,
        )  # fmt: skip
        return ep, t, batch

    def draws(st):
        def body(total, k):
            _, _, b = jax.vmap(draw_one)(st, k)
            return total + sum(jnp.sum(x) for x in b), None

        return jax.lax.scan(body, jnp.zeros(()), keys)[0]

    ep, t, batch = jax.vmap(draw_one)(states, keys[0])

    def sac_updates(sac_states):
        def body(ss, k):
            new, metrics, _ = jax.vmap(lambda s, b, kk: sac.update(g.nets, s, b, kk, c.sac))(ss, batch, k)
            return new, metrics["critic_loss"]

        return jax.lax.scan(body, sac_states, keys)

    row: dict[str, Any] = {"method": method, "updates_per_vector_step": n_updates, "seeds": g.n_members}
    for name, fn, arg, chained in (
        ("updates", updates, states, True),
        ("sequential", sequential, states, True),
        ("draw", draws, states, False),
        ("sac", sac_updates, states.sac, True),
    ):
        compile_s, call_s = timed(fn, arg, args.repeats, chained)
        row[f"{name}_us_per_update"] = 1e6 * call_s / n_updates
        row[f"{name}_compile_s"] = compile_s
    if c.sampler.prioritized:
        td = jnp.abs(jax.random.normal(jax.random.PRNGKey(3), ep.shape))

        def priorities(replay):
            def body(r, _):
                return jax.vmap(lambda rr, e, tt, d: sampling.update(rr, e, tt, d, c.sampler))(
                    r, ep, t, td
                ), None

            return jax.lax.scan(body, replay, None, length=n_updates)

        compile_s, call_s = timed(priorities, states.replay, args.repeats, chained=True)
        row["priorities_us_per_update"] = 1e6 * call_s / n_updates
    row["ratio_updates_to_sac"] = row["updates_us_per_update"] / row["sac_us_per_update"]
    print(
        f"[learner] {method}: updates {row['updates_us_per_update']:.0f} us, sequential "
        f"{row['sequential_us_per_update']:.0f} us, draw {row['draw_us_per_update']:.0f} us, "
        f"sac {row['sac_us_per_update']:.0f} us per update ({g.n_members} seeds), ratio {row['ratio_updates_to_sac']:.2f}",
        flush=True,
    )
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="FetchPush")
    ap.add_argument("--methods", default="her,her+per")
    ap.add_argument(
        "--num-envs", type=int, default=64, help="envs per seed = updates per vector step at UTD 1"
    )
    ap.add_argument("--seeds", default="42,123,999")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--fill-rounds", type=int, default=2, help="warm-up rounds that fill the replay first")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tag", default="", help="label of this code version in the result file name")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    rows = [bench_method(args, m) for m in args.methods.split(",")]
    name = f"learner_{args.env.lower()}_n{args.num_envs}" + (f"_{args.tag}" if args.tag else "")
    write_result(args.out, name, {"args": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
