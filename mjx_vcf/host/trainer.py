"""The host loop of training: chunks of the jitted program, evaluation, logs, checkpoints.

:class:`Trainer` runs one :class:`~mjx_vcf.program.program.Program` (one run, or a pack of runs that step
one env batch) a chunk of rounds per evaluation interval. Between chunks it only does host work,
in this order: the non-finite checks (:mod:`mjx_vcf.program.health`), the host VLM channel's answers,
evaluation, logging, a checkpoint when one is due, and the deadline stop. It resumes from the
newest complete checkpoint and ends with each run's ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import numpy as np

from mjx_vcf.channels.vlm_device import VLMOut
from mjx_vcf.config import memory
from mjx_vcf.config.fields import fields_with_role
from mjx_vcf.config.train import ConfigError, TrainConfig
from mjx_vcf.host import checkpoint, runlock
from mjx_vcf.host.runlog import (
    RunLogger,
    plot_learning_curve,
    process_started,
    read_evals,
    write_json_atomic,
    write_text_atomic,
)
from mjx_vcf.program import distributed
from mjx_vcf.program.health import check_finite, check_health
from mjx_vcf.program.program import Program, Progress, committed

if TYPE_CHECKING:
    from mjx_vcf.host.vlm_channel import HostVLMChannel

CHECKPOINT_MAY_DIFFER = frozenset(fields_with_role(TrainConfig, "host_only")) | frozenset(
    fields_with_role(TrainConfig, "resume_may_change")
)
"""Config fields in which a checkpoint's stored config may differ from the run that resumes it:
what only the host loop reads (schedule, logs, files), and what a ``--resume`` may change, which
changes how a run is logged, kept or placed (``devices``: the checkpoint holds the real states,
whatever the mesh; ``threads``: bit-identical results). Any other difference means the
checkpoint holds another computation's numbers."""


def _vlm_channel(program: Program) -> HostVLMChannel:
    """The host VLM channel of a VLM run, imported only then: the providers load their HTTP
    clients and SDK (anthropic, httpx2) at import, which a run without a VLM must not need (a
    GPU host with only the physics and learning packages trains every other method)."""
    from mjx_vcf.host.vlm_channel import HostVLMChannel

    return HostVLMChannel(program.groups[0])


def _last_logged_success(run_dir: str) -> list[float] | None:
    """The newest evaluation in the run's log (a resume that found the run already finished
    evaluates nothing itself)."""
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


@dataclasses.dataclass
class _Attempt:
    """The host state of one :meth:`Trainer.run` call."""

    logs: list[RunLogger]
    channel: HostVLMChannel | None
    eval_index: int  # evaluations done so far, the next one's index (a resumed run's included)
    wall_before: float  # wall seconds of the attempts this one resumes
    started: float = 0.0  # time.time() when this attempt's training began
    last_success: list[np.ndarray] | None = None  # per run, its latest evaluation's [S] successes

    def wall(self) -> float:
        return self.wall_before + time.time() - self.started


class _Chunk(NamedTuple):
    """One call of the training program, its outputs on the host."""

    rounds: int
    metrics: list[dict]  # per run: name -> [rounds, S]
    healths: list[dict]  # per run: the non-finite report (mjx_vcf.program.health)
    vlm_out: VLMOut | None  # the host VLM channel's episodes ([rounds, S, K, ...]), or None
    dispatched: float  # time.time() when it was dispatched (after any compile)
    seconds: float  # until its metrics were on the host


def refuse_impossible_sizes(configs: tuple[TrainConfig, ...]) -> None:
    """Raise ConfigError (one line: the estimate and the memory there is) when the runs' arrays
    cannot fit, before anything is allocated or compiled (:mod:`mjx_vcf.config.memory`). On a
    GPU the device's free memory counts; on the CPU, what this process may still allocate."""
    need = sum((memory.estimate(c) for c in configs[1:]), memory.estimate(configs[0]))
    device = jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        free, where = stats["bytes_limit"] - stats.get("bytes_in_use", 0), f"free on {device}"
    else:
        free, bound = memory.host_available()
        where = f"left to this process ({bound})"
    problem = memory.memory_problem(need, free, where)
    if problem is not None:
        raise ConfigError(problem)


class Trainer:
    """Host loop: chunks of rounds, evaluation, logging, checkpoints, resume -- of one run, or of a
    pack of runs (:meth:`packed`) that share one Program, each with its own run directory, logs,
    checkpoints and summary as if it had run alone (its numbers up to float32 rounding drift:
    a pack's seeds are one wider vmapped learner)."""

    def __init__(self, config: TrainConfig, run_dir: str | None = None, mesh: distributed.Mesh | None = None):
        """``mesh`` overrides ``config.devices`` (see mjx_vcf.program.distributed and docs/distributed.md)."""
        config = config.validate()
        refuse_impossible_sizes((config,))
        mesh = mesh if mesh is not None else distributed.make_mesh(config.devices)
        self._setup((config,), (run_dir or config.out_dir,), Program.shared((config,), mesh), pack=False)

    @classmethod
    def packed(
        cls, configs: list[TrainConfig] | tuple[TrainConfig, ...], run_dirs: list[str] | tuple[str, ...]
    ):
        """Train ``configs`` (see :func:`~mjx_vcf.program.packing.check_packable`) as one packed Program;
        ``run()`` then returns one summary per run. Each run's checkpoints are those of a single
        run, so a packed run resumes alone and a lone run resumes inside a pack."""
        configs = tuple(c.validate() for c in configs)
        if len(run_dirs) != len(configs) or len(set(run_dirs)) != len(run_dirs):
            raise ConfigError(f"a pack of {len(configs)} runs needs as many distinct run directories")
        refuse_impossible_sizes(configs)
        self = cls.__new__(cls)
        self._setup(configs, tuple(run_dirs), Program.shared(configs), pack=True)
        return self

    def _setup(
        self, configs: tuple[TrainConfig, ...], run_dirs: tuple[str, ...], program: Program, pack: bool
    ) -> None:
        if jax.process_count() > 1:  # every process would write the same run directory
            raise ConfigError(
                "Trainer runs on one host; on several, drive Program directly (docs/distributed.md)"
            )
        self.configs, self.run_dirs, self.program = configs, run_dirs, program
        self.config, self.run_dir = configs[0], run_dirs[0]  # a single run's, as callers address them
        self.pack = [c.method for c in configs] if pack else None
        """The methods of a pack (they label its logs and summaries); None for a lone run."""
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
        self.compile_s = 0.0
        self.startup_s: float | None = None
        """Seconds from process start to this process's first training chunk (imports, env build,
        restore, the first evaluation and both compiles, or their cache loads)."""
        self._last_saved: int | None = None
        self._save_s: float | None = None
        self.stopped_at_deadline = False
        """The last :meth:`run` stopped early at its ``deadline`` (checkpointed, no summary)."""

    def _learns(self) -> bool:
        """Whether any vector step of the run updates the learners: one must start at or after
        the warm-up, in a round after the first (``Program._vector_step``'s ``learn``)."""
        p = self.program
        last_start = self.total_rounds * p.steps_per_round - p.num_envs  # env steps before the last step
        return max(p.warmup_steps, p.steps_per_round) <= last_start

    def _kept(self) -> str:
        """Which checkpoint a stopped run leaves to resume from (for error messages)."""
        if self._last_saved is None:
            return "no checkpoint had been written yet"
        return f"the last good checkpoint (env step {self._last_saved:,}) is kept"

    def _one_or_all(self, per_run: list[dict[str, Any]]) -> dict[str, Any] | list[dict[str, Any]]:
        """What :meth:`run` returns: the list for a pack, the one entry for a lone run."""
        return per_run if self.pack else per_run[0]

    # -- checkpoints ----------------------------------------------------------------------------
    def _save(self, states: tuple, progress: Progress, eval_index: int, wall: float) -> None:
        t0 = time.time()
        # The run's own configs (a shared Program's groups hold the first run's host-only fields).
        for c, g, s, run_dir in zip(self.configs, self.program.groups, states, self.run_dirs, strict=True):
            meta = {
                "env_steps": int(progress.env_steps),
                "rounds": int(progress.rounds),
                "eval_index": eval_index,
                "wall_s": wall,
                "config": c.to_dict(),
            }
            checkpoint.save(
                run_dir,
                int(progress.rounds),
                {"states": g.layout.real_states(s), "progress": progress},
                meta,
                c.keep_checkpoints,
            )
        self._last_saved = int(progress.env_steps)
        self._save_s = time.time() - t0

    def refuse_foreign_checkpoints(self) -> None:
        """Raise :class:`~mjx_vcf.host.checkpoint.ForeignCheckpoint` (one line naming the fields)
        if a run directory holds a checkpoint saved by another config than its run's, beyond
        :data:`CHECKPOINT_MAY_DIFFER`; nothing is read into the program and nothing is deleted."""
        for c, d in zip(self.configs, self.run_dirs, strict=True):
            checkpoint.refuse_foreign(d, c.to_dict(), CHECKPOINT_MAY_DIFFER)

    def _restore(self, states: tuple, progress: Progress) -> tuple[tuple, Progress, int, float] | None:
        """(states, progress, eval_index, wall_s) from the newest round that every run of the
        program has a usable checkpoint of; None (start afresh) if there is none."""
        groups = self.program.groups
        if not all(checkpoint.steps(d) for d in self.run_dirs):
            if any(checkpoint.steps(d) for d in self.run_dirs):
                print(f"[train] not every run of the pack has a checkpoint: starting {', '.join(self.run_dirs)} afresh",
                      file=sys.stderr, flush=True)  # fmt: skip
            return None
        got: list[Any] = [None] * len(groups)
        max_step: int | None = None
        while True:
            for i, (g, s, d) in enumerate(zip(groups, states, self.run_dirs, strict=True)):
                if got[i] is not None and got[i][0] == max_step:
                    continue  # already restored at the round the pack resumes from
                abstract = checkpoint.abstract({"states": g.layout.real_states(s), "progress": progress})
                try:
                    got[i] = checkpoint.restore_latest(d, abstract, max_step=max_step, writer=True)
                except checkpoint.NoCheckpointError as e:  # killed before its first checkpoint completed
                    print(f"[train] {e}: starting {', '.join(self.run_dirs)} from the beginning",
                          file=sys.stderr, flush=True)  # fmt: skip
                    return None
            rounds = [step for step, _, _ in got]
            if len(set(rounds)) == 1:
                break
            max_step = min(rounds)  # a pack resumes where all its runs can
        restored = tuple(
            g.layout.with_real_states(s, tree["states"])
            for g, s, (_, tree, _) in zip(groups, states, got, strict=True)
        )
        _, tree, meta = got[0]
        return restored, tree["progress"], meta["eval_index"], meta["wall_s"]

    # -- the run --------------------------------------------------------------------------------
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
        # The channel first: its preflight refuses a rejected key before the run dir is touched.
        channel = _vlm_channel(self.program) if self.program.host_vlm else None
        try:
            with runlock.holding(self.run_dirs):  # one writer per run directory
                if resume:
                    self.refuse_foreign_checkpoints()
                return self._train(channel, resume, deadline)
        finally:
            if channel is not None:
                channel.close()

    def _train(
        self, channel: HostVLMChannel | None, resume: bool, deadline: float | None
    ) -> dict[str, Any] | list[dict[str, Any]]:
        """:meth:`run`'s body, with the run directories locked."""
        logs = [
            RunLogger(d, c.seeds, tensorboard=c.tensorboard, progress=c.progress)
            for c, d in zip(self.configs, self.run_dirs, strict=True)
        ]
        states, progress, eval_index, wall_before = self._begin(logs, resume)
        attempt = _Attempt(logs, channel, eval_index, wall_before, started=time.time())
        restore_warnings = mujoco_warnings_to(self.run_dirs[0])
        try:
            # The first chunk's training program is lowered before the first evaluation, whether the
            # run is fresh or resumed: the persistent cache's key depends on what this process traced
            # before it (a resumed run, which has no evaluation at step 0, otherwise missed the
            # fresh run's entry and compiled again).
            if int(progress.rounds) < self.total_rounds:
                self._executable(self._chunk_rounds(progress), states, progress, logs)
            if attempt.eval_index == 0:
                results = self._evaluate(states, 0)
                for log, (success, returns) in zip(logs, results, strict=True):
                    log.eval(0, success, returns, wall_before)
                attempt.eval_index, attempt.last_success = 1, [s for s, _ in results]
            while int(progress.rounds) < self.total_rounds:
                states, progress, chunk = self._train_chunk(states, progress, logs)
                states, wall = self._boundary(states, progress, chunk, attempt)
                if self._deadline_stop(deadline, states, progress, chunk, attempt, wall):
                    break
        finally:
            restore_warnings()
            for log in logs:
                log.close()
        wall = attempt.wall()
        if self.stopped_at_deadline:  # resumable and unfinished: no summary.json, so no "done"
            return self._one_or_all(self._stopped(progress, wall))
        return self._one_or_all(self._summaries(progress, wall, attempt))

    def _begin(self, logs: list[RunLogger], resume: bool) -> tuple[tuple, Progress, int, float]:
        """(states, progress, eval_index, wall_s before this attempt): fresh, or when resuming
        those of the newest usable checkpoint; the logs record a start or a resume."""
        p = self.program
        states, progress = committed(p.init_states(p.seed_keys()))
        self._last_saved = None
        restored = self._restore(states, progress) if resume else None
        if restored is None:
            self._log_start(logs, resume)
            return states, progress, 0, 0.0
        progress = restored[1]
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
        return restored

    def _log_start(self, logs: list[RunLogger], resume: bool) -> None:
        """Each run's config.json and start event (a resume that found nothing to resume from
        first drops what the interrupted attempt logged)."""
        p = self.program
        for c, d, log in zip(self.configs, self.run_dirs, logs, strict=True):
            if resume:
                log.truncate_after(-1)
            write_text_atomic(os.path.join(d, "config.json"), c.to_json())
            start = {"packed_with": self.pack} if self.pack else {}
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

    def _executable(self, n: int, states: tuple, progress: Progress, logs: list[RunLogger]) -> Callable:
        """The training program for chunks of ``n`` rounds, compiled ahead of time on first use
        (and logged), so chunk times (and SPS) never include compiling. A Program shared with an
        earlier run of this process (:meth:`Program.shared`) brings its executables along."""
        executables = self.program.executables
        if n not in executables:
            t0 = time.time()
            executables[n] = self.program.run_rounds.lower(states, progress, n).compile()
            seconds = time.time() - t0
            self.compile_s += seconds
            for log in logs:
                log.write("event", int(progress.env_steps), event="compiled", rounds=n, compile_s=seconds)
        return executables[n]

    def _chunk_rounds(self, progress: Progress) -> int:
        """Rounds of the next chunk: up to the next evaluation, or to the end of the run."""
        return min(self.rounds_per_eval, self.total_rounds - int(progress.rounds))

    def _train_chunk(
        self, states: tuple, progress: Progress, logs: list[RunLogger]
    ) -> tuple[tuple, Progress, _Chunk]:
        """The rounds up to the next evaluation; their metrics on the host, after the non-finite
        checks (which stop the run before anything of the chunk is logged or saved)."""
        n = self._chunk_rounds(progress)
        run = self._executable(n, states, progress, logs)
        t0 = time.time()
        if self.startup_s is None:
            self.startup_s = t0 - process_started()
            for log in logs:
                log.write("event", int(progress.env_steps), event="training", startup_s=self.startup_s)
        states, progress, outs = run(states, progress)
        healths = [jax.device_get(o.health) for o in outs]
        for c, health in zip(self.configs, healths, strict=True):
            check_health(health, c.seeds, self._kept(), f"{c.method}: " if self.pack else "")
        metrics = [jax.device_get(o.metrics) for o in outs]
        return states, progress, _Chunk(n, metrics, healths, outs[0].vlm_out, t0, time.time() - t0)

    def _boundary(
        self, states: tuple, progress: Progress, chunk: _Chunk, attempt: _Attempt
    ) -> tuple[tuple, float]:
        """After a chunk: the host VLM channel's answers written, the metrics checked, the policy
        evaluated, everything logged, and a checkpoint when one is due; (states, wall seconds)."""
        vlm_metrics: dict[str, float] = {}
        if attempt.channel is not None:  # host-VLM runs are never packed: one group
            attempt.channel.collect(chunk.vlm_out)
            key = jax.random.fold_in(jax.random.PRNGKey(self.config.seeds[0]), int(progress.rounds))
            (group_states,) = states
            group_states, vlm_metrics = attempt.channel.apply(group_states, key)
            states = (group_states,)
            vlm_metrics.update(attempt.channel.as_dict())
        env_steps = int(progress.env_steps)
        for m in chunk.metrics:
            check_finite(m, env_steps)
        results = self._evaluate(states, attempt.eval_index)
        wall = attempt.wall()
        self._log_chunk(progress, chunk, results, vlm_metrics, wall, attempt.logs)
        attempt.eval_index += 1
        attempt.last_success = [s for s, _ in results]
        if int(progress.rounds) % self.rounds_per_ckpt == 0 or int(progress.rounds) >= self.total_rounds:
            self._save(states, progress, attempt.eval_index, wall)
        return states, wall

    def _evaluate(self, states: tuple, eval_index: int) -> list[tuple[np.ndarray, np.ndarray]]:
        p = self.program
        out = p.evaluate(states, p.eval_keys(eval_index), self.config.eval_episodes)
        return [(np.asarray(s), np.asarray(r)) for s, r in out]

    def _log_chunk(
        self,
        progress: Progress,
        chunk: _Chunk,
        results: list[tuple[np.ndarray, np.ndarray]],
        vlm_metrics: dict[str, float],
        wall: float,
        logs: list[RunLogger],
    ) -> None:
        """Each run's train record, evaluation and progress line of a chunk."""
        p, n, dt = self.program, chunk.rounds, chunk.seconds
        env_steps = int(progress.env_steps)
        pack_sps = n * p.steps_per_round * sum(len(c.seeds) for c in self.configs) / dt
        for c, log, m, (success, returns), health in zip(
            self.configs, logs, chunk.metrics, results, chunk.healths, strict=True
        ):
            sps = n * p.steps_per_round * len(c.seeds) / dt
            log.write(
                "train",
                env_steps,
                **{k: np.asarray(v).mean(axis=0) for k, v in m.items()},
                **vlm_metrics,
                chunk_seconds=dt,
                sps=sps,
                **({"pack_sps": pack_sps} if self.pack else {}),
                updates=int(progress.updates),
                td_rejected=np.sum(health["td_rejected"], axis=0),
            )
            log.eval(env_steps, success, returns, wall)
            log.line(env_steps, self.total_rounds * p.steps_per_round, sps, success,
                     f"{c.method}" if self.pack else "")  # fmt: skip

    def _deadline_stop(
        self,
        deadline: float | None,
        states: tuple,
        progress: Progress,
        chunk: _Chunk,
        attempt: _Attempt,
        wall: float,
    ) -> bool:
        """Whether to stop before the next chunk, which (timed by this one, plus a save) would end
        after ``deadline``; if so, checkpoint here (unless just saved) and log the stop."""
        if deadline is None or int(progress.rounds) >= self.total_rounds:
            return False
        cycle = time.time() - chunk.dispatched  # this chunk, its evaluation, logging and any save
        save = self._save_s if self._save_s is not None else 0.5 * cycle
        if time.time() + cycle + save <= deadline:
            return False
        env_steps = int(progress.env_steps)
        if self._last_saved != env_steps:
            self._save(states, progress, attempt.eval_index, wall)
        for log in attempt.logs:
            log.write("event", env_steps, event="stopped", reason="deadline")
        print(f"[train] stopped at {env_steps:,} env steps/seed before the deadline "
              f"(checkpointed; resume to continue): {', '.join(self.run_dirs)}", flush=True)  # fmt: skip
        self.stopped_at_deadline = True
        return True

    # -- the end --------------------------------------------------------------------------------
    def _stopped(self, progress: Progress, wall: float) -> list[dict[str, Any]]:
        """Per run, what a run stopped at its deadline returns (it writes no summary)."""
        return [
            {"env": c.env, "method": c.method, "env_steps_per_seed": int(progress.env_steps),
             "stopped_at_deadline": True, "wall_s": wall}
            for c in self.configs
        ]  # fmt: skip

    def _summaries(self, progress: Progress, wall: float, attempt: _Attempt) -> list[dict[str, Any]]:
        """Per run, its summary (learning curve plotted, ``summary.json`` written)."""
        p = self.program
        vlm = None
        if attempt.channel is not None:
            attempt.channel.close()  # its bounded wait first, so the summary counts the calls in flight
            vlm = attempt.channel.summary()
        if vlm is not None and vlm["warning"]:  # loud: a run of fallbacks looks like a weak model
            print(f"[train] warning: {vlm['warning']}", file=sys.stderr, flush=True)
        summaries = []
        for i, (c, d) in enumerate(zip(self.configs, self.run_dirs, strict=True)):
            plot = plot_learning_curve(d, f"{c.env} / {c.method} ({len(c.seeds)} seeds)")
            summary = {
                "env": c.env,
                "method": c.method,
                "env_steps_per_seed": int(progress.env_steps),
                "seeds": list(c.seeds),
                "final_success": [float(v) for v in attempt.last_success[i]]
                if attempt.last_success is not None
                else _last_logged_success(d),
                "wall_s": wall,
                "compile_s": self.compile_s,
                "startup_s": self.startup_s,
                "backend": p.env.config.backend,
                "device": str(jax.devices()[0]),
                "devices": p.groups[0].layout.n_devices,
                "learning_curve": plot,
                **({"packed_with": self.pack} if self.pack else {}),
                **({"vlm": vlm} if vlm is not None else {}),
            }
            write_json_atomic(os.path.join(d, "summary.json"), summary)  # whole or absent: "done" to the grid
            summaries.append(summary)
        return summaries


def train(config: TrainConfig, run_dir: str | None = None, resume: bool = False) -> dict[str, Any]:
    return Trainer(config, run_dir).run(resume=resume)


__all__ = ["Trainer", "train"]
