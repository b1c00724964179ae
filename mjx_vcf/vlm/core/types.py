"""Host-side data types shared by every part of the VLM layer.

Everything here is plain numpy / Python, never a traced JAX value: the VLM layer runs on host worker
threads next to the jitted training program, and these objects cross the thread boundary. The JAX
twins of the geometric rules live in :mod:`mjx_vcf.channels.geometric`.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from mjx_vcf.errors import UserError

TELEPORT_RADIUS_M = 0.05
"""A corrective position this close to the desired goal counts as teleport-collapse (paper, §3.2)."""

ACTION_DIM = 4
"""Fetch action: end-effector dx, dy, dz (x 5 cm) and gripper command, each in [-1, 1]."""

Variant = Literal["LOCALISE", "ACTION", "ACHIEVED_GOAL", "NARRATIVE", "ALL", "JUDGE"]
"""Prompt-template names (files in ``prompts/``)."""

PROPOSAL_VARIANTS: tuple[str, ...] = ("ACTION", "ACHIEVED_GOAL", "NARRATIVE", "ALL")
"""The variants a provider's ``propose`` accepts (Table 1 rows)."""

CallKind = Literal["localise", "propose", "judge"]


class FailureKind(enum.StrEnum):
    """Why a call produced no usable answer. Every failure is one of these; none raises."""

    # -- the model answered, but the answer is unusable --
    EMPTY = "empty"
    """No text at all (empty content, or only whitespace)."""
    NOT_JSON = "not_json"
    """Not parseable as JSON, even after looking for an embedded object."""
    PROSE_AROUND_JSON = "prose_around_json"
    """A valid JSON object wrapped in prose or code fences (rejected unless ``allow_prose``)."""
    NOT_OBJECT = "not_object"
    """Valid JSON, but not an object (a list, a number, a string)."""
    WRONG_KEYS = "wrong_keys"
    """Missing, extra or duplicated keys."""
    WRONG_TYPE = "wrong_type"
    """A value of the wrong type (a string index, a bool score, a 2-vector position)."""
    INDEX_OUT_OF_RANGE = "index_out_of_range"
    """``failure_frame_index`` outside ``0..K-1``."""
    ACTION_SHAPE = "action_shape"
    """An action sequence that is empty, longer than allowed, or has rows that are not 4-vectors."""
    NON_FINITE = "non_finite"
    """NaN or +-Infinity anywhere (JSON extensions Python would otherwise accept)."""
    OUT_OF_RANGE = "out_of_range"
    """A score outside [0, 1] or a position outside the task's workspace box (rejected; actions are
    clipped instead, see :class:`mjx_vcf.vlm.core.schemas.ParsePolicy`)."""
    TRUNCATED = "truncated"
    """The model hit ``max_tokens`` before finishing (stop_reason ``max_tokens``)."""
    REFUSAL = "refusal"
    """The model refused (stop_reason ``refusal``)."""
    # -- the call did not produce an answer --
    COST_CAP = "cost_cap"
    """The pre-call estimate exceeded the per-call cap even after shrinking ``max_tokens``."""
    BUDGET_EXHAUSTED = "budget_exhausted"
    """The run budget is spent; no further paid calls are made."""
    RATE_LIMITED = "rate_limited"
    """HTTP 429 after all retries."""
    OVERLOADED = "overloaded"
    """HTTP 529 (Anthropic overload) after all retries."""
    SERVER_ERROR = "server_error"
    """HTTP 5xx after all retries."""
    TIMEOUT = "timeout"
    """The request timed out on every attempt."""
    CONNECTION = "connection_error"
    """No connection could be made (DNS, refused, reset)."""
    AUTH = "auth_error"
    """HTTP 401/403: bad or missing credentials."""
    NOT_FOUND = "not_found"
    """HTTP 404 (Anthropic ``not_found_error``): no such model, or no API at the base URL."""
    BAD_REQUEST = "bad_request"
    """HTTP 400/413/422: the request itself is wrong (schema, image size)."""
    API_ERROR = "api_error"
    """Any other API error."""
    # -- local failures --
    MISSING_INPUT = "missing_input"
    """The record lacks what the call needs (no frame or state for a keyframe, no fork state)."""
    UNSUPPORTED = "unsupported"
    """This provider does not implement this call (e.g. the oracle has no judge)."""
    CASSETTE_MISS = "cassette_miss"
    """Replay mode found no recorded answer for this query."""
    INTERNAL = "internal_error"
    """A bug: an unexpected exception, caught so that it cannot reach the training loop."""


ANSWER_FAILURES: frozenset[FailureKind] = frozenset(
    {
        FailureKind.EMPTY,
        FailureKind.NOT_JSON,
        FailureKind.PROSE_AROUND_JSON,
        FailureKind.NOT_OBJECT,
        FailureKind.WRONG_KEYS,
        FailureKind.WRONG_TYPE,
        FailureKind.INDEX_OUT_OF_RANGE,
        FailureKind.ACTION_SHAPE,
        FailureKind.NON_FINITE,
        FailureKind.OUT_OF_RANGE,
        FailureKind.TRUNCATED,
        FailureKind.REFUSAL,
    }
)
"""Failures of an answer that did arrive: these count against the parse rate."""

FATAL_FAILURES: frozenset[FailureKind] = frozenset({FailureKind.AUTH, FailureKind.NOT_FOUND})
"""Failures no retry or fallback can fix: every later call would fail the same way, so a run that
met one would only look like a run with a bad model. They stop the run (:class:`VLMSetupError`)."""


class VLMSetupError(UserError):
    """The VLM endpoint refused the key or does not know the model: fatal, printed as one line."""


def fatal_error(provider: str, model: str, kind: FailureKind | None, detail: str) -> VLMSetupError | None:
    """The fatal error for a failure of ``kind`` (None if it is an ordinary, counted failure).
    ``detail`` must already be scrubbed of the key (every failure message is)."""
    if kind == FailureKind.AUTH:
        return VLMSetupError(
            f"the {provider} API refused the credentials for model {model} ({detail[:200]}); "
            "check the API key (its environment variable, e.g. $ANTHROPIC_API_KEY) and its permissions"
        )
    if kind == FailureKind.NOT_FOUND:
        return VLMSetupError(
            f"the {provider} API has no model {model!r} at this endpoint ({detail[:200]}); "
            "check --model / vlm.model and the base URL"
        )
    return None


def raise_if_fatal(*results: VLMResult | None) -> None:
    """Raise the :class:`VLMSetupError` of the first result that failed fatally (a key revoked
    mid-run, or an endpoint no preflight could check): every later call would fail the same way."""
    for r in results:
        if r is not None and not r.ok:
            fatal = fatal_error(r.provider, r.model, r.failure, r.error or "")
            if fatal is not None:
                raise fatal


class ParseStatus(enum.StrEnum):
    """How an answer's text became (or did not become) a result."""

    OK = "ok"
    """Strict JSON, valid against the schema, nothing changed."""
    REPAIRED = "repaired"
    """Accepted after a documented repair (actions clipped to [-1, 1], prose stripped when allowed)."""
    FAILED = "failed"
    """An answer arrived but was rejected; ``VLMResult.failure`` says why."""
    NONE = "none"
    """No answer to parse: the call failed first, or the provider is not a language model."""


@dataclasses.dataclass(frozen=True)
class Usage:
    """Token counts reported by the API for one call (zeros for local providers and cache hits)."""

    input_tokens: int = 0
    """Uncached input tokens."""
    output_tokens: int = 0
    """Output tokens, thinking included (what is billed)."""
    cache_creation_input_tokens: int = 0
    """Input tokens written to the prompt cache."""
    cache_read_input_tokens: int = 0
    """Input tokens read from the prompt cache."""

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> Usage:
        d = d or {}
        return cls(**{f.name: int(d.get(f.name) or 0) for f in dataclasses.fields(cls)})


def canonical_task(task: str) -> str:
    """``"FetchPush-v4"`` -> ``"FetchPush"`` (the registry name used everywhere in this layer)."""
    return task[: -len("-v4")] if task.endswith("-v4") else task


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeRecord:
    """One finished (normally failed) episode, on the host: what any provider needs to answer.

    Built by the trainer from its rollout arrays when a failed episode passes the
    :class:`~mjx_vcf.vlm.runtime.gate.CallGate`. Arrays are copied to numpy here so that the record is safe
    to hand to a worker thread while the device keeps training. Keyframe images come from
    ``frames`` when present, else are rendered from ``states``; providers that fork the simulator
    (the oracle) need ``states`` at the failure step.
    """

    task: str
    """Registry name, e.g. ``"FetchPush"`` (a ``-v4`` suffix is stripped)."""
    obs: np.ndarray
    """Observations [T+1, obs_dim] (25 for object tasks, 10 for Reach), float32."""
    achieved_goal: np.ndarray
    """Achieved goals [T+1, 3]."""
    desired_goal: np.ndarray
    """The episode's desired goal [3]."""
    actions: np.ndarray
    """Actions taken [T, 4]."""
    episode_id: int
    """Unique id of this episode (monotone over the run): results carry it for stale checks."""
    slot: int = -1
    """Replay-buffer slot that holds the episode (-1 if none): the buffer drops a result whose
    ``(slot, episode_id)`` no longer matches what the slot holds."""
    success: bool = False
    """Whether the episode succeeded (the gate only forwards failures)."""
    frames: Mapping[int, np.ndarray] | None = None
    """Pre-rendered RGB uint8 frames [H, W, 3] by env step (any subset of 0..T)."""
    states: Mapping[int, Any] | None = None
    """Unbatched env ``State`` pytrees by env step (any subset of 0..T), host or device arrays."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "task", canonical_task(self.task))
        set_(self, "obs", np.asarray(self.obs, np.float32))
        set_(self, "achieved_goal", np.asarray(self.achieved_goal, np.float32))
        set_(self, "desired_goal", np.asarray(self.desired_goal, np.float32).reshape(3))
        set_(self, "actions", np.asarray(self.actions, np.float32))
        if self.obs.ndim != 2 or self.achieved_goal.shape != (self.obs.shape[0], 3):
            raise ValueError(
                f"obs [T+1, d] and achieved_goal [T+1, 3] must agree; got {self.obs.shape}, "
                f"{self.achieved_goal.shape}"
            )
        if self.actions.shape != (self.obs.shape[0] - 1, ACTION_DIM):
            raise ValueError(
                f"actions must be [T, 4] with T = {self.obs.shape[0] - 1}; got {self.actions.shape}"
            )
        if self.frames is not None:
            set_(self, "frames", {int(k): np.asarray(v) for k, v in self.frames.items()})
        if self.states is not None:
            set_(self, "states", {int(k): v for k, v in self.states.items()})

    @property
    def T(self) -> int:
        """Episode length in env steps (observations are 0..T)."""
        return int(self.actions.shape[0])

    @classmethod
    def from_rollout(
        cls,
        task: str,
        obs: Any,
        achieved_goal: Any,
        desired_goal: Any,
        actions: Any,
        episode_id: int,
        slot: int = -1,
        success: bool = False,
        states: Sequence[Any] | Mapping[int, Any] | None = None,
        frames: Sequence[np.ndarray] | Mapping[int, np.ndarray] | np.ndarray | None = None,
    ) -> EpisodeRecord:
        """Build from per-step sequences: ``states[t]`` / ``frames[t]`` for t = 0..T (lists or
        arrays), or mappings step -> value for a subset."""

        def as_map(x: Any) -> Mapping[int, Any] | None:
            if x is None or isinstance(x, Mapping):
                return x
            return dict(enumerate(x))

        return cls(
            task=task,
            obs=np.asarray(obs),
            achieved_goal=np.asarray(achieved_goal),
            desired_goal=np.asarray(desired_goal),
            actions=np.asarray(actions),
            episode_id=int(episode_id),
            slot=int(slot),
            success=bool(success),
            states=as_map(states),
            frames=as_map(frames),
        )


@dataclasses.dataclass(frozen=True)
class Localisation:
    """Where the episode's failure became inevitable."""

    frame_index: int
    """Keyframe index in 0..K-1 (for step-level localisers: the nearest keyframe)."""
    step: int
    """Env timestep in 0..T (the keyframe's step, or the exact step for step-level localisers)."""
    reasoning: str = ""
    """The model's (or the rule's) one-line justification."""


@dataclasses.dataclass(frozen=True, eq=False)
class Proposal:
    """A counterfactual correction for one failed episode."""

    variant: str
    """Which prompt/rule produced it: ACTION, ACHIEVED_GOAL, NARRATIVE or ALL."""
    start_step: int
    """Env step the correction starts from (the fork point for the verifier)."""
    actions: np.ndarray | None = None
    """[n, 4] float32 in [-1, 1], n <= max_steps (ACTION, ALL; geometric and oracle too)."""
    corrective_position: np.ndarray | None = None
    """[3] world-frame position the achieved goal should reach (ACHIEVED_GOAL, ALL)."""
    failure_frame_index: int | None = None
    """The failure keyframe this proposal names itself (ALL answers carry one)."""
    text: str = ""
    """Reasoning or narrative text."""
    n_clipped: int = 0
    """Action entries clipped into [-1, 1] by the parser."""
    teleport_distance: float | None = None
    """||corrective_position - desired_goal|| in metres (None without a position)."""

    @property
    def teleport_collapse(self) -> bool | None:
        """Corrective position within 5 cm of the desired goal: the goal was copied, not reasoned."""
        if self.teleport_distance is None:
            return None
        return bool(self.teleport_distance < TELEPORT_RADIUS_M)


@dataclasses.dataclass(frozen=True)
class Judgement:
    """A judge's scores of one proposal (Table 1 columns)."""

    plausibility: float
    """In [0, 1]: physically feasible and sensible for this robot and scene."""
    goal_progress: float
    """In [0, 1]: how far carrying it out would move the achieved goal towards the desired goal."""
    reasoning: str = ""


@dataclasses.dataclass(frozen=True, eq=False)
class VLMResult:
    """The typed outcome of one provider call. Never an exception: check ``ok``.

    ``provider`` names what produced the payload ("anthropic", "openai-compatible", "geometric",
    "oracle"): a stand-in's output is never labelled as a VLM's. ``served_by`` says how it was
    obtained ("live", "cache", "replay", "local").
    """

    call: CallKind
    variant: str
    provider: str
    model: str
    episode_id: int
    slot: int
    ok: bool
    failure: FailureKind | None = None
    error: str = ""
    """Human-readable failure detail (secrets scrubbed)."""
    parse_status: ParseStatus = ParseStatus.NONE
    repairs: tuple[str, ...] = ()
    """Repairs applied to an accepted answer (e.g. ``"clipped_actions"``)."""
    localisation: Localisation | None = None
    proposal: Proposal | None = None
    judgement: Judgement | None = None
    keyframe_steps: tuple[int, ...] = ()
    """Env step of each keyframe sent (frame index -> timestep)."""
    template_hash: str = ""
    """sha256 of the prompt template file the query used ("" for rule-based providers)."""
    prompt_hash: str = ""
    """sha256 of the whole rendered query (text, captions, images, schema)."""
    usage: Usage = Usage()
    cost_usd: float = 0.0
    latency_s: float = 0.0
    retries: int = 0
    served_by: str = "live"
    provenance: str = ""
    """Where the answer came from: "api", "hand_written_fixture", "geometric-rules-v1", ..."""
    raw_text: str | None = None
    """The model's raw answer text, kept for debugging and cassettes."""

    def is_stale(self, slot_episode_id: int) -> bool:
        """True when the buffer slot now holds a different episode than this result is about."""
        return int(slot_episode_id) != self.episode_id

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable dict (arrays as lists, enums as strings)."""
        return _jsonable(dataclasses.asdict(self))


BUDGET_FAILURES: frozenset[str] = frozenset({FailureKind.BUDGET_EXHAUSTED.value, FailureKind.COST_CAP.value})
"""Calls our own cost guard refused: never sent, so no evidence about the model."""


def budget_refused(results: Sequence[Mapping[str, Any] | None]) -> bool:
    """Whether any of an episode's call results (``VLMResult.to_json()`` dicts) was refused by
    the cost guard: such an episode says nothing about the model, so tables count it apart."""
    return any(r is not None and r.get("failure") in BUDGET_FAILURES for r in results)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, enum.Enum):
        return x.value
    if isinstance(x, np.generic):
        return x.item()
    return x
