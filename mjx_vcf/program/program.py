"""The jitted training program: one env batch stepped for one run or for a pack of runs.

Device side (one ``jax.jit``), one named function per scan level, innermost first:

* *update* (:meth:`~mjx_vcf.program.group.Group.updates`): per group, ``num_envs * utd`` sequential SAC
  updates of every seed (each: sample -> HER relabel -> update -> new priorities);
* *vector step* (:meth:`Program._vector_step`): every group acts, the joint env batch steps once,
  and every group updates (a scalar ``lax.cond`` outside the seed vmap: warm-up or learning, a
  real branch);
* *round* (:meth:`Program._round`): reset ``num_envs`` envs per seed, scan the 50 vector steps of
  the episode, then store the finished episodes, update the normalisers and write the
  counterfactuals (:meth:`~mjx_vcf.program.group.Group.end_round`, every group's candidates verified in
  one rollout);
* *chunk* (:meth:`Program._run_rounds`, jitted as ``run_rounds``): scan ``n`` rounds.

All seeds run in lockstep through ``vmap``. A single run is a pack of one: states, keys and
outputs are always tuples with one entry per group (config), ``(states,)`` for a lone run. What
crosses between the scan levels and between the Program and its groups is named:
:class:`StepCarry`, :class:`StepKeys`, :class:`StepOut`, :class:`RoundKeys` here,
:class:`~mjx_vcf.program.group.StepRecord`, :class:`~mjx_vcf.program.group.RoundEnd` and
:class:`~mjx_vcf.program.group.RoundOut` (what ``run_rounds`` returns per group) in the group.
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
from flax import struct

import envs
from mjx_vcf.channels import counterfactual
from mjx_vcf.channels.verifier import VerifyResult
from mjx_vcf.config.fields import fields_with_role
from mjx_vcf.config.train import ConfigError, TrainConfig
from mjx_vcf.program import distributed, faults
from mjx_vcf.program.group import Group, RoundEnd, RoundOut, SeedState, StepRecord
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
    """What the vector steps of a round carry: every group's seed states, the joint env batch,
    and the shared counters."""

    states: tuple[SeedState, ...]  # per group
    env: State  # [S, N] over every group's seeds
    env_steps: jax.Array
    updates: jax.Array


class StepOut(NamedTuple):
    """What one vector step yields (stacked to ``[T, ...]`` by the round's scan), per group."""

    records: tuple[StepRecord, ...]
    metrics: tuple[dict[str, jax.Array], ...]  # the step's update metrics [S]
    learn: jax.Array  # () bool, whether the step updated the learners
    bad: tuple[dict[str, jax.Array], ...]  # [S] non-finite flags (mjx_vcf.program.health.nonfinite)


class StepKeys(NamedTuple):
    """One vector step's keys, per group (the round's scan slices them off ``[T, ...]``)."""

    act: tuple[jax.Array, ...]  # [S, 2] each seed's exploration key
    update: tuple[jax.Array, ...]  # [2] the step's update key (split per seed by Group.updates)


class RoundKeys(NamedTuple):
    """One group's per-seed keys of a round, split off each seed's own key."""

    reset: jax.Array  # [S] the round's env resets
    step: jax.Array  # [S] the exploration actions
    update: jax.Array  # [S] the SAC updates (only the first seed's is used: per-seed keys inside)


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
    """The compiled pieces of a run or of a pack of runs: env, groups and the jitted
    init/round/eval functions.

    ``Program(configs)`` holds one :class:`~mjx_vcf.program.group.Group` per config; several configs form
    a *pack* (:func:`~mjx_vcf.program.packing.check_packable`) and every vector step steps all groups'
    envs as one batch. States, keys and metrics are tuples with one entry per config."""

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
        self.groups = tuple(Group(c, self.env, distributed.SeedLayout(tuple(c.seeds), mesh)) for c in configs)
        g0 = self.groups[0]
        self.num_envs = first.num_envs
        self.updates_per_step = g0.updates_per_step
        self.steps_per_round = first.num_envs * self.horizon
        self.warmup_steps = first.warmup_steps
        self.faults = g0.faults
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
        """A tree along the joint seed axis -> one per group (inverse of :func:`concat_seeds`)."""
        return split_seeds(tree, [g.n_seeds for g in self.groups])

    # -- state ----------------------------------------------------------------------------------
    def _init_states(self, keys: tuple) -> tuple[tuple, Progress]:
        states = tuple(jax.vmap(g.init_seed)(k) for g, k in zip(self.groups, keys, strict=True))
        zero = jnp.int32(0)
        return states, Progress(env_steps=zero, rounds=zero, updates=zero)

    def seed_keys(self) -> tuple:
        return tuple(g.seed_keys() for g in self.groups)

    def eval_keys(self, eval_index: int) -> tuple:
        return tuple(g.eval_keys(eval_index) for g in self.groups)

    # -- one vector step ------------------------------------------------------------------------
    def _vector_step(self, rounds: jax.Array, carry: StepCarry, keys: StepKeys) -> tuple[StepCarry, StepOut]:
        """Every group acts, the joint env batch steps once, and -- after the warm-up, from the
        second round on (``rounds``: the round's index) -- every group runs its updates."""
        groups, n_envs = self.groups, self.num_envs
        random_phase = carry.env_steps < self.warmup_steps
        obs = self.faults.inject("obs", carry.env.obs, carry.env_steps + n_envs)
        obs_g = self._part(obs)
        actions_g = [
            g.actions(s, o, k, random_phase)
            for g, s, o, k in zip(groups, carry.states, obs_g, keys.act, strict=True)
        ]
        next_env = jax.vmap(jax.vmap(self.env.step))(carry.env, concat_seeds(actions_g))
        env_steps = carry.env_steps + n_envs
        learn = (~random_phase) & (rounds > 0)
        new_states, metrics = [], []
        for g, s, k in zip(groups, carry.states, keys.update, strict=True):
            s, m = jax.lax.cond(
                learn,
                lambda st, g=g, k=k: g.updates(st, k, env_steps),
                lambda st, g=g: (st, g.metric_zeros()),
                s,
            )
            new_states.append(s)
            metrics.append(m)
        updates = carry.updates + jnp.where(learn, self.updates_per_step, 0)
        env_g = self._part(carry.env) if any(g.needs_snapshots for g in groups) else (None,) * len(groups)
        records = tuple(
            StepRecord(
                o["observation"],
                o["achieved_goal"],
                a,
                jax.vmap(jax.vmap(self.env.snapshot))(e) if g.needs_snapshots else None,
            )
            for g, o, a, e in zip(groups, obs_g, actions_g, env_g, strict=True)
        )
        bad = tuple(nonfinite(o, m) for o, m in zip(obs_g, metrics, strict=True))
        return (
            StepCarry(tuple(new_states), next_env, env_steps, updates),
            StepOut(records, tuple(metrics), learn, bad),
        )

    # -- one episode round ----------------------------------------------------------------------
    def _round(
        self, carry: tuple[tuple, Progress], _: Any
    ) -> tuple[tuple[tuple, Progress], tuple[RoundOut, ...]]:
        """Reset every seed's envs, scan the episode's vector steps, end the round of every group."""
        states, progress = carry
        groups, n_envs = self.groups, self.num_envs

        def split(s: SeedState) -> tuple[SeedState, RoundKeys]:
            k = jax.random.split(s.rng, 4)
            return s.replace(rng=k[0]), RoundKeys(reset=k[1], step=k[2], update=k[3])

        split_g = [jax.vmap(split)(s) for s in states]
        states = tuple(s for s, _ in split_g)
        keys_g = [keys for _, keys in split_g]
        reset_keys = concat_seeds([jax.vmap(lambda k: jax.random.split(k, n_envs))(k.reset) for k in keys_g])
        env_states = jax.vmap(jax.vmap(self.env.reset))(reset_keys)  # [S, N] (S: every group's seeds)
        step_keys = tuple(
            jax.vmap(lambda k: jax.random.split(k, self.horizon))(k.step).swapaxes(0, 1) for k in keys_g
        )
        upd_keys = tuple(jax.random.split(k.update[0], self.horizon) for k in keys_g)  # per-seed keys inside
        last, steps = jax.lax.scan(
            functools.partial(self._vector_step, progress.rounds),
            StepCarry(states, env_states, progress.env_steps, progress.updates),
            StepKeys(step_keys, upd_keys),
        )
        ends = [
            g.end_round(s, r, m, steps.learn, b, f, progress.env_steps)
            for g, s, r, m, b, f in zip(
                groups,
                last.states,
                steps.records,
                steps.metrics,
                steps.bad,
                self._part(last.env),
                strict=True,
            )
        ]
        verified = self._verify(ends)
        finished = [g.finish_round(e, r) for g, e, r in zip(groups, ends, verified, strict=True)]
        progress = Progress(env_steps=last.env_steps, rounds=progress.rounds + 1, updates=last.updates)
        return (tuple(s for s, _ in finished), progress), tuple(out for _, out in finished)

    def _verify(self, ends: list[RoundEnd]) -> list[VerifyResult | None]:
        """Every group's verifier candidates rolled out together, one rollout per candidate shape
        and verifier setting: a pack's oracle and geometric channels share one compiled rollout
        instead of tracing the physics once each. Per group: its result, or None."""
        pending = [e.pending for e in ends]
        results: list[VerifyResult | None] = [None] * len(pending)
        buckets: dict[Any, list[int]] = {}
        for i, (g, p) in enumerate(zip(self.groups, pending, strict=True)):
            if p is not None:
                buckets.setdefault((p.seqs.shape[1:], g.config.cf.verifier), []).append(i)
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
        seeds only)."""
        (states, progress), outs = jax.lax.scan(self._round, (tuple(states), progress), None, length=n_rounds)
        outs = tuple(g.layout.real(o, axis=1) for g, o in zip(self.groups, outs, strict=True))
        return states, progress, outs

    # -- evaluation -----------------------------------------------------------------------------
    def _evaluate(self, states: tuple, keys: tuple, n_episodes: int) -> tuple:
        """Per group: (success rate [S], mean return [S]) of the deterministic policy on fresh
        episodes."""
        reset_keys = concat_seeds([jax.vmap(lambda k: jax.random.split(k, n_episodes))(k) for k in keys])
        env_states = jax.vmap(jax.vmap(self.env.reset))(reset_keys)  # [S, E]

        def body(es, _):
            obs_g = self._part(es.obs)
            a = concat_seeds(
                [g.greedy_actions(s, o) for g, s, o in zip(self.groups, states, obs_g, strict=True)]
            )
            es = jax.vmap(jax.vmap(self.env.step))(es, a)
            return es, es.reward

        es, rewards = jax.lax.scan(body, env_states, None, length=self.horizon)
        success = jnp.mean(es.info["is_success"], axis=-1)
        returns = jnp.mean(jnp.sum(rewards, axis=0), axis=-1)
        return tuple(
            g.layout.real((sc, rt))
            for g, sc, rt in zip(self.groups, self._part(success), self._part(returns), strict=True)
        )
