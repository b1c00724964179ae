"""The provider interface, and the provider that asks a language model through a backend.

Every provider (VLM-backed or rule-based) answers the same four calls, each returning a
:class:`~mjx_vcf.vlm.core.types.VLMResult` and never raising:

* ``localise(record)`` -> where the failure became inevitable;
* ``propose(record, failure_step, variant)`` -> a counterfactual (``propose_actions`` and
  ``propose_goal`` are the ACTION and ACHIEVED_GOAL/ALL shorthands);
* ``judge(record, proposal)`` -> plausibility and goal-progress scores.

:class:`VLMProvider` renders keyframes and prompts into a :class:`~mjx_vcf.vlm.core.query.Query`,
sends it through a :class:`~mjx_vcf.vlm.core.query.Backend` (Anthropic, OpenAI-compatible, possibly
behind a disk cache or a cassette), and parses the answer against the template's schema.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from mjx_vcf.vlm.core.keyframes import KeyframeConfig, KeyframeRenderer, MissingFrameError, nearest_frame
from mjx_vcf.vlm.core.prompts import PromptLibrary, default_library, format_vec
from mjx_vcf.vlm.core.query import Backend, Query, RawAnswer
from mjx_vcf.vlm.core.schemas import (
    MAX_ACTION_STEPS,
    ParsePolicy,
    answer_schema,
    parse_answer,
    to_judgement,
    to_localisation,
    to_proposal,
)
from mjx_vcf.vlm.core.types import (
    PROPOSAL_VARIANTS,
    CallKind,
    EpisodeRecord,
    FailureKind,
    ParseStatus,
    Proposal,
    VLMResult,
)
from mjx_vcf.vlm.providers.redact import logger, scrub
from mjx_vcf.vlm.providers.store import CassetteMiss

DEFAULT_MAX_TOKENS: dict[str, int] = {
    "LOCALISE": 512,
    "ACTION": 2048,
    "ACHIEVED_GOAL": 512,
    "NARRATIVE": 768,
    "ALL": 2560,
    "JUDGE": 512,
}
"""Output cap asked for per template (50 x 4 numbers need ~1.2k tokens)."""

MIN_MAX_TOKENS: dict[str, int] = {
    "LOCALISE": 128,
    "ACTION": 1024,
    "ACHIEVED_GOAL": 128,
    "NARRATIVE": 256,
    "ALL": 1280,
    "JUDGE": 128,
}
"""The cost guard may shrink the cap to fit the per-call dollar cap, but not below these."""


class Provider(abc.ABC):
    """The one interface the trainer, worker pool and probe use. Subclasses implement ``_localise``,
    ``_propose`` and ``_judge``; the public methods guarantee that nothing raises."""

    name: str
    """Provider label carried by every result ("anthropic", "geometric", ...)."""
    model: str
    """Model id, or the rule-set version for rule-based providers."""
    metrics: Any = None
    """Optional :class:`~mjx_vcf.vlm.core.metrics.VLMMetrics` that every result is recorded in."""

    def localise(self, record: EpisodeRecord) -> VLMResult:
        return self._guarded("localise", "LOCALISE", record, lambda: self._localise(record))

    def propose(self, record: EpisodeRecord, failure_step: int, variant: str = "ACTION") -> VLMResult:
        if variant not in PROPOSAL_VARIANTS:
            return self._failure(
                "propose", variant, record, FailureKind.UNSUPPORTED, f"unknown variant {variant}"
            )
        return self._guarded(
            "propose", variant, record, lambda: self._propose(record, int(failure_step), variant)
        )

    def propose_actions(self, record: EpisodeRecord, failure_step: int) -> VLMResult:
        """A corrective action sequence from ``failure_step`` (the verified-CF channel)."""
        return self.propose(record, failure_step, "ACTION")

    def propose_goal(
        self, record: EpisodeRecord, failure_step: int, variant: str = "ACHIEVED_GOAL"
    ) -> VLMResult:
        """A corrective position (VLM-CF channel); ``variant`` ACHIEVED_GOAL or ALL."""
        return self.propose(record, failure_step, variant)

    def judge(self, record: EpisodeRecord, proposal: Proposal) -> VLMResult:
        return self._guarded("judge", "JUDGE", record, lambda: self._judge(record, proposal))

    def close(self) -> None:
        """Release the calling thread's rendering resources (GL contexts); none by default."""
        return None

    # -- to implement ---------------------------------------------------------------------------
    @abc.abstractmethod
    def _localise(self, record: EpisodeRecord) -> VLMResult: ...

    @abc.abstractmethod
    def _propose(self, record: EpisodeRecord, failure_step: int, variant: str) -> VLMResult: ...

    @abc.abstractmethod
    def _judge(self, record: EpisodeRecord, proposal: Proposal) -> VLMResult: ...

    # -- shared ---------------------------------------------------------------------------------
    def _failure(
        self,
        call: CallKind,
        variant: str,
        record: EpisodeRecord,
        kind: FailureKind,
        error: str,
        **extra: Any,
    ) -> VLMResult:
        return VLMResult(
            call=call,
            variant=variant,
            provider=self.name,
            model=self.model,
            episode_id=record.episode_id,
            slot=record.slot,
            ok=False,
            failure=kind,
            error=scrub(error)[:1000],
            **extra,
        )

    def _guarded(
        self, call: CallKind, variant: str, record: EpisodeRecord, fn: Callable[[], VLMResult]
    ) -> VLMResult:
        try:
            result = fn()
        except MissingFrameError as e:
            result = self._failure(call, variant, record, FailureKind.MISSING_INPUT, str(e))
        except CassetteMiss:  # strict replay: a loud configuration error, by design
            raise
        except Exception as e:
            logger.exception("VLM provider %s failed on %s (episode %d)", self.name, call, record.episode_id)
            result = self._failure(call, variant, record, FailureKind.INTERNAL, f"{type(e).__name__}: {e}")
        if self.metrics is not None:
            self.metrics.record(result)
        return result


@dataclasses.dataclass(frozen=True)
class QueryConfig:
    """How a VLM provider renders queries."""

    keyframes: KeyframeConfig = KeyframeConfig()
    """Keyframe count, size, camera."""
    description_set: str = "paper"
    """Task-sentence set from ``prompts/task_descriptions.txt`` ("paper" or "scene")."""
    parse: ParsePolicy = ParsePolicy()
    """Answer strictness."""
    max_steps: int = MAX_ACTION_STEPS
    """Longest action sequence asked for and accepted."""
    max_tokens: Mapping[str, int] | None = None
    """Per-template output caps overriding :data:`DEFAULT_MAX_TOKENS`."""


def describe_proposal(p: Proposal) -> str:
    """A proposal as the judge reads it."""
    parts = []
    if p.actions is not None:
        rows = json.dumps(np.round(p.actions.astype(np.float64), 2).tolist())
        parts.append(f"Action sequence ({len(p.actions)} steps of [dx, dy, dz, gripper]): {rows}")
    if p.corrective_position is not None:
        parts.append(f"Corrective position for the achieved goal: {format_vec(p.corrective_position)}")
    if p.text:
        parts.append(("Plan: " if p.variant == "NARRATIVE" else "Reasoning: ") + p.text)
    return "\n".join(parts) if parts else "(empty proposal)"


class VLMProvider(Provider):
    """A provider answered by a language model behind ``backend``."""

    def __init__(
        self,
        backend: Backend,
        config: QueryConfig = QueryConfig(),
        *,
        renderer: KeyframeRenderer | None = None,
        prompts: PromptLibrary | None = None,
        metrics: Any = None,
        env_for: Mapping[str, Any] | Callable[[str], Any] | None = None,
    ):
        self.backend = backend
        self.name = backend.provider
        self.model = backend.model
        self.config = config
        self.prompts = prompts or default_library()
        self.renderer = renderer or KeyframeRenderer(config.keyframes, env_for)
        self.metrics = metrics
        self._max_tokens = {**DEFAULT_MAX_TOKENS, **(config.max_tokens or {})}

    def close(self) -> None:
        self.renderer.close()

    # -- query building (public: the batch relabeller builds queries without sending them) -------
    def build_query(
        self,
        variant: str,
        record: EpisodeRecord,
        *,
        fork_step: int | None = None,
        proposal: Proposal | None = None,
    ) -> Query:
        """Render keyframes and the ``variant`` template for ``record``."""
        steps = self.renderer.steps_for(record, fork_step)
        frames = self.renderer.keyframes(record, steps)
        template = self.prompts.template(variant)
        fork = steps[0] if fork_step is None else int(np.clip(fork_step, 0, record.T))
        values: dict[str, Any] = {
            "task_description": self.prompts.task_description(record.task, self.config.description_set),
            "K": len(steps),
            "T": record.T,
            "max_steps": self.config.max_steps,
            "failure_step": fork,
            "failure_frame_index": nearest_frame(steps, fork),
            "achieved_goal": format_vec(record.achieved_goal[-1]),
            "desired_goal": format_vec(record.desired_goal),
        }
        if proposal is not None:
            values["proposal"] = describe_proposal(proposal)
        prompt = template.render({k: v for k, v in values.items() if k in template.fields})
        return Query(
            variant=variant,
            template_hash=template.sha256,
            prompt=prompt,
            captions=self.prompts.captions(steps, record.T),
            images=frames.pngs,
            image_hashes=frames.hashes,
            image_size=(frames.width, frames.height),
            keyframe_steps=steps,
            schema=answer_schema(variant, len(steps), self.config.max_steps),
            max_output_tokens=self._max_tokens[variant],
            min_output_tokens=min(MIN_MAX_TOKENS[variant], self._max_tokens[variant]),
            episode_id=record.episode_id,
            slot=record.slot,
            aux_hashes={
                "caption": self.prompts.caption.sha256,
                "task_descriptions": self.prompts.descriptions_sha256,
            },
        )

    def finish(
        self,
        call: CallKind,
        query: Query,
        answer: RawAnswer,
        record: EpisodeRecord,
        fork_step: int | None = None,
    ) -> VLMResult:
        """Parse ``answer`` to ``query`` into a result (also used for Message Batches answers)."""
        common: dict[str, Any] = {
            "call": call,
            "variant": query.variant,
            "provider": self.name,
            "model": answer.model or self.model,
            "episode_id": record.episode_id,
            "slot": record.slot,
            "keyframe_steps": query.keyframe_steps,
            "template_hash": query.template_hash,
            "prompt_hash": query.content_hash,
            "usage": answer.usage,
            "cost_usd": answer.cost_usd,
            "latency_s": answer.latency_s,
            "retries": answer.retries,
            "served_by": answer.served_by,
            "provenance": answer.provenance,
            "raw_text": answer.text,
        }
        if answer.failure is not None:
            return VLMResult(ok=False, failure=answer.failure, error=scrub(answer.error)[:1000], **common)
        parsed = parse_answer(answer.text, query.variant, query.K, self.config.parse, answer.stop_reason)
        if not parsed.ok or parsed.value is None:
            return VLMResult(
                ok=False,
                failure=parsed.failure,
                error=parsed.detail,
                parse_status=ParseStatus.FAILED,
                **common,
            )
        payload: dict[str, Any] = {}
        if call == "localise":
            payload["localisation"] = to_localisation(parsed.value, query.keyframe_steps)
        elif call == "judge":
            payload["judgement"] = to_judgement(parsed.value)
        else:
            start = query.keyframe_steps[0] if fork_step is None else int(fork_step)
            payload["proposal"] = to_proposal(
                query.variant,
                parsed.value,
                start,
                record.desired_goal,
                query.keyframe_steps,
                parsed.n_clipped,
            )
        return VLMResult(ok=True, parse_status=parsed.status, repairs=parsed.repairs, **common, **payload)

    def _ask(
        self,
        call: CallKind,
        variant: str,
        record: EpisodeRecord,
        fork_step: int | None,
        proposal: Proposal | None,
    ) -> VLMResult:
        query = self.build_query(variant, record, fork_step=fork_step, proposal=proposal)
        t0 = time.monotonic()
        answer = self.backend.complete(query)
        if answer.latency_s == 0.0 and answer.served_by == "live":
            answer = dataclasses.replace(answer, latency_s=time.monotonic() - t0)
        return self.finish(call, query, answer, record, fork_step)

    def _localise(self, record: EpisodeRecord) -> VLMResult:
        return self._ask("localise", "LOCALISE", record, None, None)

    def _propose(self, record: EpisodeRecord, failure_step: int, variant: str) -> VLMResult:
        # ALL names its own failure frame, so it gets the plain even keyframes
        return self._ask("propose", variant, record, None if variant == "ALL" else failure_step, None)

    def _judge(self, record: EpisodeRecord, proposal: Proposal) -> VLMResult:
        return self._ask("judge", "JUDGE", record, proposal.start_step, proposal)

    # -- Message Batches (offline relabelling) ---------------------------------------------------
    def submit_batch(self, jobs: Sequence[tuple[str, EpisodeRecord, int | None]]) -> Any:
        """Send many (variant, record, fork_step) queries as one Message Batch (50% cheaper).

        Returns an opaque handle for :meth:`collect_batch`. Needs a backend with ``submit_batch``
        (the Anthropic backend)."""
        submit = getattr(self.backend, "submit_batch", None)
        if submit is None:
            raise TypeError(f"backend {self.backend.provider} has no Message Batches support")
        queries = [self.build_query(v, r, fork_step=f) for v, r, f in jobs]
        return {"handle": submit(queries), "jobs": list(jobs), "queries": queries}

    def collect_batch(self, batch: Mapping[str, Any]) -> list[VLMResult] | None:
        """Results of a submitted batch in job order, or None while it is still processing."""
        answers = self.backend.collect_batch(batch["handle"])  # type: ignore[attr-defined]
        if answers is None:
            return None
        out = []
        for (variant, record, fork), query in zip(batch["jobs"], batch["queries"], strict=True):
            call: CallKind = (
                "localise" if variant == "LOCALISE" else "judge" if variant == "JUDGE" else "propose"
            )
            answer = answers[query.fingerprint(self.name, self.model)]
            result = self.finish(call, query, answer, record, None if variant == "ALL" else fork)
            if self.metrics is not None:
                self.metrics.record(result)
            out.append(result)
        return out
