"""Answer schemas per template, a small JSON-Schema validator, and the never-raising answer parser.

Why our own validator: ``jsonschema`` is not a dependency, and we need each violation *classified*
(wrong keys vs. index out of range vs. wrong action shape ...) for the parse-failure metrics, which
generic validators do not give. The validator implements exactly the subset the schemas use:
``type`` (object, array, string, integer, number), ``properties``, ``required``,
``additionalProperties: false``, ``items``, ``minItems``, ``maxItems``, ``minimum``, ``maximum``.

The same schema dicts are sent to the model (Anthropic structured outputs after
``anthropic.transform_schema``; OpenAI-compatible ``response_format``) and used here, so what the
model is constrained to and what we accept cannot drift apart.

Documented repairs and rejections (:class:`ParsePolicy`):

* action entries outside [-1, 1] are **clipped** (the env clips them anyway); the result is
  ``REPAIRED`` with ``n_clipped`` set. NaN/inf anywhere is **rejected** (``non_finite``).
* ``failure_frame_index`` outside 0..K-1 is **rejected** (``index_out_of_range``); an integral
  float (``2.0``) is accepted as an integer, ``2.5`` and ``true`` are not.
* judge scores outside [0, 1] and corrective positions outside the workspace box are
  **rejected** (``out_of_range``): a score of 1.3 or a goal under the floor says the answer is
  confused, and silently clipping it would hide that.
* prose or code fences around an otherwise valid object are **rejected** (``prose_around_json``)
  unless ``allow_prose`` is set, in which case the object is used and the repair recorded.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from envs.tasks import TASKS, WORKSPACE_HIGH, WORKSPACE_LOW
from mjx_vcf.vlm.core.types import (
    ACTION_DIM,
    FailureKind,
    Judgement,
    Localisation,
    ParseStatus,
    Proposal,
)

MAX_ACTION_STEPS = max(t.max_episode_steps for t in TASKS.values())
"""The verifier's rollout horizon N (one Fetch episode, from the task registry)."""


# ------------------------------------------------------------------------------------------------
# schemas
# ------------------------------------------------------------------------------------------------
def _obj(properties: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": dict(properties),
        "required": list(properties),
        "additionalProperties": False,
    }


def _index_schema(K: int) -> dict[str, Any]:
    return {"type": "integer", "minimum": 0, "maximum": K - 1, "description": "keyframe index"}


def _actions_schema(max_steps: int) -> dict[str, Any]:
    row = {
        "type": "array",
        "items": {"type": "number", "minimum": -1.0, "maximum": 1.0},
        "minItems": ACTION_DIM,
        "maxItems": ACTION_DIM,
        "description": "[dx, dy, dz, gripper]",
    }
    return {"type": "array", "items": row, "minItems": 1, "maxItems": max_steps}


_POSITION = {
    "type": "array",
    "items": {"type": "number"},
    "minItems": 3,
    "maxItems": 3,
    "description": "[x, y, z] in metres, world frame",
}
_TEXT = {"type": "string"}
_SCORE = {"type": "number", "minimum": 0.0, "maximum": 1.0}


def answer_schema(variant: str, K: int, max_steps: int = MAX_ACTION_STEPS) -> dict[str, Any]:
    """The JSON schema a ``variant`` answer must satisfy, for ``K`` keyframes."""
    if variant == "LOCALISE":
        return _obj({"failure_frame_index": _index_schema(K), "reasoning": _TEXT})
    if variant == "ACTION":
        return _obj({"actions": _actions_schema(max_steps), "reasoning": _TEXT})
    if variant == "ACHIEVED_GOAL":
        return _obj({"corrective_position": _POSITION, "reasoning": _TEXT})
    if variant == "NARRATIVE":
        return _obj({"what_went_wrong": _TEXT, "corrective_behaviour": _TEXT})
    if variant == "ALL":
        return _obj(
            {
                "failure_frame_index": _index_schema(K),
                "corrective_position": _POSITION,
                "actions": _actions_schema(max_steps),
                "reasoning": _TEXT,
            }
        )
    if variant == "JUDGE":
        return _obj({"plausibility": _SCORE, "goal_progress": _SCORE, "reasoning": _TEXT})
    raise ValueError(f"no schema for variant {variant!r}")


# ------------------------------------------------------------------------------------------------
# validator
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SchemaError:
    """One violation: where (JSON path) and which rule."""

    path: tuple[str | int, ...]
    code: str
    """``type``, ``non_finite``, ``required``, ``additional``, ``minItems``, ``maxItems``,
    ``minimum`` or ``maximum``."""


_MAX_ERRORS = 16


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_finite(x: int | float) -> bool:
    """``math.isfinite`` that also takes ints too large for a float (JSON allows them)."""
    return isinstance(x, int) or math.isfinite(x)


def validate(value: Any, schema: Mapping[str, Any], path: tuple[str | int, ...] = ()) -> list[SchemaError]:
    """Violations of ``schema`` by ``value`` (at most a handful; empty when valid)."""
    errors: list[SchemaError] = []
    _validate(value, schema, path, errors)
    return errors


def _validate(
    value: Any, schema: Mapping[str, Any], path: tuple[str | int, ...], errors: list[SchemaError]
) -> None:
    if len(errors) >= _MAX_ERRORS:
        return
    kind = schema.get("type")
    if kind == "object":
        if not isinstance(value, dict):
            errors.append(SchemaError(path, "type"))
            return
        props: Mapping[str, Any] = schema.get("properties", {})
        errors.extend(
            SchemaError((*path, k), "required") for k in schema.get("required", ()) if k not in value
        )
        if schema.get("additionalProperties") is False:
            errors.extend(SchemaError((*path, k), "additional") for k in value if k not in props)
        for k, sub in props.items():
            if k in value:
                _validate(value[k], sub, (*path, k), errors)
        return
    if kind == "array":
        if not isinstance(value, list):
            errors.append(SchemaError(path, "type"))
            return
        if "minItems" in schema and len(value) < schema["minItems"]:
            errors.append(SchemaError(path, "minItems"))
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            errors.append(SchemaError(path, "maxItems"))
        items = schema.get("items")
        if items is not None:
            for i, v in enumerate(value):
                if len(errors) >= _MAX_ERRORS:
                    return
                _validate(v, items, (*path, i), errors)
        return
    if kind == "string":
        if not isinstance(value, str):
            errors.append(SchemaError(path, "type"))
        return
    if kind in ("number", "integer"):
        if not _is_number(value):
            errors.append(SchemaError(path, "type"))
            return
        if not _is_finite(value):
            errors.append(SchemaError(path, "non_finite"))
            return
        if kind == "integer" and isinstance(value, float) and not value.is_integer():
            errors.append(SchemaError(path, "type"))
            return
        if "minimum" in schema and value < schema["minimum"]:
            errors.append(SchemaError(path, "minimum"))
        if "maximum" in schema and value > schema["maximum"]:
            errors.append(SchemaError(path, "maximum"))
        return
    raise ValueError(f"schema type {kind!r} is outside the supported subset")


_PRIORITY = (
    FailureKind.NOT_OBJECT,
    FailureKind.NON_FINITE,
    FailureKind.WRONG_KEYS,
    FailureKind.ACTION_SHAPE,
    FailureKind.WRONG_TYPE,
    FailureKind.INDEX_OUT_OF_RANGE,
    FailureKind.OUT_OF_RANGE,
)


def classify(error: SchemaError) -> FailureKind:
    """Which failure kind a schema violation counts as."""
    path, code = error.path, error.code
    head = path[0] if path else None
    if not path and code == "type":
        return FailureKind.NOT_OBJECT
    if code == "non_finite":
        return FailureKind.NON_FINITE
    if code in ("required", "additional"):
        return FailureKind.WRONG_KEYS
    if head == "actions" and (code in ("minItems", "maxItems") or (code == "type" and len(path) <= 2)):
        return FailureKind.ACTION_SHAPE
    if code in ("type", "minItems", "maxItems"):
        return FailureKind.WRONG_TYPE
    if head == "failure_frame_index":
        return FailureKind.INDEX_OUT_OF_RANGE
    return FailureKind.OUT_OF_RANGE


# ------------------------------------------------------------------------------------------------
# parser
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ParsePolicy:
    """How strictly answers are read (see the module docstring for each rule)."""

    allow_prose: bool = False
    """Accept a valid object wrapped in prose/code fences (recorded as a repair). Off: the paper's
    prompts ask for strict JSON, and the parse rate should measure that."""
    clip_actions: bool = True
    """Clip finite action entries into [-1, 1] instead of rejecting the whole sequence."""
    max_steps: int = MAX_ACTION_STEPS
    """Longest accepted action sequence; longer ones are rejected (``action_shape``)."""


@dataclasses.dataclass(frozen=True)
class ParsedAnswer:
    """The parser's verdict on one answer text."""

    status: ParseStatus
    value: dict[str, Any] | None = None
    """The validated JSON object (after repairs); None unless status is OK or REPAIRED."""
    failure: FailureKind | None = None
    detail: str = ""
    repairs: tuple[str, ...] = ()
    n_clipped: int = 0

    @property
    def ok(self) -> bool:
        return self.status in (ParseStatus.OK, ParseStatus.REPAIRED)


class _NonFinite(ValueError):
    pass


def _reject_constant(name: str) -> Any:
    raise _NonFinite(name)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _Duplicate(k)
        out[k] = v
    return out


class _Duplicate(ValueError):
    pass


def _loads(text: str) -> Any:
    return json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)


_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)


def _embedded_object(text: str) -> str | None:
    """The JSON object inside prose: a fenced block, else the outermost ``{...}`` span."""
    m = _FENCE.search(text)
    if m:
        inner = m.group(1).strip()
        if inner.startswith("{"):
            return inner
    start, end = text.find("{"), text.rfind("}")
    if start < 0 or end <= start:
        return None
    return text[start : end + 1]


def _clip_actions(value: Any) -> int:
    """Clip finite numeric action entries into [-1, 1] in place; returns how many changed."""
    if not isinstance(value, dict) or not isinstance(value.get("actions"), list):
        return 0
    n = 0
    for row in value["actions"]:
        if not isinstance(row, list):
            continue
        for j, x in enumerate(row):
            if _is_number(x) and _is_finite(x) and not -1.0 <= x <= 1.0:
                row[j] = 1.0 if x > 0 else -1.0
                n += 1
    return n


def _outside_workspace(value: dict[str, Any]) -> bool:
    pos = value.get("corrective_position")
    if pos is None:
        return False
    return any(not lo <= x <= hi for x, lo, hi in zip(pos, WORKSPACE_LOW, WORKSPACE_HIGH, strict=True))


def _failed(kind: FailureKind, detail: str) -> ParsedAnswer:
    return ParsedAnswer(ParseStatus.FAILED, failure=kind, detail=detail[:500])


def parse_answer(
    text: str | None,
    variant: str,
    K: int,
    policy: ParsePolicy = ParsePolicy(),
    stop_reason: str | None = None,
) -> ParsedAnswer:
    """Parse and validate one answer; never raises (a bug becomes ``internal_error``)."""
    try:
        return _parse(text, variant, K, policy, stop_reason)
    except Exception as e:  # the contract: nothing escapes the provider layer
        return _failed(FailureKind.INTERNAL, f"parser bug: {type(e).__name__}: {e}")


def _parse(
    text: str | None, variant: str, K: int, policy: ParsePolicy, stop_reason: str | None
) -> ParsedAnswer:
    if stop_reason == "refusal":
        return _failed(FailureKind.REFUSAL, "the model refused")
    if text is None or not text.strip():
        if stop_reason == "max_tokens":
            return _failed(FailureKind.TRUNCATED, "max_tokens reached before any text")
        return _failed(FailureKind.EMPTY, "empty answer")
    repairs: list[str] = []
    try:
        value = _loads(text)
    except _NonFinite as e:
        return _failed(FailureKind.NON_FINITE, f"non-finite constant {e}")
    except _Duplicate as e:
        return _failed(FailureKind.WRONG_KEYS, f"duplicate key {e}")
    except (ValueError, RecursionError):
        embedded = _embedded_object(text)
        value = None
        if embedded is not None and embedded != text.strip():
            try:
                value = _loads(embedded)
            except _NonFinite as e:
                return _failed(FailureKind.NON_FINITE, f"non-finite constant {e}")
            except (ValueError, RecursionError):
                value = None
        if value is None:
            kind = FailureKind.TRUNCATED if stop_reason == "max_tokens" else FailureKind.NOT_JSON
            return _failed(kind, f"not JSON: {text[:120]!r}")
        if not policy.allow_prose:
            return _failed(FailureKind.PROSE_AROUND_JSON, f"prose around the JSON object: {text[:120]!r}")
        repairs.append("stripped_prose")
    n_clipped = _clip_actions(value) if policy.clip_actions else 0
    if n_clipped:
        repairs.append("clipped_actions")
    errors = validate(value, answer_schema(variant, K, policy.max_steps))
    if errors:
        kinds = {classify(e) for e in errors}
        kind = next(k for k in _PRIORITY if k in kinds)
        where = ", ".join(f"{'/'.join(map(str, e.path)) or '<root>'}: {e.code}" for e in errors[:4])
        return _failed(kind, where)
    if _outside_workspace(value):
        return _failed(
            FailureKind.OUT_OF_RANGE, f"corrective_position {value['corrective_position']} outside workspace"
        )
    status = ParseStatus.REPAIRED if repairs else ParseStatus.OK
    return ParsedAnswer(status, value=value, repairs=tuple(repairs), n_clipped=n_clipped)


# ------------------------------------------------------------------------------------------------
# validated JSON -> typed payloads
# ------------------------------------------------------------------------------------------------
def to_localisation(value: Mapping[str, Any], keyframe_steps: tuple[int, ...]) -> Localisation:
    i = int(value["failure_frame_index"])
    return Localisation(frame_index=i, step=int(keyframe_steps[i]), reasoning=str(value.get("reasoning", "")))


def to_proposal(
    variant: str,
    value: Mapping[str, Any],
    start_step: int,
    desired_goal: np.ndarray,
    keyframe_steps: tuple[int, ...],
    n_clipped: int = 0,
) -> Proposal:
    """A validated answer as a :class:`Proposal`; ALL answers start at their own failure frame."""
    actions = value.get("actions")
    pos = value.get("corrective_position")
    index = value.get("failure_frame_index")
    if index is not None:
        start_step = int(keyframe_steps[int(index)])
    corrective = None if pos is None else np.asarray(pos, np.float32)
    text = str(value.get("reasoning", ""))
    if variant == "NARRATIVE":
        text = f"{value['what_went_wrong']}\nCorrective behaviour: {value['corrective_behaviour']}"
    return Proposal(
        variant=variant,
        start_step=int(start_step),
        actions=None if actions is None else np.asarray(actions, np.float32).reshape(-1, ACTION_DIM),
        corrective_position=corrective,
        failure_frame_index=None if index is None else int(index),
        text=text,
        n_clipped=n_clipped,
        teleport_distance=None
        if corrective is None
        else float(np.linalg.norm(corrective.astype(np.float64) - np.asarray(desired_goal, np.float64))),
    )


def to_judgement(value: Mapping[str, Any]) -> Judgement:
    return Judgement(
        plausibility=float(value["plausibility"]),
        goal_progress=float(value["goal_progress"]),
        reasoning=str(value.get("reasoning", "")),
    )
