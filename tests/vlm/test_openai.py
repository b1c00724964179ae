"""OpenAI-compatible (vLLM / SGLang) backend over a local transport."""

from __future__ import annotations

import json

import httpx2

from mjx_vcf.vlm.core.types import FailureKind
from mjx_vcf.vlm.providers.openai_backend import OpenAICompatBackend, OpenAICompatConfig
from mjx_vcf.vlm.providers.provider import QueryConfig, VLMProvider

from .conftest import MockAPI, fixture_response, synthetic_record


def _provider(mock: MockAPI, sleeps: list[float], **cfg) -> VLMProvider:
    backend = OpenAICompatBackend(OpenAICompatConfig(**cfg), http_client=mock.client(), sleep=sleeps.append)
    return VLMProvider(backend, QueryConfig(), env_for={})


def test_request_shape_and_retry() -> None:
    unavailable = httpx2.Response(503, text="loading model")
    mock = MockAPI(lambda r: unavailable, "openai_localise_ok")
    sleeps: list[float] = []
    result = _provider(mock, sleeps).localise(synthetic_record())
    assert result.ok and result.provider == "openai-compatible" and result.localisation.frame_index == 1
    assert len(mock.requests) == 2 and len(sleeps) == 1 and 0 < sleeps[0] <= 0.5
    req = mock.requests[-1]
    assert str(req.url) == "http://127.0.0.1:8000/v1/chat/completions"
    body = json.loads(req.content)
    urls = [b["image_url"]["url"] for b in body["messages"][0]["content"] if b["type"] == "image_url"]
    assert len(urls) == 5 and all(u.startswith("data:image/png;base64,iVBOR") for u in urls)
    assert body["response_format"]["type"] == "json_schema"
    assert (
        body["response_format"]["json_schema"]["schema"]["properties"]["failure_frame_index"]["maximum"] == 4
    )
    assert result.cost_usd == 0.0 and result.usage.input_tokens == 950


def test_truncation_and_persistent_failure() -> None:
    def truncated(request: httpx2.Request) -> httpx2.Response:
        r = fixture_response("openai_localise_ok")
        body = json.loads(r.content)
        body["choices"][0]["finish_reason"] = "length"
        body["choices"][0]["message"]["content"] = '{"failure_frame_index": 1, "reas'
        return httpx2.Response(200, json=body)

    assert _provider(MockAPI(truncated), []).localise(synthetic_record()).failure == FailureKind.TRUNCATED
    sleeps: list[float] = []
    down = _provider(MockAPI(httpx2.ConnectError("refused")), sleeps, max_retries=2).localise(
        synthetic_record()
    )
    assert down.failure == FailureKind.CONNECTION and len(sleeps) == 2
    bad = _provider(MockAPI(lambda r: httpx2.Response(400, text="bad schema")), []).localise(
        synthetic_record()
    )
    assert bad.failure == FailureKind.BAD_REQUEST
