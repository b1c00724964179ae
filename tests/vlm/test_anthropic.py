"""The Anthropic provider against a local transport: the real SDK code path, offline.

All responses are the hand-written fixtures of tests/fixtures/vlm/messages (not model outputs).
"""

from __future__ import annotations

import base64
import http.server
import json
import logging
import threading

import httpx2
import numpy as np
import pytest

from mjx_vcf.vlm.core.metrics import VLMMetrics
from mjx_vcf.vlm.core.types import FailureKind, ParseStatus
from mjx_vcf.vlm.providers.anthropic_backend import AnthropicBackend, AnthropicConfig, MissingAPIKeyError
from mjx_vcf.vlm.providers.pricing import ANTHROPIC_PRICES, ModelPrice, lookup_price
from mjx_vcf.vlm.providers.provider import QueryConfig, VLMProvider
from mjx_vcf.vlm.providers.store import CachedBackend, CassetteBackend
from mjx_vcf.vlm.runtime.gate import CallGate, GateConfig

from .conftest import (
    API_KEY,
    FIXTURES,
    MockAPI,
    anthropic_provider,
    fixture_response,
    load_fixture,
    synthetic_record,
)


def test_request_carries_images_schema_and_key(api_key: str) -> None:
    mock = MockAPI("localise_ok")
    metrics = VLMMetrics()
    result = anthropic_provider(mock, metrics=metrics).localise(synthetic_record())
    assert result.ok and result.parse_status == ParseStatus.OK
    assert result.provider == "anthropic" and result.served_by == "live" and result.provenance == "api"
    assert result.localisation is not None
    assert result.localisation.frame_index == 2 and result.localisation.step == 25  # keyframes 0,12,25,38,50
    assert (result.episode_id, result.slot) == (7, 3)

    (request,) = mock.requests
    assert request.url.path == "/v1/messages"
    assert request.headers["authorization"] == f"Bearer {API_KEY}"
    body = json.loads(request.content)
    assert body["model"] == "claude-opus-4-7" and body["max_tokens"] == 512
    content = body["messages"][0]["content"]
    assert content[0]["type"] == "text" and "Examine the 5 keyframes" in content[0]["text"]
    images = [b for b in content if b["type"] == "image"]
    assert len(images) == 5
    for img in images:
        assert img["source"]["media_type"] == "image/png"
        assert base64.b64decode(img["source"]["data"])[:8] == b"\x89PNG\r\n\x1a\n"
    captions = [b["text"] for b in content[1:] if b["type"] == "text"]
    assert captions[2] == "Keyframe 2 (env step 25 of 50):"
    fmt = body["output_config"]["format"]
    assert fmt["type"] == "json_schema"
    assert fmt["schema"]["required"] == ["failure_frame_index", "reasoning"]
    assert fmt["schema"]["additionalProperties"] is False
    assert "tools" not in body

    usage = load_fixture("localise_ok")["body"]["usage"]
    price = lookup_price("claude-opus-4-7", ANTHROPIC_PRICES)
    assert price is not None
    expected = (
        usage["input_tokens"] * price.input_per_mtok + usage["output_tokens"] * price.output_per_mtok
    ) / 1e6
    assert result.cost_usd == pytest.approx(expected)
    assert result.usage.input_tokens == usage["input_tokens"]
    m = metrics.as_dict()
    assert m["vlm/calls"] == 1 and m["vlm/parse_rate"] == 1.0 and m["vlm/cost_usd"] == pytest.approx(expected)


def test_retries_on_429_and_529_then_succeeds(api_key: str) -> None:
    mock = MockAPI("error_429", "error_529", "action_ok")
    result = anthropic_provider(mock, max_retries=3).propose_actions(synthetic_record(), 30)
    assert result.ok and result.retries == 2 and len(mock.requests) == 3
    assert result.proposal is not None and result.proposal.actions.shape == (14, 4)
    assert result.proposal.start_step == 30 and 30 in result.keyframe_steps
    assert "keyframe 2 (env step 30 of 50)" in mock.bodies()[0]["messages"][0]["content"][0]["text"]


@pytest.mark.parametrize(
    ("fixture", "kind"),
    [
        ("error_529", FailureKind.OVERLOADED),
        ("error_429", FailureKind.RATE_LIMITED),
        ("error_500", FailureKind.SERVER_ERROR),
    ],
)
def test_persistent_errors_become_typed_failures(api_key: str, fixture: str, kind: FailureKind) -> None:
    mock = MockAPI(fixture)
    result = anthropic_provider(mock, max_retries=2).localise(synthetic_record())
    assert not result.ok and result.failure == kind and len(mock.requests) == 3
    assert result.cost_usd == 0.0 and result.parse_status == ParseStatus.NONE


def test_timeouts(api_key: str) -> None:
    mock = MockAPI(httpx2.ReadTimeout("read timed out"))
    result = anthropic_provider(mock, max_retries=0).localise(synthetic_record())
    assert result.failure == FailureKind.TIMEOUT and len(mock.requests) == 1
    mock = MockAPI(httpx2.ReadTimeout("read timed out"), "localise_ok")  # the SDK backs off ~0.4 s
    result = anthropic_provider(mock, max_retries=1).localise(synthetic_record())
    assert result.ok and result.retries == 1


def test_auth_error_does_not_leak_the_key(api_key: str) -> None:
    result = anthropic_provider(MockAPI("error_401")).localise(synthetic_record())
    assert result.failure == FailureKind.AUTH and API_KEY not in result.error


@pytest.mark.parametrize(
    ("fixture", "variant", "kind"),
    [
        ("action_prose", "ACTION", FailureKind.PROSE_AROUND_JSON),
        ("action_bad_shape", "ACTION", FailureKind.ACTION_SHAPE),
        ("truncated", "ACTION", FailureKind.TRUNCATED),
        ("refusal", "ACTION", FailureKind.REFUSAL),
        ("judge_out_of_range", "JUDGE", FailureKind.OUT_OF_RANGE),
    ],
)
def test_bad_answers_fall_back_to_typed_failures(
    api_key: str, fixture: str, variant: str, kind: FailureKind
) -> None:
    metrics = VLMMetrics()
    provider = anthropic_provider(MockAPI(fixture), metrics=metrics)
    record = synthetic_record()
    if variant == "JUDGE":
        from mjx_vcf.vlm.core.types import Proposal

        result = provider.judge(record, Proposal("ACTION", 30, actions=np.zeros((2, 4), np.float32)))
    else:
        result = provider.propose(record, 30, variant)
    assert not result.ok and result.failure == kind and result.parse_status == ParseStatus.FAILED
    assert result.cost_usd > 0  # the answer was paid for
    m = metrics.as_dict()
    assert m["vlm/parse_rate"] == 0.0 and m[f"vlm/failures/{kind.value}"] == 1


def test_clipped_actions_and_teleport_metrics(api_key: str) -> None:
    metrics = VLMMetrics()
    provider = anthropic_provider(MockAPI("action_clipped", "achieved_goal_teleport"), metrics=metrics)
    record = synthetic_record()
    clipped = provider.propose_actions(record, 30)
    assert (
        clipped.ok
        and clipped.parse_status == ParseStatus.REPAIRED
        and clipped.repairs == ("clipped_actions",)
    )
    assert clipped.proposal is not None and clipped.proposal.n_clipped == 2
    assert float(np.abs(clipped.proposal.actions).max()) == 1.0
    goal = provider.propose_goal(record, 30)
    assert goal.ok and goal.proposal is not None and goal.proposal.teleport_collapse is True
    m = metrics.as_dict()
    assert m["vlm/teleport_collapse_rate"] == 1.0 and m["vlm/teleport_n"] == 1
    assert m["vlm/parse_rate"] == 1.0 and m["vlm/strict_parse_rate"] == 0.5


def test_forced_tool_use_mode(api_key: str) -> None:
    mock = MockAPI("tool_use_localise")
    result = anthropic_provider(mock, output_mode="tool").localise(synthetic_record())
    assert result.ok and result.localisation is not None and result.localisation.frame_index == 3
    body = mock.bodies()[0]
    assert body["tool_choice"] == {"type": "tool", "name": "submit_answer"}
    assert body["tools"][0]["input_schema"]["required"] == ["failure_frame_index", "reasoning"]
    assert "output_config" not in body


def test_auto_mode_uses_tools_for_legacy_models(api_key: str) -> None:
    cfg = AnthropicConfig(model="claude-opus-4-1-20250805")
    assert AnthropicBackend(cfg, http_client=MockAPI("localise_ok").client()).mode == "tool"
    assert (
        AnthropicBackend(AnthropicConfig(), http_client=MockAPI("localise_ok").client()).mode == "json_schema"
    )


def test_cost_cap_downsizes_or_refuses(api_key: str) -> None:
    mock = MockAPI("action_ok")
    result = anthropic_provider(mock).propose_actions(synthetic_record(), 30)
    assert result.ok
    # ACTION asks for 2048 tokens; at $25/MTok output that alone is $0.051 > $0.05 -> shrunk
    assert 1024 <= mock.bodies()[0]["max_tokens"] < 2048
    mock = MockAPI("action_ok")
    result = anthropic_provider(mock, per_call_cap_usd=0.01).propose_actions(synthetic_record(), 30)
    assert result.failure == FailureKind.COST_CAP and mock.requests == []


def test_actual_cost_over_cap_is_counted(api_key: str) -> None:
    provider = anthropic_provider(MockAPI("expensive"))
    result = provider.localise(synthetic_record())
    assert result.ok and result.cost_usd > 0.05
    assert provider.backend.guard.over_cap_after == 1  # type: ignore[attr-defined]


def test_run_budget_stops_calls_not_training(api_key: str) -> None:
    mock = MockAPI("expensive")
    provider = anthropic_provider(mock, run_budget_usd=0.1, per_call_cap_usd=None)
    guard = provider.backend.guard  # type: ignore[attr-defined]
    gate = CallGate(GateConfig(min_episodes=1, success_threshold=0.0), guard=guard)
    first = provider.localise(synthetic_record())
    assert first.ok and guard.spent_usd == pytest.approx(first.cost_usd)
    second = provider.localise(synthetic_record())
    assert second.failure == FailureKind.BUDGET_EXHAUSTED and len(mock.requests) == 1
    gate.observe([False])
    assert not gate.should_call(False) and gate.counters["skipped_budget"] == 1


def test_missing_key_and_unpriced_model(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ANTHROPIC_API_KEY", raising=False)
    with pytest.raises(MissingAPIKeyError, match="ANTHROPIC_API_KEY is not set"):
        AnthropicBackend(AnthropicConfig())
    monkeypatch.setenv("ANTHROPIC_API_KEY", API_KEY)
    with pytest.raises(ValueError, match="no price"):
        AnthropicBackend(AnthropicConfig(model="claude-unknown-9"))
    priced = AnthropicConfig(model="claude-unknown-9", prices={"claude-unknown-9": ModelPrice(1.0, 2.0)})
    assert AnthropicBackend(priced).price.output_per_mtok == 2.0


def test_key_never_in_logs_cassettes_or_caches(
    api_key: str, tmp_path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    mock = MockAPI("error_429", "localise_ok", "error_401")
    live = AnthropicBackend(AnthropicConfig(max_retries=1), http_client=mock.client())
    recording = CassetteBackend(tmp_path / "cassette.jsonl", mode="record", inner=live)
    provider = VLMProvider(CachedBackend(recording, tmp_path / "cache"), QueryConfig(), env_for={})
    ok = provider.localise(synthetic_record())
    again = provider.localise(synthetic_record(episode_id=8))  # same frames and prompt: a cache hit
    failed = provider.propose_actions(synthetic_record(), 30)
    assert again.ok and again.served_by == "cache" and again.cost_usd == 0.0
    assert ok.ok and failed.failure == FailureKind.AUTH
    logging.getLogger("mjx_vcf.vlm").error("about to call with key %s", API_KEY)
    files = [tmp_path / "cassette.jsonl", *(tmp_path / "cache").rglob("*.json")]
    assert len(files) == 2
    for text in [
        caplog.text,
        *(f.read_text() for f in files),
        json.dumps(ok.to_json()),
        json.dumps(failed.to_json()),
    ]:
        assert API_KEY not in text
        assert "do-not-leak" not in text
    assert "[REDACTED]" in caplog.text


def test_message_batches(api_key: str) -> None:
    polls = {"n": 0}

    def handler(request: httpx2.Request) -> httpx2.Response:
        path = request.url.path
        if request.method == "POST" and path == "/v1/messages/batches":
            handler.custom_ids = [r["custom_id"] for r in json.loads(request.content)["requests"]]  # type: ignore[attr-defined]
            return fixture_response("batch_in_progress")
        if path.endswith("/results"):
            msg = load_fixture("localise_ok")["body"]
            lines = [
                json.dumps({"custom_id": c, "result": {"type": "succeeded", "message": msg}})
                for c in handler.custom_ids
            ]  # type: ignore[attr-defined]
            return httpx2.Response(200, content=("\n".join(lines) + "\n").encode())
        polls["n"] += 1
        return fixture_response("batch_in_progress" if polls["n"] == 1 else "batch_ended")

    mock = MockAPI(handler)
    provider = anthropic_provider(mock)
    records = [synthetic_record(episode_id=i, slot=i) for i in range(2)]
    batch = provider.submit_batch([("LOCALISE", r, None) for r in records])
    created = json.loads(mock.requests[0].content)["requests"]
    assert len(created) == 2 and created[0]["params"]["output_config"]["format"]["type"] == "json_schema"
    assert provider.collect_batch(batch) is None  # still processing
    results = provider.collect_batch(batch)
    assert results is not None and [r.episode_id for r in results] == [0, 1]
    assert all(r.ok and r.localisation is not None and r.localisation.frame_index == 2 for r in results)
    single = anthropic_provider(MockAPI("localise_ok")).localise(records[0]).cost_usd
    assert results[0].cost_usd == pytest.approx(single * 0.5)  # batch discount


def test_real_local_http_server(api_key: str) -> None:
    """Real sockets: a stdlib HTTP server on 127.0.0.1 stands in for the API."""
    seen: list[dict] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_POST(self) -> None:
            seen.append(json.loads(self.rfile.read(int(self.headers["content-length"]))))
            body = json.dumps(load_fixture("localise_ok")["body"]).encode()
            self.send_response(200)
            self.send_header("content-type", "application/json")
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        cfg = AnthropicConfig(
            base_url=f"http://127.0.0.1:{server.server_address[1]}", max_retries=0, timeout_s=10
        )
        result = VLMProvider(AnthropicBackend(cfg), QueryConfig(), env_for={}).localise(synthetic_record())
    finally:
        server.shutdown()
        server.server_close()
    assert result.ok and result.localisation is not None and len(seen) == 1
    assert sum(b["type"] == "image" for b in seen[0]["messages"][0]["content"]) == 5
    assert FIXTURES.exists()
