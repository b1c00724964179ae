"""Answer stores in front of a backend: a disk cache, and record/replay cassettes.

Both key answers by :meth:`Query.fingerprint` (provider, model, template hash, and the hash of
everything the model sees: prompt text, captions, image hashes, schema), so a changed prompt,
frame or model can never be served an old answer. Neither stores credentials: entries hold the
answer text, usage and provenance only, and every line is passed through
:func:`~mjx_vcf.vlm.providers.redact.scrub` before it is written.

* :class:`CachedBackend`: answers that arrived (parseable or not) are kept as one JSON file per
  key; hits cost nothing and are labelled ``served_by="cache"``. Failed calls are not cached.
* :class:`CassetteBackend`: JSON-lines cassettes. ``mode="record"`` passes queries to the inner
  backend and appends each answer with provenance (time, model, template hash, usage); ``"replay"``
  serves recorded answers and fails loudly on a miss (:class:`CassetteMiss`), because a replayed
  test or probe that silently fell back to something else would be measuring the wrong thing.
"""

from __future__ import annotations

import datetime
import json
import os
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from mjx_vcf.vlm.core.query import Backend, Query, RawAnswer
from mjx_vcf.vlm.core.types import FailureKind, Usage
from mjx_vcf.vlm.providers.redact import scrub


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


class CachedBackend:
    """A disk cache in front of any backend, with hit/miss counts."""

    def __init__(self, inner: Backend, directory: str | os.PathLike[str]) -> None:
        self.inner = inner
        self.provider = inner.provider
        self.model = inner.model
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.hits = 0
        self.misses = 0
        self._lock = threading.Lock()

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def complete(self, query: Query) -> RawAnswer:
        key = query.fingerprint(self.provider, self.model)
        path = self._path(key)
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            entry = None
        if entry is not None:
            with self._lock:
                self.hits += 1
            answer = RawAnswer.from_json(entry["answer"])
            return RawAnswer(
                text=answer.text,
                stop_reason=answer.stop_reason,
                usage=answer.usage,
                model=answer.model,
                request_id=answer.request_id,
                served_by="cache",
                provenance=answer.provenance,
            )
        with self._lock:
            self.misses += 1
        answer = self.inner.complete(query)
        if answer.failure is None and answer.text is not None:
            self._write(path, {"key": key, "created": _now(), **_describe(query), "answer": answer.to_json()})
        return answer

    def _write(self, path: Path, entry: Mapping[str, Any]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(scrub(json.dumps(entry)))
        os.replace(tmp, path)

    def as_dict(self) -> dict[str, float]:
        return {"cache_hits": float(self.hits), "cache_misses": float(self.misses)}


def _describe(query: Query) -> dict[str, Any]:
    return {
        "variant": query.variant,
        "template_hash": query.template_hash,
        "content_hash": query.content_hash,
        "image_hashes": list(query.image_hashes),
        "keyframe_steps": list(query.keyframe_steps),
        "aux_hashes": dict(query.aux_hashes),
    }


class CassetteMiss(LookupError):
    """Replay mode was asked a query the cassette does not hold."""


class CassetteBackend:
    """Record or replay answers to a JSON-lines cassette."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        mode: Literal["replay", "record"] = "replay",
        inner: Backend | None = None,
        provider: str | None = None,
        model: str | None = None,
        on_miss: Literal["raise", "fail"] = "raise",
    ):
        """Replay needs ``provider`` and ``model`` (what was recorded); record needs ``inner``.

        ``on_miss="fail"`` turns a miss into a ``cassette_miss`` failure instead of raising.
        """
        if mode == "record" and inner is None:
            raise ValueError("record mode needs the inner backend to record from")
        if mode == "replay" and inner is None and (provider is None or model is None):
            raise ValueError("replay mode needs the recorded provider and model")
        self.path = Path(path)
        self.mode = mode
        self.inner = inner
        self.provider = provider or (inner.provider if inner else "")
        self.model = model or (inner.model if inner else "")
        self.on_miss = on_miss
        self._lock = threading.Lock()
        self.entries: dict[str, dict[str, Any]] = {}
        if self.path.exists():
            for line in self.path.read_text(encoding="utf-8").splitlines():
                if line.strip():
                    e = json.loads(line)
                    self.entries[e["key"]] = e
        self.hits = 0
        self.misses = 0

    def complete(self, query: Query) -> RawAnswer:
        key = query.fingerprint(self.provider, self.model)
        if self.mode == "replay":
            entry = self.entries.get(key)
            if entry is None:
                with self._lock:
                    self.misses += 1
                msg = (
                    f"cassette {self.path} has no answer for {query.variant} query {key[:12]} "
                    f"(provider {self.provider}, model {self.model}, template {query.template_hash[:12]}); "
                    "re-record it with --record"
                )
                if self.on_miss == "raise":
                    raise CassetteMiss(msg)
                return RawAnswer(None, failure=FailureKind.CASSETTE_MISS, error=msg, model=self.model)
            with self._lock:
                self.hits += 1
            return RawAnswer(
                text=entry["text"],
                stop_reason=entry.get("stop_reason"),
                usage=Usage.from_dict(entry.get("usage")),
                model=entry.get("model_echo") or self.model,
                request_id=entry.get("request_id", ""),
                served_by="replay",
                provenance=entry.get("provenance", "api"),
            )
        assert self.inner is not None
        answer = self.inner.complete(query)
        if answer.failure is None and answer.text is not None:
            self._append(key, query, answer)
        return answer

    def _append(self, key: str, query: Query, answer: RawAnswer) -> None:
        entry = {
            "key": key,
            "provider": self.provider,
            "model": self.model,
            "recorded_at": _now(),
            **_describe(query),
            "text": answer.text,
            "stop_reason": answer.stop_reason,
            "usage": answer.usage.as_dict(),
            "cost_usd": answer.cost_usd,
            "model_echo": answer.model,
            "request_id": answer.request_id,
            "provenance": answer.provenance,
        }
        line = scrub(json.dumps(entry))
        with self._lock:
            self.entries[key] = json.loads(line)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("a", encoding="utf-8") as f:
                f.write(line + "\n")
