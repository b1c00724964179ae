"""OpenAI-compatible chat-completions backend: a plain HTTP client for local vLLM / SGLang servers.

For users with no API budget: serve an open VLM (e.g. ``vllm serve Qwen/Qwen2.5-VL-7B-Instruct``)
and point ``base_url`` at it. Images go as ``image_url`` data URIs; the answer is constrained with
``response_format={"type": "json_schema", ...}`` (both servers support guided JSON decoding). The
same request shape works for hosted OpenAI-compatible APIs; give a ``price`` to have their calls
cost-capped like Anthropic's (a local server costs nothing, so by default no guard applies).

Retries: 429, 5xx, timeouts and connection errors, with exponential backoff (``backoff_s``
doubling to ``max_backoff_s``; ``Retry-After`` honoured up to ``max_backoff_s``), ``max_retries``
times, all within one call deadline (:mod:`~mjx_vcf.vlm.providers.deadline`).
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import time
from collections.abc import Callable
from typing import Any

import httpx2

from mjx_vcf.vlm.core.query import Query, RawAnswer
from mjx_vcf.vlm.core.types import FailureKind, Usage
from mjx_vcf.vlm.providers.deadline import Failed, RetryPolicy, call_with_retries, deadline_client
from mjx_vcf.vlm.providers.pricing import CostGuard, ModelPrice, estimate_input_tokens
from mjx_vcf.vlm.providers.redact import register_secret, scrub

_FINISH = {"stop": "end_turn", "length": "max_tokens", "content_filter": "refusal", "tool_calls": "tool_use"}


@dataclasses.dataclass(frozen=True)
class OpenAICompatConfig:
    """OpenAI-compatible backend settings."""

    base_url: str = "http://127.0.0.1:8000/v1"
    """Server root including ``/v1``."""
    model: str = "Qwen/Qwen2.5-VL-7B-Instruct"
    """Model name the server serves."""
    api_key_env: str | None = None
    """Environment variable with a bearer token (None: no auth, as for a local server)."""
    timeout_s: float = 120.0
    """One attempt end to end: connect, send, the whole answer (local servers can be slow on the
    first request)."""
    max_retries: int = 3
    """Retries on 429/5xx/timeouts/connection errors."""
    backoff_s: float = 0.5
    """First retry delay; doubles per retry."""
    max_backoff_s: float = 8.0
    """Retry delay ceiling."""
    temperature: float = 0.0
    """Sampling temperature (0: deterministic answers, cacheable)."""
    json_schema: bool = True
    """Use ``response_format`` json_schema (False: ``json_object``, for servers without it)."""
    price: ModelPrice | None = None
    """Per-token price for hosted endpoints; None means free (no cost guard)."""
    per_call_cap_usd: float | None = 0.05
    """Per-call cap, applied only when ``price`` is set."""
    run_budget_usd: float | None = 5.0
    """Run budget, applied only when ``price`` is set."""


def _status_failure(code: int) -> FailureKind:
    """The failure kind of a non-200 HTTP status."""
    if code == 429:
        return FailureKind.RATE_LIMITED
    if code >= 500:
        return FailureKind.SERVER_ERROR
    if code in (401, 403):
        return FailureKind.AUTH
    if code == 404:
        return FailureKind.NOT_FOUND
    if code in (400, 413, 422):
        return FailureKind.BAD_REQUEST
    return FailureKind.API_ERROR


class OpenAICompatBackend:
    """Answers queries with ``POST {base_url}/chat/completions``."""

    provider = "openai-compatible"

    def __init__(
        self,
        config: OpenAICompatConfig = OpenAICompatConfig(),
        *,
        http_client: httpx2.Client | None = None,
        guard: CostGuard | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.config = config
        self.model = config.model
        headers = {"content-type": "application/json"}
        if config.api_key_env is not None:
            key = os.environ.get(config.api_key_env, "").strip()
            if not key:
                raise RuntimeError(f"${config.api_key_env} is not set")
            register_secret(key)
            headers["authorization"] = f"Bearer {key}"
        self._network = None
        if http_client is None:
            http_client, self._network = deadline_client(config.timeout_s)
        self._client = http_client
        self.policy = RetryPolicy(
            config.timeout_s, config.max_retries, config.backoff_s, config.max_backoff_s
        )
        self._headers = headers
        self._sleep = sleep
        self.guard = None
        if config.price is not None:
            self.guard = guard or CostGuard(config.per_call_cap_usd, config.run_budget_usd)

    def request_body(self, query: Query, max_tokens: int) -> dict[str, Any]:
        content: list[dict[str, Any]] = [{"type": "text", "text": query.prompt}]
        for caption, png in zip(query.captions, query.images, strict=True):
            content.append({"type": "text", "text": caption})
            url = "data:image/png;base64," + base64.b64encode(png).decode()
            content.append({"type": "image_url", "image_url": {"url": url}})
        fmt: dict[str, Any]
        if self.config.json_schema:
            fmt = {
                "type": "json_schema",
                "json_schema": {"name": query.variant.lower(), "schema": dict(query.schema), "strict": True},
            }
        else:
            fmt = {"type": "json_object"}
        return {
            "model": self.model,
            "messages": [{"role": "user", "content": content}],
            "max_tokens": int(max_tokens),
            "temperature": self.config.temperature,
            "response_format": fmt,
        }

    def complete(self, query: Query) -> RawAnswer:
        max_tokens = query.max_output_tokens
        held = None
        if self.guard is not None and self.config.price is not None:
            text_chars = len(query.prompt) + sum(map(len, query.captions))
            tokens = estimate_input_tokens(
                text_chars, [query.image_size] * query.K, len(json.dumps(query.schema))
            )
            r = self.guard.reserve(self.config.price, tokens, max_tokens, query.min_output_tokens)
            if isinstance(r, tuple):
                return RawAnswer(None, failure=r[0], error=r[1], model=self.model)
            held, max_tokens = r, r.max_output_tokens
        t0 = time.monotonic()
        answer = self._post_with_retries(self.request_body(query, max_tokens))
        answer = dataclasses.replace(
            answer, latency_s=time.monotonic() - t0, downsized=bool(held and held.downsized)
        )
        if held is not None and self.guard is not None:
            self.guard.settle(held, answer.cost_usd)
        return answer

    def _post_with_retries(self, body: dict[str, Any]) -> RawAnswer:
        url = self.config.base_url.rstrip("/") + "/chat/completions"
        outcome = call_with_retries(lambda: self._attempt(url, body), self.policy, self._sleep, self._aborted)
        if isinstance(outcome.result, Failed):
            failure = outcome.result
            return RawAnswer(
                None,
                failure=failure.kind,
                error=scrub(failure.error),
                retries=outcome.retries,
                model=self.model,
            )
        return self._parse(outcome.result, outcome.retries)

    def _attempt(self, url: str, body: dict[str, Any]) -> httpx2.Response | Failed:
        """One POST: the 200 response, or why it failed (with the server's ``retry-after``)."""
        try:
            response = self._client.post(url, json=body, headers=self._headers, timeout=self.config.timeout_s)
        except httpx2.TimeoutException as e:
            return Failed(FailureKind.TIMEOUT, f"timeout: {e}")
        except httpx2.TransportError as e:
            return Failed(FailureKind.CONNECTION, f"{type(e).__name__}: {e}")
        if response.status_code == 200:
            return response
        return Failed(
            _status_failure(response.status_code),
            f"HTTP {response.status_code}: {response.text[:300]}",
            response.headers.get("retry-after"),
        )

    def _aborted(self) -> bool:
        return self._network is not None and self._network.aborted

    def abort(self) -> None:
        """End the calls in flight now (the run is over); later calls fail at once."""
        if self._network is not None:
            self._network.abort()

    def _parse(self, response: httpx2.Response, retries: int) -> RawAnswer:
        try:
            data = response.json()
            choice = data["choices"][0]
            message = choice.get("message") or {}
            u = data.get("usage") or {}
            usage = Usage(
                input_tokens=int(u.get("prompt_tokens") or 0),
                output_tokens=int(u.get("completion_tokens") or 0),
            )
        except Exception as e:
            return RawAnswer(
                None, failure=FailureKind.API_ERROR, error=scrub(f"malformed response: {e}"), retries=retries
            )
        stop = (
            "refusal"
            if message.get("refusal")
            else _FINISH.get(str(choice.get("finish_reason")), choice.get("finish_reason"))
        )
        cost = self.config.price.cost(usage) if self.config.price is not None else 0.0
        content = message.get("content")
        if isinstance(content, list):  # some servers return content parts
            content = "".join(str(part.get("text", "")) for part in content if isinstance(part, dict))
        return RawAnswer(
            text=None if content is None else str(content),
            stop_reason=stop,
            usage=usage,
            cost_usd=cost,
            retries=retries,
            model=str(data.get("model") or self.model),
            request_id=str(data.get("id") or ""),
        )
