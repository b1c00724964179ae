"""The host half of the VLM channel: failed episodes out of the jitted training program, VLM answers
back in, without training ever waiting for a VLM.

Per chunk of rounds the training program emits a few failed episodes per seed
(:class:`~mjx_vcf.channels.vlm_device.VLMOut`: observations, actions and a physics snapshot at
every step). :class:`HostVLMChannel` turns the ones the call gate admits into
:class:`~mjx_vcf.vlm.core.types.EpisodeRecord` s (keyframes are rendered from lazily forked
States) and submits them to a :class:`~mjx_vcf.vlm.runtime.worker.VLMWorkerPool`, under the
provider's cost guard. Finished jobs are polled between chunks, padded into
:class:`~mjx_vcf.channels.vlm_device.VLMInputs` (ACTION proposals padded to the verifier's
horizon, forked at the proposal's start step, which the host kept) and written on device by one
jitted function, :func:`mjx_vcf.channels.vlm_device.apply_answers` (its docstring says what
reaches the buffer). Unusable answers fall back to plain HER and are counted.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjx_vcf.channels import verifier
from mjx_vcf.channels.vlm_device import VLMInputs, VLMOut
from mjx_vcf.learner.replay import buffer
from mjx_vcf.program.group import Group, SeedState
from mjx_vcf.vlm.core.metrics import VLMMetrics
from mjx_vcf.vlm.core.types import BUDGET_FAILURES, EpisodeRecord, raise_if_fatal
from mjx_vcf.vlm.providers.anthropic_backend import AnthropicConfig
from mjx_vcf.vlm.providers.deadline import RetryPolicy
from mjx_vcf.vlm.providers.factory import abort_calls, make_provider, preflight
from mjx_vcf.vlm.providers.openai_backend import OpenAICompatConfig
from mjx_vcf.vlm.providers.pricing import CostGuard
from mjx_vcf.vlm.runtime.gate import CallGate, GateConfig
from mjx_vcf.vlm.runtime.worker import PipelineConfig, VLMWorkerPool


class _LazyStates(Mapping):
    """Env States of one stored episode, forked from its snapshots only when a renderer asks."""

    def __init__(self, fork: Any, snapshots: Any, goal: np.ndarray, obs: np.ndarray):
        self._fork, self._snapshots, self._goal, self._obs = fork, snapshots, goal, obs
        self._n = obs.shape[0]
        self._cache: dict[int, Any] = {}

    def __getitem__(self, t: int) -> Any:
        if not 0 <= t < self._n:
            raise KeyError(t)
        if t not in self._cache:
            snap = jax.tree.map(lambda x: x[t], self._snapshots)
            self._cache[t] = self._fork(snap, self._goal, t, self._obs[t])
        return self._cache[t]

    def __iter__(self) -> Iterator[int]:
        return iter(range(self._n))

    def __len__(self) -> int:
        return self._n


CASSETTE_FILE = "cassette.jsonl"

END_WAIT_S = 10.0
"""How long a finished run waits at most for its VLM calls in flight (their answers can no longer
train anything; the wait only lets them be counted as what they were). Never more than one call's
own deadline plus :data:`RENDER_SLACK_S`."""
RENDER_SLACK_S = 5.0
"""What a call may spend before its deadline starts: rendering its keyframes."""


def _cassette_path(path: str | None) -> str | None:
    """``vlm.cassette_dir`` / ``vlm.record_dir`` name a folder; the cassette is one file in it
    (a path ending in .jsonl is taken as the file itself)."""
    if path is None or path.endswith(".jsonl"):
        return path
    os.makedirs(path, exist_ok=True)
    return os.path.join(path, CASSETTE_FILE)


class HostVLMChannel:
    """Gate -> worker pool -> device queue, between training chunks."""

    def __init__(self, group: Group):
        """``group``: the run's part of the training program (a host-VLM run is never packed)."""
        c = group.config
        v = c.vlm
        self.config = c
        self.env = group.env
        self.metrics = VLMMetrics()
        self.guard = CostGuard(per_call_cap_usd=v.per_call_cap_usd, run_budget_usd=v.budget_usd)
        self.gate = CallGate(GateConfig(success_threshold=v.min_success), self.guard)
        provider = make_provider(
            v.provider,
            v.model,
            metrics=self.metrics,
            cache_dir=v.cache_dir,
            cassette=_cassette_path(v.cassette_dir or v.record_dir),
            record=v.record_dir is not None,
            env_for={self.env.name: self.env},
            guard=self.guard,
            base_url=v.base_url,
            anthropic=AnthropicConfig(timeout_s=v.timeout_s, max_retries=v.max_retries),
            openai=OpenAICompatConfig(timeout_s=v.timeout_s, max_retries=v.max_retries),
        )
        self.provider = provider
        self.end_wait_s = min(END_WAIT_S, RetryPolicy(v.timeout_s, v.max_retries).total_s + RENDER_SLACK_S)
        self.ended: dict[str, int] = {}
        self._final_counts: dict[str, int] | None = None
        preflight(provider)  # a rejected key or unknown model stops here, before the run starts
        self.provider_name, self.model = provider.name, provider.model
        variant = None
        if c.cf.proposer == "vlm":
            variant = "ACHIEVED_GOAL" if c.cf.channel == "goal" else "ACTION"
        self.pool = VLMWorkerPool(
            provider,
            pipeline=PipelineConfig(localise=c.localizer == "vlm", propose=variant),
            max_workers=v.concurrency,
            max_pending=v.max_pending,
            metrics=self.metrics,
        )
        self.queue = max(1, v.max_pending)
        self.horizon = c.cf.verifier.horizon
        self._episodes: OrderedDict[int, tuple[int, dict[str, np.ndarray]]] = OrderedDict()
        self._fork = jax.jit(self.env.fork)
        self._apply = jax.jit(group.apply_answers)
        self.counts = {
            "submitted": 0,
            "pool_full": 0,
            "gated_out": 0,
            "answers": 0,
            "unusable": 0,
            "forgotten": 0,
        }

    # -- out of the training program ------------------------------------------------------------
    def collect(self, out: VLMOut) -> None:
        """Submit the gate-admitted failed episodes of a chunk's rounds ([R, S, K] arrays)."""
        out = jax.device_get(out)
        rounds, seeds = out.valid.shape[:2]
        for r in range(rounds):
            for s in range(seeds):
                # The gate sees every finished episode (its rolling success rate) and names the
                # failed ones it admits; only the round's device-selected candidates can be sent.
                admitted = {int(i) for i in self.gate.select(np.asarray(out.success[r, s]) > 0.5)}
                for i in np.nonzero(out.valid[r, s])[0]:
                    if int(out.index[r, s, i]) in admitted:
                        self._submit(out, r, s, int(i))
                    else:
                        self.counts["gated_out"] += 1

    def _submit(self, out: VLMOut, r: int, s: int, i: int) -> None:
        ep = {
            "obs": np.asarray(out.obs[r, s, i]),
            "achieved_goal": np.asarray(out.achieved_goal[r, s, i]),
            "desired_goal": np.asarray(out.desired_goal[r, s, i]),
            "action": np.asarray(out.action[r, s, i]),
            "snapshots": jax.tree.map(lambda x: np.asarray(x[r, s, i]), out.snapshots),
            "slot": int(out.slots[r, s, i]),
        }
        episode_id = int(out.episode_ids[r, s, i])
        if not hasattr(self, "_template"):
            self._template = {k: jax.tree.map(np.zeros_like, v) for k, v in ep.items() if k != "slot"}
        record = EpisodeRecord.from_rollout(
            self.env.name,
            ep["obs"],
            ep["achieved_goal"],
            ep["desired_goal"],
            ep["action"],
            episode_id=episode_id,
            slot=ep["slot"],
            success=False,
            states=_LazyStates(self._fork, ep["snapshots"], ep["desired_goal"], ep["obs"]),
        )
        if not self.pool.submit(record):
            self.counts["pool_full"] += 1
            return
        self.counts["submitted"] += 1
        # Episode ids are unique per seed only: key by (seed, id).
        self._episodes[(s, episode_id)] = (s, ep)
        while len(self._episodes) > 4 * self.queue:
            self._episodes.popitem(last=False)
            self.counts["forgotten"] += 1

    # -- back into the replay buffers -------------------------------------------------------------
    def apply(self, states: SeedState, key: jax.Array) -> tuple[SeedState, dict[str, float]]:
        """Poll finished jobs and write them on device; never blocks on a VLM. Raises
        :class:`~mjx_vcf.vlm.core.types.VLMSetupError` on a rejected key or unknown model."""
        results = self.pool.poll()
        if not results:
            return states, {}
        n_seeds = len(self.config.seeds)
        per_seed: list[list[tuple[Any, dict]]] = [[] for _ in range(n_seeds)]
        for res in results:
            raise_if_fatal(res.localisation, res.proposal, res.judgement)
            self.counts["answers"] += 1
            match = next(
                (
                    (k, v)
                    for k, v in self._episodes.items()
                    if k[1] == res.episode_id and v[1]["slot"] == res.slot
                ),
                None,
            )
            if match is None or res.error:
                self.counts["unusable"] += 1
                continue
            (s, _), (_, ep) = match
            del self._episodes[match[0]]
            per_seed[s].append((res, ep))
        totals: dict[str, float] = {}
        for start in range(0, max((len(x) for x in per_seed), default=0), self.queue):
            inputs = self._pack([rows[start : start + self.queue] for rows in per_seed])
            states, m = self._apply(states, inputs, jax.random.split(key, n_seeds))
            for k, v in jax.device_get(m).items():
                totals[k] = totals.get(k, 0.0) + float(np.sum(v))
        return states, totals

    def summary(self) -> dict[str, Any]:
        """What the channel got from the VLM over the run, for summary.json: calls (those still in
        flight when the run ended included, as ``abandoned``), answers that arrived and parsed,
        failures by kind, calls the cost guard refused (``budget_refused``), and a ``warning`` when
        any call failed or no call gave a usable answer (None otherwise)."""
        c = dict(self.metrics.counts if self._final_counts is None else self._final_counts)
        abandoned = self.ended.get("abandoned", 0)
        calls, answered, parsed = c.get("calls", 0) + abandoned, c.get("answered", 0), c.get("parsed", 0)
        failures = {k.split("/", 1)[1]: n for k, n in sorted(c.items()) if k.startswith("failures/")}
        if abandoned:
            failures["abandoned"] = abandoned
        refused = sum(failures.get(k, 0) for k in BUDGET_FAILURES)
        return {
            "provider": self.provider_name,
            "model": self.model,
            "calls": calls,
            "answered": answered,
            "parsed": parsed,
            "failures": failures,
            "budget_refused": refused,
            "cancelled": self.ended.get("cancelled", 0),
            "no_answer": parsed == 0,
            "warning": self._warning(calls, parsed, failures, refused),
        }

    def _warning(self, calls: int, parsed: int, failures: dict[str, int], refused: int) -> str | None:
        """One line on what went wrong with the VLM over the run (None when nothing did)."""
        who = f"VLM channel ({self.provider_name} {self.model})"
        cancelled = self.ended.get("cancelled", 0)
        if calls == 0 and cancelled:
            return f"{who} made no call: the run ended before its {cancelled} queued episodes reached it"
        if calls == 0:
            return f"{who} made no call: no failed episode reached it; every episode used plain HER"
        if parsed and not failures:
            return None
        kinds = ", ".join(
            f"{k} {n}" for k, n in sorted(failures.items(), key=lambda kv: -kv[1]) if k not in BUDGET_FAILURES
        )
        return (
            f"{who}: {parsed} of {calls} calls gave a usable answer"
            + (" (no VLM answer at all)" if parsed == 0 else "")
            + (f"; failures, which fell back to HER: {kinds}" if kinds else "")
            + (f"; the cost guard refused {refused} calls (budget spent), never sent" if refused else "")
        )

    def _pack(self, rows_per_seed: list[list[tuple[Any, dict]]]) -> VLMInputs:
        """Pad each seed's answers to the queue size and stack over seeds (host numpy)."""
        q, h = self.queue, self.horizon
        packed = [self._pack_seed(rows, q, h) for rows in rows_per_seed]
        return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *packed)

    def _pack_seed(self, rows: list[tuple[Any, dict]], q: int, h: int) -> VLMInputs:
        template = self._template_episode()
        obs_size = template["obs"].shape[-1]
        z = {
            "loc_slots": np.full(q, -1, np.int32),
            "loc_ids": np.full(q, -1, np.int32),
            "loc_t_fail": np.zeros(q, np.int32),
            "loc_score": np.zeros(q, np.float32),
            "loc_valid": np.zeros(q, bool),
            "fork_obs": np.zeros((q, obs_size), np.float32),
            "fork_goal": np.zeros((q, 3), np.float32),
            "fork_step": np.zeros(q, np.int32),
            "fork_valid": np.zeros(q, bool),
            "proposals": np.zeros((q, h, 4), np.float32),
            "corrective_goal": np.zeros((q, 3), np.float32),
            "goal_valid": np.zeros(q, bool),
        }
        episodes = [template] * q  # padding rows share one zero episode
        snaps = [jax.tree.map(lambda x: x[0], template["snapshots"])] * q
        for j, (res, ep) in enumerate(rows):
            episodes[j] = ep
            step = int(res.failure_step) if res.failure_step is not None else 0
            step = int(np.clip(step, 0, h - 1))
            if res.localisation is not None and res.localisation.ok:
                z["loc_slots"][j], z["loc_ids"][j] = ep["slot"], res.episode_id
                z["loc_t_fail"][j], z["loc_score"][j], z["loc_valid"][j] = step, 1.0, True
            prop = res.proposal.proposal if (res.proposal is not None and res.proposal.ok) else None
            if prop is None:
                if res.proposal is not None:
                    self.counts["unusable"] += 1
                continue
            start = int(np.clip(prop.start_step, 0, h - 1))
            if prop.actions is not None:
                padded = verifier.pad_proposals(
                    jnp.asarray(prop.actions, jnp.float32)[None],
                    None,
                    h,
                    self.config.cf.verifier.pad_rule,
                )
                z["proposals"][j] = np.asarray(padded[0])
                z["fork_obs"][j], z["fork_goal"][j] = ep["obs"][start], ep["desired_goal"]
                z["fork_step"][j], z["fork_valid"][j] = start, True
                snaps[j] = jax.tree.map(lambda x, t=start: x[t], ep["snapshots"])
            if prop.corrective_position is not None:
                z["corrective_goal"][j] = np.asarray(prop.corrective_position, np.float32)
                z["goal_valid"][j] = True
        stack = lambda key: np.stack([e[key] for e in episodes])  # noqa: E731
        return VLMInputs(
            loc_slots=z["loc_slots"],
            loc_ids=z["loc_ids"],
            loc_t_fail=z["loc_t_fail"],
            loc_score=z["loc_score"],
            loc_valid=z["loc_valid"],
            forks=verifier.Forks(
                snapshot=jax.tree.map(lambda *xs: np.stack(xs), *snaps),
                observation=z["fork_obs"],
                goal=z["fork_goal"],
                step=z["fork_step"],
                valid=z["fork_valid"],
            ),
            proposals=z["proposals"],
            goal_episodes=buffer.EpisodeBatch(
                obs=stack("obs"),
                achieved_goal=stack("achieved_goal"),
                desired_goal=stack("desired_goal"),
                action=stack("action"),
            ),
            corrective_goal=z["corrective_goal"],
            goal_valid=z["goal_valid"],
        )

    def _template_episode(self) -> dict[str, Any]:
        return self._template  # set by the first submission; answers only exist after one

    def as_dict(self) -> dict[str, float]:
        out = {f"vlm_{k}": float(v) for k, v in self.counts.items()}
        for name, src in (
            ("metrics", self.metrics),
            ("gate", self.gate),
            ("pool", self.pool),
            ("cost", self.guard),
        ):
            try:
                for k, v in src.as_dict().items():
                    if isinstance(v, (int, float, np.floating, np.integer)):
                        out[f"vlm_{name}_{k}"] = float(v)
            except AttributeError:
                continue
        return out

    def close(self) -> None:
        """End of the run: wait up to ``end_wait_s`` for the calls in flight, count those still
        running as abandoned, then shut their connections so that they cannot delay the exit."""
        if self._final_counts is not None:
            return
        self.ended = self.pool.finish(self.end_wait_s)
        self._final_counts = dict(self.metrics.counts)  # before the abort turns them into errors
        abort_calls(self.provider)
