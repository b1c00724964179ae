"""A run's VLM settings (``VLMSettings``) and the provider names, without JAX or provider SDKs.

A leaf: the run config (:mod:`mjx_vcf.config.train`) checks a run's VLM settings here before anything
heavy is imported; :mod:`mjx_vcf.vlm.providers.factory` builds the named providers.
"""

from __future__ import annotations

import dataclasses
import os

from mjx_vcf.errors import raise_problems

PROVIDERS = ("anthropic", "openai-compatible", "geometric", "oracle", "replay")
"""Provider names :func:`mjx_vcf.vlm.providers.factory.make_provider` builds."""


@dataclasses.dataclass(frozen=True)
class VLMSettings:
    provider: str | None = None
    """'anthropic', 'openai-compatible', 'replay' (recorded answers), 'geometric' or 'oracle'
    (offline stand-ins, labelled as such in every log); None: no VLM configured."""
    model: str | None = None
    """Model id (provider default when None)."""
    base_url: str | None = None
    """Endpoint of an openai-compatible server (e.g. http://127.0.0.1:8000/v1)."""
    cassette_dir: str | None = None
    """Recorded answers for provider 'replay'."""
    record_dir: str | None = None
    """Record real answers here (cassettes, API keys scrubbed)."""
    cache_dir: str | None = None
    """Disk cache in front of the provider (hits are free)."""
    per_call_cap_usd: float = 0.05
    """Refuse any call whose estimated cost exceeds this (the paper's cap)."""
    budget_usd: float = 10.0
    """Run budget: once spent, no further calls (training continues on HER)."""
    concurrency: int = 4
    """Host worker threads making calls."""
    min_success: float = 0.05
    """Cold start: calls only once the rolling training success reaches this."""
    keyframes: int = 5
    """Frames per failed episode sent to the VLM."""
    max_pending: int = 16
    """Failed episodes waiting for answers at most (older ones are dropped, counted)."""
    max_per_round: int = 2
    """Failed episodes per seed and round the training program hands to the host."""
    timeout_s: float = 60.0
    """One attempt of a live provider, end to end (connect, send, the whole answer); the call, its
    retries included, has one deadline."""
    max_retries: int = 4
    """Retries of a live provider on 429/5xx/529, connection errors and timeouts (with backoff; each
    wait at most 8 s, whatever the server's retry-after)."""

    def __post_init__(self) -> None:
        raise_problems(self.problems())

    def problems(self) -> list[str]:
        """Every invalid field (invalid VLMSettings cannot be built: they raise these). Whether the
        provider can serve a run is :meth:`provider_problems`."""
        out = []
        if self.per_call_cap_usd <= 0 or self.budget_usd < 0:
            out.append("vlm.per_call_cap_usd must be > 0 and vlm.budget_usd >= 0")
        if self.timeout_s <= 0 or self.max_retries < 0:
            out.append("vlm.timeout_s must be > 0 and vlm.max_retries >= 0")
        if self.concurrency < 1 or self.keyframes < 1 or self.max_pending < 1 or self.max_per_round < 1:
            out.append("vlm.concurrency, vlm.keyframes and vlm.max_pending must be >= 1")
        if not 0.0 <= self.min_success <= 1.0:
            out.append(f"vlm.min_success must be in [0, 1], got {self.min_success}")
        return out

    def provider_problems(self, needed: bool) -> list[str]:
        """What makes the configured provider unusable: an unknown name, and, when the run will
        call it (``needed``), a missing API key or cassette. Nothing when no provider is set."""
        if self.provider is None:
            return []
        if self.provider not in PROVIDERS:
            return [f"vlm.provider {self.provider!r} unknown; valid: {', '.join(PROVIDERS)}"]
        if not needed:
            return []
        if self.provider == "anthropic" and not os.environ.get("ANTHROPIC_API_KEY", "").strip():
            return [
                "vlm.provider 'anthropic' needs an API key: $ANTHROPIC_API_KEY is not set (or use "
                "vlm.provider=openai-compatible, replay or geometric)"
            ]
        if self.provider == "replay" and (self.cassette_dir is None or self.model is None):
            return ["vlm.provider 'replay' needs vlm.cassette_dir and the recorded vlm.model"]
        return []
