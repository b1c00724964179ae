"""The statistics of the experiment reports, in one place: mean ± SE over seeds with Student-t
intervals (the grid report), and the binomial and paired tests of the parity suite.

Seeds follow the paper (Appendix D): a cell's final success is each seed's last evaluation
(``eval_episodes`` fresh episodes, 20 by default), reported as mean ± SE over seeds with
SE = s / sqrt(n) and a 95% CI from the t distribution at n - 1 degrees of freedom. Success counts
get Wilson score intervals, Fisher's exact test (independent samples) and McNemar's exact test
(paired samples). scipy is imported when a test or interval is computed.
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
    dof: float
    """Degrees of freedom of the interval: n - 1 for one cell, Welch-Satterthwaite for a difference."""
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


def t_interval(mean: float, se: float, dof: float, n: int, sd: float = math.nan) -> SeedStats:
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


NO_SPREAD = 1e-9
"""An SE below this is rounding noise of equal seeds (success rates are multiples of 1/episodes)."""


def difference_stats(a: Sequence[float], b: Sequence[float]) -> SeedStats:
    """Mean of ``a`` minus mean of ``b`` over independent seeds (two methods' cells): Welch's
    SE = sqrt(s_a²/n_a + s_b²/n_b) and a 95% t CI at the Welch-Satterthwaite d.f. (``n`` is
    n_a + n_b). Two cells whose seeds all agree have SE 0: no interval (a t CI needs a spread)."""
    sa, sb = seed_stats(a), seed_stats(b)
    n, mean = sa.n + sb.n, sa.mean - sb.mean
    if sa.n < 2 or sb.n < 2:
        return SeedStats(n, mean, math.nan, math.nan, 0, math.nan, math.nan, math.nan)
    va, vb = sa.se**2, sb.se**2
    se = math.sqrt(va + vb)
    if se < NO_SPREAD:
        return SeedStats(n, mean, 0.0, 0.0, n - 2, math.nan, math.nan, math.nan)
    dof = (va + vb) ** 2 / (va**2 / (sa.n - 1) + vb**2 / (sb.n - 1))
    return t_interval(mean, se, dof, n)


def average_differences(parts: Sequence[SeedStats]) -> SeedStats:
    """The mean of independent differences (a method's difference from a baseline averaged over
    envs): SE = sqrt(Σ SE²) / k, d.f. by Satterthwaite's rule for a sum, (Σ SE²)² / Σ (SE⁴ / d.f.)."""
    k = len(parts)
    mean = float(np.mean([p.mean for p in parts]))
    n = sum(p.n for p in parts)
    if any(math.isnan(p.se) for p in parts):
        return SeedStats(n, mean, math.nan, math.nan, 0, math.nan, math.nan, math.nan)
    var = sum(p.se**2 for p in parts)
    if math.sqrt(var) < NO_SPREAD:
        return SeedStats(n, mean, 0.0, 0.0, sum(p.dof for p in parts), math.nan, math.nan, math.nan)
    dof = var**2 / sum(p.se**4 / p.dof for p in parts if p.se >= NO_SPREAD)
    return t_interval(mean, math.sqrt(var) / k, dof, n)


def difference_statement(d: SeedStats, what: str = "") -> str:
    """Plain words for a difference's 95% CI: which side of 0 it lies on, or that it contains 0."""
    if d.n == 0 or math.isnan(d.mean):
        return "no difference computed"
    word = "higher" if d.mean > 0 else "lower"
    if math.isnan(d.ci_low):
        return f"{what}{word} by {abs(d.mean):.2f}; no CI (fewer than 2 seeds in a cell, or no spread over seeds)"
    if d.ci_low > 0 or d.ci_high < 0:
        return f"{what}{word} by {abs(d.mean):.2f}: the 95% CI {d.fmt_ci()} excludes 0"
    return f"no detectable difference: the 95% CI {d.fmt_ci()} contains 0"


def se_over_seeds(success: np.ndarray) -> np.ndarray:
    """Per-evaluation SE across seeds ([K, S] -> [K]); NaN with a single seed."""
    if success.shape[1] < 2:
        return np.full(success.shape[0], np.nan)
    return success.std(axis=1, ddof=1) / math.sqrt(success.shape[1])


# ------------------------------------------------------------------------------------------------
# Success counts: Wilson intervals, Fisher's and McNemar's exact tests
# ------------------------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95% interval of a binomial proportion (sane at 0 and n successes)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float]:
    """Two-sided Fisher exact test of equal proportions, k1 of n1 vs k2 of n2: (odds ratio, p)."""
    from scipy import stats

    odds, p = stats.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]], alternative="two-sided")
    return float(odds), float(p)


def fisher_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact test of equal success proportions: its p-value."""
    return fisher_exact(k1, n1, k2, n2)[1]


def fisher_contrast(a: tuple[int, int], b: tuple[int, int]) -> dict[str, Any]:
    """Two-sided Fisher's exact test of equal collapse proportions, (k_a of n_a) vs (k_b of n_b)."""
    (ka, na), (kb, nb) = a, b
    odds, p = fisher_exact(ka, na, kb, nb)
    return {"a": [ka, na], "b": [kb, nb], "odds_ratio": odds, "p_value": p}


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Exact McNemar test on the discordant pairs of a paired comparison."""
    from scipy import stats

    n = only_a + only_b
    return 1.0 if n == 0 else float(stats.binomtest(only_a, n, 0.5).pvalue)


# ------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------


def summarize(err: np.ndarray) -> dict[str, float]:
    """Median / 95th percentile / max of an error array and the mean of its last step."""
    return {
        "median": float(np.median(err)),
        "p95": float(np.percentile(err, 95)),
        "max": float(np.max(err)),
        "final_mean": float(np.mean(err[:, -1])),
    }
