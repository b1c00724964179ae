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

import json
import math
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
from mjx_vcf import checkpoint, counterfactual, distributed, faults, normalizer, sac
from mjx_vcf.config import ConfigError, TrainConfig
from mjx_vcf.replay import buffer, her, sampling
from mjx_vcf.runlog import RunLogger, plot_learning_curve

HORIZON = 50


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


class Program:
    """The compiled pieces of a run: env, networks and the jitted round/eval functions."""

    def __init__(self, config: TrainConfig, mesh: distributed.Mesh | None = None):
        """``mesh``: split the seed axis over these devices (mjx_vcf.distributed; None: one device).
        ``config.devices`` is resolved into a mesh by Trainer, not here."""
        self.config = config
        # The seed axis: the config's seeds plus dummies padding it to a multiple of the mesh size.
        self.layout = distributed.SeedLayout(tuple(config.seeds), mesh)
        self.n_seeds = self.layout.size
        self.env = envs.make(
            config.env,
            backend=config.backend,
            collision=config.collision,
            solver_iterations=config.solver_iterations,
            ls_iterations=config.ls_iterations,
        )
        if self.env.max_episode_steps != HORIZON:
            raise ConfigError(f"episode horizon {self.env.max_episode_steps} != {HORIZON}")
        self.obs_size = self.env.observation_size
        self.goal_size = self.env.goal_size
        self.action_size = self.env.action_size
        self.nets = sac.make_nets(config.sac, self.action_size)
        self.num_envs = config.num_envs
        self.updates_per_step = int(round(config.num_envs * config.utd))
        self.steps_per_round = config.num_envs * HORIZON
        # Test-only corrupted values (MJX_VCF_FAULT, mjx_vcf.faults); empty: nothing is traced.
        self.faults = faults.FaultPlan.from_env(stride=config.num_envs)
        # VLM work happens on host threads between chunks (mjx_vcf.vlm_channel).
        self.host_vlm = config.needs_vlm
        # Per-step physics snapshots are kept only when something forks from them.
        self.needs_snapshots = config.cf.enabled or self.host_vlm
        if mesh is not None and self.host_vlm:
            raise ConfigError("the host VLM channel does not run on a device mesh yet; leave devices unset")
        # Sharding of each argument / output (no-ops without a mesh). Keys come in replicated: host
        # arrays may only enter a multi-host program that way, and they are tiny.
        seeds, rep = "seeds", "replicated"
        lay = self.layout
        self.run_rounds = lay.jit(
            self._run_rounds, (seeds, rep), (seeds, rep, rep), static_argnums=(2,), donate_argnums=(0,)
        )
        self.evaluate = lay.jit(self._evaluate, (seeds, rep), rep, static_argnums=(2,))
        self.init_states = lay.jit(self._init_states, (rep,), (seeds, rep))

    # -- state ----------------------------------------------------------------------------------
    def _init_seed(self, key: jax.Array) -> SeedState:
        c = self.config
        k_sac, k_rng = jax.random.split(key)
        replay = buffer.init(c.replay_capacity, HORIZON, self.obs_size, self.goal_size, self.action_size)
        replay = replay.replace(priority=sampling.init_priority(c.sampler, replay.capacity_episodes, HORIZON))
        return SeedState(
            sac=sac.init(self.nets, k_sac, self.obs_size + self.goal_size, self.action_size, c.sac),
            obs_stats=normalizer.init(self.obs_size),
            goal_stats=normalizer.init(self.goal_size),
            replay=replay,
            rng=k_rng,
        )

    def _init_states(self, keys: jax.Array) -> tuple[SeedState, Progress]:
        states = jax.vmap(self._init_seed)(keys)
        zero = jnp.int32(0)
        return states, Progress(env_steps=zero, rounds=zero, updates=zero)

    def seed_keys(self) -> jax.Array:
        return jnp.stack([jax.random.PRNGKey(s) for s in self.layout.all_seeds])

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

    def _updates(self, states: SeedState, key: jax.Array, env_steps: jax.Array) -> tuple[SeedState, dict]:
        """``updates_per_step`` sequential updates of every seed."""
        keys = self.layout.split(key, self.updates_per_step)  # [updates, seeds, 2]

        def body(st, k):
            return jax.vmap(self._update_one, in_axes=(0, 0, None))(st, k, env_steps)

        states, metrics = jax.lax.scan(body, states, keys)
        return states, {
            k: (jnp.sum if k == "td_rejected" else jnp.mean)(m, axis=0) for k, m in metrics.items()
        }

    def _metric_zeros(self) -> dict:
        n = self.n_seeds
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
        return {k: jnp.zeros((n,), jnp.float32) for k in names}

    # -- one episode round ----------------------------------------------------------------------
    def _round(self, carry: tuple[SeedState, Progress], _: Any) -> tuple[tuple[SeedState, Progress], dict]:
        c = self.config
        states, progress = carry
        n_envs, n_seeds = self.num_envs, self.n_seeds

        def split(s: SeedState):
            k = jax.random.split(s.rng, 4)
            return s.replace(rng=k[0]), k[1], k[2], k[3]

        states, k_reset, k_steps, k_upd = jax.vmap(split)(states)
        reset_keys = jax.vmap(lambda k: jax.random.split(k, n_envs))(k_reset)
        env_states = jax.vmap(jax.vmap(self.env.reset))(reset_keys)  # [S, N]
        step_keys = jax.vmap(lambda k: jax.random.split(k, HORIZON))(k_steps).swapaxes(0, 1)  # [T, S]
        upd_keys = jax.random.split(k_upd[0], HORIZON)  # shared split source; per-seed keys inside

        def step(carry, inputs):
            states, env_states, env_steps, updates = carry
            keys_t, upd_key = inputs
            random_phase = env_steps < c.warmup_steps
            obs = self.faults.inject("obs", env_states.obs, env_steps + n_envs)
            actions = jax.vmap(
                lambda s, o, k: jax.vmap(self._act, in_axes=(None, 0, 0, None))(
                    s, o, jax.random.split(k, n_envs), random_phase
                )
            )(states, obs, keys_t)
            next_env = jax.vmap(jax.vmap(self.env.step))(env_states, actions)
            env_steps = env_steps + n_envs
            learn = (~random_phase) & (progress.rounds > 0)
            states, metrics = jax.lax.cond(
                learn,
                lambda st: self._updates(st, upd_key, env_steps),
                lambda st: (st, self._metric_zeros()),
                states,
            )
            updates = updates + jnp.where(learn, self.updates_per_step, 0)
            snap = jax.vmap(jax.vmap(self.env.snapshot))(env_states) if self.needs_snapshots else None
            record = (obs["observation"], obs["achieved_goal"], actions, snap)
            return (states, next_env, env_steps, updates), (record, metrics, learn, _nonfinite(obs, metrics))

        (states, final_env, env_steps, updates), (records, metrics, learned, bad) = jax.lax.scan(
            step, (states, env_states, progress.env_steps, progress.updates), (step_keys, upd_keys)
        )
        health = _first_nonfinite(bad, final_env.obs, progress.env_steps, n_envs)
        health["td_rejected"] = jnp.sum(metrics.pop("td_rejected"), axis=0)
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
        states, post = jax.vmap(self._finish_round)(states, batch, snapshots, success, finish_keys)
        n_learn = jnp.maximum(jnp.sum(learned), 1)
        round_metrics = jax.tree.map(lambda m: jnp.sum(m, axis=0) / n_learn, metrics)  # [S]
        round_metrics["train_success"] = jnp.mean(final_env.info["is_success"], axis=1)
        round_metrics["learning"] = jnp.broadcast_to(jnp.any(learned), (n_seeds,)).astype(jnp.float32)
        round_metrics.update(post)
        round_metrics["health"] = health  # popped by the host loop: checked, never averaged
        progress = Progress(env_steps=env_steps, rounds=progress.rounds + 1, updates=updates)
        return (states, progress), round_metrics

    def _finish_round(
        self, s: SeedState, b: buffer.EpisodeBatch, snapshots: Any, success: jax.Array, key: jax.Array
    ) -> tuple[SeedState, dict]:
        """One seed's end of round: store the episodes, localise failures, run the on-device
        counterfactual channel, update the normalisers."""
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
        if c.cf.on_device:
            active = jnp.mean(success) >= c.cf.min_success
            rnd = counterfactual.Round(
                episodes=b, snapshots=snapshots, success=success, slots=slots, episode_ids=ids
            )
            out = counterfactual.on_device_channel(self.env, key, rnd, t_fail, c.cf, active)
            replay, cf_slots, _ = buffer.add(replay, out.episodes, out.mask, buffer.SOURCE_COUNTERFACTUAL)
            replay = sampling.on_insert(replay, cf_slots, c.sampler)
            metrics["cf_proposals"] = out.proposals.astype(jnp.float32)
            metrics["cf_accepted"] = out.accepted.astype(jnp.float32)
            metrics["cf_written"] = jnp.sum(out.mask).astype(jnp.float32)
        if self.host_vlm:
            from mjx_vcf.vlm_channel import select_for_host

            metrics["vlm_out"] = select_for_host(
                jax.random.fold_in(key, 7), b, snapshots, success, slots, ids, c.vlm.max_per_round
            )
        if c.cf.enabled:
            stored = replay.episode_id >= 0
            metrics["cf_buffer_share"] = jnp.sum(
                stored & (replay.source == buffer.SOURCE_COUNTERFACTUAL)
            ) / jnp.maximum(jnp.sum(stored), 1)
        return s.replace(replay=replay, obs_stats=obs_stats, goal_stats=goal_stats), metrics

    def _run_rounds(self, states: SeedState, progress: Progress, n_rounds: int):
        (states, progress), metrics = jax.lax.scan(self._round, (states, progress), None, length=n_rounds)
        return states, progress, self.layout.real(metrics, axis=1)  # metrics [n_rounds, S] (real seeds)

    # -- evaluation -----------------------------------------------------------------------------
    def _evaluate(self, states: SeedState, keys: jax.Array, n_episodes: int) -> tuple[jax.Array, jax.Array]:
        """(success rate [S], mean return [S]) of the deterministic policy on fresh episodes."""

        def one_seed(s: SeedState, key: jax.Array):
            env_states = jax.vmap(self.env.reset)(jax.random.split(key, n_episodes))

            def body(es, _):
                x = self._inputs(s, es.obs["observation"], es.obs["desired_goal"])
                a = sac.policy_action(self.nets, s.sac.actor_params, x, None)
                es = jax.vmap(self.env.step)(es, a)
                return es, es.reward

            es, rewards = jax.lax.scan(body, env_states, None, length=HORIZON)
            return jnp.mean(es.info["is_success"]), jnp.mean(jnp.sum(rewards, axis=0))

        return self.layout.real(jax.vmap(one_seed)(states, keys))

    def eval_keys(self, eval_index: int) -> jax.Array:
        # Evaluation episodes depend only on (seed, evaluation index): a resumed run and an
        # uninterrupted run evaluate on the same episodes.
        return jnp.stack(
            [jax.random.fold_in(jax.random.PRNGKey(s + 1_000_003), eval_index) for s in self.layout.all_seeds]
        )


HEALTH_SOURCES = ("observation", "reward", "critic_loss", "actor_loss", "alpha_loss")
"""Where non-finite values are looked for at every vector step, upstream first (a NaN observation
becomes a NaN reward and loss later, so the earliest step and the first source name the cause)."""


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


def _first_nonfinite(bad: dict, final_obs: dict, start: jax.Array, n_envs: int) -> dict[str, jax.Array]:
    """``bad [T, S]`` -> per seed the env step (counted after the vector step) at which each source
    was first non-finite in the round, -1 if never; the round's final observations count as its
    last step."""
    ends = start + n_envs * (jnp.arange(HORIZON, dtype=jnp.int32) + 1)
    final = _rows_bad(final_obs["observation"]) | _rows_bad(final_obs["achieved_goal"])
    bad = {**bad, "observation": bad["observation"].at[-1].set(bad["observation"][-1] | final)}
    return {k: jnp.where(jnp.any(b, axis=0), ends[jnp.argmax(b, axis=0)], -1) for k, b in bad.items()}


def _check_health(health: dict[str, np.ndarray], seeds: tuple[int, ...], kept: str) -> None:
    """Raise TrainingDiverged naming the earliest non-finite source of a chunk (``health``:
    ``[rounds, S]`` first-step arrays from the training program)."""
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
        f"non-finite {source} at env step {step} (seed{'s' if len(hit) > 1 else ''} "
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


class Trainer:
    """Host loop: chunks of rounds, evaluation, logging, checkpoints, resume."""

    def __init__(self, config: TrainConfig, run_dir: str | None = None, mesh: distributed.Mesh | None = None):
        """``mesh`` overrides ``config.devices`` (see mjx_vcf.distributed and docs/distributed.md)."""
        self.config = config.validate()
        self.run_dir = run_dir or config.out_dir
        if jax.process_count() > 1:  # every process would write the same run directory
            raise ConfigError(
                "Trainer runs on one host; on several, drive Program directly (docs/distributed.md)"
            )
        self.program = Program(
            self.config, mesh if mesh is not None else distributed.make_mesh(config.devices)
        )
        p = self.program
        self.rounds_per_eval = max(1, round(config.eval_every / p.steps_per_round))
        self.total_rounds = max(1, math.ceil(config.total_steps / p.steps_per_round))
        evals_per_ckpt = max(1, round(config.checkpoint_every / (self.rounds_per_eval * p.steps_per_round)))
        self.rounds_per_ckpt = evals_per_ckpt * self.rounds_per_eval
        # Compiled ahead of time per chunk length, so chunk times (and SPS) never include compiling.
        self._executables: dict[int, Any] = {}
        self.compile_s = 0.0

    def _kept(self) -> str:
        """Which checkpoint a stopped run leaves to resume from (for error messages)."""
        if self._last_saved is None:
            return "no checkpoint had been written yet"
        return f"the last good checkpoint (env step {self._last_saved:,}) is kept"

    def _save(self, states: SeedState, progress: Progress, eval_index: int, wall: float) -> None:
        meta = {
            "env_steps": int(progress.env_steps),
            "rounds": int(progress.rounds),
            "eval_index": eval_index,
            "wall_s": wall,
            "config": self.config.to_dict(),
        }
        checkpoint.save(
            self.run_dir,
            int(progress.rounds),
            {"states": self.program.layout.real_states(states), "progress": progress},
            meta,
            self.config.keep_checkpoints,
        )
        self._last_saved = int(progress.env_steps)

    def run(self, resume: bool = False) -> dict[str, Any]:
        c, p = self.config, self.program
        os.makedirs(self.run_dir, exist_ok=True)
        log = RunLogger(self.run_dir, c.seeds, tensorboard=c.tensorboard, progress=c.progress)
        states, progress = p.init_states(p.seed_keys())
        eval_index, wall_before = 0, 0.0
        self._last_saved: int | None = None
        restored = None
        if resume and checkpoint.steps(self.run_dir):
            try:
                restored = checkpoint.restore_latest(
                    self.run_dir,
                    checkpoint.abstract({"states": p.layout.real_states(states), "progress": progress}),
                )
            except checkpoint.NoCheckpointError as e:  # killed before its first checkpoint completed
                print(f"[train] {e}: starting {self.run_dir} from the beginning", file=sys.stderr, flush=True)
        if restored is not None:
            step, tree, meta = restored
            self._last_saved = int(meta["env_steps"])
            states, progress = p.layout.with_real_states(states, tree["states"]), tree["progress"]
            eval_index, wall_before = meta["eval_index"], meta["wall_s"]
            log.truncate_after(int(progress.env_steps))
            log.write("event", int(progress.env_steps), event="resume", checkpoint_round=step)
            print(
                f"[train] resumed {self.run_dir} at round {step} ({int(progress.env_steps):,} env steps/seed)",
                flush=True,
            )
        else:
            if resume:  # nothing to resume from: drop what the interrupted attempt logged
                log.truncate_after(-1)
            with open(os.path.join(self.run_dir, "config.json.tmp"), "w") as f:
                f.write(c.to_json())
            os.replace(
                os.path.join(self.run_dir, "config.json.tmp"), os.path.join(self.run_dir, "config.json")
            )
            log.write(
                "event",
                0,
                event="start",
                seeds=list(c.seeds),
                backend=p.env.config.backend,
                device=str(jax.devices()[0]),
                devices=p.layout.n_devices,
                env=c.env,
                method=c.method,
            )
        channel = None
        if p.host_vlm:
            from mjx_vcf.vlm_channel import HostVLMChannel

            channel = HostVLMChannel(p)
        t_start = time.time()
        last_success = None
        try:
            if eval_index == 0:
                success, returns = p.evaluate(states, p.eval_keys(0), c.eval_episodes)
                success, returns = np.asarray(success), np.asarray(returns)
                log.eval(0, success, returns, wall_before)
                eval_index, last_success = 1, success
            while int(progress.rounds) < self.total_rounds:
                done = int(progress.rounds)
                n = min(self.rounds_per_eval, self.total_rounds - done)
                if n not in self._executables:
                    t0 = time.time()
                    self._executables[n] = p.run_rounds.lower(states, progress, n).compile()
                    seconds = time.time() - t0
                    self.compile_s += seconds
                    log.write("event", int(progress.env_steps), event="compiled", rounds=n, compile_s=seconds)
                t0 = time.time()
                states, progress, metrics = self._executables[n](states, progress)
                vlm_out = metrics.pop("vlm_out", None)
                health = jax.device_get(metrics.pop("health"))
                _check_health(health, c.seeds, self._kept())
                metrics = jax.device_get(metrics)
                dt = time.time() - t0
                vlm_metrics: dict[str, float] = {}
                if channel is not None:
                    channel.collect(vlm_out)
                    states, vlm_metrics = channel.apply(
                        states, jax.random.fold_in(jax.random.PRNGKey(c.seeds[0]), int(progress.rounds))
                    )
                    vlm_metrics.update(channel.as_dict())
                env_steps = int(progress.env_steps)
                _check_finite({k: v for k, v in metrics.items()}, env_steps)
                success, returns = p.evaluate(states, p.eval_keys(eval_index), c.eval_episodes)
                success, returns = np.asarray(success), np.asarray(returns)
                wall = wall_before + time.time() - t_start
                log.write(
                    "train",
                    env_steps,
                    **{k: np.asarray(v).mean(axis=0) for k, v in metrics.items()},
                    **vlm_metrics,
                    chunk_seconds=dt,
                    sps=n * p.steps_per_round * len(c.seeds) / dt,
                    updates=int(progress.updates),
                    td_rejected=np.sum(health["td_rejected"], axis=0),
                )
                log.eval(env_steps, success, returns, wall)
                eval_index += 1
                last_success = success
                log.line(
                    env_steps,
                    self.total_rounds * p.steps_per_round,
                    n * p.steps_per_round * len(c.seeds) / dt,
                    success,
                )
                if (
                    int(progress.rounds) % self.rounds_per_ckpt == 0
                    or int(progress.rounds) >= self.total_rounds
                ):
                    self._save(states, progress, eval_index, wall)
        finally:
            log.close()
            if channel is not None:
                channel.close()
        wall = wall_before + time.time() - t_start
        plot = plot_learning_curve(self.run_dir, f"{c.env} / {c.method} ({len(c.seeds)} seeds)")
        summary = {
            "env": c.env,
            "method": c.method,
            "env_steps_per_seed": int(progress.env_steps),
            "seeds": list(c.seeds),
            "final_success": [float(v) for v in last_success]
            if last_success is not None
            else _last_logged_success(self.run_dir),
            "wall_s": wall,
            "compile_s": self.compile_s,
            "backend": p.env.config.backend,
            "device": str(jax.devices()[0]),
            "devices": p.layout.n_devices,
            "learning_curve": plot,
        }
        with open(os.path.join(self.run_dir, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        return summary


def train(config: TrainConfig, run_dir: str | None = None, resume: bool = False) -> dict[str, Any]:
    return Trainer(config, run_dir).run(resume=resume)


def main(argv: list[str] | None = None) -> int:
    from mjx_vcf.cli import main as cli_main

    return cli_main(["train", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["Program", "Progress", "SeedState", "Trainer", "TrainingDiverged", "train"]
