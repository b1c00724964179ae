"""Hindsight relabelling's config (``HERConfig``), without JAX.

A leaf beside :mod:`mjx_vcf.learner.replay.her` (the relabelling itself): the run config and the CLI read
it before JAX is imported.
"""

from __future__ import annotations

import dataclasses

from mjx_vcf.errors import raise_problems

HER_STRATEGIES = ("future", "final", "none")


@dataclasses.dataclass(frozen=True)
class HERConfig:
    strategy: str = "future"
    """'future' (goal = an achieved goal later in the same episode), 'final' (the episode's last
    achieved goal) or 'none' (no relabelling)."""
    k: int = 4
    """Hindsight transitions per real one: a sampled transition is relabelled with probability
    1 - 1/(1+k) (0.8 for k=4)."""

    def __post_init__(self) -> None:
        raise_problems(self.problems())

    def problems(self) -> list[str]:
        """Every invalid field (an invalid HERConfig cannot be built: it raises these). Whether
        k=0 makes sense for a run is the run config's check (``TrainConfig.problems``)."""
        out = []
        if self.strategy not in HER_STRATEGIES:
            out.append(f"unknown HER strategy {self.strategy!r}; valid: {', '.join(HER_STRATEGIES)}")
        if self.k < 0:
            out.append(f"HER k must be >= 0, got {self.k}")
        return out

    @property
    def relabel_probability(self) -> float:
        return 0.0 if self.strategy == "none" else 1.0 - 1.0 / (1.0 + self.k)
