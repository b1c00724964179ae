"""Keep credentials out of logs, error messages, caches and cassettes.

Backends register the secrets they hold (API keys) at construction; :func:`scrub` replaces every
registered value, and anything shaped like an Anthropic/OpenAI key, before text is logged or
written to disk. :class:`RedactingFilter` applies the same to log records (installed on the
``mjx_vcf.vlm`` logger, and attachable to any other handler).
"""

from __future__ import annotations

import logging
import re
import threading

REDACTED = "[REDACTED]"

_KEY_PATTERNS = re.compile(
    r"(sk-ant-[A-Za-z0-9_\-]{8,}|sk-[A-Za-z0-9_\-]{20,}|Bearer\s+[A-Za-z0-9_\-\.]{8,})"
)
_secrets: set[str] = set()
_lock = threading.Lock()


def register_secret(value: str | None) -> None:
    """Remember a secret so that :func:`scrub` removes it (values shorter than 6 are ignored)."""
    if value and len(value) >= 6:
        with _lock:
            _secrets.add(value)


def scrub(text: str) -> str:
    """``text`` with every registered secret and key-shaped token replaced by ``[REDACTED]``."""
    with _lock:
        secrets = sorted(_secrets, key=len, reverse=True)
    for s in secrets:
        if s in text:
            text = text.replace(s, REDACTED)
    return _KEY_PATTERNS.sub(REDACTED, text)


class RedactingFilter(logging.Filter):
    """A logging filter that scrubs the formatted message (and drops the args it consumed)."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:
            return True
        record.msg, record.args = scrub(msg), None
        return True


logger = logging.getLogger("mjx_vcf.vlm")
logger.addFilter(RedactingFilter())
