"""Every hyperparameter of a training run, in one typed config (paper Table 2 defaults).

``TrainConfig.for_method("her", env="FetchPush")`` builds a run's config from a named method
preset; CLI flags (``--sac.gamma 0.95``, ``--set sac.gamma=0.95``) override any field
(:mod:`mjx_vcf.config.overrides`); ``validate()`` runs before any compilation and raises
:class:`ConfigError` with one clear line naming every problem.

Each field carries its roles as metadata (:func:`mjx_vcf.config.fields.field`): which fields only
the host loop reads, which may differ within a pack, which a ``--resume`` may change and which a
grid cell's hash leaves out are read from here, not listed by the modules that use them.

Every config reports its problems the same way: ``problems()`` returns one string per problem, and
``TrainConfig.problems()`` gathers its own, those of every nested config and the checks across
them (the episode horizon comes from the task registry, :data:`envs.tasks.REGISTRY`). The sub-configs
that refuse to be built invalid (sampler, HER, counterfactual, verifier, VLM) raise the same
strings from ``__post_init__``. This module and the sub-config modules it imports import no JAX,
so the CLI can parse, check and reject a config without it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from typing import Any, cast

from envs import backends
from envs.tasks import REGISTRY
from mjx_vcf.config.counterfactual import LOCALIZERS, CFConfig
from mjx_vcf.config.fields import field
from mjx_vcf.config.her import HERConfig
from mjx_vcf.config.overrides import apply_overrides, from_dict
from mjx_vcf.config.sampler import SamplerConfig, sampler_for_method
from mjx_vcf.config.vlm import VLMSettings
from mjx_vcf.errors import ConfigError, raise_problems

INT32_MAX = 2**31 - 1
"""Step counters, indices and step-count constants live in int32 on the device: a larger integer
would fail only when the training program is traced (or wrap)."""
SEED_LIMIT = 2**31
"""Seeds are non-negative and below this: ``jax.random.PRNGKey`` maps larger and negative ints
onto the same keys as smaller ones (2**32 and 2**40 both give key [0, 0]), and derived keys add
offsets below 2**31 to a seed."""


def numeric_problems(obj: Any, prefix: str = "") -> list[str]:
    """Every number of a config dataclass (nested ones and tuples included) that no field can
    mean: NaN or inf floats, integers beyond int32. Comparisons with NaN are all False, so range
    checks written as ``x <= 0`` let NaN through; this catches it for every field at once."""
    out = []
    for f in dataclasses.fields(obj):
        value, name = getattr(obj, f.name), prefix + f.name
        if dataclasses.is_dataclass(value):
            out += numeric_problems(value, name + ".")
            continue
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, bool):
                continue
            if isinstance(v, float) and not math.isfinite(v):
                out.append(f"{name} must be a finite number, got {v}")
            elif isinstance(v, int) and not -INT32_MAX <= v <= INT32_MAX:
                out.append(f"{name} {v:,} is out of range (at most {INT32_MAX:,}: a 32-bit device integer)")
    return out


def _backend_problems(backend: str, collision: str) -> list[str]:
    """The physics backend and collision model checked against the backend table
    (:data:`envs.backends.BACKENDS`); 'auto' is resolved only when the env is built."""
    problems = []
    if backend not in backends.choices():
        problems.append(f"backend {backend!r} unknown; valid: {', '.join(backends.choices())}")
    if collision not in ("trimmed", "original"):
        problems.append(f"collision {collision!r} unknown; valid: trimmed, original")
    if collision == "original" and backend in backends.BACKENDS:
        allowed = backends.with_original_collision()
        if backend not in allowed:
            problems.append(f"collision 'original' runs only on the {' or '.join(allowed)} backend")
    return problems


def nested_problems(obj: Any) -> list[str]:
    """``problems()`` of every config nested in the config dataclass ``obj`` (depth first, in
    field order)."""
    out = []
    for f in dataclasses.fields(obj):
        value: Any = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out += cast(Any, value).problems() + nested_problems(value)
    return out


@dataclasses.dataclass(frozen=True)
class SACConfig:
    hidden: tuple[int, ...] = field((256, 256), learner_shape=True)
    """Hidden widths of the actor and of each critic (ReLU)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critic."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log(alpha) (entropy temperature)."""
    gamma: float = 0.98
    """Discount (Fetch-standard)."""
    tau: float = 0.005
    """Polyak factor of the target critic."""
    target_entropy: float | None = None
    """Entropy target for alpha auto-tuning; None means -action_size (-4 on Fetch)."""
    init_alpha: float = 1.0
    """Initial entropy temperature."""
    batch_size: int = field(256, learner_shape=True)
    """Transitions per gradient step."""
    clip_target_q: bool = False
    """Clip the TD target to [-1/(1-gamma), 0] (the range of sparse -1/0 returns). Off: plain SAC."""
    td_reduce: str = "mean"
    """How the twin critics' |TD errors| become one priority: 'mean' or 'max'."""

    def problems(self) -> list[str]:
        """Every invalid field (a SACConfig is built unchecked; ``TrainConfig.validate`` reports
        these, together with the batch size against the replay capacity)."""
        out = []
        if self.batch_size <= 0:
            out.append(f"sac.batch_size must be > 0, got {self.batch_size}")
        if not 0.0 < self.gamma < 1.0:
            out.append(f"sac.gamma must be in (0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            out.append(f"sac.tau must be in (0, 1], got {self.tau}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            if getattr(self, name) <= 0:
                out.append(f"sac.{name} must be > 0, got {getattr(self, name)}")
        if any(w <= 0 for w in self.hidden) or not self.hidden:
            out.append(f"sac.hidden must be positive widths, got {self.hidden}")
        if self.td_reduce not in ("mean", "max"):
            out.append(f"sac.td_reduce must be 'mean' or 'max', got {self.td_reduce!r}")
        return out


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: str = "FetchPush"
    """Fetch task: FetchReach, FetchPush, FetchPickAndPlace or FetchSlide."""
    method: str = field("her", per_group=True)
    """Named method preset (:data:`METHODS`): sets the her, sampler, localizer and cf fields."""
    backend: str = "auto"
    """Physics: 'mjx' (MJX-JAX, device), 'warp' (MJX's MuJoCo Warp, device; needs warp-lang),
    'mujoco' (C MuJoCo callback) or 'auto' (mjx on GPU, else mujoco)."""
    collision: str = "trimmed"
    """Collision model: 'trimmed' (every backend) or 'original' (mujoco backend only)."""
    solver_iterations: int | None = None
    """Override of the Fetch XML's Newton iterations (100); docs/PARITY.md, "Solver settings", gives
    the cost in parity."""
    ls_iterations: int | None = None
    """Override of the Fetch XML's line-search iterations (50)."""
    threads: int | None = field(None, resume_may_change=True, unhashed=True)
    """mujoco backend only: CPU threads the env batch is stepped on (None: every core this process
    may use; 1: one). Changes speed, never a number, so it is not part of a run's identity
    (grid config hash) and a run may resume with another value."""
    total_steps: int = field(500_000, flag="--steps", host_only=True, resume_may_change=True)
    """Env steps per seed. Training runs in whole rounds of ``num_envs`` x the episode horizon env
    steps per seed (800 for 16 envs x 50), so a value that is not a multiple is rounded up to the
    next round boundary; the trainer says so in one stderr line (the run's logs, checkpoints and
    summary then count the steps actually taken)."""
    num_envs: int = 16
    """Parallel envs per seed (the paper's protocol is 1)."""
    utd: float = 1.0
    """Gradient updates per env step; num_envs * utd updates per vector step (must be a whole number)."""
    warmup_steps: int = field(10_000, flag="--warmup")
    """Env steps (per seed) of uniform-random actions before learning; rounded up to whole episode rounds."""
    replay_capacity: int = field(1_000_000, per_group=True, learner_shape=True)
    """Replay capacity in transitions (per seed)."""
    seeds: tuple[int, ...] = field((42, 123, 999), per_group=True)
    """Seeds trained together in one program (vmap)."""
    devices: int | None = field(None, resume_may_change=True, unhashed=True)
    """Split the seed axis over devices (mjx_vcf.program.distributed, docs/distributed.md): None one device
    (default), N the first N of jax.devices(), 0 all of them. Seeds that do not divide the device
    count are padded with dummy seeds that are dropped from every output."""
    eval_every: int = field(10_000, host_only=True)
    """Env steps (per seed) between evaluations; rounded to whole episode rounds."""
    eval_episodes: int = field(20, host_only=True)
    """Fresh episodes per evaluation, deterministic policy."""
    checkpoint_every: int = field(50_000, host_only=True)
    """Env steps (per seed) between checkpoints (rounded to an evaluation boundary)."""
    keep_checkpoints: int = field(2, host_only=True, resume_may_change=True, unhashed=True)
    """Checkpoints kept on disk (older ones are deleted after a newer one is complete)."""
    normalize_obs: bool = field(True, per_group=True)
    """Running mean/std normalisation of observations and goals."""
    norm_clip: float = field(5.0, per_group=True)
    """Clip of normalised inputs."""
    obs_clip: float = field(200.0, per_group=True)
    """Clip of raw observations before normalisation."""
    sac: SACConfig = field(SACConfig(), per_group=True)
    """SAC learner hyperparameters."""
    her: HERConfig = field(HERConfig(), per_group=True)
    """Hindsight relabelling."""
    sampler: SamplerConfig = field(SamplerConfig(), per_group=True)
    """Replay sampler (uniform / PER variants)."""
    localizer: str = field("none", per_group=True)
    """Failure localiser feeding Semantic PER / VLM-RB and the fork step: 'none', 'geometric'
    (on device, every failed episode) or 'vlm' (host threads, needs vlm.provider)."""
    cf: CFConfig = field(CFConfig(), per_group=True)
    """Counterfactual channel (verified-CF, VLM-CF, oracle-CF, geometric-CF, ablations)."""
    vlm: VLMSettings = field(default_factory=VLMSettings, per_group=True)
    """VLM provider for the 'vlm' localiser/proposer."""
    out_dir: str = field("runs/default", flag="--out", host_only=True, per_group=True, unhashed=True)
    """Run directory: config, logs, checkpoints, plots."""
    tensorboard: bool = field(True, host_only=True, per_group=True, resume_may_change=True, unhashed=True)
    """Write TensorBoard event files."""
    progress: bool = field(True, host_only=True, per_group=True, resume_may_change=True, unhashed=True)
    """Print a live progress line."""

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def for_method(cls, method: str, **overrides: Any) -> TrainConfig:
        """The method's preset with dotted ``overrides`` applied (unvalidated: call ``validate()``)."""
        if method not in METHODS:
            raise ConfigError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
        base = METHODS[method](cls(method=method))
        return apply_overrides(base, overrides) if overrides else base

    def validate(self) -> TrainConfig:
        """Raise ConfigError naming every problem (:meth:`problems`, one '; '-separated line);
        returns self for chaining."""
        raise_problems(self.problems())
        return self

    def problems(self) -> list[str]:
        """Every invalid value of the run: numbers no field can mean, each field's own checks,
        every nested config's ``problems()`` and the checks across fields."""
        problems = numeric_problems(self)
        if self.env not in REGISTRY:
            problems.append(f"env {self.env!r} unknown; valid: {', '.join(REGISTRY)}")
        if self.method not in METHODS:
            problems.append(f"method {self.method!r} unknown; valid: {', '.join(METHODS)}")
        problems += _backend_problems(self.backend, self.collision)
        for name in (
            "total_steps",
            "num_envs",
            "replay_capacity",
            "eval_every",
            "eval_episodes",
            "checkpoint_every",
            "keep_checkpoints",
        ):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if self.threads is not None and self.threads < 1:
            problems.append(f"threads must be None (all cores) or >= 1, got {self.threads}")
        if self.warmup_steps < 0:
            problems.append(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.utd <= 0:
            problems.append(f"utd must be > 0, got {self.utd}")
        elif (
            math.isfinite(self.utd) and abs(self.num_envs * self.utd - round(self.num_envs * self.utd)) > 1e-9
        ):
            problems.append(
                f"num_envs * utd must be a whole number of updates per vector step, got {self.num_envs * self.utd}"
            )
        if not self.seeds:
            problems.append("seeds must not be empty")
        if len(set(self.seeds)) != len(self.seeds):
            problems.append(f"seeds must be distinct, got {self.seeds}")
        if any(not 0 <= s < SEED_LIMIT for s in self.seeds):
            problems.append(f"seeds must be in [0, {SEED_LIMIT:,}), got {self.seeds}")
        for name in ("solver_iterations", "ls_iterations"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                # 0 or fewer solver iterations leave the constraints unsolved: MuJoCo then resets
                # the unstable simulation every step and the run "succeeds" on garbage physics.
                problems.append(f"{name} must be None (the model's own) or >= 1, got {getattr(self, name)}")
        if self.devices is not None and self.devices < 0:
            problems.append(
                f"devices must be None (one device), 0 (all) or a device count, got {self.devices}"
            )
        # The episode horizon is the task's: with an unknown env (reported above) there is none.
        horizon = self.horizon if self.env in REGISTRY else None
        if horizon is not None and self.replay_capacity < horizon * self.num_envs:
            problems.append(
                f"replay_capacity {self.replay_capacity} cannot hold one round of {self.num_envs} episodes ({horizon * self.num_envs} transitions)"
            )
        problems += nested_problems(self)
        if self.sac.batch_size > 0 and self.sac.batch_size > self.replay_capacity:
            problems.append(
                f"sac.batch_size {self.sac.batch_size} exceeds replay_capacity {self.replay_capacity}"
            )
        if self.her.strategy != "none" and self.her.k < 1:
            problems.append(
                f"her.k must be >= 1 with her.strategy {self.her.strategy!r} (k=0 relabels nothing; "
                f"use her.strategy=none for no relabelling), got {self.her.k}"
            )
        if self.cf.goal_reach <= 0:
            problems.append(f"cf.goal_reach must be > 0 (metres towards the goal), got {self.cf.goal_reach}")
        if self.norm_clip <= 0 or self.obs_clip <= 0:
            problems.append("norm_clip and obs_clip must be > 0")
        if self.localizer not in LOCALIZERS:
            problems.append(f"localizer {self.localizer!r} unknown; valid: {', '.join(LOCALIZERS)}")
        if self.sampler.kind in ("semantic", "vlm-rb") and self.localizer == "none":
            problems.append(f"sampler {self.sampler.kind!r} needs a localizer ('geometric' or 'vlm')")
        needs_vlm = self.needs_vlm
        if needs_vlm and self.vlm.provider is None:
            problems.append(
                f"method {self.method!r} needs a VLM provider: --set vlm.provider=anthropic (with "
                "ANTHROPIC_API_KEY), openai-compatible (with vlm.base_url), or replay (with vlm.cassette_dir)"
            )
        problems += self.vlm.provider_problems(needs_vlm)
        if horizon is not None and self.sampler.kind == "semantic" and 2 * self.sampler.window + 1 > horizon:
            problems.append(
                f"sampler.window (W) {self.sampler.window} too wide: the 2W+1 boosted steps exceed the horizon {horizon}"
            )
        if horizon is not None and self.cf.enabled and self.cf.verifier.horizon != horizon:
            problems.append(
                f"cf.verifier.horizon must equal the episode horizon {horizon} (rollouts become replay episodes)"
            )
        if self.cf.enabled and self.cf.forks_per_round > self.num_envs:
            problems.append(f"cf.forks_per_round {self.cf.forks_per_round} exceeds num_envs {self.num_envs}")
        return problems

    @property
    def horizon(self) -> int:
        """Env steps per episode: the task registry's ``max_episode_steps`` of ``env`` (a
        KeyError for an unknown env, which :meth:`problems` reports)."""
        return REGISTRY[self.env].max_episode_steps

    @property
    def needs_vlm(self) -> bool:
        """Whether the run asks the host VLM channel for anything (localiser or proposer 'vlm')."""
        return self.localizer == "vlm" or (self.cf.enabled and self.cf.proposer == "vlm")

    # -- serialisation --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        # allow_nan=False: a bare NaN is not JSON (validate() rejects non-finite values first).
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, allow_nan=False)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        if not isinstance(data, dict):  # e.g. a config.json holding a list
            raise ConfigError(f"a run config must be a JSON object of fields, got {type(data).__name__}")
        return from_dict(cls, data)


# ------------------------------------------------------------------------------------------------
# Method presets: each maps a base config to the method's config. Later channels add entries.
# ------------------------------------------------------------------------------------------------


def _preset(
    her_strategy: str, sampler: str, localizer: str = "none", channel: str = "none", proposer: str = "oracle"
) -> Callable[[TrainConfig], TrainConfig]:
    def apply(c: TrainConfig) -> TrainConfig:
        return dataclasses.replace(
            c,
            her=HERConfig(strategy=her_strategy, k=4),
            sampler=sampler_for_method(sampler),
            localizer=localizer,
            cf=dataclasses.replace(c.cf, channel=channel, proposer=proposer),
        )

    return apply


METHODS: dict[str, Callable[[TrainConfig], TrainConfig]] = {
    # Sparse-reward baselines.
    "uniform": _preset("none", "uniform"),
    "her": _preset("future", "her"),
    "per": _preset("none", "per"),
    "her+per": _preset("future", "her+per"),
    # Semantic PER and the additive VLM-RB mixture, over the same localiser output (geometric by
    # default, runs offline; --set localizer=vlm with a provider for the VLM posterior).
    "semantic-per": _preset("future", "semantic-per", "geometric"),
    "semantic-per-full": _preset("future", "semantic-per-full", "geometric"),
    "vlm-rb": _preset("future", "vlm-rb", "geometric"),
    # Counterfactual channels, all on HER + Semantic PER as in the paper.
    "oracle-cf": _preset("future", "semantic-per", "geometric", "verified", "oracle"),
    "geometric-cf": _preset("future", "semantic-per", "geometric", "verified", "geometric"),
    "verified-cf": _preset("future", "semantic-per", "vlm", "verified", "vlm"),
    "vlm-cf": _preset("future", "semantic-per", "vlm", "goal", "vlm"),
    "action-unverified": _preset("future", "semantic-per", "vlm", "action-unverified", "vlm"),
}
