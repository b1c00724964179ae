"""The jitted training program and its thin host loop.

Device side (one ``jax.jit``): a ``lax.scan`` over *episode rounds*; a round resets ``num_envs``
envs per seed, then scans the 50 env steps of the episode, each step being act -> step envs ->
``num_envs * utd`` SAC updates (each: sample -> HER relabel -> update -> new priorities); at the
round's end the finished episodes enter the replay ring and the normalisers. All seeds run in
lockstep inside the same program through ``vmap``; the warm-up / learning switch is a scalar
``lax.cond`` outside the seed vmap, so it stays a real branch.

Host side (:class:`Trainer`): runs one chunk of rounds per evaluation interval, evaluates, logs,
checkpoints, and resumes from the newest complete checkpoint.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
from mjx_vcf import checkpoint, counterfactual, distributed, faults, normalizer, sac
from mjx_vcf.config import ConfigError, TrainConfig
from mjx_vcf.replay import buffer, her, sampling
from mjx_vcf.runlog import RunLogger, plot_learning_curve, write_json_atomic, write_text_atomic


class TrainingDiverged(RuntimeError):
    """A non-finite value appeared; the message names where. The last checkpoint is kept."""


@struct.dataclass
class SeedState:
    """Everything one seed learns with (vmapped over seeds)."""

    sac: sac.SACState
    obs_stats: normalizer.RunningStats
    goal_stats: normalizer.RunningStats
    replay: buffer.ReplayState
    rng: jax.Array  # raw uint32[2] key (checkpoint-friendly)


@struct.dataclass
class Progress:
    """Counters shared by all seeds (they run in lockstep)."""

    env_steps: jax.Array  # () int32, env steps per seed so far
    rounds: jax.Array  # () int32, episode rounds so far
    updates: jax.Array  # () int32, gradient updates per seed so far


PER_GROUP_FIELDS = frozenset(
    {
        "method",
        "replay_capacity",
        "seeds",
        "normalize_obs",
        "norm_clip",
        "obs_clip",
        "sac",
        "her",
        "sampler",
        "localizer",
        "cf",
        "vlm",
        "out_dir",
        "tensorboard",
        "progress",
    }
)
"""TrainConfig fields in which the runs of one packed Program may differ (each keeps its own
learners, replay, sampler and channels); every other field -- the env and its physics, the env
count, UTD and the schedule -- is shared, because the pack steps one env batch in lockstep."""


def _shared_fields(config: TrainConfig) -> dict[str, Any]:
    """The fields every run of a pack must agree on (all but :data:`PER_GROUP_FIELDS`)."""
    return {k: v for k, v in config.to_dict().items() if k not in PER_GROUP_FIELDS}


def pack_key(config: TrainConfig) -> str:
    """Runs with equal keys can share one packed Program (:data:`PER_GROUP_FIELDS` may differ)."""
    return json.dumps(_shared_fields(config), sort_keys=True)


def check_packable(configs: tuple[TrainConfig, ...]) -> None:
    """Raise ConfigError unless ``configs`` can run as one packed Program."""
    if not configs:
        raise ConfigError("a packed program needs at least one run")
    first = _shared_fields(configs[0])
    for c in configs[1:]:
        other = _shared_fields(c)
        differ = sorted(k for k in first if first[k] != other[k])
        if differ:
            raise ConfigError(
                f"runs {configs[0].method!r} and {c.method!r} cannot share a packed program: they differ in "
                f"{', '.join(differ)} (only {', '.join(sorted(PER_GROUP_FIELDS))} may differ)"
            )
    host = [c.method for c in configs if c.needs_vlm]
    if host and len(configs) > 1:
        raise ConfigError(f"host-VLM runs ({', '.join(host)}) cannot be packed; run them on their own")
    if len(configs) > 1 and configs[0].devices not in (None, 1):
        raise ConfigError("a packed program runs on one device; leave devices unset")


def _concat(trees: Any) -> Any:
    """Trees of equal structure -> one, concatenated along the leading (seed) axis."""
    trees = list(trees)
    if len(trees) == 1:
        return trees[0]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *trees)


def _split(tree: Any, sizes: list[int]) -> tuple:
    """Inverse of :func:`_concat` for leading-axis ``sizes``."""
    if len(sizes) == 1:
        return (tree,)
    bounds = np.cumsum([0, *sizes]).tolist()
    return tuple(jax.tree.map(lambda x, a=a, b=b: x[a:b], tree) for a, b in itertools.pairwise(bounds))


class Group:
    """One run's part of a :class:`Program`: its config, seeds, networks and per-seed learning
    code (acting, SAC/replay updates, the end-of-round insert/localise/counterfactual step).

    A Program of one group is an ordinary run. A packed Program holds several groups -- e.g. the
    methods of a grid row -- that step ONE env batch together: the physics (the bulk of the program
    and of its compile time) is traced and compiled once, and each group's learners see exactly
    the transitions their own policy produced."""

    def __init__(self, config: TrainConfig, env: Any, layout: distributed.SeedLayout):
        self.config = config
        self.env = env
        self.layout = layout
        self.n_seeds = layout.size
        self.obs_size = env.observation_size
        self.goal_size = env.goal_size
        self.action_size = env.action_size
        self.horizon = env.max_episode_steps  # the task registry's (envs.tasks), as the config's
        self.nets = sac.make_nets(config.sac, self.action_size)
        self.num_envs = config.num_envs
        self.updates_per_step = int(round(config.num_envs * config.utd))
        # Test-only corrupted values (MJX_VCF_FAULT, mjx_vcf.faults); empty: nothing is traced.
        self.faults = faults.FaultPlan.from_env(stride=config.num_envs)
        # VLM work happens on host threads between chunks (mjx_vcf.vlm_channel).
        self.host_vlm = config.needs_vlm
        # Per-step physics snapshots are kept only when something forks from them.
        self.needs_snapshots = config.cf.enabled or self.host_vlm

    # -- state ----------------------------------------------------------------------------------
    def _init_seed(self, key: jax.Array) -> SeedState:
        c = self.config
        k_sac, k_rng = jax.random.split(key)
        replay = buffer.init(c.replay_capacity, self.horizon, self.obs_size, self.goal_size, self.action_size)
        replay = replay.replace(
            priority=sampling.init_priority(c.sampler, replay.capacity_episodes, self.horizon)
        )
        return SeedState(
            sac=sac.init(self.nets, k_sac, self.obs_size + self.goal_size, self.action_size, c.sac),
            obs_stats=normalizer.init(self.obs_size),
            goal_stats=normalizer.init(self.goal_size),
            replay=replay,
            rng=k_rng,
        )

    def seed_keys(self) -> jax.Array:
        return jnp.stack([jax.random.PRNGKey(s) for s in self.layout.all_seeds])

    def eval_keys(self, eval_index: int) -> jax.Array:
        # Evaluation episodes depend only on (seed, evaluation index): a resumed run and an
        # uninterrupted run evaluate on the same episodes.
        return jnp.stack(
            [jax.random.fold_in(jax.random.PRNGKey(s + 1_000_003), eval_index) for s in self.layout.all_seeds]
        )

    # -- policy inputs --------------------------------------------------------------------------
    def _inputs(self, s: SeedState, obs: jax.Array, goal: jax.Array) -> jax.Array:
        c = self.config
        obs = jnp.clip(obs, -c.obs_clip, c.obs_clip)
        if c.normalize_obs:
            obs = normalizer.normalize(s.obs_stats, obs, c.norm_clip)
            goal = normalizer.normalize(s.goal_stats, goal, c.norm_clip)
        return jnp.concatenate([obs, goal], axis=-1)

    def _act(self, s: SeedState, obs: dict, rng: jax.Array, random_phase: jax.Array) -> jax.Array:
        k_pol, k_rand = jax.random.split(rng)
        x = self._inputs(s, obs["observation"], obs["desired_goal"])
        policy = sac.policy_action(self.nets, s.sac.actor_params, x, k_pol)
        uniform = jax.random.uniform(k_rand, policy.shape, policy.dtype, -1.0, 1.0)
        return jnp.where(random_phase, uniform, policy)

    def actions(self, states: SeedState, obs: dict, keys: jax.Array, random_phase: jax.Array) -> jax.Array:
        """``[S, N, A]`` exploration actions of every seed's envs (``keys [S]``)."""
        return jax.vmap(
            lambda s, o, k: jax.vmap(self._act, in_axes=(None, 0, 0, None))(
                s, o, jax.random.split(k, self.num_envs), random_phase
            )
        )(states, obs, keys)

    def greedy_actions(self, states: SeedState, obs: dict) -> jax.Array:
        """``[S, E, A]`` deterministic (evaluation) actions."""

        def one(s: SeedState, o: dict) -> jax.Array:
            x = self._inputs(s, o["observation"], o["desired_goal"])
            return sac.policy_action(self.nets, s.sac.actor_params, x, None)

        return jax.vmap(one)(states, obs)

    # -- learning -------------------------------------------------------------------------------
    def _update_one(self, s: SeedState, key: jax.Array, env_steps: jax.Array) -> tuple[SeedState, dict]:
        c = self.config
        k_sample, k_her, k_sac = jax.random.split(key, 3)
        ep, t, weight = sampling.sample(s.replay, k_sample, c.sac.batch_size, env_steps, c.sampler)
        tb = her.make_batch(k_her, s.replay, ep, t, self.env.compute_reward, c.her)
        batch = sac.Batch(
            x=self._inputs(s, tb.obs, tb.goal),
            action=tb.action,
            reward=self.faults.inject("reward", tb.reward, env_steps),
            next_x=self._inputs(s, tb.next_obs, tb.goal),
            weight=self.faults.inject("loss", weight, env_steps),
        )
        new_sac, metrics, td_abs = sac.update(self.nets, s.sac, batch, k_sac, c.sac)
        td_abs = self.faults.inject("priority", td_abs, env_steps)
        replay = sampling.update(s.replay, ep, t, td_abs, c.sampler)  # unusable |TD|: insertion priority
        metrics = {
            **metrics,
            "reward_mean": jnp.mean(batch.reward),
            "relabelled": jnp.mean(tb.relabelled),
            "td_rejected": sampling.rejected_td(td_abs, c.sampler).astype(jnp.float32),
        }
        return s.replace(sac=new_sac, replay=replay), metrics

    def updates(self, states: SeedState, key: jax.Array, env_steps: jax.Array) -> tuple[SeedState, dict]:
        """``updates_per_step`` sequential updates of every seed."""
        keys = self.layout.split(key, self.updates_per_step)  # [updates, seeds, 2]

        def body(st, k):
            return jax.vmap(self._update_one, in_axes=(0, 0, None))(st, k, env_steps)

        states, metrics = jax.lax.scan(body, states, keys)
        return states, {
            k: (jnp.sum if k == "td_rejected" else jnp.mean)(m, axis=0) for k, m in metrics.items()
        }

    def metric_zeros(self) -> dict:
        names = (
            "critic_loss",
            "actor_loss",
            "alpha_loss",
            "alpha",
            "q_mean",
            "entropy",
            "td_abs_mean",
            "reward_mean",
            "relabelled",
            "td_rejected",
        )
        return {k: jnp.zeros((self.n_seeds,), jnp.float32) for k in names}

    # -- end of an episode round ----------------------------------------------------------------
    def end_round(
        self,
        states: SeedState,
        records: tuple,
        metrics: dict,
        learned: jax.Array,
        bad: dict,
        final_env: Any,
        start_env_steps: jax.Array,
    ) -> tuple[SeedState, dict, Any]:
        """Turn the round's per-step records (``[T, S, N, ...]``) into stored episodes, run every
        seed's end of round up to the verifier and reduce the round's metrics to ``[S]``; returns
        (states, metrics, verifier candidates or None) for :meth:`finish_round`."""
        health = _first_nonfinite(bad, final_env.obs, start_env_steps, self.num_envs, self.horizon)
        health["td_rejected"] = jnp.sum(metrics.pop("td_rejected"), axis=0)
        overflowed = getattr(self.env.physics, "overflowed", None)  # warp: a shared buffer ran out
        if overflowed is not None:
            health["physics_overflow"] = jnp.sum(jax.vmap(jax.vmap(overflowed))(final_env.physics), axis=-1)
        obs_t, ag_t, act_t, snap_t = records  # [T, S, N, ...]

        def episode_major(x):  # [T, S, N, ...] -> [S, N, T, ...]
            return jnp.moveaxis(x, 0, 2)

        obs = jnp.concatenate([episode_major(obs_t), final_env.obs["observation"][:, :, None]], axis=2)
        ag = jnp.concatenate([episode_major(ag_t), final_env.obs["achieved_goal"][:, :, None]], axis=2)
        batch = buffer.EpisodeBatch(
            obs=obs,
            achieved_goal=ag,
            desired_goal=final_env.obs["desired_goal"],
            action=episode_major(act_t),
        )
        if self.needs_snapshots:
            final_snap = jax.vmap(jax.vmap(self.env.snapshot))(final_env)
            snapshots = jax.tree.map(
                lambda steps, last: jnp.concatenate([episode_major(steps), last[:, :, None]], axis=2),
                snap_t,
                final_snap,
            )
        else:
            snapshots = None
        success = final_env.info["is_success"]  # [S, N]
        finish_keys = jax.vmap(lambda s: jax.random.fold_in(s.rng, 1))(states)
        states, post, pending = jax.vmap(self._store_round)(states, batch, snapshots, success, finish_keys)
        n_learn = jnp.maximum(jnp.sum(learned), 1)
        round_metrics = jax.tree.map(lambda m: jnp.sum(m, axis=0) / n_learn, metrics)  # [S]
        round_metrics["train_success"] = jnp.mean(final_env.info["is_success"], axis=1)
        round_metrics["learning"] = jnp.broadcast_to(jnp.any(learned), (self.n_seeds,)).astype(jnp.float32)
        round_metrics.update(post)
        round_metrics["health"] = health  # popped by the host loop: checked, never averaged
        return states, round_metrics, pending

    def finish_round(
        self, states: SeedState, round_metrics: dict, pending: Any, result: Any
    ) -> tuple[SeedState, dict]:
        """Write the verified counterfactuals of a round (``pending``: this group's candidates,
        ``result``: their rollouts, verified by the Program together with every other group's;
        both None for a group that does not verify on device)."""
        if pending is None:
            return states, round_metrics
        states, post = jax.vmap(self._write_verified)(states, pending, result)
        return states, {**round_metrics, **post}

    def _write_channel(
        self, replay: buffer.ReplayState, out: counterfactual.ChannelOutput
    ) -> tuple[Any, dict]:
        replay, cf_slots, _ = buffer.add(replay, out.episodes, out.mask, buffer.SOURCE_COUNTERFACTUAL)
        replay = sampling.on_insert(replay, cf_slots, self.config.sampler)
        metrics = {
            "cf_proposals": out.proposals.astype(jnp.float32),
            "cf_accepted": out.accepted.astype(jnp.float32),
            "cf_written": jnp.sum(out.mask).astype(jnp.float32),
        }
        return replay, metrics

    def _cf_share(self, replay: buffer.ReplayState) -> dict:
        if not self.config.cf.enabled:
            return {}
        stored = replay.episode_id >= 0
        share = jnp.sum(stored & (replay.source == buffer.SOURCE_COUNTERFACTUAL)) / jnp.maximum(
            jnp.sum(stored), 1
        )
        return {"cf_buffer_share": share}

    def _write_verified(self, s: SeedState, pending: Any, result: Any) -> tuple[SeedState, dict]:
        out = counterfactual.channel_output(self.config.cf, pending.forks, result)
        replay, metrics = self._write_channel(s.replay, out)
        return s.replace(replay=replay), {**metrics, **self._cf_share(replay)}

    def _store_round(
        self, s: SeedState, b: buffer.EpisodeBatch, snapshots: Any, success: jax.Array, key: jax.Array
    ) -> tuple[SeedState, dict, Any]:
        """One seed's end of round up to the verifier: store the episodes, localise failures,
        update the normalisers, run the 'goal' channel; a verifying channel returns its candidates
        (else None) for the Program's one rollout of every group's candidates."""
        c = self.config
        replay, slots, ids = buffer.add(s.replay, b)
        replay = sampling.on_insert(replay, slots, c.sampler)
        obs_stats = normalizer.update(s.obs_stats, jnp.clip(b.obs, -c.obs_clip, c.obs_clip))
        goal_stats = normalizer.update(normalizer.update(s.goal_stats, b.desired_goal), b.achieved_goal)
        metrics: dict[str, jax.Array] = {}
        failed = success < 0.5
        if c.localizer == "geometric" or c.cf.on_device:
            t_fail, score = counterfactual.localise(c.env, b)
        if c.localizer == "geometric":
            replay, applied, _ = buffer.set_localisation(replay, slots, ids, t_fail, score, failed)
            replay = sampling.on_localisation(replay, slots, applied, c.sampler)
            metrics["localised"] = jnp.sum(applied).astype(jnp.float32)
        pending = None
        if c.cf.on_device:
            active = jnp.mean(success) >= c.cf.min_success
            rnd = counterfactual.Round(
                episodes=b, snapshots=snapshots, success=success, slots=slots, episode_ids=ids
            )
            if counterfactual.verifies(c.cf):
                pending = counterfactual.channel_candidates(self.env, key, rnd, t_fail, c.cf, active)
            else:
                out = counterfactual.goal_channel(key, rnd, t_fail, c.cf, active)
                replay, written = self._write_channel(replay, out)
                metrics.update(written)
        if self.host_vlm:
            from mjx_vcf.vlm_channel import select_for_host

            metrics["vlm_out"] = select_for_host(
                jax.random.fold_in(key, 7), b, snapshots, success, slots, ids, c.vlm.max_per_round
            )
        if pending is None:
            metrics.update(self._cf_share(replay))
        return s.replace(replay=replay, obs_stats=obs_stats, goal_stats=goal_stats), metrics, pending


def max_worlds(configs: tuple[TrainConfig, ...], mesh=None) -> int:
    """The most envs any one vmapped env call of a program steps: training (every group's seeds x
    num_envs), evaluation (seeds x eval_episodes) or the verifier (seeds x forks x candidates, twice
    for a pack's mixed oracle/geometric rollout). Sizes the warp backend's shared contact buffer."""
    seeds = sum(distributed.padded_size(len(c.seeds), mesh) for c in configs)
    per_seed = max(
        max(c.num_envs, c.eval_episodes, 2 * c.cf.forks_per_round * c.cf.candidates) for c in configs
    )
    return seeds * per_seed


class Program:
    """The compiled pieces of a run (or of a pack of runs): env, groups and the jitted
    round/eval functions.

    ``Program(config)`` is one run; its states, keys and metrics are those of its one group.
    ``Program([config, ...])`` is a *pack* (:func:`check_packable`): states, keys and metrics are
    tuples with one entry per config, and every vector step steps all groups' envs as one batch."""

    def __init__(self, config: TrainConfig | tuple[TrainConfig, ...] | list[TrainConfig], mesh=None):
        """``mesh``: split the seed axis over these devices (mjx_vcf.distributed; None: one device;
        single runs only). ``config.devices`` is resolved into a mesh by Trainer, not here."""
        self.packed = not isinstance(config, TrainConfig)
        configs = tuple(config) if self.packed else (config,)
        if self.packed:
            check_packable(configs)
            if mesh is not None:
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
        self.obs_size, self.goal_size, self.action_size = g0.obs_size, g0.goal_size, g0.action_size
        self.num_envs = first.num_envs
        self.updates_per_step = g0.updates_per_step
        self.steps_per_round = first.num_envs * self.horizon
        self.warmup_steps = first.warmup_steps
        self.faults = g0.faults
        self.host_vlm = g0.host_vlm
        if mesh is not None and self.host_vlm:
            raise ConfigError("the host VLM channel does not run on a device mesh yet; leave devices unset")
        if not self.packed:  # a single run's group, as the rest of the code base addresses it
            self.config, self.layout, self.nets, self.n_seeds = g0.config, g0.layout, g0.nets, g0.n_seeds
            self.needs_snapshots = g0.needs_snapshots
            self._inputs = g0._inputs
        # Sharding of each argument / output (no-ops without a mesh). Keys come in replicated: host
        # arrays may only enter a multi-host program that way, and they are tiny.
        seeds, rep = "seeds", "replicated"
        lay = g0.layout
        self.run_rounds = lay.jit(
            self._run_rounds, (seeds, rep), (seeds, rep, rep), static_argnums=(2,), donate_argnums=(0,)
        )
        self.evaluate = lay.jit(self._evaluate, (seeds, rep), rep, static_argnums=(2,))
        self.init_states = lay.jit(self._init_states, (rep,), (seeds, rep))

    # -- one group or a tuple of them -----------------------------------------------------------
    def _as_groups(self, x: Any) -> tuple:
        return tuple(x) if self.packed else (x,)

    def _from_groups(self, xs: Any) -> Any:
        return tuple(xs) if self.packed else xs[0]

    def _part(self, tree: Any) -> tuple:
        """A tree along the joint seed axis -> one per group (inverse of :func:`_concat`)."""
        return _split(tree, [g.n_seeds for g in self.groups])

    def _verify(self, pending: list) -> list:
        """Every group's verifier candidates rolled out together, one rollout per candidate shape
        and verifier setting: a pack's oracle and geometric channels share one compiled rollout
        instead of tracing the physics once each. Per group: its result, or None."""
        results: list = [None] * len(pending)
        buckets: dict[Any, list[int]] = {}
        for i, (g, p) in enumerate(zip(self.groups, pending, strict=True)):
            if p is not None:
                buckets.setdefault((p.seqs.shape[1:], g.config.cf.verifier), []).append(i)
        for (_, vc), members in buckets.items():
            closed = any(self.groups[i].config.cf.proposer == "oracle" for i in members)

            def one_seed(cand, vc=vc, closed=closed):
                return counterfactual.verify_candidates(self.env, cand, vc, closed)

            joint = jax.vmap(one_seed)(_concat([pending[i] for i in members]))
            for i, r in zip(members, _split(joint, [self.groups[i].n_seeds for i in members]), strict=True):
                results[i] = r
        return results

    # -- state ----------------------------------------------------------------------------------
    def _init_states(self, keys: Any) -> tuple[Any, Progress]:
        states = [jax.vmap(g._init_seed)(k) for g, k in zip(self.groups, self._as_groups(keys), strict=True)]
        zero = jnp.int32(0)
        return self._from_groups(states), Progress(env_steps=zero, rounds=zero, updates=zero)

    def seed_keys(self) -> Any:
        return self._from_groups([g.seed_keys() for g in self.groups])

    def eval_keys(self, eval_index: int) -> Any:
        return self._from_groups([g.eval_keys(eval_index) for g in self.groups])

    # -- one episode round ----------------------------------------------------------------------
    def _round(self, carry: tuple[tuple, Progress], _: Any) -> tuple[tuple[tuple, Progress], tuple]:
        states, progress = carry
        groups, n_envs = self.groups, self.num_envs

        def split(s: SeedState):
            k = jax.random.split(s.rng, 4)
            return s.replace(rng=k[0]), k[1], k[2], k[3]

        parts = [jax.vmap(split)(s) for s in states]
        states = tuple(p[0] for p in parts)
        reset_keys = _concat([jax.vmap(lambda k: jax.random.split(k, n_envs))(p[1]) for p in parts])
        env_states = jax.vmap(jax.vmap(self.env.reset))(reset_keys)  # [S, N] (S: every group's seeds)
        step_keys = tuple(
            jax.vmap(lambda k: jax.random.split(k, self.horizon))(p[2]).swapaxes(0, 1) for p in parts
        )
        upd_keys = tuple(jax.random.split(p[3][0], self.horizon) for p in parts)  # per-seed keys inside

        def step(carry, inputs):
            states, env_states, env_steps, updates = carry
            keys_t, upd_key = inputs
            random_phase = env_steps < self.warmup_steps
            obs = self.faults.inject("obs", env_states.obs, env_steps + n_envs)
            obs_g = self._part(obs)
            actions_g = [
                g.actions(s, o, k, random_phase)
                for g, s, o, k in zip(groups, states, obs_g, keys_t, strict=True)
            ]
            next_env = jax.vmap(jax.vmap(self.env.step))(env_states, _concat(actions_g))
            env_steps = env_steps + n_envs
            learn = (~random_phase) & (progress.rounds > 0)
            new_states, metrics = [], []
            for g, s, k in zip(groups, states, upd_key, strict=True):
                s, m = jax.lax.cond(
                    learn,
                    lambda st, g=g, k=k: g.updates(st, k, env_steps),
                    lambda st, g=g: (st, g.metric_zeros()),
                    s,
                )
                new_states.append(s)
                metrics.append(m)
            updates = updates + jnp.where(learn, self.updates_per_step, 0)
            env_g = (
                self._part(env_states) if any(g.needs_snapshots for g in groups) else (None,) * len(groups)
            )
            records = tuple(
                (
                    o["observation"],
                    o["achieved_goal"],
                    a,
                    jax.vmap(jax.vmap(self.env.snapshot))(e) if g.needs_snapshots else None,
                )
                for g, o, a, e in zip(groups, obs_g, actions_g, env_g, strict=True)
            )
            bad = tuple(_nonfinite(o, m) for o, m in zip(obs_g, metrics, strict=True))
            return (tuple(new_states), next_env, env_steps, updates), (records, tuple(metrics), learn, bad)

        (states, final_env, env_steps, updates), (records, metrics, learned, bad) = jax.lax.scan(
            step, (states, env_states, progress.env_steps, progress.updates), (step_keys, upd_keys)
        )
        outs = [
            g.end_round(s, r, m, learned, b, f, progress.env_steps)
            for g, s, r, m, b, f in zip(
                groups, states, records, metrics, bad, self._part(final_env), strict=True
            )
        ]
        verified = self._verify([o[2] for o in outs])
        outs = [g.finish_round(o[0], o[1], o[2], r) for g, o, r in zip(groups, outs, verified, strict=True)]
        progress = Progress(env_steps=env_steps, rounds=progress.rounds + 1, updates=updates)
        return (tuple(o[0] for o in outs), progress), tuple(o[1] for o in outs)

    def _run_rounds(self, states: Any, progress: Progress, n_rounds: int):
        carry = (self._as_groups(states), progress)
        (states, progress), metrics = jax.lax.scan(self._round, carry, None, length=n_rounds)
        metrics = [g.layout.real(m, axis=1) for g, m in zip(self.groups, metrics, strict=True)]
        return self._from_groups(states), progress, self._from_groups(metrics)  # metrics [n_rounds, S]

    # -- evaluation -----------------------------------------------------------------------------
    def _evaluate(self, states: Any, keys: Any, n_episodes: int) -> Any:
        """(success rate [S], mean return [S]) of the deterministic policy on fresh episodes (per
        group, for a pack)."""
        states = self._as_groups(states)
        reset_keys = _concat(
            [jax.vmap(lambda k: jax.random.split(k, n_episodes))(k) for k in self._as_groups(keys)]
        )
        env_states = jax.vmap(jax.vmap(self.env.reset))(reset_keys)  # [S, E]

        def body(es, _):
            obs_g = self._part(es.obs)
            a = _concat([g.greedy_actions(s, o) for g, s, o in zip(self.groups, states, obs_g, strict=True)])
            es = jax.vmap(jax.vmap(self.env.step))(es, a)
            return es, es.reward

        es, rewards = jax.lax.scan(body, env_states, None, length=self.horizon)
        success = jnp.mean(es.info["is_success"], axis=-1)
        returns = jnp.mean(jnp.sum(rewards, axis=0), axis=-1)
        out = [
            g.layout.real((sc, rt))
            for g, sc, rt in zip(self.groups, self._part(success), self._part(returns), strict=True)
        ]
        return self._from_groups(out)


HEALTH_SOURCES = ("observation", "reward", "critic_loss", "actor_loss", "alpha_loss")
"""Where non-finite values are looked for at every vector step, upstream first (a NaN observation
becomes a NaN reward and loss later, so the earliest step and the first source name the cause)."""


def committed(tree: Any) -> Any:
    """Every array of ``tree`` committed to the sharding it already has.

    A checkpoint restores committed arrays while jit outputs (fresh states) are uncommitted, and
    jit lowers the two to different programs (the committed one carries explicit sharding
    annotations). Without this, a resumed run missed the persistent compilation cache and
    recompiled its whole training program: on the H100 grid a resumed pack spent its call
    compiling (benchmarks/results/h100_2026-12-14/grid_pack_calls.md)."""
    return jax.tree.map(lambda x: jax.device_put(x, x.sharding), tree)


def _rows_bad(x: jax.Array) -> jax.Array:
    """``[S]``: whether each seed's part of ``x`` (seed axis first) holds a NaN or inf."""
    return ~jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=-1)


def _nonfinite(obs: dict, metrics: dict) -> dict[str, jax.Array]:
    """Per seed ``[S]`` bool: which sources are non-finite at this vector step."""
    bad = {"observation": _rows_bad(obs["observation"]) | _rows_bad(obs["achieved_goal"])}
    bad["observation"] = bad["observation"] | _rows_bad(obs["desired_goal"])
    bad["reward"] = ~jnp.isfinite(metrics["reward_mean"])
    for name in HEALTH_SOURCES[2:]:
        bad[name] = ~jnp.isfinite(metrics[name])
    return bad


def _first_nonfinite(
    bad: dict, final_obs: dict, start: jax.Array, n_envs: int, horizon: int
) -> dict[str, jax.Array]:
    """``bad [T, S]`` -> per seed the env step (counted after the vector step) at which each source
    was first non-finite in the round, -1 if never; the round's final observations count as its
    last step."""
    ends = start + n_envs * (jnp.arange(horizon, dtype=jnp.int32) + 1)
    final = _rows_bad(final_obs["observation"]) | _rows_bad(final_obs["achieved_goal"])
    bad = {**bad, "observation": bad["observation"].at[-1].set(bad["observation"][-1] | final)}
    return {k: jnp.where(jnp.any(b, axis=0), ends[jnp.argmax(b, axis=0)], -1) for k, b in bad.items()}


def _check_health(health: dict[str, np.ndarray], seeds: tuple[int, ...], kept: str, where: str = "") -> None:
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


def _check_finite(metrics: dict[str, np.ndarray], env_steps: int) -> None:
    for name, value in metrics.items():
        arr = np.asarray(value, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise TrainingDiverged(
                f"non-finite {name} in the training round ending at env step {env_steps} "
                f"(values {arr.ravel()[:6]}); the last checkpoint is kept"
            )


def _last_logged_success(run_dir: str) -> list[float] | None:
    """The newest evaluation in the run's log (a resume that found the run already finished
    evaluates nothing itself)."""
    from mjx_vcf.runlog import read_evals

    try:
        steps, success, _ = read_evals(run_dir)
    except OSError:
        return None
    return [float(v) for v in success[-1]] if len(steps) else None


def mujoco_warnings_to(run_dir: str) -> Callable[[], None]:
    """Send MuJoCo's warnings (unstable physics: "Nan, Inf or huge value in QACC ...") to
    ``run_dir/MUJOCO_LOG.TXT`` instead of MuJoCo's default, a MUJOCO_LOG.TXT in the working
    directory plus a stdout line per warning; the first one is also one stderr line. Returns the
    function that restores the previous handler (the handler is process-wide)."""
    import mujoco

    path = os.path.join(run_dir, "MUJOCO_LOG.TXT")
    first = [True]

    def warn(message: str) -> None:
        with open(path, "a") as f:
            f.write(f"{time.strftime('%a %b %d %H:%M:%S %Y')}\nWARNING: {message}\n\n")
        if first[0]:
            first[0] = False
            print(f"[train] mujoco warning: {message} (this and any later ones: {path})",
                  file=sys.stderr, flush=True)  # fmt: skip

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(warn)
    return lambda: mujoco.set_mju_user_warning(previous)


class Trainer:
    """Host loop: chunks of rounds, evaluation, logging, checkpoints, resume -- of one run, or of a
    pack of runs (:meth:`packed`) that share one Program, each with its own run directory, logs,
    checkpoints and summary exactly as if it had run alone."""

    def __init__(self, config: TrainConfig, run_dir: str | None = None, mesh: distributed.Mesh | None = None):
        """``mesh`` overrides ``config.devices`` (see mjx_vcf.distributed and docs/distributed.md)."""
        config = config.validate()
        mesh = mesh if mesh is not None else distributed.make_mesh(config.devices)
        self._setup((config,), (run_dir or config.out_dir,), Program(config, mesh))

    @classmethod
    def packed(
        cls, configs: list[TrainConfig] | tuple[TrainConfig, ...], run_dirs: list[str] | tuple[str, ...]
    ):
        """Train ``configs`` (see :func:`check_packable`) as one packed Program; ``run()`` then
        returns one summary per run. Each run's checkpoints are those of a single run, so a packed
        run resumes alone and a lone run resumes inside a pack."""
        configs = tuple(c.validate() for c in configs)
        if len(run_dirs) != len(configs) or len(set(run_dirs)) != len(run_dirs):
            raise ConfigError(f"a pack of {len(configs)} runs needs as many distinct run directories")
        self = cls.__new__(cls)
        self._setup(configs, tuple(run_dirs), Program(configs))
        return self

    def _setup(self, configs: tuple[TrainConfig, ...], run_dirs: tuple[str, ...], program: Program) -> None:
        if jax.process_count() > 1:  # every process would write the same run directory
            raise ConfigError(
                "Trainer runs on one host; on several, drive Program directly (docs/distributed.md)"
            )
        self.configs, self.run_dirs, self.program = configs, run_dirs, program
        self.config, self.run_dir = configs[0], run_dirs[0]  # a single run's, as callers address them
        config, p = configs[0], program
        self.rounds_per_eval = max(1, round(config.eval_every / p.steps_per_round))
        self.total_rounds = max(1, math.ceil(config.total_steps / p.steps_per_round))
        evals_per_ckpt = max(1, round(config.checkpoint_every / (self.rounds_per_eval * p.steps_per_round)))
        self.rounds_per_ckpt = evals_per_ckpt * self.rounds_per_eval
        taken = self.total_rounds * p.steps_per_round
        if taken != config.total_steps:  # rounds are whole: say how far the run really goes
            print(
                f"[train] total_steps {config.total_steps:,} is not a whole number of rounds of "
                f"{p.steps_per_round:,} env steps/seed (num_envs x episode horizon): training runs "
                f"{taken:,} env steps/seed",
                file=sys.stderr,
                flush=True,
            )
        if not self._learns():
            print(
                f"[train] warning: no gradient update will happen in {', '.join(run_dirs)}: the warm-up "
                f"of random actions ({config.warmup_steps:,} env steps/seed, and at least the first "
                f"round of {p.steps_per_round:,}) covers the whole run "
                f"({self.total_rounds * p.steps_per_round:,} env steps/seed); lower --warmup or raise --steps",
                file=sys.stderr,
                flush=True,
            )
        # Compiled ahead of time per chunk length, so chunk times (and SPS) never include compiling.
        self._executables: dict[int, Any] = {}
        self.compile_s = 0.0
        self._last_saved: int | None = None
        self._save_s: float | None = None
        self.stopped_at_deadline = False
        """The last :meth:`run` stopped early at its ``deadline`` (checkpointed, no summary)."""

    def _learns(self) -> bool:
        """Whether any vector step of the run updates the learners: one must start at or after
        the warm-up, in a round after the first (``Program._round``'s ``learn``)."""
        p = self.program
        last_start = self.total_rounds * p.steps_per_round - p.num_envs  # env steps before the last step
        return max(p.warmup_steps, p.steps_per_round) <= last_start

    def _kept(self) -> str:
        """Which checkpoint a stopped run leaves to resume from (for error messages)."""
        if self._last_saved is None:
            return "no checkpoint had been written yet"
        return f"the last good checkpoint (env step {self._last_saved:,}) is kept"

    def _save(self, states: Any, progress: Progress, eval_index: int, wall: float) -> None:
        t0 = time.time()
        for g, s, run_dir in zip(
            self.program.groups, self.program._as_groups(states), self.run_dirs, strict=True
        ):
            meta = {
                "env_steps": int(progress.env_steps),
                "rounds": int(progress.rounds),
                "eval_index": eval_index,
                "wall_s": wall,
                "config": g.config.to_dict(),
            }
            checkpoint.save(
                run_dir,
                int(progress.rounds),
                {"states": g.layout.real_states(s), "progress": progress},
                meta,
                g.config.keep_checkpoints,
            )
        self._last_saved = int(progress.env_steps)
        self._save_s = time.time() - t0

    def _restore(self, states: Any, progress: Progress) -> tuple[Any, Progress, int, float] | None:
        """(states, progress, eval_index, wall_s) from the newest round that every run of the
        program has a usable checkpoint of; None (start afresh) if there is none."""
        p = self.program
        groups, fresh = p.groups, p._as_groups(states)
        if not all(checkpoint.steps(d) for d in self.run_dirs):
            if any(checkpoint.steps(d) for d in self.run_dirs):
                print(f"[train] not every run of the pack has a checkpoint: starting {', '.join(self.run_dirs)} afresh",
                      file=sys.stderr, flush=True)  # fmt: skip
            return None
        got: list[Any] = [None] * len(groups)
        max_step: int | None = None
        while True:
            for i, (g, s, d) in enumerate(zip(groups, fresh, self.run_dirs, strict=True)):
                if got[i] is not None and got[i][0] == max_step:
                    continue  # already restored at the round the pack resumes from
                abstract = checkpoint.abstract({"states": g.layout.real_states(s), "progress": progress})
                try:
                    got[i] = checkpoint.restore_latest(d, abstract, max_step=max_step)
                except checkpoint.NoCheckpointError as e:  # killed before its first checkpoint completed
                    print(f"[train] {e}: starting {', '.join(self.run_dirs)} from the beginning",
                          file=sys.stderr, flush=True)  # fmt: skip
                    return None
            rounds = [step for step, _, _ in got]
            if len(set(rounds)) == 1:
                break
            max_step = min(rounds)  # a pack resumes where all its runs can
        restored = [
            g.layout.with_real_states(s, tree["states"])
            for g, s, (_, tree, _) in zip(groups, fresh, got, strict=True)
        ]
        _, tree, meta = got[0]
        return p._from_groups(restored), tree["progress"], meta["eval_index"], meta["wall_s"]

    def _evaluate(self, states: Any, eval_index: int) -> list[tuple[np.ndarray, np.ndarray]]:
        p = self.program
        out = p._as_groups(p.evaluate(states, p.eval_keys(eval_index), self.config.eval_episodes))
        return [(np.asarray(s), np.asarray(r)) for s, r in out]

    def run(
        self, resume: bool = False, deadline: float | None = None
    ) -> dict[str, Any] | list[dict[str, Any]]:
        """Train to ``total_steps``; the run's summary (a list of them for a pack).

        ``deadline`` (a ``time.time()`` value): stop at the last round boundary before it, with a
        checkpoint there, when the next chunk (measured by the last one, plus a save) would not
        finish in time. The run is then left resumable without a summary, and
        :attr:`stopped_at_deadline` is set. This is for time-limited machines: a kill mid-chunk
        loses everything since the last scheduled checkpoint."""
        self.stopped_at_deadline = False
        p = self.program
        units = list(zip(self.configs, self.run_dirs, strict=True))
        pack = [c.method for c in self.configs] if p.packed else None
        channel = None
        if p.host_vlm:  # first: its preflight refuses a rejected key before the run dir is touched
            from mjx_vcf.vlm_channel import HostVLMChannel

            channel = HostVLMChannel(p)
        for d in self.run_dirs:
            os.makedirs(d, exist_ok=True)
        logs = [RunLogger(d, c.seeds, tensorboard=c.tensorboard, progress=c.progress) for c, d in units]
        states, progress = committed(p.init_states(p.seed_keys()))
        eval_index, wall_before = 0, 0.0
        self._last_saved = None
        restored = self._restore(states, progress) if resume else None
        if restored is not None:
            states, progress, eval_index, wall_before = restored
            self._last_saved = int(progress.env_steps)
            step = int(progress.rounds)
            for log in logs:
                log.truncate_after(int(progress.env_steps))
                log.write("event", int(progress.env_steps), event="resume", checkpoint_round=step)
            print(
                f"[train] resumed {', '.join(self.run_dirs)} at round {step} "
                f"({int(progress.env_steps):,} env steps/seed)",
                flush=True,
            )
        else:
            for (c, d), log in zip(units, logs, strict=True):
                if resume:  # nothing to resume from: drop what the interrupted attempt logged
                    log.truncate_after(-1)
                write_text_atomic(os.path.join(d, "config.json"), c.to_json())
                start = {"packed_with": pack} if pack else {}
                log.write(
                    "event",
                    0,
                    event="start",
                    seeds=list(c.seeds),
                    backend=p.env.config.backend,
                    device=str(jax.devices()[0]),
                    devices=p.groups[0].layout.n_devices,
                    env=c.env,
                    method=c.method,
                    **start,
                )
        t_start = time.time()
        last_success: list[np.ndarray] | None = None
        restore_warnings = mujoco_warnings_to(self.run_dirs[0])
        try:
            if eval_index == 0:
                results = self._evaluate(states, 0)
                for log, (success, returns) in zip(logs, results, strict=True):
                    log.eval(0, success, returns, wall_before)
                eval_index, last_success = 1, [s for s, _ in results]
            while int(progress.rounds) < self.total_rounds:
                done = int(progress.rounds)
                n = min(self.rounds_per_eval, self.total_rounds - done)
                if n not in self._executables:
                    t0 = time.time()
                    self._executables[n] = p.run_rounds.lower(states, progress, n).compile()
                    seconds = time.time() - t0
                    self.compile_s += seconds
                    for log in logs:
                        log.write(
                            "event", int(progress.env_steps), event="compiled", rounds=n, compile_s=seconds
                        )
                t0 = time.time()
                states, progress, metrics = self._executables[n](states, progress)
                metrics = list(p._as_groups(metrics))
                vlm_out = metrics[0].pop("vlm_out", None)
                healths = [jax.device_get(m.pop("health")) for m in metrics]
                for (c, _), health in zip(units, healths, strict=True):
                    _check_health(health, c.seeds, self._kept(), f"{c.method}: " if pack else "")
                metrics = [jax.device_get(m) for m in metrics]
                dt = time.time() - t0
                vlm_metrics: dict[str, float] = {}
                if channel is not None:
                    channel.collect(vlm_out)
                    states, vlm_metrics = channel.apply(
                        states,
                        jax.random.fold_in(jax.random.PRNGKey(self.config.seeds[0]), int(progress.rounds)),
                    )
                    vlm_metrics.update(channel.as_dict())
                env_steps = int(progress.env_steps)
                for m in metrics:
                    _check_finite(m, env_steps)
                results = self._evaluate(states, eval_index)
                wall = wall_before + time.time() - t_start
                pack_sps = n * p.steps_per_round * sum(len(c.seeds) for c in self.configs) / dt
                for (c, _), log, m, (success, returns), health in zip(
                    units, logs, metrics, results, healths, strict=True
                ):
                    sps = n * p.steps_per_round * len(c.seeds) / dt
                    log.write(
                        "train",
                        env_steps,
                        **{k: np.asarray(v).mean(axis=0) for k, v in m.items()},
                        **vlm_metrics,
                        chunk_seconds=dt,
                        sps=sps,
                        **({"pack_sps": pack_sps} if pack else {}),
                        updates=int(progress.updates),
                        td_rejected=np.sum(health["td_rejected"], axis=0),
                    )
                    log.eval(env_steps, success, returns, wall)
                    log.line(env_steps, self.total_rounds * p.steps_per_round, sps, success,
                             f"{c.method}" if pack else "")  # fmt: skip
                eval_index += 1
                last_success = [s for s, _ in results]
                if (
                    int(progress.rounds) % self.rounds_per_ckpt == 0
                    or int(progress.rounds) >= self.total_rounds
                ):
                    self._save(states, progress, eval_index, wall)
                if deadline is not None and int(progress.rounds) < self.total_rounds:
                    cycle = time.time() - t0  # this chunk, its evaluation, logging and any save
                    save = self._save_s if self._save_s is not None else 0.5 * cycle
                    if time.time() + cycle + save > deadline:
                        if self._last_saved != env_steps:
                            self._save(states, progress, eval_index, wall)
                        for log in logs:
                            log.write("event", env_steps, event="stopped", reason="deadline")
                        print(f"[train] stopped at {env_steps:,} env steps/seed before the deadline "
                              f"(checkpointed; resume to continue): {', '.join(self.run_dirs)}", flush=True)  # fmt: skip
                        self.stopped_at_deadline = True
                        break
        finally:
            restore_warnings()
            for log in logs:
                log.close()
            if channel is not None:
                channel.close()
        wall = wall_before + time.time() - t_start
        if self.stopped_at_deadline:  # resumable and unfinished: no summary.json, so no "done"
            stopped = [
                {"env": c.env, "method": c.method, "env_steps_per_seed": int(progress.env_steps),
                 "stopped_at_deadline": True, "wall_s": wall}
                for c in self.configs
            ]  # fmt: skip
            return stopped if pack else stopped[0]
        vlm = channel.summary() if channel is not None else None
        if vlm is not None and vlm["warning"]:  # loud: a run of fallbacks looks like a weak model
            print(f"[train] warning: {vlm['warning']}", file=sys.stderr, flush=True)
        summaries = []
        for i, (c, d) in enumerate(units):
            plot = plot_learning_curve(d, f"{c.env} / {c.method} ({len(c.seeds)} seeds)")
            summary = {
                "env": c.env,
                "method": c.method,
                "env_steps_per_seed": int(progress.env_steps),
                "seeds": list(c.seeds),
                "final_success": [float(v) for v in last_success[i]]
                if last_success is not None
                else _last_logged_success(d),
                "wall_s": wall,
                "compile_s": self.compile_s,
                "backend": p.env.config.backend,
                "device": str(jax.devices()[0]),
                "devices": p.groups[0].layout.n_devices,
                "learning_curve": plot,
                **({"packed_with": pack} if pack else {}),
                **({"vlm": vlm} if vlm is not None else {}),
            }
            write_json_atomic(os.path.join(d, "summary.json"), summary)  # whole or absent: "done" to the grid
            summaries.append(summary)
        return summaries if pack else summaries[0]


def train(config: TrainConfig, run_dir: str | None = None, resume: bool = False) -> dict[str, Any]:
    return Trainer(config, run_dir).run(resume=resume)


__all__ = ["Program", "Progress", "SeedState", "Trainer", "TrainingDiverged", "train"]
