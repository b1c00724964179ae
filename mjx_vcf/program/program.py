"""The jitted training program: one env batch stepped for one run or for a pack of runs.

Device side (one ``jax.jit``), one named function per scan level, innermost first:

* *update* (:meth:`~mjx_vcf.program.group.Learners.updates`): ``num_envs * utd`` sequential SAC
  updates of every member (each: sample -> HER relabel -> update -> new priorities), ONE scan for
  all the runs of a pack (their seeds are the members of one vmapped learner);
* *vector step* (:meth:`Program._vector_step`): every member acts, the joint env batch steps once,
  and every member updates (a scalar ``lax.cond`` outside the member vmap: warm-up or learning, a
  real branch);
* *round* (:meth:`Program._round`): reset ``num_envs`` envs per seed, scan the 50 vector steps of
  the episode, then store the finished episodes, update the normalisers and localise failures
  (:meth:`~mjx_vcf.program.group.Learners.end_round`) and run each run's counterfactual channel on
  its slice of the member axis (every run's candidates verified in one rollout);
* *chunk* (:meth:`Program._run_rounds`, jitted as ``run_rounds``): scan ``n`` rounds.

All seeds run in lockstep through ``vmap``. A single run is a pack of one: states, keys and
outputs at the program's boundary are always tuples with one entry per group (config),
``(states,)`` for a lone run. What crosses between the scan levels and between the Program and
its learners is named: :class:`StepCarry`, :class:`StepKeys`, :class:`StepOut`,
:class:`RoundKeys` here, :class:`~mjx_vcf.program.group.StepRecord`,
:class:`~mjx_vcf.program.group.RoundEnd`, :class:`~mjx_vcf.program.group.Proposed` and
:class:`~mjx_vcf.program.group.RoundOut` (what ``run_rounds`` returns per group) in the learners.
The host loop around it (evaluation, logs, checkpoints) is :class:`mjx_vcf.host.trainer.Trainer`.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
from mjx_vcf.channels import counterfactual
from mjx_vcf.channels.verifier import VerifyResult
from mjx_vcf.config.fields import fields_with_role
from mjx_vcf.config.train import ConfigError, TrainConfig
from mjx_vcf.program import distributed, faults
from mjx_vcf.program.group import (
    Channel,
    Group,
    Learners,
    Proposed,
    RoundEnd,
    RoundOut,
    SeedState,
    StepRecord,
    episode_major,
)
from mjx_vcf.program.health import nonfinite
from mjx_vcf.program.packing import check_packable, concat_seeds, max_worlds, split_seeds

if TYPE_CHECKING:
    from envs.base import State


@struct.dataclass
class Progress:
    """Counters shared by all seeds (they run in lockstep)."""

    env_steps: jax.Array  # () int32, env steps per seed so far
    rounds: jax.Array  # () int32, episode rounds so far
    updates: jax.Array  # () int32, gradient updates per seed so far


class StepCarry(NamedTuple):
    """What the vector steps of a round carry: every member's state (one member-axis tree), the
    joint env batch, and the shared counters."""

    states: SeedState  # [M]
    env: State  # [M, N] over every run's seeds
    env_steps: jax.Array
    updates: jax.Array


class StepOut(NamedTuple):
    """What one vector step yields (stacked to ``[T, ...]`` by the round's scan), member axis first."""

    records: StepRecord
    metrics: dict[str, jax.Array]  # the step's update metrics [M]
    learn: jax.Array  # () bool, whether the step updated the learners
    bad: dict[str, jax.Array]  # [M] non-finite flags (mjx_vcf.program.health.nonfinite)


class StepKeys(NamedTuple):
    """One vector step's keys (the round's scan slices them off ``[T, ...]``)."""

    act: jax.Array  # [M, 2] each member's exploration key
    update: tuple[
        jax.Array, ...
    ]  # per run: [2] the step's update key (split per seed by Learners.update_keys)


class RoundKeys(NamedTuple):
    """Every member's keys of a round, split off each member's own key."""

    reset: jax.Array  # [M] the round's env resets
    step: jax.Array  # [M] the exploration actions
    update: jax.Array  # [M] the SAC updates (only each run's first seed's is used: per-seed keys inside)


def committed(tree: Any) -> Any:
    """Every array of ``tree`` committed to the sharding it already has.

    A checkpoint restores committed arrays while jit outputs (fresh states) are uncommitted, and
    jit lowers the two to different programs (the committed one carries explicit sharding
    annotations). Without this, a resumed run missed the persistent compilation cache and
    recompiled its whole training program: on the H100 grid a resumed pack spent its call
    compiling (benchmarks/results/h100_2026-12-14/grid_pack_calls.md)."""
    return jax.tree.map(lambda x: jax.device_put(x, x.sharding), tree)


HOST_ONLY_FIELDS = fields_with_role(TrainConfig, "host_only")
"""TrainConfig fields that only the host loop reads (its schedule, logs and files), never the
device program: runs that differ only in these lower to one program (tests/host/test_trainer.py checks
it), so one process may share a Program, and its compiled executables, between them."""

SHARED_PROGRAMS = 8
"""Programs :meth:`Program.shared` keeps per process (least recently used dropped first)."""

_shared: collections.OrderedDict[str, Program] = collections.OrderedDict()


def sharing_key(configs: Sequence[TrainConfig], mesh: distributed.Mesh | None) -> str | None:
    """What identifies a Program among the ones this process built: every config with its
    host-only fields blanked, and the test-only fault plan. None (never shared): a device mesh,
    or a host VLM channel (its runtime is per run)."""
    if mesh is not None or any(c.needs_vlm for c in configs):
        return None
    blank = {f: getattr(TrainConfig, f) for f in HOST_ONLY_FIELDS}
    device_side = [dataclasses.replace(c, **blank).to_dict() for c in configs]
    return json.dumps([device_side, os.environ.get(faults.ENV_VAR, "")], sort_keys=True, default=str)


class Program:
    """The compiled pieces of a run or of a pack of runs: env, learners and the jitted
    init/round/eval functions.

    ``Program(configs)`` holds one :class:`~mjx_vcf.program.group.Group` per config (its part) and one
    :class:`~mjx_vcf.program.group.Learners` for all of them: several configs form a *pack*
    (:func:`~mjx_vcf.program.packing.check_packable`), whose runs' seeds are the members of one
    vmapped learner, and every vector step steps all their envs as one batch and runs ONE update
    scan. States, keys and metrics at the program's boundary are tuples with one entry per config;
    inside, states are one member-axis tree."""

    def __init__(self, configs: Sequence[TrainConfig], mesh: distributed.Mesh | None = None):
        """``mesh``: split the seed axis over these devices (mjx_vcf.program.distributed; None: one device;
        single runs only). ``config.devices`` is resolved into a mesh by Trainer, not here."""
        configs = tuple(configs)
        check_packable(configs)
        if mesh is not None and len(configs) > 1:
            raise ConfigError("a packed program runs on one device; leave devices unset")
        first = configs[0]
        self.env = envs.make(
            first.env,
            backend=first.backend,
            collision=first.collision,
            solver_iterations=first.solver_iterations,
            ls_iterations=first.ls_iterations,
            threads=first.threads,
            max_worlds=max_worlds(configs, mesh),
        )
        self.horizon = self.env.max_episode_steps  # the task registry's (envs.tasks), as the config's
        # The seed axis of each group: its seeds plus dummies padding it to a multiple of the mesh size.
        layouts = [distributed.SeedLayout(tuple(c.seeds), mesh) for c in configs]
        starts = np.cumsum([0, *(lay.size for lay in layouts)]).tolist()
        self.groups = tuple(
            Group(c, self.env, lay, start) for c, lay, start in zip(configs, layouts, starts, strict=False)
        )
        self.learners = Learners(self.groups, self.env)
        # The runs with end-of-round channels of their own (counterfactuals, host VLM selection).
        self.channels = {
            i: Channel(g, self.env) for i, g in enumerate(self.groups) if g.config.cf.on_device or g.host_vlm
        }
        g0 = self.groups[0]
        self.num_envs = first.num_envs
        self.updates_per_step = self.learners.updates_per_step
        self.steps_per_round = first.num_envs * self.horizon
        self.warmup_steps = first.warmup_steps
        self.faults = self.learners.faults
        self.host_vlm = g0.host_vlm
        if mesh is not None and self.host_vlm:
            raise ConfigError("the host VLM channel does not run on a device mesh yet; leave devices unset")
        # Sharding of each argument / output (no-ops without a mesh). Keys come in replicated: host
        # arrays may only enter a multi-host program that way, and they are tiny.
        seeds, rep = "seeds", "replicated"
        lay = g0.layout
        self.run_rounds = lay.jit(
            self._run_rounds, (seeds, rep), (seeds, rep, rep), static_argnums=(2,), donate_argnums=(0,)
        )
        self.evaluate = lay.jit(self._evaluate, (seeds, rep), rep, static_argnums=(2,))
        self.init_states = lay.jit(self._init_states, (rep,), (seeds, rep))
        self.executables: dict[int, Any] = {}
        """``run_rounds`` compiled per chunk length (by :class:`~mjx_vcf.host.trainer.Trainer`)."""

    @classmethod
    def shared(cls, configs: Sequence[TrainConfig], mesh: distributed.Mesh | None = None) -> Program:
        """The Program of ``configs``: one this process already built for configs that differ only
        in :data:`HOST_ONLY_FIELDS` (a resume, a longer run, a pack run again), else a new one.
        Its compiled executables come with it, so such a run compiles nothing; in particular a C
        MuJoCo program, whose host callbacks keep it out of the persistent compilation cache."""
        key = sharing_key(configs, mesh)
        if key is None:
            return cls(configs, mesh)
        if key in _shared:
            _shared.move_to_end(key)
            return _shared[key]
        program = _shared[key] = cls(configs, mesh)
        while len(_shared) > SHARED_PROGRAMS:
            _shared.popitem(last=False)
        return program

    def _part(self, tree: Any) -> tuple:
        """A tree along the member axis -> one per group (inverse of :func:`concat_seeds`)."""
        return split_seeds(tree, [g.n_seeds for g in self.groups])

    # -- state ----------------------------------------------------------------------------------
    def _init_states(self, keys: tuple) -> tuple[tuple, Progress]:
        states = self._part(self.learners.init(concat_seeds(list(keys))))
        zero = jnp.int32(0)
        return states, Progress(env_steps=zero, rounds=zero, updates=zero)

    def seed_keys(self) -> tuple:
        return tuple(g.seed_keys() for g in self.groups)

    def eval_keys(self, eval_index: int) -> tuple:
        return tuple(g.eval_keys(eval_index) for g in self.groups)

    # -- one vector step ------------------------------------------------------------------------
    def _vector_step(self, rounds: jax.Array, carry: StepCarry, keys: StepKeys) -> tuple[StepCarry, StepOut]:
        """Every member acts, the joint env batch steps once, and -- after the warm-up, from the
        second round on (``rounds``: the round's index) -- every member runs its updates in one
        scan."""
        learners, n_envs = self.learners, self.num_envs
        random_phase = carry.env_steps < self.warmup_steps
        members = jnp.arange(learners.n_members)
        obs = self.faults.inject("obs", carry.env.obs, carry.env_steps + n_envs, members)
        actions = learners.actions(carry.states, obs, keys.act, random_phase)
        next_env = jax.vmap(jax.vmap(self.env.step))(carry.env, actions)
        env_steps = carry.env_steps + n_envs
        learn = (~random_phase) & (rounds > 0)
        states, metrics = jax.lax.cond(
            learn,
            lambda st: learners.updates(st, learners.update_keys(keys.update), env_steps),
            lambda st: (st, learners.metric_zeros()),
            carry.states,
        )
        updates = carry.updates + jnp.where(learn, self.updates_per_step, 0)
        snapshots = {
            i: jax.vmap(jax.vmap(self.env.snapshot))(g.part(carry.env))
            for i, g in enumerate(self.groups)
            if g.needs_snapshots
        }
        records = StepRecord(obs["observation"], obs["achieved_goal"], actions, snapshots)
        bad = nonfinite(obs, metrics)
        return StepCarry(states, next_env, env_steps, updates), StepOut(records, metrics, learn, bad)

    def vector_step_text(self) -> str:
        """The lowered (StableHLO) text of one learning vector step, traced on abstract states:
        what structure checks and benchmarks count (e.g. its ``while`` loops: the update scan)."""
        keys = self.seed_keys()
        states, progress = jax.eval_shape(self._init_states, keys)
        states = jax.eval_shape(lambda s: concat_seeds(list(s)), states)
        env_states = jax.eval_shape(
            lambda k: jax.vmap(jax.vmap(self.env.reset))(
                jax.vmap(lambda kk: jax.random.split(kk, self.num_envs))(concat_seeds(list(k)))
            ),
            keys,
        )
        act_keys = jax.eval_shape(lambda k: concat_seeds(list(k)), keys)
        upd_keys: Any = tuple(jax.ShapeDtypeStruct((2,), jnp.uint32) for _ in self.groups)  # abstract keys
        carry = StepCarry(states, env_states, progress.env_steps, progress.updates)
        step = jax.jit(functools.partial(self._vector_step, jnp.int32(1)))
        return step.lower(carry, StepKeys(act_keys, upd_keys)).as_text()

    # -- one episode round ----------------------------------------------------------------------
    def _round(
        self, carry: tuple[SeedState, Progress], _: Any
    ) -> tuple[tuple[SeedState, Progress], tuple[RoundOut, ...]]:
        """Reset every member's envs, scan the episode's vector steps, end the round of every
        member, then the per-run channels."""
        states, progress = carry
        n_envs = self.num_envs

        def split(s: SeedState) -> tuple[SeedState, RoundKeys]:
            k = jax.random.split(s.rng, 4)
            return s.replace(rng=k[0]), RoundKeys(reset=k[1], step=k[2], update=k[3])

        states, keys = jax.vmap(split)(states)
        reset_keys = jax.vmap(lambda k: jax.random.split(k, n_envs))(keys.reset)
        env_states = jax.vmap(jax.vmap(self.env.reset))(reset_keys)  # [M, N] (M: every run's seeds)
        step_keys = jax.vmap(lambda k: jax.random.split(k, self.horizon))(keys.step).swapaxes(0, 1)
        # One key per run and vector step, from the run's first seed (per-seed keys inside).
        upd_keys = tuple(jax.random.split(keys.update[g.start], self.horizon) for g in self.groups)
        last, steps = jax.lax.scan(
            functools.partial(self._vector_step, progress.rounds),
            StepCarry(states, env_states, progress.env_steps, progress.updates),
            StepKeys(step_keys, upd_keys),
        )
        end = self.learners.end_round(
            last.states, steps.records, steps.metrics, steps.learn, steps.bad, last.env, progress.env_steps
        )
        states, proposed = self._channels(end, steps.records.snapshots, last.env)
        outs = []
        for i, (g, m, h) in enumerate(
            zip(self.groups, self._part(end.metrics), self._part(end.health), strict=True)
        ):
            m = {k: v for k, v in m.items() if k in g.metric_names}
            if i not in proposed:  # a run without end-of-round channels
                outs.append(RoundOut(m, h, None))
                continue
            outs.append(RoundOut({**m, **proposed[i].metrics}, h, proposed[i].vlm_out))
        progress = Progress(env_steps=last.env_steps, rounds=progress.rounds + 1, updates=last.updates)
        return (states, progress), tuple(outs)

    def _channels(
        self, end: RoundEnd, snaps: dict[int, Any], final_env: State
    ) -> tuple[SeedState, dict[int, Proposed]]:
        """Every channel run's counterfactuals (candidates verified in one rollout) and host
        selection, on its slice of the member axis; (states, what each channel run proposed, by
        run index, its replay written back into the states)."""
        states = end.states
        proposed: dict[int, Proposed] = {}
        for i, ch in self.channels.items():
            g = self.groups[i]
            snapshots = None
            if i in snaps:
                final_snap = jax.vmap(jax.vmap(self.env.snapshot))(g.part(final_env))
                snapshots = jax.tree.map(
                    lambda steps, last: jnp.concatenate([episode_major(steps), last[:, :, None]], axis=2),
                    snaps[i],
                    final_snap,
                )
            proposed[i] = ch.propose(g.part(states.replay), g.part(end.round), snapshots)
        verified = self._verify({i: p.pending for i, p in proposed.items() if p.pending is not None})
        replay = states.replay
        for i, ch in self.channels.items():
            p, g = proposed[i], self.groups[i]
            if i in verified:
                assert p.pending is not None, "only pending candidates are verified"
                written, post = ch.write_verified(p.replay, p.pending, verified[i])
                p = proposed[i] = p._replace(replay=written, metrics={**p.metrics, **post})
            replay = jax.tree.map(
                lambda full, part, g=g: full.at[g.start : g.stop].set(part), replay, p.replay
            )
        return states.replace(replay=replay), proposed

    def _verify(self, pending: dict[int, counterfactual.Candidates]) -> dict[int, VerifyResult]:
        """Every channel run's verifier candidates rolled out together, one rollout per candidate
        shape and verifier setting: a pack's oracle and geometric channels share one compiled
        rollout instead of tracing the physics once each. Per run index: its result."""
        results: dict[int, VerifyResult] = {}
        buckets: dict[Any, list[int]] = {}
        for i, p in pending.items():
            buckets.setdefault((p.seqs.shape[1:], self.groups[i].config.cf.verifier), []).append(i)
        for (_, vc), members in buckets.items():
            closed = any(self.groups[i].config.cf.proposer == "oracle" for i in members)

            def one_seed(cand, vc=vc, closed=closed):
                return counterfactual.verify_candidates(self.env, cand, vc, closed)

            joint = jax.vmap(one_seed)(concat_seeds([pending[i] for i in members]))
            for i, r in zip(
                members, split_seeds(joint, [self.groups[i].n_seeds for i in members]), strict=True
            ):
                results[i] = r
        return results

    # -- a chunk of rounds ----------------------------------------------------------------------
    def _run_rounds(
        self, states: tuple, progress: Progress, n_rounds: int
    ) -> tuple[tuple, Progress, tuple[RoundOut, ...]]:
        """``n_rounds`` rounds; per group what its rounds yielded, ``[n_rounds, S, ...]`` (real
        seeds only). The runs' states join on the member axis once per chunk, not per vector step."""
        joint: SeedState = concat_seeds(list(states))
        (joint, progress), outs = jax.lax.scan(self._round, (joint, progress), None, length=n_rounds)
        outs = tuple(g.layout.real(o, axis=1) for g, o in zip(self.groups, outs, strict=True))
        return self._part(joint), progress, outs

    # -- evaluation -----------------------------------------------------------------------------
    def _evaluate(self, states: tuple, keys: tuple, n_episodes: int) -> tuple:
        """Per group: (success rate [S], mean return [S]) of the deterministic policy on fresh
        episodes, every member's policy in one call."""
        reset_keys = concat_seeds([jax.vmap(lambda k: jax.random.split(k, n_episodes))(k) for k in keys])
        env_states = jax.vmap(jax.vmap(self.env.reset))(reset_keys)  # [M, E]
        # The policies' parts only: joining the replays would copy them for nothing.
        policies = concat_seeds([s.replace(replay=None) for s in states])

        def body(es, _):
            a = self.learners.greedy_actions(policies, es.obs)
            es = jax.vmap(jax.vmap(self.env.step))(es, a)
            return es, es.reward

        es, rewards = jax.lax.scan(body, env_states, None, length=self.horizon)
        success = jnp.mean(es.info["is_success"], axis=-1)
        returns = jnp.mean(jnp.sum(rewards, axis=0), axis=-1)
        return tuple(
            g.layout.real((sc, rt))
            for g, sc, rt in zip(self.groups, self._part(success), self._part(returns), strict=True)
        )
