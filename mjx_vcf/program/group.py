"""The learners of a training program: every run's seeds as ONE vmapped learner.

A program's runs (one, or a *pack*: e.g. the methods of a grid row, or a hyperparameter sweep)
differ only in numbers -- learning rates, gamma, tau, the HER relabel fraction, the PER exponent
and beta schedule, the semantic boost, the VLM-RB mixture weight, whether the geometric localiser
writes -- so each is a point of one parameter space (:class:`MemberParams`), and the M runs x S
seeds are the members of one learner with a leading member axis: one policy call, one update scan
(sample -> HER relabel -> update -> new priorities), one end of round. Shape-changing fields
(widths, batch size, replay capacity, env, env count, UTD) split programs
(:mod:`mjx_vcf.program.packing`). A single run is a learner of one run through the same code, so a
pack member computes what its single run computes.

:class:`Group` is one run's part (its config, seed layout, params and metric names); the host
(checkpoints, rollouts, the host VLM channel) addresses runs through it. :class:`Learners` holds the
member functions that :class:`mjx_vcf.program.program.Program` scans, all vmapped over members.
The counterfactual channels run per run on its slice of the member axis (their candidates differ
in shape and proposer), and the Program verifies every run's candidates in one rollout.

What crosses between the Program and the learners is named: :class:`StepRecord` (a vector step's
envs), :class:`RoundEnd` (the learners' end of round), :class:`Proposed` (a run's channels up to
the verifier) and :class:`RoundOut` (what ``run_rounds`` returns per run).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_vcf.channels import counterfactual, verifier, vlm_device
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.learner import normalizer, sac
from mjx_vcf.learner.replay import buffer, her, sampling
from mjx_vcf.learner.replay.per import SamplerParams
from mjx_vcf.program import distributed, faults
from mjx_vcf.program.health import first_nonfinite

if TYPE_CHECKING:
    from envs.base import FetchEnv, State

UPDATE_METRICS = (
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
"""What every update reports (per member, averaged over a vector step's updates; td_rejected summed)."""


class Drawn(NamedTuple):
    """One update's sampled batch and the key its SAC update uses."""

    ep: jax.Array  # [B] episode slots
    t: jax.Array  # [B] steps
    batch: sac.Batch
    relabelled: jax.Array  # [B] bool, HER replaced the goal
    sac_key: jax.Array


@struct.dataclass
class SeedState:
    """Everything one seed learns with (vmapped over members)."""

    sac: sac.SACState
    obs_stats: normalizer.RunningStats
    goal_stats: normalizer.RunningStats
    replay: buffer.ReplayState
    rng: jax.Array  # raw uint32[2] key (checkpoint-friendly)


@struct.dataclass
class MemberParams:
    """Every number in which the learners of one program may differ, as arrays (scalars for one
    member, a leading member axis for a program's learners)."""

    sac: sac.SACParams
    her: her.HERParams
    sampler: SamplerParams
    # numpy scalars on the host (MemberParams.of), arrays once stacked or traced
    normalize: jax.Array | np.bool_  # bool: normalize_obs
    norm_clip: jax.Array | np.float32
    obs_clip: jax.Array | np.float32
    localize: (
        jax.Array | np.bool_
    )  # bool: the geometric localiser writes t_fail / score (localizer 'geometric')
    member: jax.Array | np.int32 = np.int32(
        0
    )  # int32: the row of the member axis (which learner a test fault hits)

    @classmethod
    def of(cls, config: TrainConfig, action_size: int) -> MemberParams:
        return cls(
            sac=sac.SACParams.of(config.sac, action_size),
            her=her.HERParams.of(config.her),
            sampler=SamplerParams.of(config.sampler),
            normalize=np.bool_(config.normalize_obs),
            norm_clip=np.float32(config.norm_clip),
            obs_clip=np.float32(config.obs_clip),
            localize=np.bool_(config.localizer == "geometric"),
        )


def stack(trees: list[Any]) -> Any:
    """Host trees of equal structure -> one with a leading axis (numpy)."""
    return jax.tree.map(lambda *xs: np.stack(xs), *trees)


def inputs(hp: MemberParams, s: SeedState, obs: jax.Array, goal: jax.Array) -> jax.Array:
    """The policy's and critics' input: clipped (and, if configured, normalised) obs ++ goal."""
    obs = jnp.clip(obs, -hp.obs_clip, hp.obs_clip)
    normed_obs = normalizer.normalize(s.obs_stats, obs, hp.norm_clip)
    normed_goal = normalizer.normalize(s.goal_stats, goal, hp.norm_clip)
    obs = jnp.where(hp.normalize, normed_obs, obs)
    goal = jnp.where(hp.normalize, normed_goal, goal)
    return jnp.concatenate([obs, goal], axis=-1)


def metric_names(config: TrainConfig) -> frozenset[str]:
    """The round metrics a run reports (the learner computes the union for every member; each run
    keeps its own)."""
    names = set(UPDATE_METRICS) - {"td_rejected"} | {"train_success", "learning"}
    if config.localizer == "geometric":
        names.add("localised")
    if config.cf.on_device:
        names |= {"cf_proposals", "cf_accepted", "cf_written"}
    if config.cf.enabled:
        names.add("cf_buffer_share")
    return frozenset(names)


class Group:
    """One run's part of a :class:`~mjx_vcf.program.program.Program`: its config, seeds (``layout``),
    networks, member params and the slice ``[start, stop)`` of the learners' member axis it owns."""

    def __init__(self, config: TrainConfig, env: FetchEnv, layout: distributed.SeedLayout, start: int = 0):
        self.config = config
        self.env = env
        self.layout = layout
        self.n_seeds = layout.size
        self.start, self.stop = start, start + layout.size
        self.horizon = env.max_episode_steps
        self.nets = sac.make_nets(config.sac, env.action_size)
        self.params = MemberParams.of(config, env.action_size)
        self.metric_names = metric_names(config)
        # VLM calls happen on host threads between chunks; the program only picks the episodes
        # and writes the answers (mjx_vcf.channels.vlm_device).
        self.host_vlm = config.needs_vlm
        # Per-step physics snapshots are kept only for runs that fork from them.
        self.needs_snapshots = config.cf.enabled or self.host_vlm

    def inputs(self, s: SeedState, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """One seed's policy input (host rollouts; the learners use :func:`inputs`)."""
        return inputs(self.params, s, obs, goal)

    def seed_keys(self) -> jax.Array:
        return jnp.stack([jax.random.PRNGKey(s) for s in self.layout.all_seeds])

    def eval_keys(self, eval_index: int) -> jax.Array:
        # Evaluation episodes depend only on (seed, evaluation index): a resumed run and an
        # uninterrupted run evaluate on the same episodes.
        return jnp.stack(
            [jax.random.fold_in(jax.random.PRNGKey(s + 1_000_003), eval_index) for s in self.layout.all_seeds]
        )

    def part(self, tree: Any) -> Any:
        """This run's rows of a member-axis tree (a static slice)."""
        return jax.tree.map(lambda x: x[self.start : self.stop], tree)

    def apply_answers(
        self, states: SeedState, inputs: vlm_device.VLMInputs, keys: jax.Array
    ) -> tuple[SeedState, dict[str, jax.Array]]:
        """Write the host VLM channel's answers (``inputs``, ``keys``: one row per seed) into every
        seed's replay of this run (:func:`mjx_vcf.channels.vlm_device.apply_answers`)."""
        c = self.config

        def one(s: SeedState, x: vlm_device.VLMInputs, key: jax.Array) -> tuple[SeedState, dict]:
            replay, metrics = vlm_device.apply_answers(c.cf, c.sampler, self.env, s.replay, x, key)
            return s.replace(replay=replay), metrics

        return jax.vmap(one)(states, inputs, keys)


class StepRecord(NamedTuple):
    """What a vector step keeps of every member's envs for the end of the round: ``[M, N, ...]``,
    and ``[T, M, N, ...]`` once the round's steps are scanned."""

    obs: jax.Array
    achieved_goal: jax.Array
    action: jax.Array
    snapshots: dict[int, Any]  # run index -> its physics snapshots, for the runs that fork only


class Round(NamedTuple):
    """What the per-run channels read of a finished round (member axis first)."""

    episodes: buffer.EpisodeBatch
    success: jax.Array
    slots: jax.Array
    ids: jax.Array
    t_fail: jax.Array
    keys: jax.Array


class StoredRound(NamedTuple):
    """One member's end of round up to the channels (:meth:`Learners._store_round`)."""

    state: SeedState
    metrics: dict[str, jax.Array]
    round: Round


class RoundEnd(NamedTuple):
    """The learners' round up to the channels (:meth:`Learners.end_round`), member axis first."""

    states: SeedState
    metrics: dict[str, jax.Array]  # name -> [M], the union of every run's metrics
    health: dict[str, jax.Array]  # name -> [M], the non-finite report (mjx_vcf.program.health)
    round: Round


class Proposed(NamedTuple):
    """One run's channels up to the verifier (:meth:`Channel.propose`), its members first: the
    Program rolls every run's ``pending`` candidates out together, then
    :meth:`Channel.write_verified` writes them."""

    replay: buffer.ReplayState
    metrics: dict[str, jax.Array]
    vlm_out: vlm_device.VLMOut | None  # failed episodes for the host VLM channel, if it runs
    pending: counterfactual.Candidates | None  # verifier candidates, if the channel verifies


class RoundOut(NamedTuple):
    """What a round yields per run, stacked to ``[rounds, S, ...]`` over a chunk: the metrics the
    host averages and logs, the non-finite report it checks (never averaged), and the failed
    episodes for the host VLM channel (None when the run has none)."""

    metrics: dict[str, jax.Array]
    health: dict[str, jax.Array]
    vlm_out: vlm_device.VLMOut | None


class Learners:
    """The learners of a program's groups, one vmapped learner over their members (module
    docstring). Every function takes and returns member-axis states."""

    def __init__(self, groups: tuple[Group, ...], env: FetchEnv):
        first = groups[0].config
        self.groups = groups
        self.env = env
        self.n_members = groups[-1].stop
        self.horizon = env.max_episode_steps
        self.obs_size, self.goal_size, self.action_size = env.observation_size, env.goal_size, env.action_size
        self.nets = groups[0].nets
        self.batch_size = first.sac.batch_size
        self.replay_capacity = first.replay_capacity
        self.num_envs = first.num_envs
        self.updates_per_step = int(round(first.num_envs * first.utd))
        rows = [g.params for g in groups for _ in range(g.n_seeds)]
        self.params = stack([hp.replace(member=np.int32(i)) for i, hp in enumerate(rows)])
        self.branches = sampling.Branches.of([g.config.sampler for g in groups])
        self.localizes = any(g.config.localizer == "geometric" or g.config.cf.on_device for g in groups)
        # Test-only corrupted values (MJX_VCF_FAULT, mjx_vcf.program.faults); empty: nothing is traced.
        self.faults = faults.FaultPlan.from_env(stride=first.num_envs)

    def _vmap(self, fn: Any, in_axes: tuple = ()) -> Any:
        """``fn(hp, ...)`` vmapped over members, the params bound (``in_axes`` of the rest)."""
        return lambda *args: jax.vmap(fn, in_axes=(0, *in_axes))(self.params, *args)

    # -- state ----------------------------------------------------------------------------------
    def _init_member(self, hp: MemberParams, key: jax.Array) -> SeedState:
        k_sac, k_rng = jax.random.split(key)
        replay = buffer.init(
            self.replay_capacity, self.horizon, self.obs_size, self.goal_size, self.action_size
        )
        replay = replay.replace(
            priority=sampling.init_priority(hp.sampler, replay.capacity_episodes, self.horizon)
        )
        return SeedState(
            sac=sac.init(self.nets, k_sac, self.obs_size + self.goal_size, self.action_size, hp.sac),
            obs_stats=normalizer.init(self.obs_size),
            goal_stats=normalizer.init(self.goal_size),
            replay=replay,
            rng=k_rng,
        )

    def init(self, keys: jax.Array) -> SeedState:
        """``[members]`` fresh states from ``[members, 2]`` seed keys."""
        return self._vmap(self._init_member, (0,))(keys)

    # -- acting ---------------------------------------------------------------------------------
    def _act(
        self, hp: MemberParams, s: SeedState, obs: dict, rng: jax.Array, random_phase: jax.Array
    ) -> jax.Array:
        k_pol, k_rand = jax.random.split(rng)
        x = inputs(hp, s, obs["observation"], obs["desired_goal"])
        policy = sac.policy_action(self.nets, s.sac.actor_params, x, k_pol)
        uniform = jax.random.uniform(k_rand, policy.shape, policy.dtype, -1.0, 1.0)
        return jnp.where(random_phase, uniform, policy)

    def actions(self, states: SeedState, obs: dict, keys: jax.Array, random_phase: jax.Array) -> jax.Array:
        """``[M, N, A]`` exploration actions of every member's envs (``keys [M]``)."""

        def member(hp, s, o, k):
            ks = jax.random.split(k, self.num_envs)
            return jax.vmap(self._act, in_axes=(None, None, 0, 0, None))(hp, s, o, ks, random_phase)

        return self._vmap(member, (0, 0, 0))(states, obs, keys)

    def greedy_actions(self, states: SeedState, obs: dict) -> jax.Array:
        """``[M, E, A]`` deterministic (evaluation) actions."""

        def member(hp: MemberParams, s: SeedState, o: dict) -> jax.Array:
            x = inputs(hp, s, o["observation"], o["desired_goal"])
            return sac.policy_action(self.nets, s.sac.actor_params, x, None)

        return self._vmap(member, (0, 0))(states, obs)

    # -- learning -------------------------------------------------------------------------------
    def _draw(self, hp: MemberParams, s: SeedState, key: jax.Array, env_steps: jax.Array) -> Drawn:
        """One update's batch: sample transitions, relabel their goals (HER), build the inputs."""
        k_sample, k_her, k_sac = jax.random.split(key, 3)
        sampler = sampling.make_sampler(hp.sampler, self.branches)
        ep, t, weight = sampler.sample(s.replay, k_sample, self.batch_size, env_steps)
        tb = her.make_batch(k_her, s.replay, ep, t, self.env.compute_reward, hp.her)
        batch = sac.Batch(
            x=inputs(hp, s, tb.obs, tb.goal),
            action=tb.action,
            reward=self.faults.inject("reward", tb.reward, env_steps, hp.member),
            next_x=inputs(hp, s, tb.next_obs, tb.goal),
            weight=self.faults.inject("loss", weight, env_steps, hp.member),
        )
        return Drawn(ep, t, batch, tb.relabelled, k_sac)

    def _learn(
        self, hp: MemberParams, s: SeedState, drawn: Drawn, env_steps: jax.Array
    ) -> tuple[SeedState, dict]:
        """One SAC update on a drawn batch, then the sampled transitions' new priorities."""
        new_sac, metrics, td_abs = sac.update(self.nets, s.sac, drawn.batch, drawn.sac_key, hp.sac)
        td_abs = self.faults.inject("priority", td_abs, env_steps, hp.member)
        sampler = sampling.make_sampler(hp.sampler, self.branches)
        replay = sampler.update(s.replay, drawn.ep, drawn.t, td_abs)  # unusable |TD|: insertion priority
        metrics = {
            **metrics,
            "reward_mean": jnp.mean(drawn.batch.reward),
            "relabelled": jnp.mean(drawn.relabelled),
            "td_rejected": sampler.rejected_td(td_abs).astype(jnp.float32),
        }
        return s.replace(sac=new_sac, replay=replay), metrics

    def _update_one(
        self, hp: MemberParams, s: SeedState, key: jax.Array, env_steps: jax.Array
    ) -> tuple[SeedState, dict]:
        return self._learn(hp, s, self._draw(hp, s, key, env_steps), env_steps)

    def update_keys(self, run_keys: tuple) -> jax.Array:
        """``[updates, members, 2]``: each run's per-seed keys from its one key of the vector step,
        laid out as a single run lays them out (so a pack member draws its single run's batches)."""
        keys = [g.layout.split(k, self.updates_per_step) for g, k in zip(self.groups, run_keys, strict=True)]
        return keys[0] if len(keys) == 1 else jnp.concatenate(keys, axis=1)

    def updates(self, states: SeedState, keys: jax.Array, env_steps: jax.Array) -> tuple[SeedState, dict]:
        """``updates_per_step`` sequential updates of every member: ONE scan for all of them, each
        update sampling from the replay (and tree) its predecessor left. Every program draws its
        batches this one way -- a single priority-free run included, which before packs were one
        learner drew its batches in chunks up front -- so a pack member does the arithmetic of its
        single run, not merely the same draws."""
        update_all = self._vmap(self._update_one, (0, 0, None))

        def body(st, k):
            return update_all(st, k, env_steps)

        states, metrics = jax.lax.scan(body, states, keys)
        return states, {
            k: (jnp.sum if k == "td_rejected" else jnp.mean)(m, axis=0) for k, m in metrics.items()
        }

    def metric_zeros(self) -> dict:
        return {k: jnp.zeros((self.n_members,), jnp.float32) for k in UPDATE_METRICS}

    # -- end of an episode round ----------------------------------------------------------------
    def end_round(
        self,
        states: SeedState,
        records: StepRecord,
        metrics: dict,
        learned: jax.Array,
        bad: dict,
        final_env: State,
        start_env_steps: jax.Array,
    ) -> RoundEnd:
        """Turn the round's per-step records (``[T, M, N, ...]``) into stored episodes, run every
        member's insert / normalisers / localiser and reduce the round's metrics to ``[M]``, for
        the per-run channels."""
        health = first_nonfinite(bad, final_env.obs, start_env_steps, self.num_envs)
        health["td_rejected"] = jnp.sum(metrics.pop("td_rejected"), axis=0)
        overflowed = getattr(self.env.physics, "overflowed", None)  # warp: a shared buffer ran out
        if overflowed is not None:
            health["physics_overflow"] = jnp.sum(jax.vmap(jax.vmap(overflowed))(final_env.physics), axis=-1)
        obs = jnp.concatenate([episode_major(records.obs), final_env.obs["observation"][:, :, None]], axis=2)
        ag = jnp.concatenate(
            [episode_major(records.achieved_goal), final_env.obs["achieved_goal"][:, :, None]], axis=2
        )
        batch = buffer.EpisodeBatch(
            obs=obs,
            achieved_goal=ag,
            desired_goal=final_env.obs["desired_goal"],
            action=episode_major(records.action),
        )
        success = final_env.info["is_success"]  # [M, N]
        finish_keys = jax.vmap(lambda s: jax.random.fold_in(s.rng, 1))(states)
        stored = self._vmap(self._store_round, (0, 0, 0, 0))(states, batch, success, finish_keys)
        n_learn = jnp.maximum(jnp.sum(learned), 1)
        round_metrics = jax.tree.map(lambda m: jnp.sum(m, axis=0) / n_learn, metrics)  # [M]
        round_metrics["train_success"] = jnp.mean(success, axis=1)
        round_metrics["learning"] = jnp.broadcast_to(jnp.any(learned), (self.n_members,)).astype(jnp.float32)
        round_metrics.update(stored.metrics)
        return RoundEnd(stored.state, round_metrics, health, stored.round)

    def _store_round(
        self, hp: MemberParams, s: SeedState, b: buffer.EpisodeBatch, success: jax.Array, key: jax.Array
    ) -> StoredRound:
        """One member's end of round up to the channels: store the episodes, update the
        normalisers, localise failures (written where the member's localiser is geometric)."""
        sampler = sampling.make_sampler(hp.sampler, self.branches)
        replay, slots, ids = buffer.add(s.replay, b)
        replay = sampler.on_insert(replay, slots)
        obs_stats = normalizer.update(s.obs_stats, jnp.clip(b.obs, -hp.obs_clip, hp.obs_clip))
        goal_stats = normalizer.update(normalizer.update(s.goal_stats, b.desired_goal), b.achieved_goal)
        metrics: dict[str, jax.Array] = {}
        t_fail = jnp.zeros(success.shape, jnp.int32)
        if self.localizes:
            t_fail, score = counterfactual.localise(self.env.name, b)
            failed = (success < 0.5) & hp.localize
            replay, applied, _ = buffer.set_localisation(replay, slots, ids, t_fail, score, failed)
            replay = sampler.on_localisation(replay, slots, applied)
            metrics["localised"] = jnp.sum(applied).astype(jnp.float32)
        s = s.replace(replay=replay, obs_stats=obs_stats, goal_stats=goal_stats)
        return StoredRound(s, metrics, Round(b, success, slots, ids, t_fail, key))


def episode_major(x: jax.Array) -> jax.Array:
    """``[T, M, N, ...]`` -> ``[M, N, T, ...]``."""
    return jnp.moveaxis(x, 0, 2)


class Channel:
    """One run's end-of-round channels on its slice of the member axis: the on-device
    counterfactual channel (its verifier candidates, verified by the Program together with every
    other run's, then written) and the host VLM channel's selection
    (:func:`mjx_vcf.channels.vlm_device.select_for_host`)."""

    def __init__(self, group: Group, env: FetchEnv):
        self.group = group
        self.config = group.config
        self.env = env

    def propose(self, replay: buffer.ReplayState, rnd: Round, snapshots: Any) -> Proposed:
        """This run's members after the 'goal' channel's writes and the host selection, with the
        verifier candidates of a verifying channel (else None)."""
        c = self.config

        def member(replay: buffer.ReplayState, r: Round, snaps: Any) -> Proposed:
            metrics: dict[str, jax.Array] = {}
            pending = None
            if c.cf.on_device:
                active = jnp.mean(r.success) >= c.cf.min_success
                cf_round = counterfactual.Round(
                    episodes=r.episodes, snapshots=snaps, success=r.success, slots=r.slots, episode_ids=r.ids
                )
                if counterfactual.verifies(c.cf):
                    pending = counterfactual.channel_candidates(
                        self.env, r.keys, cf_round, r.t_fail, c.cf, active
                    )
                else:
                    out = counterfactual.goal_channel(r.keys, cf_round, r.t_fail, c.cf, active)
                    replay, written = self.write(replay, out)
                    metrics.update(written)
            vlm_out = None
            if self.group.host_vlm:
                vlm_out = vlm_device.select_for_host(
                    jax.random.fold_in(r.keys, 7),
                    r.episodes,
                    snaps,
                    r.success,
                    r.slots,
                    r.ids,
                    c.vlm.max_per_round,
                )
            if pending is None:
                metrics.update(self.cf_share(replay))
            return Proposed(replay, metrics, vlm_out, pending)

        return jax.vmap(member)(replay, rnd, snapshots)

    def write(
        self, replay: buffer.ReplayState, out: counterfactual.ChannelOutput
    ) -> tuple[buffer.ReplayState, dict]:
        """Write one member's gated counterfactuals (:func:`mjx_vcf.channels.counterfactual.write`)."""
        replay, written = counterfactual.write(replay, out, self.config.sampler)
        metrics = {
            "cf_proposals": out.proposals.astype(jnp.float32),
            "cf_accepted": out.accepted.astype(jnp.float32),
            "cf_written": written.astype(jnp.float32),
        }
        return replay, metrics

    def cf_share(self, replay: buffer.ReplayState) -> dict:
        if not self.config.cf.enabled:
            return {}
        stored = replay.episode_id >= 0
        share = jnp.sum(stored & (replay.source == buffer.SOURCE_COUNTERFACTUAL)) / jnp.maximum(
            jnp.sum(stored), 1
        )
        return {"cf_buffer_share": share}

    def write_verified(
        self, replay: buffer.ReplayState, pending: counterfactual.Candidates, result: verifier.VerifyResult
    ) -> tuple[buffer.ReplayState, dict]:
        """Write the verified counterfactuals of this run's members."""

        def member(
            replay: buffer.ReplayState, pending: counterfactual.Candidates, result: verifier.VerifyResult
        ) -> tuple[buffer.ReplayState, dict]:
            out = counterfactual.verified_output(self.config.cf, pending.forks, result)
            replay, metrics = self.write(replay, out)
            return replay, {**metrics, **self.cf_share(replay)}

        return jax.vmap(member)(replay, pending, result)
