"""Call gating and the asynchronous worker pool."""

from __future__ import annotations

import threading
import time

import pytest

from mjx_vcf.vlm.core.metrics import VLMMetrics
from mjx_vcf.vlm.core.types import EpisodeRecord, FailureKind, Localisation, Proposal, VLMResult
from mjx_vcf.vlm.providers.local import GeometricProvider
from mjx_vcf.vlm.providers.pricing import CostGuard, ModelPrice
from mjx_vcf.vlm.providers.provider import Provider
from mjx_vcf.vlm.runtime.gate import CallGate, GateConfig
from mjx_vcf.vlm.runtime.worker import PipelineConfig, VLMWorkerPool

from .conftest import synthetic_record


def test_gate_cold_start_threshold_and_caps() -> None:
    gate = CallGate(GateConfig(success_threshold=0.05, window=40, min_episodes=20, max_calls=2))
    gate.observe([False] * 19)
    assert not gate.should_call(False) and gate.counters["skipped_cold_start"] == 1
    gate.observe([False] * 20)  # 39 episodes, 0% success
    assert not gate.should_call(False)
    gate.observe([True, True])  # 2/40 = 5%
    assert gate.warm and gate.success_rate == pytest.approx(0.05)
    assert not gate.should_call(True) and gate.counters["skipped_success"] == 1
    assert gate.should_call(False) and gate.should_call(False)
    assert not gate.should_call(False) and gate.counters["skipped_max_calls"] == 1
    d = gate.as_dict()
    assert d["gate/allowed"] == 2 and d["gate/warm"] == 1.0


def test_gate_select_and_budget() -> None:
    guard = CostGuard(per_call_cap_usd=None, run_budget_usd=1.0)
    gate = CallGate(GateConfig(success_threshold=0.1, window=10, min_episodes=10), guard=guard)
    idx = gate.select([True, False, False, True, False, False, False, False, False, False])
    assert idx.tolist() == [1, 2, 4, 5, 6, 7, 8, 9]
    held = guard.reserve(_price(), 1000, 10, 1)
    guard.settle(held, 1.0)  # type: ignore[arg-type]
    assert guard.exhausted and gate.select([False]).tolist() == [] and gate.counters["skipped_budget"] == 1


def _price() -> ModelPrice:
    return ModelPrice(1.0, 1.0)


class SlowProvider(Provider):
    """A stand-in VLM that takes ``delay`` seconds per call (network-like)."""

    name, model = "fake-vlm", "slow"

    def __init__(self, delay: float = 0.2, fail_localise: bool = False) -> None:
        self.delay, self.fail_localise = delay, fail_localise
        self.threads: set[str] = set()

    def _wait(self) -> None:
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay)

    def _localise(self, record: EpisodeRecord) -> VLMResult:
        self._wait()
        if self.fail_localise:
            return self._failure("localise", "LOCALISE", record, FailureKind.NOT_JSON, "garbage")
        return VLMResult(
            "localise",
            "LOCALISE",
            self.name,
            self.model,
            record.episode_id,
            record.slot,
            True,
            localisation=Localisation(1, 12),
            keyframe_steps=(0, 12, 25, 38, 50),
        )

    def _propose(self, record: EpisodeRecord, failure_step: int, variant: str) -> VLMResult:
        self._wait()
        if record.episode_id == 666:
            raise RuntimeError("provider bug")
        return VLMResult(
            "propose",
            variant,
            self.name,
            self.model,
            record.episode_id,
            record.slot,
            True,
            proposal=Proposal(variant, failure_step),
        )

    def _judge(self, record: EpisodeRecord, proposal: Proposal) -> VLMResult:
        return self._failure("judge", "JUDGE", record, FailureKind.UNSUPPORTED, "no")


def test_pool_never_blocks_and_returns_slot_ids() -> None:
    provider = SlowProvider(delay=0.2)
    metrics = VLMMetrics()
    with VLMWorkerPool(
        provider, max_workers=3, max_pending=4, metrics=metrics, heuristic=GeometricProvider()
    ) as pool:
        pool.heuristic.localise(synthetic_record())  # compile the heuristic outside the timing
        records = [synthetic_record(episode_id=i, slot=10 + i) for i in range(6)]
        t0 = time.monotonic()
        accepted = [pool.submit(r) for r in records]
        assert time.monotonic() - t0 < 0.15  # submit returns at once (6 calls of 0.2 s are queued)
        assert accepted == [True] * 4 + [False] * 2 and pool.counters["rejected_full"] == 2
        assert pool.poll() == []  # nothing done yet, and poll did not wait
        results = pool.drain(timeout_s=10)
    assert sorted((r.episode_id, r.slot) for r in results) == [(i, 10 + i) for i in range(4)]
    for r in results:
        assert r.ok and r.failure_step == 12 and r.failure_step_source == "fake-vlm"
        assert r.proposal.proposal.start_step == 12 and r.heuristic.provider == "geometric"
        assert r.keyframe_agreement is not None
        assert r.is_stale(r.episode_id + 1) and not r.is_stale(r.episode_id)
    assert len(provider.threads) >= 2 and all(t.startswith("vlm") for t in provider.threads)
    assert metrics.as_dict()["vlm/keyframe_agreement_n"] == 4


def test_pool_falls_back_to_heuristic_and_survives_bugs() -> None:
    provider = SlowProvider(delay=0.0, fail_localise=True)
    with VLMWorkerPool(provider, pipeline=PipelineConfig(propose="ACTION")) as pool:
        pool.submit(synthetic_record(episode_id=1))
        pool.submit(synthetic_record(episode_id=666))
        results = {r.episode_id: r for r in pool.drain(timeout_s=10)}
    fallback = results[1]
    assert not fallback.localisation.ok and fallback.failure_step_source == "geometric"
    assert fallback.proposal.ok and fallback.keyframe_agreement is None
    crashed = results[666]
    assert crashed.proposal.failure == FailureKind.INTERNAL and not crashed.ok
    assert "provider bug" in crashed.proposal.error
