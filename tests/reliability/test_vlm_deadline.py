"""A slow or hostile VLM server cannot hang a call: one deadline per call, enforced on our side of
the socket, and ``retry-after`` capped and read defensively, for both live providers.

Real sockets: the fault server on 127.0.0.1 drips its answer one byte at a time (each read
returns, so a per-read timeout never fires) or answers 429 with a ``retry-after`` of an hour,
-1, nan, an HTTP-date or garbage.
"""

from __future__ import annotations

import logging
import math
import time

import pytest

from mjx_vcf.vlm.core.query import Query
from mjx_vcf.vlm.core.types import FailureKind
from mjx_vcf.vlm.providers.deadline import RetryPolicy, parse_retry_after, retry_delay
from tests.reliability.fault_server import FaultyMessagesAPI

KEY = "sk-ant-api03-DEADLINE-SENTINEL-00000000000000000000"
SCHEMA = {
    "type": "object",
    "properties": {"failure_frame_index": {"type": "integer"}, "reasoning": {"type": "string"}},
    "required": ["failure_frame_index", "reasoning"],
    "additionalProperties": False,
}


def _query() -> Query:
    """A one-image LOCALISE query (the server answers it whatever the image)."""
    return Query(
        variant="LOCALISE",
        template_hash="t",
        prompt="Which frame shows the failure?",
        captions=("frame 0",),
        images=(b"\x89PNG fake",),
        image_hashes=("h",),
        image_size=(64, 64),
        keyframe_steps=(0,),
        schema=SCHEMA,
        max_output_tokens=256,
        min_output_tokens=64,
        episode_id=0,
        slot=0,
    )


def _backend(provider: str, url: str, timeout_s: float, max_retries: int, monkeypatch, cap_s: float = 1.0):
    """A live backend of ``provider`` at ``url``, built the way the run's VLM channel builds it,
    with waits between attempts capped at ``cap_s`` (8 s by default; 1 s keeps the tests short)."""
    from mjx_vcf.vlm.providers.anthropic_backend import AnthropicConfig
    from mjx_vcf.vlm.providers.factory import make_backend
    from mjx_vcf.vlm.providers.openai_backend import OpenAICompatConfig

    monkeypatch.setenv("ANTHROPIC_API_KEY", KEY)
    if provider == "anthropic":
        return make_backend(
            "anthropic",
            base_url=url,
            anthropic=AnthropicConfig(timeout_s=timeout_s, max_retries=max_retries, max_backoff_s=cap_s),
        )
    return make_backend(
        "openai-compatible",
        "served-model",
        base_url=url + "/v1",
        openai=OpenAICompatConfig(timeout_s=timeout_s, max_retries=max_retries, max_backoff_s=cap_s),
    )


PROVIDERS = ("anthropic", "openai-compatible")


@pytest.mark.parametrize("provider", PROVIDERS)
def test_a_dripping_server_cannot_outlast_the_timeout(provider, monkeypatch) -> None:
    """The server sends one byte every 50 ms (a whole answer takes about a minute); with a 1 s
    timeout and one retry the call ends as a timeout by its deadline (2 attempts + one wait)."""
    with FaultyMessagesAPI(("drip",), drip_s=0.05, drip_max_s=60.0) as api:
        backend = _backend(provider, api.base_url, timeout_s=1.0, max_retries=1, monkeypatch=monkeypatch)
        t0 = time.monotonic()
        answer = backend.complete(_query())
        elapsed = time.monotonic() - t0
    assert answer.failure == FailureKind.TIMEOUT, (answer.failure, answer.error)
    assert api.served["drip"] == 2 and answer.retries == 1  # max_retries honoured (openai: it was 3)
    # two 1 s attempts and one backoff wait of at most 0.5 s, plus scheduling slack
    assert 2.0 <= elapsed < 4.0, elapsed


@pytest.mark.parametrize("provider", PROVIDERS)
def test_an_hour_of_retry_after_is_capped(provider, monkeypatch) -> None:
    """``retry-after: 3600`` on every answer: each wait is capped at our ceiling (1 s here), and
    the call fails, typed, within its deadline, every retry made."""
    with FaultyMessagesAPI(("retry_after_huge",)) as api:
        backend = _backend(provider, api.base_url, timeout_s=1.0, max_retries=2, monkeypatch=monkeypatch)
        t0 = time.monotonic()
        answer = backend.complete(_query())
        elapsed = time.monotonic() - t0
    assert answer.failure == FailureKind.RATE_LIMITED, (answer.failure, answer.error)
    assert 2.0 <= elapsed < RetryPolicy(1.0, 2, max_backoff_s=1.0).total_s, elapsed  # was: an hour
    assert api.served["retry_after_huge"] == 3 and answer.retries == 2


BAD_RETRY_AFTER = ("retry_after_negative", "retry_after_nan", "retry_after_date", "retry_after_garbage")


@pytest.mark.parametrize("provider", PROVIDERS)
@pytest.mark.parametrize("mode", BAD_RETRY_AFTER)
def test_bad_retry_after_values_back_off_without_a_traceback(provider, mode, monkeypatch, caplog) -> None:
    """-1, nan, a date in 2099 and garbage: each is ignored (our own backoff applies, or the
    cap for the date), every retry is made, no traceback is logged, and the retry gets the answer."""
    schedule = (mode, mode, "ok") if mode != "retry_after_date" else (mode, "ok")
    caplog.set_level(logging.DEBUG)
    with FaultyMessagesAPI(schedule) as api:
        backend = _backend(provider, api.base_url, timeout_s=2.0, max_retries=3, monkeypatch=monkeypatch)
        t0 = time.monotonic()
        answer = backend.complete(_query())
        elapsed = time.monotonic() - t0
    assert answer.failure is None and answer.text, (answer.failure, answer.error)  # retried to the "ok"
    assert answer.retries == len(schedule) - 1
    assert "Traceback" not in caplog.text
    assert elapsed < 1.0 * len(schedule) + 1.0, elapsed  # each wait at most the 1 s cap


def test_parse_retry_after() -> None:
    now = 1_000_000.0
    assert parse_retry_after("2") == 2.0 and parse_retry_after(" 0.5 ") == 0.5
    for bad in (None, "", "-1", "nan", "inf", "-inf", "soon", "Thu, 99 Foo 2020", "1e999"):
        assert parse_retry_after(bad, now) is None, bad
    assert parse_retry_after("Thu, 01 Jan 1970 00:00:00 GMT", now) is None  # in the past
    date = parse_retry_after("Mon, 12 Jan 1970 13:46:50 GMT", now)  # 1,000,010 s after the epoch
    assert date is not None and math.isclose(date, 10.0)
    policy = RetryPolicy(1.0, 3, backoff_s=0.5, max_backoff_s=8.0)
    assert retry_delay("3600", 0, policy) == 8.0
    assert 0.375 <= retry_delay("nan", 0, policy) <= 0.5  # our jittered backoff
    assert retry_delay("1.5", 2, policy) == 1.5
    assert policy.total_s == 1.0 * 4 + 8.0 * 3


def test_abort_ends_a_call_in_flight_at_once(monkeypatch) -> None:
    """The run is over: ``abort`` shuts the call's socket, so the worker thread does not wait out
    the server (here a 30 s drip under a 20 s timeout)."""
    import threading

    with FaultyMessagesAPI(("drip",), drip_s=0.2, drip_max_s=30.0) as api:
        backend = _backend("anthropic", api.base_url, timeout_s=20.0, max_retries=4, monkeypatch=monkeypatch)
        answers = []
        worker = threading.Thread(target=lambda: answers.append(backend.complete(_query())))
        worker.start()
        time.sleep(0.5)
        t0 = time.monotonic()
        backend.abort()
        worker.join(timeout=5.0)
        elapsed = time.monotonic() - t0
    assert not worker.is_alive() and elapsed < 2.0, elapsed
    assert answers[0].failure in (FailureKind.CONNECTION, FailureKind.TIMEOUT), answers[0]
    assert api.served["drip"] == 1  # no retry after an abort
