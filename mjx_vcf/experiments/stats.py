"""The statistics of the experiment reports: mean ± SE over seeds with Student-t intervals, and
Fisher's exact test of two proportions.

Seeds follow the paper (Appendix D): a cell's final success is each seed's last evaluation,
reported as mean ± SE over seeds with SE = s / sqrt(n) and a 95% CI from the t distribution at
n - 1 degrees of freedom. scipy is imported when a test or interval is computed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

CONFIDENCE = 0.95
"""Level of the t intervals."""


# ------------------------------------------------------------------------------------------------
# Over seeds: mean ± SE, Student-t intervals
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SeedStats:
    """Mean ± SE over independent replicates with a t-based confidence interval."""

    n: int
    mean: float
    sd: float
    se: float
    dof: int
    t_crit: float
    ci_low: float
    ci_high: float

    def to_json(self) -> dict[str, Any]:
        return {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in dataclasses.asdict(self).items()
        }

    def fmt(self, digits: int = 2) -> str:
        if self.n == 0:
            return "n/a"
        if math.isnan(self.se):
            return f"{self.mean:.{digits}f} (n={self.n})"
        return f"{self.mean:.{digits}f} ± {self.se:.{digits}f}"

    def fmt_ci(self, digits: int = 2) -> str:
        return "n/a" if math.isnan(self.ci_low) else f"[{self.ci_low:.{digits}f}, {self.ci_high:.{digits}f}]"


def t_interval(mean: float, se: float, dof: int, n: int, sd: float = math.nan) -> SeedStats:
    """The CI mean ± t(1 - (1 - CONFIDENCE) / 2, dof) · se (NaN when dof < 1)."""
    from scipy import stats

    if dof < 1 or math.isnan(se):
        return SeedStats(n, mean, sd, math.nan, dof, math.nan, math.nan, math.nan)
    t = float(stats.t.ppf(0.5 + CONFIDENCE / 2, dof))
    return SeedStats(n, mean, sd, se, dof, t, mean - t * se, mean + t * se)


def seed_stats(values: Sequence[float]) -> SeedStats:
    """Mean ± SE over seeds, 95% CI at n - 1 d.f. (the paper's protocol)."""
    a = np.asarray(values, np.float64)
    n = int(a.size)
    if n == 0:
        return SeedStats(0, math.nan, math.nan, math.nan, 0, math.nan, math.nan, math.nan)
    mean = float(a.mean())
    if n < 2:
        return SeedStats(n, mean, math.nan, math.nan, 0, math.nan, math.nan, math.nan)
    sd = float(a.std(ddof=1))
    return t_interval(mean, sd / math.sqrt(n), n - 1, n, sd)


def average_stats(parts: Sequence[SeedStats]) -> SeedStats:
    """The mean of independent cell means (e.g. a method's three-env average): SE = sqrt(Σ SE²) / k,
    CI at Σ(n - 1) d.f. (a pooled-variance approximation; exact when the SEs are equal)."""
    k = len(parts)
    mean = float(np.mean([p.mean for p in parts]))
    se = math.sqrt(sum(p.se**2 for p in parts)) / k
    return t_interval(mean, se, sum(p.n - 1 for p in parts), sum(p.n for p in parts))


def se_over_seeds(success: np.ndarray) -> np.ndarray:
    """Per-evaluation SE across seeds ([K, S] -> [K]); NaN with a single seed."""
    if success.shape[1] < 2:
        return np.full(success.shape[0], np.nan)
    return success.std(axis=1, ddof=1) / math.sqrt(success.shape[1])


# ------------------------------------------------------------------------------------------------
# Success counts: Fisher's exact test
# ------------------------------------------------------------------------------------------------


def fisher_contrast(a: tuple[int, int], b: tuple[int, int]) -> dict[str, Any]:
    """Two-sided Fisher's exact test of equal collapse proportions, (k_a of n_a) vs (k_b of n_b)."""
    from scipy import stats

    (ka, na), (kb, nb) = a, b
    odds, p = stats.fisher_exact([[ka, na - ka], [kb, nb - kb]], alternative="two-sided")
    return {"a": [ka, na], "b": [kb, nb], "odds_ratio": float(odds), "p_value": float(p)}
