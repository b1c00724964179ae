"""Which stored transitions a gradient step sees, and with what importance weight.

One entry point for every sampler the methods use, so the trainer never branches on the sampler
kind. ``SamplerConfig.kind``:

* ``uniform``: uniform over stored transitions, weights 1.
* ``per``: proportional PER (Schaul et al., 2016) over stored transitions.
* ``semantic``: Semantic PER (paper eq. 1): PER priority times a window boost around the
  episode's localised failure step; ``is_correction`` picks the paper's under-correction or the
  full correction.
* ``vlm-rb``: the additive VLM-RB mixture baseline (Sharony et al.): TD priorities mixed with an
  episode-score distribution, corrected for the TD part only.

All functions are pure (state in, state out), jit-, vmap- and scan-able. ``config`` is static: close
over it or mark it ``static_argnums``; it is a frozen, hashable dataclass. The trainer's calls:

1. ``state = state.replace(priority=init_priority(config, E, T))`` once;
2. after ``state, slots, _ = buffer.add(...)``: ``state = on_insert(state, slots, config)``;
3. per gradient step: ``ep, t, w = sample(state, rng, B, env_step, config)``, HER relabels the
   gathered batch (``her.make_batch``), the critic loss uses ``w``, then
   ``state = update(state, ep, t, td_abs, config)`` with ``td_abs`` the twin critics' |TD|
   reduced per ``SACConfig.td_reduce`` (the trainer's choice; 'mean' by default);
4. after ``state, applied, _ = buffer.set_localisation(state, slots, ...)``:
   ``state = on_localisation(state, slots, applied, config)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mjx_vcf.replay import buffer, per
from mjx_vcf.replay.buffer import ReplayState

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
        def check(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(f"SamplerConfig: {message}")

        check(self.kind in SAMPLER_KINDS, f"unknown sampler {self.kind!r}; valid: {', '.join(SAMPLER_KINDS)}")
        check(self.alpha >= 0, f"alpha must be >= 0, got {self.alpha}")
        check(self.eps > 0, f"eps must be > 0 (zero-priority slots are never resampled), got {self.eps}")
        check(self.initial_priority > 0, f"initial_priority must be > 0, got {self.initial_priority}")
        check(0 <= self.beta0 <= 1, f"beta0 must be in [0, 1], got {self.beta0}")
        check(0 <= self.beta_end <= 1, f"beta_end must be in [0, 1], got {self.beta_end}")
        check(self.beta_steps > 0, f"beta_steps must be > 0, got {self.beta_steps}")
        check(self.window >= 0, f"window (W) must be >= 0, got {self.window}")
        check(self.w_max >= 1, f"w_max must be >= 1 (a boost, not a penalty), got {self.w_max}")
        check(
            self.is_correction in IS_CORRECTIONS,
            f"is_correction must be one of {IS_CORRECTIONS}, got {self.is_correction!r}",
        )
        check(
            self.is_correction == "under" or self.kind == "semantic",
            f"is_correction='full' only exists for kind 'semantic' (got kind {self.kind!r}); "
            "PER's standard weight is already full, and VLM-RB by design corrects the TD part only",
        )
        check(0 <= self.vlm_mix <= 1, f"vlm_mix (lambda) must be in [0, 1], got {self.vlm_mix}")
        check(self.vlm_mix_steps >= 0, f"vlm_mix_steps must be >= 0, got {self.vlm_mix_steps}")
        check(self.vlm_floor >= 0, f"vlm_floor must be >= 0, got {self.vlm_floor}")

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


def init_priority(config: SamplerConfig, capacity_episodes: int, horizon: int) -> per.PriorityState | None:
    """Priority state to store in ``ReplayState.priority`` (None for uniform)."""
    if not config.prioritized:
        return None
    return per.init(config, capacity_episodes, horizon)


def on_insert(state: ReplayState, slots: jax.Array, config: SamplerConfig) -> ReplayState:
    """Give freshly written episodes their initial priority (slots of -1 are ignored).

    All T leaves of a written slot are reset, so an episode that the ring overwrote leaves none of
    its priorities, boosts or scores behind.
    """
    return per.on_insert(state, slots, config) if config.prioritized else state


def on_localisation(
    state: ReplayState, slots: jax.Array, applied: jax.Array, config: SamplerConfig
) -> ReplayState:
    """Apply late localiser results to the sampler: call right after ``buffer.set_localisation``.

    ``slots [K]`` and ``applied [K]`` are that call's ``slots`` argument and ``applied`` result, so
    stale results (the slot was overwritten meanwhile) are already excluded. The new
    ``state.t_fail`` / ``state.score`` of the applied slots become Semantic PER boosts or VLM-RB
    masses; the TD priorities are kept. A no-op for 'uniform' and 'per'.
    """
    return per.on_localisation(state, slots, applied, config) if config.prioritized else state


def sample(
    state: ReplayState, rng: jax.Array, batch_size: int, step: jax.Array, config: SamplerConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(episode slot [B], step [B], importance weight [B]); ``step`` is the env step (annealing)."""
    if config.prioritized:
        return per.sample(state, rng, batch_size, step, config)
    ep, t = buffer.sample_uniform(state, rng, batch_size)
    return ep, t, jnp.ones((batch_size,), jnp.float32)


def update(
    state: ReplayState,
    ep: jax.Array,
    t: jax.Array,
    td_abs: jax.Array,
    config: SamplerConfig,
    valid: jax.Array | None = None,
) -> ReplayState:
    """New priorities from the critic's |TD error| of the sampled transitions (``td_abs [B]``,
    already reduced over the twin critics by the trainer, ``SACConfig.td_reduce``).

    ``valid [B]`` (optional) masks rows out; rows of empty slots are always ignored. Rows with an
    unusable ``td_abs`` (NaN, inf, negative; counted by :func:`rejected_td`) get the insertion
    priority (``per.update``), so no NaN or negative value ever reaches the tree.
    """
    return per.update(state, ep, t, td_abs, config, valid) if config.prioritized else state


def rejected_td(td_abs: jax.Array, config: SamplerConfig) -> jax.Array:
    """How many rows of ``td_abs`` :func:`update` finds unusable (NaN, inf or negative |TD|;
    ``per.usable_td``): an int32 count, always 0 for 'uniform' (which keeps no priorities)."""
    if not config.prioritized:
        return jnp.int32(0)
    return jnp.sum(~per.usable_td(td_abs, config), dtype=jnp.int32)
