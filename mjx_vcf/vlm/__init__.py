"""The VLM layer: keyframes, versioned prompts, providers, parsing, caching and cost control.

Host-side library; the trainer talks to it through a few objects (see ``README.md`` here):

* :class:`EpisodeRecord` — a failed episode on the host (arrays + frames or env states);
* :class:`CallGate` — whether to spend a call on it (failed, policy warm, budget left);
* :class:`VLMWorkerPool` — ``submit(record)`` / ``poll()`` on worker threads, never blocking;
* a :class:`Provider` from :func:`make_provider` ("anthropic", "openai-compatible", "geometric",
  "oracle", "replay"), answering ``localise`` / ``propose`` / ``judge`` with :class:`VLMResult`;
* :mod:`mjx_vcf.vlm.geometric` — the same geometric rules as pure JAX, for use on device.
"""

from __future__ import annotations

import importlib
from typing import Any

# Names resolve lazily (PEP 562): importing mjx_vcf.vlm.geometric on a GPU machine, inside the
# training program, must not pull in the provider SDKs (anthropic, httpx).
_EXPORTS: dict[str, str] = {
    "ANTHROPIC_PRICES": "mjx_vcf.vlm.pricing",
    "AnthropicBackend": "mjx_vcf.vlm.anthropic_backend",
    "AnthropicConfig": "mjx_vcf.vlm.anthropic_backend",
    "Backend": "mjx_vcf.vlm.query",
    "CachedBackend": "mjx_vcf.vlm.store",
    "CallGate": "mjx_vcf.vlm.gate",
    "CassetteBackend": "mjx_vcf.vlm.store",
    "CassetteMiss": "mjx_vcf.vlm.store",
    "CostGuard": "mjx_vcf.vlm.pricing",
    "EpisodeJobResult": "mjx_vcf.vlm.worker",
    "EpisodeRecord": "mjx_vcf.vlm.types",
    "FailureKind": "mjx_vcf.vlm.types",
    "GateConfig": "mjx_vcf.vlm.gate",
    "GeometricConfig": "mjx_vcf.vlm.geometric",
    "GeometricProvider": "mjx_vcf.vlm.local",
    "Judgement": "mjx_vcf.vlm.types",
    "KeyframeConfig": "mjx_vcf.vlm.keyframes",
    "KeyframeRenderer": "mjx_vcf.vlm.keyframes",
    "Keyframes": "mjx_vcf.vlm.keyframes",
    "Localisation": "mjx_vcf.vlm.types",
    "MissingAPIKeyError": "mjx_vcf.vlm.anthropic_backend",
    "ModelPrice": "mjx_vcf.vlm.pricing",
    "OpenAICompatBackend": "mjx_vcf.vlm.openai_backend",
    "OpenAICompatConfig": "mjx_vcf.vlm.openai_backend",
    "OracleProvider": "mjx_vcf.vlm.local",
    "PRICE_SOURCE": "mjx_vcf.vlm.pricing",
    "PROVIDERS": "mjx_vcf.vlm.settings",
    "ParsePolicy": "mjx_vcf.vlm.schemas",
    "ParseStatus": "mjx_vcf.vlm.types",
    "PipelineConfig": "mjx_vcf.vlm.worker",
    "PromptLibrary": "mjx_vcf.vlm.prompts",
    "Proposal": "mjx_vcf.vlm.types",
    "Provider": "mjx_vcf.vlm.provider",
    "Query": "mjx_vcf.vlm.query",
    "QueryConfig": "mjx_vcf.vlm.provider",
    "RawAnswer": "mjx_vcf.vlm.query",
    "Usage": "mjx_vcf.vlm.types",
    "VLMMetrics": "mjx_vcf.vlm.metrics",
    "VLMProvider": "mjx_vcf.vlm.provider",
    "VLMResult": "mjx_vcf.vlm.types",
    "VLMWorkerPool": "mjx_vcf.vlm.worker",
    "answer_schema": "mjx_vcf.vlm.schemas",
    "default_library": "mjx_vcf.vlm.prompts",
    "even_steps": "mjx_vcf.vlm.keyframes",
    "geometric_actions": "mjx_vcf.vlm.geometric",
    "geometric_goal": "mjx_vcf.vlm.geometric",
    "geometric_localise": "mjx_vcf.vlm.geometric",
    "make_backend": "mjx_vcf.vlm.factory",
    "make_provider": "mjx_vcf.vlm.factory",
    "parse_answer": "mjx_vcf.vlm.schemas",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


__all__ = sorted(_EXPORTS)
