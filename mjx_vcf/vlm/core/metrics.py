"""Per-run VLM metrics: calls, parse rate, cost, latency, keyframe agreement, teleport-collapse.

* **parse rate**: answers accepted (strictly or after a documented repair) over answers that
  arrived; calls that failed before an answer (budget, transport) are counted separately.
* **keyframe agreement**: the localiser's keyframe against the geometric heuristic's, tolerant by
  +-1 frame (paper §4.3).
* **teleport-collapse rate**: the fraction of corrective positions within 5 cm of the desired
  goal (paper Table 1), over proposals that carry a position.
"""

from __future__ import annotations

import collections
import threading

import numpy as np

from mjx_vcf.vlm.core.types import ANSWER_FAILURES, ParseStatus, VLMResult


class VLMMetrics:
    """Thread-safe accumulator; ``as_dict()`` gives flat scalars for the run logger."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts: collections.Counter[str] = collections.Counter()
        self.cost_usd = 0.0
        self.latencies: list[float] = []
        self.agreements: list[bool] = []
        self.teleports: list[bool] = []

    def record(self, result: VLMResult) -> None:
        """Count one provider result (providers call this themselves when given the metrics)."""
        with self._lock:
            c = self.counts
            c["calls"] += 1
            c[f"calls/{result.provider}/{result.variant}"] += 1
            c[f"served/{result.served_by}"] += 1
            self.cost_usd += result.cost_usd
            if result.served_by == "live" and result.latency_s > 0:
                self.latencies.append(result.latency_s)
            answered = result.parse_status != ParseStatus.NONE or result.failure in ANSWER_FAILURES
            if answered:
                c["answered"] += 1
                if result.ok:
                    c["parsed"] += 1
                    c["parsed_strict"] += int(result.parse_status == ParseStatus.OK)
            if result.failure is not None:
                c[f"failures/{result.failure.value}"] += 1
            for r in result.repairs:
                c[f"repairs/{r}"] += 1
            p = result.proposal
            if p is not None and p.teleport_collapse is not None:
                self.teleports.append(p.teleport_collapse)

    def record_agreement(self, frame: int, heuristic_frame: int, tolerance: int = 1) -> bool:
        """Record whether two localisations agree within ``tolerance`` keyframes."""
        agree = abs(int(frame) - int(heuristic_frame)) <= tolerance
        with self._lock:
            self.agreements.append(agree)
        return agree

    def as_dict(self) -> dict[str, float]:
        with self._lock:
            c = dict(self.counts)
            lat = np.asarray(self.latencies, np.float64)
            out: dict[str, float] = {f"vlm/{k}": float(v) for k, v in c.items()}
            answered = c.get("answered", 0)
            out["vlm/calls"] = float(c.get("calls", 0))
            out["vlm/parse_rate"] = c.get("parsed", 0) / answered if answered else float("nan")
            out["vlm/strict_parse_rate"] = c.get("parsed_strict", 0) / answered if answered else float("nan")
            out["vlm/cost_usd"] = self.cost_usd
            out["vlm/latency_mean_s"] = float(lat.mean()) if lat.size else float("nan")
            out["vlm/latency_p50_s"] = float(np.percentile(lat, 50)) if lat.size else float("nan")
            out["vlm/latency_p95_s"] = float(np.percentile(lat, 95)) if lat.size else float("nan")
            out["vlm/keyframe_agreement"] = (
                float(np.mean(self.agreements)) if self.agreements else float("nan")
            )
            out["vlm/keyframe_agreement_n"] = float(len(self.agreements))
            out["vlm/teleport_collapse_rate"] = (
                float(np.mean(self.teleports)) if self.teleports else float("nan")
            )
            out["vlm/teleport_n"] = float(len(self.teleports))
            out["vlm/cache_hits"] = float(c.get("served/cache", 0))
            return out
