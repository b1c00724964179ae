"""Disk cache and record/replay cassettes."""

from __future__ import annotations

import json

import pytest

from mjx_vcf.vlm.core.types import FailureKind
from mjx_vcf.vlm.providers.anthropic_backend import AnthropicBackend, AnthropicConfig
from mjx_vcf.vlm.providers.provider import QueryConfig, VLMProvider
from mjx_vcf.vlm.providers.store import CachedBackend, CassetteBackend, CassetteMiss

from .conftest import FIXTURES, MockAPI, synthetic_record


def _provider(backend) -> VLMProvider:
    return VLMProvider(backend, QueryConfig(), env_for={})


def test_cache_hits_and_misses(api_key: str, tmp_path) -> None:
    mock = MockAPI("localise_ok")
    cache = CachedBackend(AnthropicBackend(AnthropicConfig(), http_client=mock.client()), tmp_path)
    p = _provider(cache)
    first, second = p.localise(synthetic_record()), p.localise(synthetic_record(episode_id=9, slot=1))
    assert first.served_by == "live" and second.served_by == "cache" and len(mock.requests) == 1
    assert second.cost_usd == 0.0 and (second.episode_id, second.slot) == (9, 1)
    assert second.localisation == first.localisation and second.template_hash == first.template_hash
    assert (cache.hits, cache.misses) == (1, 1)
    p.propose_actions(synthetic_record(), 30)  # other template -> other key
    assert cache.misses == 2


def test_failures_are_not_cached(api_key: str, tmp_path) -> None:
    mock = MockAPI("error_401", "localise_ok")
    p = _provider(
        CachedBackend(AnthropicBackend(AnthropicConfig(max_retries=0), http_client=mock.client()), tmp_path)
    )
    assert p.localise(synthetic_record()).failure == FailureKind.AUTH
    assert p.localise(synthetic_record()).served_by == "live" and len(mock.requests) == 2


def test_record_then_replay(api_key: str, tmp_path) -> None:
    path = tmp_path / "c.jsonl"
    mock = MockAPI("localise_ok", "action_ok")
    live = AnthropicBackend(AnthropicConfig(), http_client=mock.client())
    rec = _provider(CassetteBackend(path, mode="record", inner=live))
    a, b = rec.localise(synthetic_record()), rec.propose_actions(synthetic_record(), 30)
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert len(lines) == 2
    assert {"recorded_at", "model", "template_hash", "usage", "image_hashes", "provenance"} <= set(lines[0])
    assert lines[0]["provenance"] == "api" and lines[0]["usage"]["input_tokens"] == 812

    replay = _provider(CassetteBackend(path, provider="anthropic", model="claude-opus-4-7"))
    ra, rb = replay.localise(synthetic_record()), replay.propose_actions(synthetic_record(), 30)
    assert ra.served_by == rb.served_by == "replay" and ra.provider == "anthropic"
    assert ra.localisation == a.localisation and (rb.proposal.actions == b.proposal.actions).all()
    assert ra.cost_usd == 0.0


def test_replay_miss_fails_loudly(tmp_path) -> None:
    path = tmp_path / "empty.jsonl"
    with pytest.raises(CassetteMiss, match="no answer"):
        _provider(CassetteBackend(path, provider="anthropic", model="claude-opus-4-7")).localise(
            synthetic_record()
        )
    soft = _provider(CassetteBackend(path, provider="anthropic", model="claude-opus-4-7", on_miss="fail"))
    assert soft.localise(synthetic_record()).failure == FailureKind.CASSETTE_MISS
    other_model = _provider(
        CassetteBackend(
            FIXTURES / "cassettes" / "localise_fixture.jsonl", provider="anthropic", model="claude-sonnet-4-6"
        )
    )
    with pytest.raises(CassetteMiss):
        other_model.localise(synthetic_record())


def test_checked_in_cassette_replays() -> None:
    """Fails when prompts/localise.txt changes: run tests/vlm/regen_fixtures.py (by design)."""
    p = _provider(
        CassetteBackend(
            FIXTURES / "cassettes" / "localise_fixture.jsonl", provider="anthropic", model="claude-opus-4-7"
        )
    )
    r = p.localise(synthetic_record())
    assert r.ok and r.provenance == "hand_written_fixture" and r.localisation.frame_index == 2
