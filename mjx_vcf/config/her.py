"""Hindsight relabelling's config (``HERConfig``), without JAX.

A leaf beside :mod:`mjx_vcf.learner.replay.her` (the relabelling itself): the run config and the CLI read
it before JAX is imported.
"""

from __future__ import annotations

import dataclasses

from mjx_vcf.config.fields import field
from mjx_vcf.errors import raise_problems

HER_STRATEGIES = ("future", "final", "none")
UNIMPLEMENTED_STRATEGIES = {
    "episode": "SB3's goal_selection_strategy 'episode' (any achieved goal of the episode)"
}
"""Strategy names other HER implementations accept that this one refuses, each with what it means."""


@dataclasses.dataclass(frozen=True)
class HERConfig:
    strategy: str = field("future", aliases=("goal_selection_strategy",))
    """'future' (goal = an achieved goal later in the same episode), 'final' (the episode's last
    achieved goal) or 'none' (no relabelling). Also spelt goal_selection_strategy, as in
    Stable-Baselines3; SB3's 'episode' (any achieved goal of the episode) is not implemented."""
    k: int = field(4, aliases=("n_sampled_goal",))
    """Hindsight transitions per real one: a sampled transition is relabelled with probability
    k/(k+1) (0.8 for k=4). Also spelt n_sampled_goal: Stable-Baselines3's n_sampled_goal is this k."""

    def __post_init__(self) -> None:
        raise_problems(self.problems())

    def problems(self) -> list[str]:
        """Every invalid field (an invalid HERConfig cannot be built: it raises these). Whether
        k=0 makes sense for a run is the run config's check (``TrainConfig.problems``)."""
        out = []
        if self.strategy in UNIMPLEMENTED_STRATEGIES:
            out.append(
                f"HER strategy {self.strategy!r} is not implemented: "
                f"{UNIMPLEMENTED_STRATEGIES[self.strategy]}; valid: {', '.join(HER_STRATEGIES)}"
            )
        elif self.strategy not in HER_STRATEGIES:
            out.append(f"unknown HER strategy {self.strategy!r}; valid: {', '.join(HER_STRATEGIES)}")
        if self.k < 0:
            out.append(f"HER k must be >= 0, got {self.k}")
        return out

    @property
    def relabel_probability(self) -> float:
        return 0.0 if self.strategy == "none" else 1.0 - 1.0 / (1.0 + self.k)
