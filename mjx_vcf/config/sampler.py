"""The replay sampler's config (``SamplerConfig``) and each method's sampler, without JAX.

A leaf: the run config (:mod:`mjx_vcf.config.train`), the CLI and the sampler code itself
(:mod:`mjx_vcf.learner.replay.sampling`, :mod:`mjx_vcf.learner.replay.per`) all read it, so a config can be built
and checked before JAX is imported. ``SamplerConfig.kind``:

* ``uniform``: uniform over stored transitions, weights 1.
* ``per``: proportional PER (Schaul et al., 2016) over stored transitions.
* ``semantic``: Semantic PER (paper eq. 1): PER priority times a window boost around the
  episode's localised failure step; ``is_correction`` picks the paper's under-correction or the
  full correction.
* ``vlm-rb``: the additive VLM-RB mixture baseline (Sharony et al.): TD priorities mixed with an
  episode-score distribution, corrected for the TD part only.
"""

from __future__ import annotations

import dataclasses

from mjx_vcf.errors import raise_problems

SAMPLER_KINDS = ("uniform", "per", "semantic", "vlm-rb")
IS_CORRECTIONS = ("under", "full")


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    kind: str = "uniform"
    """'uniform' (no priorities), 'per', 'semantic' or 'vlm-rb' (see the module docstring)."""

    alpha: float = 0.6
    """PER exponent: base priority p_i = (|delta_i| + eps)^alpha (0 gives uniform over stored)."""
    eps: float = 1e-6
    """Added to |delta| so no stored transition ever has zero priority (it would never be
    sampled again, and its IS weight would be undefined)."""
    initial_priority: float = 1.0
    """Base priority of the very first insertions, before any TD error is seen. New episodes
    enter at the running maximum of base priorities, which starts here."""
    beta0: float = 0.4
    """IS exponent at env step 0."""
    beta_end: float = 1.0
    """IS exponent after annealing (1 = full correction of the PER shift)."""
    beta_steps: int = 500_000
    """Env steps over which beta goes linearly from beta0 to beta_end."""

    window: int = 5
    """Semantic PER half-width W: the 2W+1 steps around t_fail (clipped to the episode, not
    shifted, so fewer are boosted near its ends) get the boost. Needs 2W+1 <= horizon."""
    w_max: float = 10.0
    """Semantic PER boost cap: w_sem = w_max inside the window, 1 elsewhere (>= 1; 1 = plain PER)."""
    is_correction: str = "under"
    """Semantic PER IS weight: 'under' (the paper's choice: the standard PER weight from the base
    priorities, ignoring the boost) or 'full' ((N mu_Sem)^-beta, unbiased as beta -> 1)."""

    vlm_mix: float = 0.5
    """VLM-RB: final weight lambda in [0, 1] of the VLM-score distribution in the sampling mixture
    P = (1 - lambda) P_TD + lambda P_VLM."""
    vlm_mix_steps: int = 500_000
    """VLM-RB: env steps over which lambda warms linearly from 0 to ``vlm_mix`` (0: at once)."""
    vlm_floor: float = 1e-2
    """VLM-RB: added to every stored episode's score (scores clipped at 0) before it becomes
    sampling mass, so episodes with no score yet are not excluded from the VLM channel (with no
    scores at all it is uniform over stored transitions)."""

    def __post_init__(self) -> None:
        raise_problems(self.problems())

    def problems(self) -> list[str]:
        """Every invalid field (an invalid SamplerConfig cannot be built: it raises these)."""
        checks = (
            (self.kind in SAMPLER_KINDS, f"unknown sampler {self.kind!r}; valid: {', '.join(SAMPLER_KINDS)}"),
            (self.alpha >= 0, f"alpha must be >= 0, got {self.alpha}"),
            (self.eps > 0, f"eps must be > 0 (zero-priority slots are never resampled), got {self.eps}"),
            (self.initial_priority > 0, f"initial_priority must be > 0, got {self.initial_priority}"),
            (0 <= self.beta0 <= 1, f"beta0 must be in [0, 1], got {self.beta0}"),
            (0 <= self.beta_end <= 1, f"beta_end must be in [0, 1], got {self.beta_end}"),
            (self.beta_steps > 0, f"beta_steps must be > 0, got {self.beta_steps}"),
            (self.window >= 0, f"window (W) must be >= 0, got {self.window}"),
            (self.w_max >= 1, f"w_max must be >= 1 (a boost, not a penalty), got {self.w_max}"),
            (
                self.is_correction in IS_CORRECTIONS,
                f"is_correction must be one of {IS_CORRECTIONS}, got {self.is_correction!r}",
            ),
            (
                self.is_correction == "under" or self.kind == "semantic",
                f"is_correction='full' only exists for kind 'semantic' (got kind {self.kind!r}); "
                "PER's standard weight is already full, and VLM-RB by design corrects the TD part only",
            ),
            (0 <= self.vlm_mix <= 1, f"vlm_mix (lambda) must be in [0, 1], got {self.vlm_mix}"),
            (self.vlm_mix_steps >= 0, f"vlm_mix_steps must be >= 0, got {self.vlm_mix_steps}"),
            (self.vlm_floor >= 0, f"vlm_floor must be >= 0, got {self.vlm_floor}"),
        )
        return [f"SamplerConfig: {message}" for ok, message in checks if not ok]

    @property
    def prioritized(self) -> bool:
        return self.kind != "uniform"


METHOD_SAMPLERS: dict[str, SamplerConfig] = {
    "uniform": SamplerConfig("uniform"),
    "her": SamplerConfig("uniform"),
    "per": SamplerConfig("per"),
    "her+per": SamplerConfig("per"),
    "semantic-per": SamplerConfig("semantic", is_correction="under"),
    "semantic-per-full": SamplerConfig("semantic", is_correction="full"),
    "vlm-rb": SamplerConfig("vlm-rb"),
}
"""Sampler of each method. Whether HER relabels is the trainer's (HERConfig) business: 'uniform'
and 'per' run without it, the others with it; the sampler is the same either way, since
priorities belong to stored transitions and relabelling happens after sampling."""


def sampler_for_method(name: str, **overrides) -> SamplerConfig:
    """The method's SamplerConfig, with fields replaced by ``overrides`` (validated again)."""
    if name not in METHOD_SAMPLERS:
        raise KeyError(f"no sampler for method {name!r}; known: {', '.join(METHOD_SAMPLERS)}")
    return dataclasses.replace(METHOD_SAMPLERS[name], **overrides)
