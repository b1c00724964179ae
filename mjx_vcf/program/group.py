"""One run's part of the jitted training program: its learners and its per-seed learning code.

A :class:`Group` holds a config, its seed layout and networks, and the functions the program
scans: the initial :class:`SeedState`, acting (exploration and greedy), ``updates_per_step`` SAC
updates (the *update* level of the program: sample -> HER relabel -> update -> new priorities),
and the end of an episode round (insert the episodes, localise failures, update the normalisers,
propose and write counterfactuals). :class:`mjx_vcf.program.program.Program` steps one env batch for
one or several groups (a pack) and calls these; everything here is vmapped over a group's seeds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from mjx_vcf.channels import counterfactual, verifier, vlm_device
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.learner import normalizer, sac
from mjx_vcf.learner.replay import buffer, her, sampling
from mjx_vcf.program import distributed, faults
from mjx_vcf.program.health import first_nonfinite

if TYPE_CHECKING:
    from envs.base import FetchEnv, State

DRAW_CHUNK = 128
"""Updates whose batches are drawn together when the sampler keeps no priorities (``Group.updates``):
large enough to batch the gathers, small enough that the drawn batches (chunk x seeds x 256 rows of
inputs) stay tens of MB at any env count."""


class Drawn(NamedTuple):
    """One update's sampled batch and the key its SAC update uses."""

    ep: jax.Array  # [B] episode slots
    t: jax.Array  # [B] steps
    batch: sac.Batch
    relabelled: jax.Array  # [B] bool, HER replaced the goal
    sac_key: jax.Array


@struct.dataclass
class SeedState:
    """Everything one seed learns with (vmapped over seeds)."""

    sac: sac.SACState
    obs_stats: normalizer.RunningStats
    goal_stats: normalizer.RunningStats
    replay: buffer.ReplayState
    rng: jax.Array  # raw uint32[2] key (checkpoint-friendly)


class StepRecord(NamedTuple):
    """What a vector step keeps of a group's envs for the end of the round: ``[S, N, ...]``, and
    ``[T, S, N, ...]`` once the round's steps are scanned."""

    obs: jax.Array
    achieved_goal: jax.Array
    action: jax.Array
    snapshot: Any  # physics snapshots; None unless the group forks from its episodes


class StoredRound(NamedTuple):
    """One seed's end of round up to the verifier (:meth:`Group._store_round`)."""

    state: SeedState
    metrics: dict[str, jax.Array]
    vlm_out: vlm_device.VLMOut | None  # failed episodes for the host VLM channel, if it runs
    pending: counterfactual.Candidates | None  # verifier candidates, if the channel verifies


class RoundEnd(NamedTuple):
    """A group's round up to the verifier (:meth:`Group.end_round`): the Program rolls every
    group's ``pending`` candidates out together, then :meth:`Group.finish_round` writes them."""

    states: SeedState
    metrics: dict[str, jax.Array]  # name -> [S]
    health: dict[str, jax.Array]  # name -> [S], the non-finite report (mjx_vcf.program.health)
    vlm_out: vlm_device.VLMOut | None
    pending: counterfactual.Candidates | None


class RoundOut(NamedTuple):
    """What a round yields per group, stacked to ``[rounds, S, ...]`` over a chunk: the metrics the
    host averages and logs, the non-finite report it checks (never averaged), and the failed
    episodes for the host VLM channel (None when the run has none)."""

    metrics: dict[str, jax.Array]
    health: dict[str, jax.Array]
    vlm_out: vlm_device.VLMOut | None


class Group:
    """One run's part of a :class:`~mjx_vcf.program.program.Program`: its config, seeds, networks and
    per-seed learning code (acting, SAC/replay updates, the end-of-round insert/localise/
    counterfactual step).

    A Program of one group is an ordinary run. A packed Program holds several groups -- e.g. the
    methods of a grid row -- that step ONE env batch together: the physics (the bulk of the program
    and of its compile time) is traced and compiled once, and each group's learners see exactly
    the transitions their own policy produced."""

    def __init__(self, config: TrainConfig, env: FetchEnv, layout: distributed.SeedLayout):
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
        # Test-only corrupted values (MJX_VCF_FAULT, mjx_vcf.program.faults); empty: nothing is traced.
        self.faults = faults.FaultPlan.from_env(stride=config.num_envs)
        # VLM calls happen on host threads between chunks; the program only picks the episodes
        # and writes the answers (mjx_vcf.channels.vlm_device).
        self.host_vlm = config.needs_vlm
        # Per-step physics snapshots are kept only when something forks from them.
        self.needs_snapshots = config.cf.enabled or self.host_vlm

    # -- state ----------------------------------------------------------------------------------
    def init_seed(self, key: jax.Array) -> SeedState:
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
    def inputs(self, s: SeedState, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """The policy's and critics' input: clipped (and, if configured, normalised) obs ++ goal."""
        c = self.config
        obs = jnp.clip(obs, -c.obs_clip, c.obs_clip)
        if c.normalize_obs:
            obs = normalizer.normalize(s.obs_stats, obs, c.norm_clip)
            goal = normalizer.normalize(s.goal_stats, goal, c.norm_clip)
        return jnp.concatenate([obs, goal], axis=-1)

    def _act(self, s: SeedState, obs: dict, rng: jax.Array, random_phase: jax.Array) -> jax.Array:
        k_pol, k_rand = jax.random.split(rng)
        x = self.inputs(s, obs["observation"], obs["desired_goal"])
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
            x = self.inputs(s, o["observation"], o["desired_goal"])
            return sac.policy_action(self.nets, s.sac.actor_params, x, None)

        return jax.vmap(one)(states, obs)

    # -- learning -------------------------------------------------------------------------------
    def _draw(self, s: SeedState, key: jax.Array, env_steps: jax.Array) -> Drawn:
        """One update's batch: sample transitions, relabel their goals (HER), build the inputs."""
        c = self.config
        k_sample, k_her, k_sac = jax.random.split(key, 3)
        ep, t, weight = sampling.sample(s.replay, k_sample, c.sac.batch_size, env_steps, c.sampler)
        tb = her.make_batch(k_her, s.replay, ep, t, self.env.compute_reward, c.her)
        batch = sac.Batch(
            x=self.inputs(s, tb.obs, tb.goal),
            action=tb.action,
            reward=self.faults.inject("reward", tb.reward, env_steps),
            next_x=self.inputs(s, tb.next_obs, tb.goal),
            weight=self.faults.inject("loss", weight, env_steps),
        )
        return Drawn(ep, t, batch, tb.relabelled, k_sac)

    def _learn(self, s: SeedState, drawn: Drawn, env_steps: jax.Array) -> tuple[SeedState, dict]:
        """One SAC update on a drawn batch, then the sampled transitions' new priorities."""
        c = self.config
        new_sac, metrics, td_abs = sac.update(self.nets, s.sac, drawn.batch, drawn.sac_key, c.sac)
        td_abs = self.faults.inject("priority", td_abs, env_steps)
        replay = sampling.update(
            s.replay, drawn.ep, drawn.t, td_abs, c.sampler
        )  # unusable |TD|: insertion priority
        metrics = {
            **metrics,
            "reward_mean": jnp.mean(drawn.batch.reward),
            "relabelled": jnp.mean(drawn.relabelled),
            "td_rejected": sampling.rejected_td(td_abs, c.sampler).astype(jnp.float32),
        }
        return s.replace(sac=new_sac, replay=replay), metrics

    def _update_one(self, s: SeedState, key: jax.Array, env_steps: jax.Array) -> tuple[SeedState, dict]:
        return self._learn(s, self._draw(s, key, env_steps), env_steps)

    def updates(self, states: SeedState, key: jax.Array, env_steps: jax.Array) -> tuple[SeedState, dict]:
        """``updates_per_step`` sequential updates of every seed.

        Without priorities nothing an update reads from the replay changes between updates, so
        every update's batch is drawn up front, ``DRAW_CHUNK`` updates at a time: one batched
        sample/gather/relabel per chunk instead of a small one per update, the same keys and so
        the same batches. With priorities each update samples from the tree its predecessor
        updated, so it draws its own."""
        keys = self.layout.split(key, self.updates_per_step)  # [updates, seeds, 2]
        if self.config.sampler.prioritized:

            def body(st, k):
                return jax.vmap(self._update_one, in_axes=(0, 0, None))(st, k, env_steps)

            states, metrics = jax.lax.scan(body, states, keys)
        else:
            draw = jax.vmap(jax.vmap(self._draw, in_axes=(0, 0, None)), in_axes=(None, 0, None))
            learn = jax.vmap(self._learn, in_axes=(0, 0, None))

            def one(sac_states, drawn):  # only the SAC state changes: the carry holds nothing else
                new, metrics = learn(states.replace(sac=sac_states), drawn, env_steps)
                return new.sac, metrics

            def chunk(sac_states, k):  # k: [chunk, seeds, 2]
                return jax.lax.scan(one, sac_states, draw(states, k, env_steps))

            n = self.updates_per_step
            size = min(n, DRAW_CHUNK)
            whole, rest = divmod(n, size)
            head = keys[: whole * size].reshape(whole, size, *keys.shape[1:])
            sac_states, metrics = jax.lax.scan(chunk, states.sac, head)
            metrics = jax.tree.map(lambda m: m.reshape(whole * size, *m.shape[2:]), metrics)
            if rest:
                sac_states, tail = chunk(sac_states, keys[whole * size :])
                metrics = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), metrics, tail)
            states = states.replace(sac=sac_states)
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
        records: StepRecord,
        metrics: dict,
        learned: jax.Array,
        bad: dict,
        final_env: State,
        start_env_steps: jax.Array,
    ) -> RoundEnd:
        """Turn the round's per-step records (``[T, S, N, ...]``) into stored episodes, run every
        seed's end of round up to the verifier and reduce the round's metrics to ``[S]``, for
        :meth:`finish_round`."""
        health = first_nonfinite(bad, final_env.obs, start_env_steps, self.num_envs)
        health["td_rejected"] = jnp.sum(metrics.pop("td_rejected"), axis=0)
        overflowed = getattr(self.env.physics, "overflowed", None)  # warp: a shared buffer ran out
        if overflowed is not None:
            health["physics_overflow"] = jnp.sum(jax.vmap(jax.vmap(overflowed))(final_env.physics), axis=-1)

        def episode_major(x):  # [T, S, N, ...] -> [S, N, T, ...]
            return jnp.moveaxis(x, 0, 2)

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
        if self.needs_snapshots:
            final_snap = jax.vmap(jax.vmap(self.env.snapshot))(final_env)
            snapshots = jax.tree.map(
                lambda steps, last: jnp.concatenate([episode_major(steps), last[:, :, None]], axis=2),
                records.snapshot,
                final_snap,
            )
        else:
            snapshots = None
        success = final_env.info["is_success"]  # [S, N]
        finish_keys = jax.vmap(lambda s: jax.random.fold_in(s.rng, 1))(states)
        stored = jax.vmap(self._store_round)(states, batch, snapshots, success, finish_keys)
        n_learn = jnp.maximum(jnp.sum(learned), 1)
        round_metrics = jax.tree.map(lambda m: jnp.sum(m, axis=0) / n_learn, metrics)  # [S]
        round_metrics["train_success"] = jnp.mean(final_env.info["is_success"], axis=1)
        round_metrics["learning"] = jnp.broadcast_to(jnp.any(learned), (self.n_seeds,)).astype(jnp.float32)
        round_metrics.update(stored.metrics)
        return RoundEnd(stored.state, round_metrics, health, stored.vlm_out, stored.pending)

    def finish_round(self, end: RoundEnd, result: verifier.VerifyResult | None) -> tuple[SeedState, RoundOut]:
        """Write the verified counterfactuals of a round (``end.pending``: this group's candidates,
        ``result``: their rollouts, verified by the Program together with every other group's;
        both None for a group that does not verify on device)."""
        states, metrics = end.states, end.metrics
        if end.pending is not None:
            assert result is not None, "the Program verifies every group's pending candidates"
            states, post = jax.vmap(self._write_verified)(states, end.pending, result)
            metrics = {**metrics, **post}
        return states, RoundOut(metrics, end.health, end.vlm_out)

    def apply_answers(
        self, states: SeedState, inputs: vlm_device.VLMInputs, keys: jax.Array
    ) -> tuple[SeedState, dict[str, jax.Array]]:
        """Write the host VLM channel's answers (``inputs``, ``keys``: one row per seed) into every
        seed's replay (:func:`mjx_vcf.channels.vlm_device.apply_answers`)."""
        c = self.config

        def one(s: SeedState, x: vlm_device.VLMInputs, key: jax.Array) -> tuple[SeedState, dict]:
            replay, metrics = vlm_device.apply_answers(c.cf, c.sampler, self.env, s.replay, x, key)
            return s.replace(replay=replay), metrics

        return jax.vmap(one)(states, inputs, keys)

    def _write_channel(
        self, replay: buffer.ReplayState, out: counterfactual.ChannelOutput
    ) -> tuple[buffer.ReplayState, dict]:
        replay, written = counterfactual.write(replay, out, self.config.sampler)
        metrics = {
            "cf_proposals": out.proposals.astype(jnp.float32),
            "cf_accepted": out.accepted.astype(jnp.float32),
            "cf_written": written.astype(jnp.float32),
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

    def _write_verified(
        self, s: SeedState, pending: counterfactual.Candidates, result: verifier.VerifyResult
    ) -> tuple[SeedState, dict]:
        out = counterfactual.verified_output(self.config.cf, pending.forks, result)
        replay, metrics = self._write_channel(s.replay, out)
        return s.replace(replay=replay), {**metrics, **self._cf_share(replay)}

    def _store_round(
        self, s: SeedState, b: buffer.EpisodeBatch, snapshots: Any, success: jax.Array, key: jax.Array
    ) -> StoredRound:
        """One seed's end of round up to the verifier: store the episodes, localise failures,
        update the normalisers, run the 'goal' channel, pick the host VLM channel's episodes; a
        verifying channel returns its candidates (else None) for the Program's one rollout of
        every group's candidates."""
        c = self.config
        replay, slots, ids = buffer.add(s.replay, b)
        replay = sampling.on_insert(replay, slots, c.sampler)
        obs_stats = normalizer.update(s.obs_stats, jnp.clip(b.obs, -c.obs_clip, c.obs_clip))
        goal_stats = normalizer.update(normalizer.update(s.goal_stats, b.desired_goal), b.achieved_goal)
        metrics: dict[str, Any] = {}  # arrays, and the host VLM channel's VLMOut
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
        vlm_out = None
        if self.host_vlm:
            vlm_out = vlm_device.select_for_host(
                jax.random.fold_in(key, 7), b, snapshots, success, slots, ids, c.vlm.max_per_round
            )
        if pending is None:
            metrics.update(self._cf_share(replay))
        state = s.replace(replay=replay, obs_stats=obs_stats, goal_stats=goal_stats)
        return StoredRound(state, metrics, vlm_out, pending)
