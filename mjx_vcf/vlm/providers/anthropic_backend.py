"""Anthropic Messages API backend (official ``anthropic`` SDK, 2.x).

Request shape: one user turn with the rendered prompt, then per keyframe a caption text block and a
base64 PNG image block. The answer is constrained by the template's JSON schema, preferably through
structured outputs (``output_config={"format": {"type": "json_schema", "schema": ...}}``, the
schema adapted by ``anthropic.transform_schema``, which moves bounds the API does not enforce into
descriptions; we re-check them locally), else through a forced tool call (``tools`` +
``tool_choice={"type": "tool"}``) for older models. ``output_mode="auto"`` picks structured
outputs for every current model (4.5 generation on) and tool use for the legacy ids in
:data:`TOOL_USE_MODELS`; newer models (e.g. Sonnet 5.5) reject forced tool use, older ones lack
structured outputs.

Retries: ours, not the SDK's (its own are off: it would honour a ``retry-after`` of an hour).
429/5xx (529 overload included), connection errors and timeouts are retried with exponential
backoff (0.5 s doubling to 8 s, jittered, ``retry-after`` honoured up to 8 s), up to
``max_retries`` times; ``timeout_s`` bounds each attempt end to end and the whole call has one
deadline (:mod:`~mjx_vcf.vlm.providers.deadline`). What still fails becomes a typed failure.

Cost: see :mod:`mjx_vcf.vlm.providers.pricing`; the guard is consulted before every call and settled after.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

from mjx_vcf.vlm.core.query import Query, RawAnswer
from mjx_vcf.vlm.core.types import FailureKind, Usage, fatal_error
from mjx_vcf.vlm.providers.deadline import Failed, Outcome, RetryPolicy, call_with_retries, deadline_client
from mjx_vcf.vlm.providers.pricing import (
    ANTHROPIC_PRICES,
    CostGuard,
    ModelPrice,
    Reservation,
    estimate_input_tokens,
    lookup_price,
)
from mjx_vcf.vlm.providers.redact import register_secret, scrub

DEFAULT_MODEL = "claude-opus-4-7"
"""The paper's VLM (Claude Opus 4.7); the SDK's ``ModelParam`` lists it."""

TOOL_NAME = "submit_answer"

TOOL_USE_MODELS: tuple[str, ...] = (
    "claude-3",
    "claude-opus-4-0",
    "claude-opus-4-1",
    "claude-opus-4-2025",
    "claude-sonnet-4-0",
    "claude-sonnet-4-2025",
)
"""Model-id prefixes that get forced tool use under ``output_mode="auto"`` (no structured outputs)."""


class MissingAPIKeyError(RuntimeError):
    """The API key environment variable is unset or empty."""


@dataclasses.dataclass(frozen=True)
class AnthropicConfig:
    """Anthropic backend settings."""

    model: str = DEFAULT_MODEL
    """Model id, e.g. claude-opus-4-7, claude-sonnet-4-6, claude-haiku-4-5 (paper: Opus 4.7 and
    Sonnet 4.5; ``claude-sonnet-4-5`` is not in this SDK's model list but is accepted as a string)."""
    api_key_env: str = "ANTHROPIC_API_KEY"
    """Environment variable holding the key (never logged, cached or recorded)."""
    base_url: str | None = None
    """API base URL (None: the SDK default / ``ANTHROPIC_BASE_URL``)."""
    timeout_s: float = 60.0
    """One attempt end to end: connect, send, the whole answer."""
    max_retries: int = 4
    """Retries on 429/5xx/529, connection errors and timeouts (all within one call deadline)."""
    max_backoff_s: float = 8.0
    """The longest wait between attempts, whatever the server's ``retry-after`` asks for."""
    output_mode: Literal["auto", "json_schema", "tool"] = "auto"
    """How the answer is constrained (see module docstring)."""
    per_call_cap_usd: float | None = 0.05
    """Per-call dollar cap (paper: $0.05); None disables."""
    run_budget_usd: float | None = 5.0
    """Total spend after which calls are refused; None disables."""
    prices: Mapping[str, ModelPrice] | None = None
    """Price-table entries overriding :data:`~mjx_vcf.vlm.providers.pricing.ANTHROPIC_PRICES`."""
    effort: str | None = None
    """``output_config.effort`` (low/medium/high/xhigh/max); None: the model default."""
    thinking: Mapping[str, Any] | None = None
    """``thinking`` parameter passed through (None: the model default; not sent in tool mode,
    where forced tool use and thinking are incompatible)."""


def resolve_output_mode(config: AnthropicConfig) -> Literal["json_schema", "tool"]:
    if config.output_mode != "auto":
        return config.output_mode
    return "tool" if config.model.startswith(TOOL_USE_MODELS) else "json_schema"


def classify_exception(e: BaseException) -> tuple[FailureKind, str]:
    """An SDK (or transport) exception as a failure kind and a scrubbed message."""
    import anthropic

    msg = scrub(f"{type(e).__name__}: {e}")
    if isinstance(e, anthropic.APITimeoutError):
        return FailureKind.TIMEOUT, msg
    if isinstance(e, anthropic.APIConnectionError):
        return FailureKind.CONNECTION, msg
    if isinstance(e, anthropic.APIStatusError):
        code = e.status_code
        if code == 429:
            return FailureKind.RATE_LIMITED, msg
        if code == 529:
            return FailureKind.OVERLOADED, msg
        if code >= 500:
            return FailureKind.SERVER_ERROR, msg
        if code in (401, 403):
            return FailureKind.AUTH, msg
        if code == 404:  # not_found_error: an unknown model id (or a base URL with no API)
            return FailureKind.NOT_FOUND, msg
        if code in (400, 413, 422):
            return FailureKind.BAD_REQUEST, msg
        return FailureKind.API_ERROR, msg
    if isinstance(e, anthropic.AnthropicError):
        return FailureKind.API_ERROR, msg
    return FailureKind.INTERNAL, msg


def _usage(u: Any) -> Usage:
    return Usage(
        input_tokens=int(getattr(u, "input_tokens", 0) or 0),
        output_tokens=int(getattr(u, "output_tokens", 0) or 0),
        cache_creation_input_tokens=int(getattr(u, "cache_creation_input_tokens", 0) or 0),
        cache_read_input_tokens=int(getattr(u, "cache_read_input_tokens", 0) or 0),
    )


def message_text(message: Any, mode: str) -> str | None:
    """The answer text of a Message: the forced tool call's input (as JSON), else text blocks."""
    if mode == "tool":
        for block in message.content:
            if getattr(block, "type", None) == "tool_use" and getattr(block, "name", None) == TOOL_NAME:
                return json.dumps(block.input)
    texts = [block.text for block in message.content if getattr(block, "type", None) == "text"]
    return "".join(texts) if texts else None


@dataclasses.dataclass
class BatchHandle:
    """A submitted Message Batch and what is needed to settle it."""

    batch_id: str
    custom_ids: dict[str, str]
    """custom_id -> query fingerprint."""
    reservations: dict[str, Reservation]
    refused: dict[str, RawAnswer]
    """Fingerprint -> failure answer for queries the cost guard refused (never sent)."""
    answers: dict[str, RawAnswer] | None = None
    """Filled once collected (collecting twice returns these; costs are booked once)."""


class AnthropicBackend:
    """Answers queries with ``client.messages.create``; never raises for API trouble."""

    provider = "anthropic"

    def __init__(
        self,
        config: AnthropicConfig = AnthropicConfig(),
        *,
        http_client: Any = None,
        guard: CostGuard | None = None,
    ):
        """``http_client``: an ``httpx2.Client`` (e.g. with a ``MockTransport`` in tests)."""
        key = os.environ.get(config.api_key_env, "").strip()
        if not key:
            raise MissingAPIKeyError(
                f"${config.api_key_env} is not set: the anthropic provider needs an Anthropic API key. "
                "Set it, or use --provider openai-compatible (local server), geometric, oracle or replay."
            )
        register_secret(key)
        table = {**ANTHROPIC_PRICES, **(config.prices or {})}
        price = lookup_price(config.model, table)
        if price is None:
            raise ValueError(
                f"no price for model {config.model!r}: calls could not be cost-capped; "
                "pass AnthropicConfig(prices={model: ModelPrice(...)})"
            )
        import anthropic

        self.config = config
        self.model = config.model
        self.price = price
        self.mode = resolve_output_mode(config)
        self.guard = guard or CostGuard(config.per_call_cap_usd, config.run_budget_usd)
        self._transform = anthropic.transform_schema
        self._network = None
        if http_client is None:
            http_client, self._network = deadline_client(config.timeout_s)
        self.policy = RetryPolicy(config.timeout_s, config.max_retries, max_backoff_s=config.max_backoff_s)
        self._client = anthropic.Anthropic(
            api_key=key,
            base_url=config.base_url,
            timeout=config.timeout_s,
            max_retries=0,
            http_client=http_client,
        )

    # -- preflight -------------------------------------------------------------------------------
    def preflight(self) -> None:
        """Raise :class:`~mjx_vcf.vlm.core.types.VLMSetupError` if the API refuses the key (401/403)
        or does not know the model (404 ``not_found_error``).

        One free ``GET /v1/models/{model}``, without retries: a run with a rejected key would
        otherwise train to the end with every call a counted failure, looking like a bad model.
        Anything else (timeouts, 5xx, an endpoint without the models API) is inconclusive and
        passes: those failures are transient, counted and summarised at the end of the run."""
        import anthropic

        try:
            self._client.with_options(max_retries=0).models.retrieve(self.model)
        except anthropic.APIStatusError as e:
            body = e.body if isinstance(e.body, dict) else {}
            error = body.get("error") if isinstance(body.get("error"), dict) else {}
            if e.status_code == 404 and error.get("type") != "not_found_error":
                return  # a 404 of a proxy that lacks the models API says nothing about the model
            kind, msg = classify_exception(e)
            fatal = fatal_error(self.provider, self.model, kind, msg)
            if fatal is not None:
                raise fatal from None
        except anthropic.AnthropicError:
            return  # unreachable now: the run's calls will count it, as they count any outage

    # -- request ---------------------------------------------------------------------------------
    def request_params(self, query: Query, max_tokens: int) -> dict[str, Any]:
        """The ``messages.create`` keyword arguments for ``query``."""
        content: list[dict[str, Any]] = [{"type": "text", "text": query.prompt}]
        for caption, png in zip(query.captions, query.images, strict=True):
            content.append({"type": "text", "text": caption})
            content.append(
                {
                    "type": "image",
                    "source": {
                        "type": "base64",
                        "media_type": "image/png",
                        "data": base64.b64encode(png).decode(),
                    },
                }
            )
        params: dict[str, Any] = {
            "model": self.model,
            "max_tokens": int(max_tokens),
            "messages": [{"role": "user", "content": content}],
        }
        wire_schema = self._transform(dict(query.schema))
        output_config: dict[str, Any] = {}
        if self.config.effort is not None:
            output_config["effort"] = self.config.effort
        if self.mode == "json_schema":
            output_config["format"] = {"type": "json_schema", "schema": wire_schema}
            if self.config.thinking is not None:
                params["thinking"] = dict(self.config.thinking)
        else:
            params["tools"] = [
                {
                    "name": TOOL_NAME,
                    "description": "Submit the answer; its input must follow the schema exactly.",
                    "input_schema": wire_schema,
                }
            ]
            params["tool_choice"] = {"type": "tool", "name": TOOL_NAME}
        if output_config:
            params["output_config"] = output_config
        return params

    def estimate_input_tokens(self, query: Query) -> int:
        text = len(query.prompt) + sum(len(c) for c in query.captions)
        return estimate_input_tokens(text, [query.image_size] * query.K, len(json.dumps(query.schema)))

    def _reserve(self, query: Query, batch: bool = False) -> Reservation | RawAnswer:
        held = self.guard.reserve(
            self.price,
            self.estimate_input_tokens(query),
            query.max_output_tokens,
            query.min_output_tokens,
            batch,
        )
        if isinstance(held, tuple):
            return RawAnswer(None, failure=held[0], error=held[1], model=self.model)
        return held

    def _answer(self, message: Any, batch: bool, **extra: Any) -> RawAnswer:
        usage = _usage(message.usage)
        return RawAnswer(
            text=message_text(message, self.mode),
            stop_reason=message.stop_reason,
            usage=usage,
            cost_usd=self.price.cost(usage, batch),
            model=str(message.model),
            request_id=str(message.id),
            **extra,
        )

    # -- one call --------------------------------------------------------------------------------
    def complete(self, query: Query) -> RawAnswer:
        held = self._reserve(query)
        if isinstance(held, RawAnswer):
            return held
        t0 = time.monotonic()
        cost = 0.0
        params = self.request_params(query, held.max_output_tokens)
        try:
            outcome = self._with_retries(lambda: self._client.messages.create(**params))
            if isinstance(outcome.result, Failed):
                failure = outcome.result
                return RawAnswer(
                    None,
                    failure=failure.kind,
                    error=failure.error,
                    latency_s=time.monotonic() - t0,
                    retries=outcome.retries,
                    model=self.model,
                )
            answer = self._answer(
                outcome.result,
                False,
                latency_s=time.monotonic() - t0,
                retries=outcome.retries,
                downsized=held.downsized,
            )
            cost = answer.cost_usd
            return answer
        except Exception as e:
            kind, msg = classify_exception(e)
            return RawAnswer(None, failure=kind, error=msg, latency_s=time.monotonic() - t0, model=self.model)
        finally:
            self.guard.settle(held, cost)

    def _with_retries(self, send: Callable[[], Any]) -> Outcome[Any]:
        """``send()`` (one SDK request) under the call's deadline and our retry policy."""
        return call_with_retries(lambda: self._attempt(send), self.policy, aborted=self._aborted)

    @staticmethod
    def _attempt(send: Callable[[], Any]) -> Any:
        """One SDK request: its result, or why it failed (with the server's ``retry-after``)."""
        import anthropic

        try:
            return send()
        except anthropic.APIError as e:
            kind, msg = classify_exception(e)
            response = getattr(e, "response", None)
            retry_after = response.headers.get("retry-after") if response is not None else None
            return Failed(kind, msg, retry_after)

    def _aborted(self) -> bool:
        return self._network is not None and self._network.aborted

    def abort(self) -> None:
        """End the calls in flight now (the run is over); later calls fail at once."""
        if self._network is not None:
            self._network.abort()

    # -- Message Batches -------------------------------------------------------------------------
    def submit_batch(self, queries: Sequence[Query]) -> BatchHandle:
        """Create one Message Batch for ``queries`` (billed at the batch discount)."""
        custom_ids: dict[str, str] = {}
        reservations: dict[str, Reservation] = {}
        refused: dict[str, RawAnswer] = {}
        requests = []
        for i, q in enumerate(queries):
            fp = q.fingerprint(self.provider, self.model)
            held = self._reserve(q, batch=True)
            if isinstance(held, RawAnswer):
                refused[fp] = held
                continue
            cid = f"q{i}-{fp[:48]}"
            custom_ids[cid] = fp
            reservations[cid] = held
            requests.append({"custom_id": cid, "params": self.request_params(q, held.max_output_tokens)})
        batch_id = ""
        if requests:
            batches = self._client.messages.batches
            result = self._with_retries(lambda: batches.create(requests=requests)).result
            if isinstance(result, Failed):
                for cid, fp in custom_ids.items():
                    self.guard.settle(reservations[cid], 0.0)
                    refused[fp] = RawAnswer(None, failure=result.kind, error=result.error, model=self.model)
                custom_ids, reservations = {}, {}
            else:
                batch_id = result.id
        return BatchHandle(batch_id, custom_ids, reservations, refused)

    def collect_batch(self, handle: BatchHandle) -> dict[str, RawAnswer] | None:
        """Fingerprint -> answer once the batch has ended; None while it is processing."""
        if handle.answers is not None:
            return handle.answers
        out = dict(handle.refused)
        if not handle.custom_ids:
            handle.answers = out
            return out
        try:
            status = self._client.messages.batches.retrieve(handle.batch_id).processing_status
            if status != "ended":
                return None
            items = list(self._client.messages.batches.results(handle.batch_id))
        except Exception as e:
            kind, msg = classify_exception(e)
            if kind in (
                FailureKind.TIMEOUT,
                FailureKind.CONNECTION,
                FailureKind.RATE_LIMITED,
                FailureKind.OVERLOADED,
            ):
                return None  # transient: poll again later
            items, err = [], (kind, msg)
        else:
            err = None
        seen: set[str] = set()
        for item in items:
            cid = item.custom_id
            if cid not in handle.custom_ids:
                continue
            seen.add(cid)
            result = item.result
            if result.type == "succeeded":
                answer = self._answer(result.message, True)
            else:
                detail = getattr(getattr(result, "error", None), "error", None)
                answer = RawAnswer(
                    None, failure=FailureKind.API_ERROR, error=scrub(f"batch {result.type}: {detail}")
                )
            self.guard.settle(handle.reservations[cid], answer.cost_usd)
            out[handle.custom_ids[cid]] = answer
        for cid, fp in handle.custom_ids.items():
            if cid not in seen:
                self.guard.settle(handle.reservations[cid], 0.0)
                kind, msg = err or (FailureKind.API_ERROR, "missing from batch results")
                out[fp] = RawAnswer(None, failure=kind, error=msg, model=self.model)
        handle.answers = out
        return out
