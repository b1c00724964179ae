"""Asynchronous VLM calls on host worker threads, while training continues on device.

The trainer hands each gated failed episode to :meth:`VLMWorkerPool.submit` (returns at once;
``False`` when the pool is full or closed) and collects finished work with :meth:`~VLMWorkerPool.poll`
(never blocks). One job runs the per-episode pipeline: localise (VLM, falling back to the
geometric rule when the VLM answer is unusable), then propose from the failure step, then
optionally judge. Every result carries the episode's ``slot`` and ``episode_id``, so the replay
buffer can drop results whose slot has since been overwritten.

Threads, not processes: the work is network-bound (seconds per call) and the GIL is released
while waiting; rendering creates one GL context per worker thread (see :mod:`~mjx_vcf.vlm.core.keyframes`).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import threading
import time

from mjx_vcf.vlm.core.keyframes import nearest_frame
from mjx_vcf.vlm.core.metrics import VLMMetrics
from mjx_vcf.vlm.core.types import EpisodeRecord, FailureKind, VLMResult
from mjx_vcf.vlm.providers.local import GeometricProvider
from mjx_vcf.vlm.providers.provider import Provider
from mjx_vcf.vlm.providers.redact import logger, scrub


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """What one episode job does."""

    localise: bool = True
    """Ask the localiser for the failure step (else use the geometric rule's step)."""
    propose: str | None = "ACTION"
    """Proposal variant from the failure step (None: localisation only, for Semantic PER)."""
    judge: bool = False
    """Score the proposal with the judge provider (probe / diagnostics; costs a call)."""
    fallback_to_heuristic: bool = True
    """When the localiser fails, propose from the geometric failure step instead of giving up."""
    agreement_tolerance: int = 1
    """Keyframe tolerance of the localiser/heuristic agreement metric."""


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeJobResult:
    """Everything one episode's job produced; the buffer matches it by ``(slot, episode_id)``."""

    episode_id: int
    slot: int
    localisation: VLMResult | None
    """The localiser's result (None when ``PipelineConfig.localise`` is off)."""
    heuristic: VLMResult
    """The geometric localisation (always computed: cheap, and the agreement reference)."""
    failure_step: int | None
    """The step proposals started from (localiser's, else heuristic's)."""
    failure_step_source: str
    """Which provider supplied ``failure_step`` ("anthropic", "geometric", ...)."""
    proposal: VLMResult | None = None
    judgement: VLMResult | None = None
    keyframe_agreement: bool | None = None
    """Localiser and heuristic within tolerance (None if the localiser failed or was off)."""
    wall_s: float = 0.0
    error: str = ""
    """Set when the job itself crashed (a bug; results are then missing)."""

    @property
    def ok(self) -> bool:
        """The requested final product exists (a proposal if one was requested, else a localisation)."""
        if self.proposal is not None:
            return self.proposal.ok
        return self.localisation is not None and self.localisation.ok

    def is_stale(self, slot_episode_id: int) -> bool:
        """True when the slot now holds another episode: drop the result."""
        return int(slot_episode_id) != self.episode_id


def heuristic_frame_on(localisation: VLMResult, heuristic: VLMResult) -> int:
    """The heuristic's failure step as a frame index of the localiser's keyframes (the two may use
    different K, so frame indices are only comparable on one grid)."""
    assert heuristic.localisation is not None
    steps = localisation.keyframe_steps or heuristic.keyframe_steps
    return nearest_frame(steps, heuristic.localisation.step)


class VLMWorkerPool:
    """A bounded pool of worker threads running :class:`PipelineConfig` jobs."""

    def __init__(
        self,
        localiser: Provider,
        proposer: Provider | None = None,
        judge: Provider | None = None,
        *,
        pipeline: PipelineConfig = PipelineConfig(),
        max_workers: int = 4,
        max_pending: int = 64,
        metrics: VLMMetrics | None = None,
        heuristic: GeometricProvider | None = None,
    ):
        """``proposer`` defaults to ``localiser``; ``max_pending`` bounds queued + running jobs."""
        self.localiser = localiser
        self.proposer = proposer or localiser
        self.judge = judge
        self.pipeline = pipeline
        self.max_pending = max_pending
        self.metrics = metrics
        self.heuristic = heuristic or GeometricProvider()
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=max_workers, thread_name_prefix="vlm"
        )
        self._done: collections.deque[EpisodeJobResult] = collections.deque()
        self._lock = threading.Lock()
        self._pending = 0
        self._running = 0
        self._closed = False
        self.counters: collections.Counter[str] = collections.Counter()

    @property
    def pending(self) -> int:
        """Jobs submitted and not yet finished."""
        with self._lock:
            return self._pending

    @property
    def running(self) -> int:
        """Jobs a worker has started (their calls are in flight) and not yet finished."""
        with self._lock:
            return self._running

    def submit(self, record: EpisodeRecord) -> bool:
        """Queue one episode; returns False (and counts it) instead of blocking when full."""
        with self._lock:
            if self._closed:
                self.counters["rejected_closed"] += 1
                return False
            if self._pending >= self.max_pending:
                self.counters["rejected_full"] += 1
                return False
            self._pending += 1
            self.counters["submitted"] += 1
        future = self._executor.submit(self._job, record)
        future.add_done_callback(self._collect)
        return True

    def poll(self) -> list[EpisodeJobResult]:
        """Results finished since the last poll (possibly none); never blocks."""
        out = []
        while True:
            try:
                out.append(self._done.popleft())
            except IndexError:
                return out

    def drain(self, timeout_s: float | None = None) -> list[EpisodeJobResult]:
        """Wait (up to ``timeout_s``) for all pending jobs, then poll. For shutdown and tests."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self.pending and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.005)
        return self.poll()

    def finish(self, wait_s: float) -> dict[str, int]:
        """End of the run: cancel the queued jobs (never sent), let the running ones finish their
        current call without starting another, and wait up to ``wait_s`` for them (their results
        are then counted as what they were). Returns how many were still running (``abandoned``)
        and how many were ``cancelled``."""
        self.close(wait=False)  # cancelling runs each queued job's callback, which counts it
        deadline = time.monotonic() + wait_s
        while self.running and time.monotonic() < deadline:
            time.sleep(0.01)
        with self._lock:
            return {"abandoned": self._running, "cancelled": self.counters["cancelled"]}

    def close(self, wait: bool = True) -> None:
        with self._lock:
            self._closed = True
        self._executor.shutdown(wait=wait, cancel_futures=not wait)

    def __enter__(self) -> VLMWorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def as_dict(self) -> dict[str, float]:
        with self._lock:
            out = {f"pool/{k}": float(v) for k, v in self.counters.items()}
            out["pool/pending"] = float(self._pending)
        return out

    # -- internals -------------------------------------------------------------------------------
    def _collect(self, future: concurrent.futures.Future[EpisodeJobResult]) -> None:
        result = None
        if future.cancelled():  # queued when the pool closed: never sent, counted, not an error
            outcome = "cancelled"
        else:
            try:
                result = future.result()
                outcome = "completed"
            except BaseException as e:  # crashed outside _job's own guard
                outcome = "lost"
                logger.error("VLM job lost: %s", scrub(repr(e)))
        with self._lock:
            self._pending -= 1
            self.counters[outcome] += 1
        if result is not None:
            self._done.append(result)

    def _job(self, record: EpisodeRecord) -> EpisodeJobResult:
        t0 = time.monotonic()
        with self._lock:
            self._running += 1
        try:
            return self._run_pipeline(record, t0)
        except Exception as e:  # providers never raise; this guards the pipeline code itself
            logger.exception("VLM pipeline crashed on episode %d", record.episode_id)
            heuristic = self.heuristic._failure("localise", "LOCALISE", record, FailureKind.INTERNAL, repr(e))
            return EpisodeJobResult(
                episode_id=record.episode_id,
                slot=record.slot,
                localisation=None,
                heuristic=heuristic,
                failure_step=None,
                failure_step_source="",
                wall_s=time.monotonic() - t0,
                error=scrub(f"{type(e).__name__}: {e}"),
            )
        finally:
            with self._lock:
                self._running -= 1

    def _run_pipeline(self, record: EpisodeRecord, t0: float) -> EpisodeJobResult:
        p = self.pipeline
        heuristic = self.heuristic.localise(record)
        localisation = self.localiser.localise(record) if p.localise else None
        agreement = None
        step, source = None, ""
        if localisation is not None and localisation.ok and localisation.localisation is not None:
            step, source = localisation.localisation.step, localisation.provider
            if heuristic.localisation is not None:
                frame = localisation.localisation.frame_index
                heuristic_frame = heuristic_frame_on(localisation, heuristic)
                agreement = abs(frame - heuristic_frame) <= p.agreement_tolerance
                if self.metrics is not None:
                    self.metrics.record_agreement(frame, heuristic_frame, p.agreement_tolerance)
        elif (not p.localise or p.fallback_to_heuristic) and heuristic.localisation is not None:
            step, source = heuristic.localisation.step, heuristic.provider
        proposal = judgement = None
        if p.propose is not None and step is not None and not self._closed:  # closed: the run is over
            proposal = self.proposer.propose(record, step, p.propose)
            if p.judge and self.judge is not None and proposal.ok and proposal.proposal is not None:
                judgement = self.judge.judge(record, proposal.proposal)
        return EpisodeJobResult(
            episode_id=record.episode_id,
            slot=record.slot,
            localisation=localisation,
            heuristic=heuristic,
            failure_step=step,
            failure_step_source=source,
            proposal=proposal,
            judgement=judgement,
            keyframe_agreement=agreement,
            wall_s=time.monotonic() - t0,
        )
