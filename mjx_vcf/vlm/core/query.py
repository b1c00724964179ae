"""Queries to language-model backends and their raw answers.

A :class:`Query` is one fully rendered request (prompt text, frame captions, PNG keyframes, answer
schema): everything a backend sends and everything a cache or cassette key depends on. A
:class:`RawAnswer` is what came back (text or a typed failure, usage, cost, latency), before
parsing. Keeping the two apart lets the disk cache and the record/replay cassettes sit between
the provider logic and any backend, and lets the Message Batches path reuse the exact requests.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from mjx_vcf.vlm.core.types import FailureKind, Usage


def _sha(*parts: str) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode("utf-8"))
        h.update(b"\x00")
    return h.hexdigest()


@dataclasses.dataclass(frozen=True, eq=False)
class Query:
    """One rendered request for one episode."""

    variant: str
    """Template name (LOCALISE, ACTION, ACHIEVED_GOAL, NARRATIVE, ALL, JUDGE)."""
    template_hash: str
    """sha256 of the template file."""
    prompt: str
    """Rendered template text."""
    captions: tuple[str, ...]
    """Caption text placed before each image."""
    images: tuple[bytes, ...]
    """PNG keyframes, in order."""
    image_hashes: tuple[str, ...]
    """sha256 of each PNG."""
    image_size: tuple[int, int]
    """(width, height) of every image."""
    keyframe_steps: tuple[int, ...]
    """Env step of each image (frame index -> timestep)."""
    schema: Mapping[str, Any]
    """The answer's JSON schema (full, with bounds; backends adapt it to their API)."""
    max_output_tokens: int
    """Output cap asked for (the cost guard may shrink it)."""
    min_output_tokens: int
    """The guard never shrinks the cap below this (a complete answer needs about this many)."""
    episode_id: int
    slot: int
    aux_hashes: Mapping[str, str] = dataclasses.field(default_factory=dict)
    """Versions of the other prompt files used (caption template, task descriptions)."""

    @property
    def K(self) -> int:
        return len(self.images)

    @property
    def content_hash(self) -> str:
        """sha256 over everything the model sees (text, captions, image hashes, schema)."""
        return _sha(
            self.prompt,
            json.dumps(self.captions),
            json.dumps(self.image_hashes),
            json.dumps(self.schema, sort_keys=True),
        )

    def fingerprint(self, provider: str, model: str) -> str:
        """Cache / cassette key: provider, model, template version and content."""
        return _sha(provider, model, self.variant, self.template_hash, self.content_hash)


@dataclasses.dataclass(frozen=True)
class RawAnswer:
    """A backend's unparsed reply (or why there is none)."""

    text: str | None
    """The answer text (structured-output JSON, or a tool call's input re-serialised)."""
    stop_reason: str | None = None
    """API stop reason normalised to Anthropic's names (end_turn, max_tokens, refusal, ...)."""
    failure: FailureKind | None = None
    """Set when no answer arrived (transport, budget, cap)."""
    error: str = ""
    usage: Usage = Usage()
    cost_usd: float = 0.0
    """What this call cost (0 for cache/replay hits and local servers)."""
    latency_s: float = 0.0
    retries: int = 0
    model: str = ""
    """The model id the API reports."""
    request_id: str = ""
    served_by: str = "live"
    """live, cache or replay."""
    provenance: str = "api"
    """api for real API answers; hand_written_fixture for test fixtures; etc."""
    downsized: bool = False
    """The cost guard shrank max_tokens to fit the per-call cap."""

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["usage"] = self.usage.as_dict()
        d["failure"] = None if self.failure is None else self.failure.value
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> RawAnswer:
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["usage"] = Usage.from_dict(d.get("usage"))
        kw["failure"] = None if d.get("failure") is None else FailureKind(d["failure"])
        return cls(**kw)


@runtime_checkable
class Backend(Protocol):
    """Something that answers rendered queries: an API client, a cache, a cassette.

    ``complete`` never raises for model or transport problems; it returns a :class:`RawAnswer`
    with ``failure`` set. (The one deliberate exception: a replay cassette miss in strict mode.)
    """

    provider: str
    model: str

    def complete(self, query: Query) -> RawAnswer: ...
