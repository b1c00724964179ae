"""Regenerate tests/fixtures/vlm/cassettes/localise_fixture.jsonl (after editing a prompt file).

    python tests/vlm/regen_fixtures.py

The cassette's one answer is the HAND-WRITTEN ``localise_ok`` fixture, keyed to the synthetic
episode of ``conftest.synthetic_record`` under the current localiser template; it is labelled
``"provenance": "hand_written_fixture"`` and is not a real model output.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
CASSETTE = HERE.parents[0] / "fixtures" / "vlm" / "cassettes" / "localise_fixture.jsonl"
PROVIDER, MODEL = "anthropic", "claude-opus-4-7"


def fixture_entry() -> dict:
    sys.path.insert(0, str(HERE))
    from conftest import load_fixture, synthetic_record  # type: ignore[import-not-found]

    from mjx_vcf.vlm.core.query import RawAnswer
    from mjx_vcf.vlm.providers.provider import QueryConfig, VLMProvider

    class _Unused:
        provider, model = PROVIDER, MODEL

        def complete(self, query):  # pragma: no cover
            return RawAnswer(None)

    query = VLMProvider(_Unused(), QueryConfig(), env_for={}).build_query("LOCALISE", synthetic_record())
    body = load_fixture("localise_ok")["body"]
    return {
        "key": query.fingerprint(PROVIDER, MODEL),
        "provider": PROVIDER,
        "model": MODEL,
        "recorded_at": "2026-12-01T00:00:00+00:00",
        "variant": query.variant,
        "template_hash": query.template_hash,
        "content_hash": query.content_hash,
        "image_hashes": list(query.image_hashes),
        "keyframe_steps": list(query.keyframe_steps),
        "aux_hashes": dict(query.aux_hashes),
        "text": body["content"][0]["text"],
        "stop_reason": body["stop_reason"],
        "usage": body["usage"],
        "cost_usd": 0.0,
        "model_echo": MODEL,
        "request_id": "req_fixture_localise_ok",
        "provenance": "hand_written_fixture",
    }


if __name__ == "__main__":
    CASSETTE.parent.mkdir(parents=True, exist_ok=True)
    CASSETTE.write_text(json.dumps(fixture_entry()) + "\n")
    print(f"wrote {CASSETTE}")
