"""One end-to-end deadline per VLM call, enforced on our side of the socket, and the retry loop
both live backends share.

Why not the HTTP client's own timeouts: they bound each socket operation, so a server that sends
one byte a second never trips a 60 s read timeout and a call can last for ever. Here every
connect, read and write of a call is given only what is left of the call's deadline
(:class:`DeadlineBackend`), so an attempt ends ``timeout_s`` after it started, whatever the server
does, and the whole call (all attempts and the waits between them) ends by :attr:`RetryPolicy.total_s`.

Why our own retry loop: the SDK's honours any ``retry-after`` (3600 s is an hour asleep) and cannot
see the call's deadline. :func:`call_with_retries` caps every wait by ``max_backoff_s`` and by the
time left, and reads ``retry-after`` defensively (``-1``, ``nan``, huge, an HTTP-date, garbage).

:meth:`DeadlineBackend.abort` ends every call in flight at once (their sockets are shut down), so a
finished run never waits for a hung server beyond the bound its channel chose.
"""

from __future__ import annotations

import contextlib
import dataclasses
import email.utils
import math
import random
import socket
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Generic, TypeVar

import httpcore2
import httpx2

from mjx_vcf.vlm.core.types import FailureKind

R = TypeVar("R")

RETRYABLE: frozenset[FailureKind] = frozenset(
    {
        FailureKind.TIMEOUT,
        FailureKind.CONNECTION,
        FailureKind.RATE_LIMITED,
        FailureKind.OVERLOADED,
        FailureKind.SERVER_ERROR,
    }
)
"""Failures another attempt may cure (what the SDK retries: 408/409/429/5xx/529, transport)."""

_local = threading.local()


def remaining_s() -> float | None:
    """Seconds left of the current thread's call deadline (None outside a call)."""
    at = getattr(_local, "at", None)
    return None if at is None else at - time.monotonic()


@contextlib.contextmanager
def deadline(at: float) -> Iterator[None]:
    """Run the block under the absolute ``time.monotonic()`` deadline ``at`` (nested: the earlier wins)."""
    previous = getattr(_local, "at", None)
    _local.at = at if previous is None else min(at, previous)
    try:
        yield
    finally:
        _local.at = previous


def _clip(timeout: float | None, error: type[Exception], aborted: threading.Event) -> float | None:
    """``timeout`` cut to what is left of the call; raises ``error`` once nothing is left."""
    if aborted.is_set():
        raise error("VLM call abandoned: the run ended")
    left = remaining_s()
    if left is None:
        return timeout
    if left <= 0:
        raise error("VLM call deadline passed")
    return left if timeout is None else min(timeout, left)


class _DeadlineStream(httpcore2.NetworkStream):
    """A network stream whose every operation is bounded by the call's deadline."""

    def __init__(self, inner: httpcore2.NetworkStream, aborted: threading.Event):
        self._inner = inner
        self._aborted = aborted

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        return self._inner.read(max_bytes, _clip(timeout, httpcore2.ReadTimeout, self._aborted))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._inner.write(buffer, _clip(timeout, httpcore2.WriteTimeout, self._aborted))

    def close(self) -> None:
        self._inner.close()

    def start_tls(self, ssl_context: Any, server_hostname: str | None = None, timeout: float | None = None):
        clipped = _clip(timeout, httpcore2.ConnectTimeout, self._aborted)
        return _DeadlineStream(self._inner.start_tls(ssl_context, server_hostname, clipped), self._aborted)

    def get_extra_info(self, info: str) -> Any:
        return self._inner.get_extra_info(info)

    def shutdown(self) -> None:
        """Wake a blocked read or write at once (from another thread)."""
        sock = self._inner.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)


class DeadlineBackend(httpcore2.NetworkBackend):
    """httpcore's sync network backend with every socket operation bounded by the call deadline."""

    def __init__(self) -> None:
        self._inner = httpcore2.SyncBackend()
        self._aborted = threading.Event()
        self._streams: weakref.WeakSet[_DeadlineStream] = weakref.WeakSet()

    def connect_tcp(
        self,
        host: str,
        port: int,
        timeout: float | None = None,
        local_address: str | None = None,
        socket_options: Iterable[Any] | None = None,
    ) -> httpcore2.NetworkStream:
        clipped = _clip(timeout, httpcore2.ConnectTimeout, self._aborted)
        stream = _DeadlineStream(
            self._inner.connect_tcp(host, port, clipped, local_address, socket_options), self._aborted
        )
        self._streams.add(stream)
        return stream

    def connect_unix_socket(
        self, path: str, timeout: float | None = None, socket_options: Iterable[Any] | None = None
    ) -> httpcore2.NetworkStream:
        clipped = _clip(timeout, httpcore2.ConnectTimeout, self._aborted)
        stream = _DeadlineStream(
            self._inner.connect_unix_socket(path, clipped, socket_options), self._aborted
        )
        self._streams.add(stream)
        return stream

    def sleep(self, seconds: float) -> None:
        self._inner.sleep(seconds)

    def abort(self) -> None:
        """End every call in flight now and refuse new ones (the run is over)."""
        self._aborted.set()
        for stream in list(self._streams):
            stream.shutdown()

    @property
    def aborted(self) -> bool:
        return self._aborted.is_set()


def deadline_client(timeout_s: float) -> tuple[httpx2.Client, DeadlineBackend]:
    """An ``httpx2.Client`` whose connections run on a :class:`DeadlineBackend`, and that backend."""
    backend = DeadlineBackend()
    transport = httpx2.HTTPTransport()
    # httpx builds its connection pool without a way to choose the network backend: swap it.
    transport._pool = httpcore2.ConnectionPool(network_backend=backend)
    return httpx2.Client(transport=transport, timeout=timeout_s), backend


@dataclasses.dataclass(frozen=True)
class RetryPolicy:
    """How long one call may take, end to end."""

    timeout_s: float
    """One attempt: connect, send and the whole answer."""
    max_retries: int
    """Attempts after the first, on a :data:`RETRYABLE` failure."""
    backoff_s: float = 0.5
    """First wait between attempts; doubles per retry."""
    max_backoff_s: float = 8.0
    """The longest wait between attempts, whatever ``retry-after`` asks for."""

    @property
    def total_s(self) -> float:
        """The call's deadline: every attempt at its timeout, every wait at its ceiling."""
        return self.timeout_s * (self.max_retries + 1) + self.max_backoff_s * self.max_retries


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """``retry-after`` in seconds: a number or an HTTP-date; None for absent, negative, non-finite
    or unreadable values (the caller then backs off on its own schedule)."""
    if value is None:
        return None
    text = str(value).strip()
    try:
        seconds = float(text)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(text)
        except (TypeError, ValueError, IndexError, OverflowError):
            return None
        if when is None or when.tzinfo is None:
            return None
        seconds = when.timestamp() - (time.time() if now is None else now)
    if not math.isfinite(seconds) or seconds < 0:
        return None
    return seconds


def retry_delay(retry_after: str | None, attempt: int, policy: RetryPolicy) -> float:
    """The wait before attempt ``attempt + 1``: the server's ``retry-after`` if readable, else
    jittered exponential backoff; never more than ``policy.max_backoff_s``."""
    asked = parse_retry_after(retry_after)
    if asked is None:
        asked = policy.backoff_s * 2 ** min(attempt, 30) * (1 - 0.25 * random.random())
    return min(asked, policy.max_backoff_s)


@dataclasses.dataclass(frozen=True)
class Failed:
    """One attempt's failure: its kind, a scrubbed message, and the server's ``retry-after``."""

    kind: FailureKind
    error: str
    retry_after: str | None = None


@dataclasses.dataclass(frozen=True)
class Outcome(Generic[R]):
    """What :func:`call_with_retries` ended with, and how many retries it took."""

    result: R | Failed
    retries: int


def call_with_retries(
    attempt: Callable[[], R | Failed],
    policy: RetryPolicy,
    sleep: Callable[[float], None] = time.sleep,
    aborted: Callable[[], bool] = lambda: False,
) -> Outcome[R]:
    """Run ``attempt`` until it succeeds, fails for good, or the call's deadline would pass.

    Each attempt runs under ``min(its own timeout_s, the call's deadline)``; a retry is made only
    if its wait leaves time for it, so the call returns by ``policy.total_s``."""
    total = time.monotonic() + policy.total_s
    n = 0
    while True:
        with deadline(min(total, time.monotonic() + policy.timeout_s)):
            result = attempt()
        if not isinstance(result, Failed) or result.kind not in RETRYABLE or n >= policy.max_retries:
            return Outcome(result, n)
        wait = retry_delay(result.retry_after, n, policy)
        if aborted() or time.monotonic() + wait >= total:
            return Outcome(result, n)
        sleep(wait)
        n += 1
