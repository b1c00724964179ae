"""Dollar cost of VLM calls: a price table, pre-call estimates, a per-call cap and a run budget.

Prices (USD per million tokens) are Anthropic's list prices as shown on
https://platform.claude.com/docs/en/about-claude/pricing and the per-model overview pages
(read from a documentation snapshot when this table was written, late 2026; not fetched live).
They change: override any entry with ``AnthropicConfig.prices`` or a JSON file passed to
:func:`load_price_table` (``{"model-id": {"input_per_mtok": .., "output_per_mtok": ..}}``). Models
missing from the table cannot be cost-capped, so the Anthropic provider refuses to start with
one unless a price is supplied.

The paper capped every call at $0.05 (§4). The cap is enforced *before* the call on a
conservative estimate (every input token counted at the uncached rate, output at ``max_tokens``);
if the estimate is over the cap, ``max_tokens`` is shrunk to fit (never below the template's
minimum) or the call is refused. The real cost from the API's ``usage`` is checked afterwards and
over-cap calls are counted. The run budget stops further paid calls once spent; it never stops
training, callers simply receive ``budget_exhausted`` failures.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mjx_vcf.vlm.core.types import FailureKind, Usage

PRICE_SOURCE = (
    "Anthropic list prices, platform.claude.com/docs/en/about-claude/pricing and model overview pages "
    "(documentation snapshot, late 2026); configurable via AnthropicConfig.prices / load_price_table()"
)

BATCH_DISCOUNT = 0.5
"""Message Batches API: 50% off input and output (same pricing page)."""


@dataclasses.dataclass(frozen=True)
class ModelPrice:
    """One model's list prices, USD per million tokens."""

    input_per_mtok: float
    """Base (uncached) input tokens."""
    output_per_mtok: float
    """Output tokens (thinking included)."""
    cache_write_per_mtok: float | None = None
    """5-minute prompt-cache writes (default: 1.25 x input)."""
    cache_read_per_mtok: float | None = None
    """Prompt-cache hits (default: 0.1 x input)."""

    def cost(self, usage: Usage, batch: bool = False) -> float:
        """USD for one call's reported usage."""
        write = (
            self.cache_write_per_mtok if self.cache_write_per_mtok is not None else 1.25 * self.input_per_mtok
        )
        read = self.cache_read_per_mtok if self.cache_read_per_mtok is not None else 0.1 * self.input_per_mtok
        usd = (
            usage.input_tokens * self.input_per_mtok
            + usage.output_tokens * self.output_per_mtok
            + usage.cache_creation_input_tokens * write
            + usage.cache_read_input_tokens * read
        ) / 1e6
        return usd * (BATCH_DISCOUNT if batch else 1.0)

    def estimate(self, input_tokens: int, max_output_tokens: int, batch: bool = False) -> float:
        """Worst-case USD: all input uncached, output at its cap."""
        return self.cost(Usage(input_tokens=input_tokens, output_tokens=max_output_tokens), batch)


def _p(i: float, o: float, w: float, r: float) -> ModelPrice:
    return ModelPrice(i, o, w, r)


ANTHROPIC_PRICES: dict[str, ModelPrice] = {
    # model id (prefix; dated ids such as claude-haiku-4-5-20251001 match their family)
    "claude-fable-5-1": _p(10.0, 50.0, 12.5, 0.25),
    "claude-fable-5": _p(10.0, 50.0, 12.5, 1.0),
    "claude-mythos-5-1": _p(10.0, 50.0, 12.5, 0.25),
    "claude-mythos-5": _p(10.0, 50.0, 12.5, 1.0),
    "claude-opus-5-5": _p(4.0, 20.0, 5.0, 0.20),
    "claude-opus-5": _p(5.0, 25.0, 6.25, 0.50),
    "claude-opus-4-8": _p(5.0, 25.0, 6.25, 0.50),
    "claude-opus-4-7": _p(5.0, 25.0, 6.25, 0.50),
    "claude-opus-4-6": _p(5.0, 25.0, 6.25, 0.50),
    "claude-opus-4-5": _p(5.0, 25.0, 6.25, 0.50),
    "claude-opus-4-1": _p(15.0, 75.0, 18.75, 1.50),
    "claude-opus-4": _p(15.0, 75.0, 18.75, 1.50),
    "claude-sonnet-5-5": _p(2.0, 10.0, 2.5, 0.10),
    "claude-sonnet-5": _p(2.0, 10.0, 2.5, 0.20),
    "claude-sonnet-4-6": _p(3.0, 15.0, 3.75, 0.30),
    "claude-sonnet-4-5": _p(3.0, 15.0, 3.75, 0.30),
    "claude-sonnet-4": _p(3.0, 15.0, 3.75, 0.30),
    "claude-haiku-5-5": _p(0.10, 0.50, 0.125, 0.01),  # prompts <= 100k tokens (ours are ~1k)
    "claude-haiku-4-5": _p(1.0, 5.0, 1.25, 0.10),
}
"""Default Anthropic price table (see :data:`PRICE_SOURCE`)."""


def lookup_price(model: str, table: Mapping[str, ModelPrice]) -> ModelPrice | None:
    """The entry whose id is the longest prefix of ``model`` ending at a ``-`` boundary."""
    best: str | None = None
    for key in table:
        if (model == key or model.startswith(key + "-")) and (best is None or len(key) > len(best)):
            best = key
    return None if best is None else table[best]


def load_price_table(
    path: str | Path, base: Mapping[str, ModelPrice] = ANTHROPIC_PRICES
) -> dict[str, ModelPrice]:
    """``base`` updated from a JSON file of ``{model: {input_per_mtok, output_per_mtok, ...}}``."""
    raw: dict[str, Any] = json.loads(Path(path).read_text())
    table = dict(base)
    table.update({k: ModelPrice(**v) for k, v in raw.items()})
    return table


IMAGE_PIXELS_PER_TOKEN = 750.0
"""Anthropic's documented vision cost: tokens ~= width * height / 750 per image."""
CHARS_PER_TOKEN = 3.0
"""Conservative text density (English prose runs ~3.5-4 characters per token)."""
REQUEST_OVERHEAD_TOKENS = 400
"""Allowance for message framing and the structured-output / tool system prompt."""


def estimate_input_tokens(text_chars: int, image_sizes: list[tuple[int, int]], schema_chars: int) -> int:
    """A deliberately high estimate of a request's input tokens (no network round trip)."""
    images = sum(math.ceil(w * h / IMAGE_PIXELS_PER_TOKEN) for w, h in image_sizes)
    return int(math.ceil((text_chars + schema_chars) / CHARS_PER_TOKEN) + images + REQUEST_OVERHEAD_TOKENS)


@dataclasses.dataclass(frozen=True)
class Reservation:
    """Budget held for one in-flight call."""

    estimate_usd: float
    max_output_tokens: int
    """The (possibly shrunk) output cap the call must use."""
    downsized: bool


class CostGuard:
    """Thread-safe per-call cap and run budget, shared by every paid backend of a run."""

    def __init__(self, per_call_cap_usd: float | None = 0.05, run_budget_usd: float | None = None) -> None:
        self.per_call_cap_usd = per_call_cap_usd
        self.run_budget_usd = run_budget_usd
        self._lock = threading.Lock()
        self.spent_usd = 0.0
        self.reserved_usd = 0.0
        self.calls = 0
        self.refused_cap = 0
        self.refused_budget = 0
        self.downsized = 0
        self.over_cap_after = 0

    @property
    def exhausted(self) -> bool:
        """No budget left for even a minimal call (the gate stops asking)."""
        with self._lock:
            return self.run_budget_usd is not None and self.spent_usd >= self.run_budget_usd

    def reserve(
        self,
        price: ModelPrice,
        input_tokens: int,
        max_output_tokens: int,
        min_output_tokens: int,
        batch: bool = False,
    ) -> Reservation | tuple[FailureKind, str]:
        """Hold the estimated cost of a call, shrinking its output cap to fit; or say why not."""
        out = max_output_tokens
        est = price.estimate(input_tokens, out, batch)
        cap = self.per_call_cap_usd
        downsized = False
        if cap is not None and est > cap:
            per_out = price.output_per_mtok * (BATCH_DISCOUNT if batch else 1.0) / 1e6
            fit = int((cap - price.estimate(input_tokens, 0, batch)) / per_out) if per_out > 0 else out
            if fit < min_output_tokens:
                with self._lock:
                    self.refused_cap += 1
                return FailureKind.COST_CAP, (
                    f"estimated ${est:.4f} > cap ${cap:.4f} and {fit} output tokens < minimum {min_output_tokens}"
                )
            out, est, downsized = fit, price.estimate(input_tokens, fit, batch), True
        with self._lock:
            budget = self.run_budget_usd
            if budget is not None and self.spent_usd + self.reserved_usd + est > budget:
                self.refused_budget += 1
                return FailureKind.BUDGET_EXHAUSTED, (
                    f"run budget ${budget:.2f}: spent ${self.spent_usd:.4f}, in flight ${self.reserved_usd:.4f}, "
                    f"this call ~${est:.4f}"
                )
            self.reserved_usd += est
            self.downsized += int(downsized)
        return Reservation(est, out, downsized)

    def settle(self, reservation: Reservation, actual_usd: float) -> bool:
        """Release the hold and book the real cost; returns whether the call overshot the cap."""
        with self._lock:
            self.reserved_usd = max(0.0, self.reserved_usd - reservation.estimate_usd)
            self.spent_usd += actual_usd
            self.calls += 1
            over = self.per_call_cap_usd is not None and actual_usd > self.per_call_cap_usd
            self.over_cap_after += int(over)
            return over

    def as_dict(self) -> dict[str, float]:
        with self._lock:
            return {
                "spent_usd": self.spent_usd,
                "reserved_usd": self.reserved_usd,
                "paid_calls": float(self.calls),
                "refused_cost_cap": float(self.refused_cap),
                "refused_budget": float(self.refused_budget),
                "downsized": float(self.downsized),
                "over_cap_after": float(self.over_cap_after),
            }
