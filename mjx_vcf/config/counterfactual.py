"""The counterfactual channel's config (``CFConfig``) and its verifier's (``VerifierConfig``),
without JAX.

A leaf: the run config (:mod:`mjx_vcf.config.train`) and the CLI build and check these before JAX is
imported; the on-device channel (:mod:`mjx_vcf.channels.counterfactual`) and the batched verifier
(:mod:`mjx_vcf.channels.verifier`) read them. Channels, proposers and localisers are described in
:mod:`mjx_vcf.channels.counterfactual`.
"""

from __future__ import annotations

import dataclasses

from mjx_vcf.errors import raise_problems

CHANNELS = ("none", "verified", "action-unverified", "goal")
PROPOSERS = ("oracle", "geometric", "vlm")
LOCALIZERS = ("none", "geometric", "vlm")
PAD_RULES = ("hold", "zeros")


@dataclasses.dataclass(frozen=True)
class VerifierConfig:
    horizon: int = 50
    """Rollout steps per candidate (one Fetch episode); also the replay episode length."""
    accept: str = "any"
    """'any': accepted when the sparse reward fires at some step of the rollout; 'final': only
    when it holds at the last step."""
    pad_rule: str = "hold"
    """How shorter action sequences reach ``horizon``: 'hold' appends zero displacement with the
    last gripper command repeated (the arm stays put, a grasp stays closed); 'zeros' appends
    all-zero actions."""
    teleport_rho: float = 0.05
    """Teleport gate (m): position answers closer than this to the desired goal are rejected."""

    def __post_init__(self) -> None:
        raise_problems(self.problems())

    def problems(self) -> list[str]:
        """Every invalid field (an invalid VerifierConfig cannot be built: it raises these)."""
        failed = (
            (self.horizon <= 0, f"verifier horizon must be > 0, got {self.horizon}"),
            (
                self.accept not in ("any", "final"),
                f"verifier accept must be 'any' or 'final', got {self.accept!r}",
            ),
            (
                self.pad_rule not in PAD_RULES,
                f"verifier pad_rule must be one of {PAD_RULES}, got {self.pad_rule!r}",
            ),
            (self.teleport_rho < 0, f"teleport_rho must be >= 0, got {self.teleport_rho}"),
        )
        return [message for bad, message in failed if bad]


@dataclasses.dataclass(frozen=True)
class CFConfig:
    channel: str = "none"
    """'none', 'verified', 'action-unverified' or 'goal' (see :mod:`mjx_vcf.channels.counterfactual`)."""
    proposer: str = "oracle"
    """Who proposes: 'oracle' (scripted controller from the fork), 'geometric' (hand-designed
    rules) or 'vlm' (a VLM provider on host threads; needs a configured provider)."""
    forks_per_round: int = 4
    """Failed episodes per seed and round that get proposals (the others fall back to HER)."""
    candidates: int = 4
    """Best-of-P: candidates verified per fork (the proposal plus P-1 perturbations)."""
    perturbation: float = 0.15
    """Std of the Gaussian action noise that makes the extra candidates."""
    fork_at: str = "t_fail"
    """Fork at the localised failure step ('t_fail') or at the episode start ('start')."""
    min_success: float = 0.0
    """Cold start: proposals only once the seed's training success rate reaches this (the paper
    advises 0.05-0.10 for VLM calls; on-device proposers cost no API money, default 0)."""
    goal_reach: float = 0.15
    """'goal' channel with the geometric proposer: how far (m) the corrective goal moves the
    fork-step achieved goal towards the desired goal."""
    verifier: VerifierConfig = VerifierConfig()
    """Rollout horizon, acceptance rule, padding and the teleport gate."""

    def __post_init__(self) -> None:
        raise_problems(self.problems())

    def problems(self) -> list[str]:
        """Every invalid field (an invalid CFConfig cannot be built: it raises these)."""
        out = []
        if self.channel not in CHANNELS:
            out.append(f"unknown counterfactual channel {self.channel!r}; valid: {', '.join(CHANNELS)}")
        if self.proposer not in PROPOSERS:
            out.append(f"unknown proposer {self.proposer!r}; valid: {', '.join(PROPOSERS)}")
        if self.fork_at not in ("t_fail", "start"):
            out.append(f"fork_at must be 't_fail' or 'start', got {self.fork_at!r}")
        if self.forks_per_round < 1 or self.candidates < 1:
            out.append("forks_per_round and candidates must be >= 1")
        if self.perturbation < 0:
            out.append(f"perturbation must be >= 0, got {self.perturbation}")
        if not 0.0 <= self.min_success <= 1.0:
            out.append(f"min_success must be in [0, 1], got {self.min_success}")
        if self.channel == "goal" and self.proposer == "oracle":
            out.append("the 'goal' channel needs a goal proposer: 'geometric' or 'vlm'")
        return out

    @property
    def enabled(self) -> bool:
        return self.channel != "none"

    @property
    def on_device(self) -> bool:
        return self.enabled and self.proposer != "vlm"
