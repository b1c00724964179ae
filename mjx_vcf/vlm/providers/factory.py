"""Build a provider by name (what the CLI and the trainer's config use).

Names: ``anthropic``, ``openai-compatible``, ``geometric``, ``oracle``, and ``replay`` (serve a
cassette recorded from ``replay_of``). ``record=`` wraps a live backend so that its answers are
appended to the cassette; ``cache_dir=`` puts a disk cache in front (cache outermost, so cache hits
are neither paid nor re-recorded).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from mjx_vcf.config.vlm import PROVIDERS
from mjx_vcf.vlm.core.metrics import VLMMetrics
from mjx_vcf.vlm.core.query import Backend
from mjx_vcf.vlm.providers.anthropic_backend import DEFAULT_MODEL, AnthropicBackend, AnthropicConfig
from mjx_vcf.vlm.providers.local import GeometricProvider, OracleProvider
from mjx_vcf.vlm.providers.openai_backend import OpenAICompatBackend, OpenAICompatConfig
from mjx_vcf.vlm.providers.pricing import CostGuard
from mjx_vcf.vlm.providers.provider import Provider, QueryConfig, VLMProvider
from mjx_vcf.vlm.providers.store import CachedBackend, CassetteBackend


def make_backend(
    name: str,
    model: str | None = None,
    *,
    guard: CostGuard | None = None,
    base_url: str | None = None,
    anthropic: AnthropicConfig | None = None,
    openai: OpenAICompatConfig | None = None,
    http_client: Any = None,
) -> Backend:
    """A live backend: ``anthropic`` or ``openai-compatible``."""
    if name == "anthropic":
        cfg = anthropic or AnthropicConfig()
        cfg = dataclasses.replace(
            cfg, model=model or cfg.model or DEFAULT_MODEL, base_url=base_url or cfg.base_url
        )
        return AnthropicBackend(cfg, http_client=http_client, guard=guard)
    if name == "openai-compatible":
        ocfg = openai or OpenAICompatConfig()
        ocfg = dataclasses.replace(ocfg, model=model or ocfg.model, base_url=base_url or ocfg.base_url)
        return OpenAICompatBackend(ocfg, http_client=http_client, guard=guard)
    raise ValueError(f"{name!r} is not a live VLM backend; valid: anthropic, openai-compatible")


def make_provider(
    name: str,
    model: str | None = None,
    *,
    query: QueryConfig = QueryConfig(),
    metrics: VLMMetrics | None = None,
    cache_dir: str | Path | None = None,
    cassette: str | Path | None = None,
    record: bool = False,
    replay_of: str = "anthropic",
    env_for: Mapping[str, Any] | Callable[[str], Any] | None = None,
    guard: CostGuard | None = None,
    base_url: str | None = None,
    anthropic: AnthropicConfig | None = None,
    openai: OpenAICompatConfig | None = None,
    http_client: Any = None,
) -> Provider:
    """A ready provider. ``replay`` needs ``cassette`` (and ``model``, the recorded one)."""
    if name == "geometric":
        return GeometricProvider(keyframes=query.keyframes, metrics=metrics)
    if name == "oracle":
        return OracleProvider(env_for, metrics=metrics)
    backend: Backend
    if name == "replay":
        if cassette is None or model is None:
            raise ValueError("--provider replay needs --cassette and the recorded --model")
        backend = CassetteBackend(cassette, mode="replay", provider=replay_of, model=model)
    elif name in ("anthropic", "openai-compatible"):
        backend = make_backend(
            name,
            model,
            guard=guard,
            base_url=base_url,
            anthropic=anthropic,
            openai=openai,
            http_client=http_client,
        )
        if record:
            if cassette is None:
                raise ValueError("--record needs --cassette")
            backend = CassetteBackend(cassette, mode="record", inner=backend)
    else:
        raise ValueError(f"unknown provider {name!r}; valid: {', '.join(PROVIDERS)}")
    if cache_dir is not None:
        backend = CachedBackend(backend, cache_dir)
    return VLMProvider(backend, query, metrics=metrics, env_for=env_for)


def _backend_method(provider: Provider, name: str) -> Callable[[], None] | None:
    """The method ``name`` of the first backend behind ``provider`` (through a cache or a
    recording cassette) that has one; None for rule-based and replay providers."""
    backend = getattr(provider, "backend", None)
    while backend is not None:
        method = getattr(backend, name, None)
        if method is not None:
            return method
        backend = getattr(backend, "inner", None)
    return None


def preflight(provider: Provider) -> None:
    """Check the live backend behind ``provider`` with its ``preflight()``, if it has one: raises
    :class:`~mjx_vcf.vlm.core.types.VLMSetupError` for a rejected key or an unknown model.
    Rule-based and replay providers make no call."""
    check = _backend_method(provider, "preflight")
    if check is not None:
        check()


def abort_calls(provider: Provider) -> None:
    """End the live backend's calls in flight now (their sockets shut down; later calls fail at
    once), so that nothing the run no longer needs holds up its exit."""
    abort = _backend_method(provider, "abort")
    if abort is not None:
        abort()
