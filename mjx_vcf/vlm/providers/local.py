"""Rule-based and privileged stand-ins behind the same provider interface.

* :class:`GeometricProvider` ("geometric"): the hand-designed rules of :mod:`mjx_vcf.channels.geometric`
  run on the host CPU (the paper's geometric counterfactual baseline, and the heuristic localiser
  of the keyframe-agreement metric).
* :class:`OracleProvider` ("oracle"): forks the env at the failure step and runs the scripted
  closed-loop controller of ``envs/scripted.py`` from there; its action sequence is the proposal
  (privileged state: an upper bound, not a method).

Their results say so: ``provider`` is "geometric" / "oracle", ``served_by`` is "local" and
``provenance`` names the rule set, so nothing downstream can mistake them for VLM answers.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from mjx_vcf.channels.geometric import (
    DEFAULT_CONFIG,
    GeometricConfig,
    geometric_actions,
    geometric_goal,
    geometric_localise,
)
from mjx_vcf.vlm.core.keyframes import KeyframeConfig, even_steps, nearest_frame
from mjx_vcf.vlm.core.types import (
    CallKind,
    EpisodeRecord,
    FailureKind,
    Localisation,
    Proposal,
    VLMResult,
    canonical_task,
)
from mjx_vcf.vlm.providers.provider import Provider

GEOMETRIC_VERSION = "rules-v1"

RolloutFn = Callable[..., tuple[Any, Any, Any]]
"""``rollout(env, state, policy, num_steps) -> (actions [N, 4], final_state, success)``."""


def _distance(a: np.ndarray | None, b: np.ndarray) -> float | None:
    return None if a is None else float(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64)))


class _LocalProvider(Provider):
    provenance: str

    def _ok(self, call: CallKind, variant: str, record: EpisodeRecord, **payload: Any) -> VLMResult:
        return VLMResult(
            call=call,
            variant=variant,
            provider=self.name,
            model=self.model,
            episode_id=record.episode_id,
            slot=record.slot,
            ok=True,
            served_by="local",
            provenance=self.provenance,
            **payload,
        )

    def _unsupported(self, call: CallKind, variant: str, record: EpisodeRecord) -> VLMResult:
        return self._failure(
            call, variant, record, FailureKind.UNSUPPORTED, f"{self.name} has no {call} for {variant}"
        )

    def _judge(self, record: EpisodeRecord, proposal: Proposal) -> VLMResult:
        return self._unsupported("judge", "JUDGE", record)


class GeometricProvider(_LocalProvider):
    """The geometric rules on the host (CPU), behind the provider interface."""

    name = "geometric"
    model = GEOMETRIC_VERSION
    provenance = f"geometric-{GEOMETRIC_VERSION}"

    def __init__(
        self,
        config: GeometricConfig = DEFAULT_CONFIG,
        keyframes: KeyframeConfig = KeyframeConfig(),
        horizon: int = 50,
        metrics: Any = None,
    ):
        self.config = config
        self.keyframes = keyframes
        self.horizon = horizon
        self.metrics = metrics
        self._cpu = jax.devices("cpu")[0]

    def _run(self, fn: Callable[..., jax.Array], *args: Any, **static: Any) -> np.ndarray:
        with jax.default_device(self._cpu):
            return np.asarray(_jitted(fn, **static)(*args))

    def step(self, record: EpisodeRecord) -> int:
        """The rule's failure step for ``record`` (0..T)."""
        t = self._run(
            geometric_localise,
            record.obs,
            record.achieved_goal,
            record.desired_goal,
            task=record.task,
            config=self.config,
        )
        return int(t)

    def _localise(self, record: EpisodeRecord) -> VLMResult:
        steps = even_steps(record.T, self.keyframes.num_keyframes)
        t = self.step(record)
        loc = Localisation(
            nearest_frame(steps, t), t, f"geometric rule for {record.task} ({GEOMETRIC_VERSION})"
        )
        return self._ok("localise", "LOCALISE", record, localisation=loc, keyframe_steps=steps)

    def _propose(self, record: EpisodeRecord, failure_step: int, variant: str) -> VLMResult:
        if variant == "NARRATIVE":
            return self._unsupported("propose", variant, record)
        frame_index = None
        if variant == "ALL":
            failure_step = self.step(record)
            frame_index = nearest_frame(even_steps(record.T, self.keyframes.num_keyframes), failure_step)
        t = int(np.clip(failure_step, 0, record.T))
        actions = position = None
        if variant in ("ACTION", "ALL"):
            actions = self._run(
                geometric_actions,
                record.obs[t],
                record.desired_goal,
                task=record.task,
                horizon=self.horizon,
                config=self.config,
            )
        if variant in ("ACHIEVED_GOAL", "ALL"):
            position = self._run(
                geometric_goal, record.achieved_goal[t], record.desired_goal, config=self.config
            )
        proposal = Proposal(
            variant=variant,
            start_step=t,
            actions=actions,
            corrective_position=position,
            failure_frame_index=frame_index,
            text=f"geometric {variant.lower()} rule for {record.task} from step {t} ({GEOMETRIC_VERSION})",
            teleport_distance=_distance(position, record.desired_goal),
        )
        return self._ok("propose", variant, record, proposal=proposal)


@functools.cache
def _jitted(fn: Callable[..., jax.Array], **static: Any) -> Callable[..., jax.Array]:
    return jax.jit(functools.partial(fn, **static))


class OracleProvider(_LocalProvider):
    """Privileged proposer: the scripted controller run in a fork of the env from the failure step.

    ``env_for`` maps a task to the env whose ``State`` pytrees the records carry (default: a
    C-MuJoCo env per task). ``policy_factory(task)`` and ``rollout_fn(env, state, policy,
    num_steps) -> (actions [N, 4], final_state, success [N] or scalar)`` default to
    ``envs.scripted``'s ``scripted_policy`` and ``rollout`` (jitted once per task; an injected
    ``rollout_fn`` is called as given).
    """

    name = "oracle"
    model = "scripted-controller"
    provenance = "oracle-scripted-controller"

    def __init__(
        self,
        env_for: Mapping[str, Any] | Callable[[str], Any] | None = None,
        *,
        policy_factory: Callable[[str], Any] | None = None,
        rollout_fn: RolloutFn | None = None,
        horizon: int = 50,
        metrics: Any = None,
    ):
        self._env_for = env_for
        self._envs: dict[str, Any] = {}
        self._rollouts: dict[str, Callable[[Any], tuple[Any, Any, Any]]] = {}
        self._policy_factory = policy_factory
        self._rollout_fn = rollout_fn
        self.horizon = horizon
        self.metrics = metrics

    def _env(self, task: str) -> Any:
        task = canonical_task(task)
        if task not in self._envs:
            if self._env_for is None:
                import envs

                self._envs[task] = envs.make(task, backend="mujoco")
            elif isinstance(self._env_for, Mapping):
                self._envs[task] = self._env_for[task]
            else:
                self._envs[task] = self._env_for(task)
        return self._envs[task]

    def _scripted(self) -> tuple[Callable[[str], Any], RolloutFn, bool] | str:
        """(policy factory, rollout, whether to jit it), or why the controller is unavailable."""
        if self._policy_factory is not None and self._rollout_fn is not None:
            return self._policy_factory, self._rollout_fn, False
        try:
            from envs import scripted  # type: ignore[attr-defined]
        except ImportError as e:
            return f"envs/scripted.py is not available ({e})"
        return self._policy_factory or scripted.scripted_policy, self._rollout_fn or scripted.rollout, True

    def _rollout(
        self, task: str, policy_factory: Callable[[str], Any], rollout: RolloutFn, jit: bool
    ) -> Callable[[Any], tuple[Any, Any, Any]]:
        """``state -> rollout(env, state, policy, horizon)``, built (and jitted) once per task."""
        if task not in self._rollouts:
            env, policy, n = self._env(task), policy_factory(task), self.horizon

            def run(state: Any) -> tuple[Any, Any, Any]:
                return rollout(env, state, policy, n)

            self._rollouts[task] = jax.jit(run) if jit else run
        return self._rollouts[task]

    def _localise(self, record: EpisodeRecord) -> VLMResult:
        return self._unsupported("localise", "LOCALISE", record)

    def _propose(self, record: EpisodeRecord, failure_step: int, variant: str) -> VLMResult:
        if variant == "NARRATIVE":
            return self._unsupported("propose", variant, record)
        t = int(np.clip(failure_step, 0, record.T))
        state = (record.states or {}).get(t)
        if state is None:
            return self._failure(
                "propose", variant, record, FailureKind.MISSING_INPUT, f"no env state at fork step {t}"
            )
        scripted = self._scripted()
        if isinstance(scripted, str):
            return self._failure("propose", variant, record, FailureKind.UNSUPPORTED, scripted)
        actions, final_state, success = self._rollout(record.task, *scripted)(state)
        succeeded = bool(np.any(np.asarray(jax.device_get(success))))  # per-step flags or one flag
        final_ag = np.asarray(jax.device_get(final_state.obs["achieved_goal"]), np.float32)
        position = final_ag if variant in ("ACHIEVED_GOAL", "ALL") else None
        proposal = Proposal(
            variant=variant,
            start_step=t,
            actions=np.asarray(jax.device_get(actions), np.float32) if variant in ("ACTION", "ALL") else None,
            corrective_position=position,
            text=f"scripted controller from step {t}: {'succeeded' if succeeded else 'failed'} in the fork",
            teleport_distance=_distance(position, record.desired_goal),
        )
        return self._ok("propose", variant, record, proposal=proposal)
