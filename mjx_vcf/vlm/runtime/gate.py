"""When to spend a VLM call: only on failed episodes, and only once the policy is warm.

The paper's cold-start advice (§5): calls made while the base policy succeeds on fewer than 5-10%
of episodes are rejected by the verifier ~100% of the time ("signal extinction"), i.e. pure API
cost. :class:`CallGate` tracks the rolling success rate of the episodes the trainer reports and
opens only above ``success_threshold``; it also closes for good when the run budget is spent or
``max_calls`` is reached. Every decision is counted, so the logs say why calls were (not) made.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from collections.abc import Iterable

import numpy as np

from mjx_vcf.vlm.providers.pricing import CostGuard


@dataclasses.dataclass(frozen=True)
class GateConfig:
    """Call-gating policy."""

    success_threshold: float = 0.05
    """Rolling success rate at or above which calls are allowed (paper: 5%)."""
    window: int = 100
    """Episodes in the rolling success window."""
    min_episodes: int = 20
    """Episodes observed before the rate is trusted (the gate stays closed until then)."""
    max_calls: int | None = None
    """Hard cap on allowed calls per run (None: unlimited; the dollar budget still applies)."""
    call_fraction: float = 1.0
    """Fraction of eligible failed episodes forwarded (random subsample, for rate limiting)."""
    seed: int = 0
    """Seed of the subsampling RNG."""


class CallGate:
    """Decides, per finished episode, whether to submit it to the VLM; thread-safe."""

    def __init__(self, config: GateConfig = GateConfig(), guard: CostGuard | None = None) -> None:
        self.config = config
        self.guard = guard
        self._window: collections.deque[bool] = collections.deque(maxlen=config.window)
        self._rng = np.random.default_rng(config.seed)
        self._lock = threading.Lock()
        self.counters: dict[str, int] = collections.Counter()

    def observe(self, successes: bool | Iterable[bool] | np.ndarray) -> None:
        """Feed the outcome of finished episodes (any number, in order)."""
        values = np.atleast_1d(np.asarray(successes, dtype=bool)).tolist()
        with self._lock:
            self._window.extend(values)
            self.counters["observed"] += len(values)

    @property
    def success_rate(self) -> float:
        with self._lock:
            return float(np.mean(self._window)) if self._window else 0.0

    @property
    def warm(self) -> bool:
        """Enough episodes seen and the rolling success rate is at the threshold."""
        with self._lock:
            n = len(self._window)
            rate = float(np.mean(self._window)) if n else 0.0
        return n >= self.config.min_episodes and rate >= self.config.success_threshold

    def should_call(self, success: bool) -> bool:
        """Whether this finished episode should be sent (does not ``observe`` it)."""
        reason = self._reason(bool(success))
        with self._lock:
            self.counters[reason] += 1
            if reason == "allowed":
                self.counters["allowed_total"] += 1
        return reason == "allowed"

    def _reason(self, success: bool) -> str:
        if success:
            return "skipped_success"
        if not self.warm:
            return "skipped_cold_start"
        if self.guard is not None and self.guard.exhausted:
            return "skipped_budget"
        with self._lock:
            if self.config.max_calls is not None and self.counters["allowed_total"] >= self.config.max_calls:
                return "skipped_max_calls"
            if self.config.call_fraction < 1.0 and self._rng.random() >= self.config.call_fraction:
                return "skipped_sampled"
        return "allowed"

    def select(self, successes: Iterable[bool] | np.ndarray) -> np.ndarray:
        """Observe a batch of finished episodes and return the indices to submit."""
        values = np.atleast_1d(np.asarray(successes, dtype=bool))
        self.observe(values)
        return np.asarray([i for i, s in enumerate(values.tolist()) if self.should_call(s)], dtype=np.int64)

    def as_dict(self) -> dict[str, float]:
        with self._lock:
            out = {f"gate/{k}": float(v) for k, v in self.counters.items()}
        out["gate/success_rate"] = self.success_rate
        out["gate/warm"] = float(self.warm)
        return out
