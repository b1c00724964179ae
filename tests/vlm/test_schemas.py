"""Answer parsing: every malformed answer is classified, nothing raises, repairs are explicit."""

from __future__ import annotations

import json

import anthropic
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mjx_vcf.vlm.core.schemas import ParsePolicy, answer_schema, parse_answer, validate
from mjx_vcf.vlm.core.types import PROPOSAL_VARIANTS, FailureKind, ParseStatus

K = 5
VALID = {
    "LOCALISE": {"failure_frame_index": 2, "reasoning": "contact lost"},
    "ACTION": {"actions": [[0.1, -0.2, 0.0, 1.0]] * 3, "reasoning": "push"},
    "ACHIEVED_GOAL": {"corrective_position": [1.3, 0.7, 0.45], "reasoning": "closer"},
    "NARRATIVE": {"what_went_wrong": "missed", "corrective_behaviour": "aim left"},
    "ALL": {
        "failure_frame_index": 1,
        "corrective_position": [1.3, 0.7, 0.45],
        "actions": [[0.0, 0.0, 0.5, -1.0]],
        "reasoning": "r",
    },
    "JUDGE": {"plausibility": 0.25, "goal_progress": 1.0, "reasoning": "ok"},
}


@pytest.mark.parametrize("variant", list(VALID))
def test_valid_answers_parse_and_schemas_are_api_compatible(variant: str) -> None:
    schema = answer_schema(variant, K)
    assert validate(VALID[variant], schema) == []
    assert anthropic.transform_schema(schema)["additionalProperties"] is False
    parsed = parse_answer(json.dumps(VALID[variant]), variant, K)
    assert parsed.status == ParseStatus.OK and parsed.value == VALID[variant]


BAD = [
    ("LOCALISE", "", FailureKind.EMPTY),
    ("LOCALISE", "   \n", FailureKind.EMPTY),
    ("LOCALISE", "The failure is at frame 2.", FailureKind.NOT_JSON),
    ("LOCALISE", '{"failure_frame_index": 2, "reasoning": ', FailureKind.NOT_JSON),
    (
        "LOCALISE",
        'Answer: {"failure_frame_index": 2, "reasoning": "x"} hope this helps',
        FailureKind.PROSE_AROUND_JSON,
    ),
    ("LOCALISE", '```json\n{"failure_frame_index": 2, "reasoning": "x"}\n```', FailureKind.PROSE_AROUND_JSON),
    ("LOCALISE", "[2]", FailureKind.NOT_OBJECT),
    ("LOCALISE", '"2"', FailureKind.NOT_OBJECT),
    ("LOCALISE", '{"failure_frame_index": 2}', FailureKind.WRONG_KEYS),
    ("LOCALISE", '{"failure_frame_index": 2, "reasoning": "x", "confidence": 0.9}', FailureKind.WRONG_KEYS),
    ("LOCALISE", '{"frame": 2, "reasoning": "x"}', FailureKind.WRONG_KEYS),
    (
        "LOCALISE",
        '{"failure_frame_index": 2, "failure_frame_index": 3, "reasoning": "x"}',
        FailureKind.WRONG_KEYS,
    ),
    ("LOCALISE", '{"failure_frame_index": 5, "reasoning": "x"}', FailureKind.INDEX_OUT_OF_RANGE),
    ("LOCALISE", '{"failure_frame_index": -1, "reasoning": "x"}', FailureKind.INDEX_OUT_OF_RANGE),
    ("LOCALISE", '{"failure_frame_index": 1e400, "reasoning": "x"}', FailureKind.NON_FINITE),
    ("LOCALISE", '{"failure_frame_index": 2.5, "reasoning": "x"}', FailureKind.WRONG_TYPE),
    ("LOCALISE", '{"failure_frame_index": "2", "reasoning": "x"}', FailureKind.WRONG_TYPE),
    ("LOCALISE", '{"failure_frame_index": true, "reasoning": "x"}', FailureKind.WRONG_TYPE),
    ("LOCALISE", '{"failure_frame_index": NaN, "reasoning": "x"}', FailureKind.NON_FINITE),
    ("ACTION", '{"actions": [], "reasoning": "x"}', FailureKind.ACTION_SHAPE),
    ("ACTION", '{"actions": [[0.1, 0.2, 0.3]], "reasoning": "x"}', FailureKind.ACTION_SHAPE),
    ("ACTION", '{"actions": [0.1, 0.2, 0.3, 0.4], "reasoning": "x"}', FailureKind.ACTION_SHAPE),
    ("ACTION", '{"actions": "push left", "reasoning": "x"}', FailureKind.ACTION_SHAPE),
    ("ACTION", json.dumps({"actions": [[0.0] * 4] * 51, "reasoning": "x"}), FailureKind.ACTION_SHAPE),
    ("ACTION", '{"actions": [[0.1, Infinity, 0.0, 0.0]], "reasoning": "x"}', FailureKind.NON_FINITE),
    ("ACTION", '{"actions": [[0.1, -Infinity, 0.0, 0.0]], "reasoning": "x"}', FailureKind.NON_FINITE),
    ("ACTION", '{"actions": [[0.1, "up", 0.0, 0.0]], "reasoning": "x"}', FailureKind.WRONG_TYPE),
    ("ACHIEVED_GOAL", '{"corrective_position": [1.3, 0.7], "reasoning": "x"}', FailureKind.WRONG_TYPE),
    (
        "ACHIEVED_GOAL",
        '{"corrective_position": [1.3, 0.7, -0.2], "reasoning": "x"}',
        FailureKind.OUT_OF_RANGE,
    ),
    ("ACHIEVED_GOAL", '{"corrective_position": [130, 70, 45], "reasoning": "cm"}', FailureKind.OUT_OF_RANGE),
    ("JUDGE", '{"plausibility": 1.3, "goal_progress": 0.5, "reasoning": "x"}', FailureKind.OUT_OF_RANGE),
    ("JUDGE", '{"plausibility": "high", "goal_progress": 0.5, "reasoning": "x"}', FailureKind.WRONG_TYPE),
]


@pytest.mark.parametrize(("variant", "text", "kind"), BAD)
def test_malformed_answers_are_classified(variant: str, text: str, kind: FailureKind) -> None:
    parsed = parse_answer(text, variant, K)
    assert parsed.status == ParseStatus.FAILED
    assert parsed.failure == kind, parsed.detail


def test_stop_reasons() -> None:
    assert (
        parse_answer('{"actions": [[0.1', "ACTION", K, stop_reason="max_tokens").failure
        == FailureKind.TRUNCATED
    )
    assert parse_answer("", "ACTION", K, stop_reason="refusal").failure == FailureKind.REFUSAL
    ok = parse_answer(json.dumps(VALID["LOCALISE"]), "LOCALISE", K, stop_reason="max_tokens")
    assert ok.status == ParseStatus.OK  # complete despite hitting the cap


def test_documented_repairs() -> None:
    clipped = parse_answer('{"actions": [[1.7, -3, 0.5, 1.0]], "reasoning": "x"}', "ACTION", K)
    assert clipped.status == ParseStatus.REPAIRED and clipped.n_clipped == 2
    assert clipped.value is not None and clipped.value["actions"] == [[1.0, -1.0, 0.5, 1.0]]
    strict = parse_answer(
        '{"actions": [[1.7, 0, 0, 0]], "reasoning": "x"}', "ACTION", K, ParsePolicy(clip_actions=False)
    )
    assert strict.failure == FailureKind.OUT_OF_RANGE
    prose = 'Here you go: {"failure_frame_index": 1, "reasoning": "x"}'
    lenient = parse_answer(prose, "LOCALISE", K, ParsePolicy(allow_prose=True))
    assert lenient.status == ParseStatus.REPAIRED and lenient.repairs == ("stripped_prose",)
    assert parse_answer("2.0", "LOCALISE", K).failure == FailureKind.NOT_OBJECT
    assert parse_answer('{"failure_frame_index": 2.0, "reasoning": "x"}', "LOCALISE", K).ok


# -- fuzzing -------------------------------------------------------------------------------------
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=20), children, max_size=5)
    ),
    max_leaves=30,
)
variants = st.sampled_from([*PROPOSAL_VARIANTS, "LOCALISE", "JUDGE"])
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _check(parsed) -> None:
    assert parsed.status in ParseStatus
    if parsed.ok:
        assert parsed.value is not None and parsed.failure is None
    else:
        assert parsed.status == ParseStatus.FAILED and isinstance(parsed.failure, FailureKind)
        assert parsed.failure != FailureKind.INTERNAL, parsed.detail


@FUZZ
@given(text=st.text(max_size=200), variant=variants)
def test_fuzz_arbitrary_text(text: str, variant: str) -> None:
    _check(parse_answer(text, variant, K))


@FUZZ
@given(value=json_values, variant=variants, wrap=st.sampled_from(["", "prose", "fence"]))
def test_fuzz_arbitrary_json(value, variant: str, wrap: str) -> None:
    text = json.dumps(value)
    text = {"": text, "prose": f"Answer: {text} thanks", "fence": f"```json\n{text}\n```"}[wrap]
    _check(parse_answer(text, variant, K))


@FUZZ
@given(variant=st.sampled_from(list(VALID)), key=st.text(max_size=20), value=json_values, drop=st.booleans())
def test_fuzz_mutated_valid_answers(variant: str, key: str, value, drop: bool) -> None:
    answer = json.loads(json.dumps(VALID[variant]))
    target = next(iter(answer)) if drop else (key if key else next(iter(answer)))
    if drop:
        answer.pop(target)
    else:
        answer[target] = value
    _check(parse_answer(json.dumps(answer), variant, K))


@FUZZ
@given(
    rows=st.lists(
        st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**30), 10**30), max_size=6),
        max_size=60,
    )
)
def test_fuzz_action_matrices(rows) -> None:
    parsed = parse_answer(json.dumps({"actions": rows, "reasoning": "r"}), "ACTION", K)
    _check(parsed)
    if parsed.ok:
        assert parsed.value is not None
        assert all(len(r) == 4 and all(-1.0 <= x <= 1.0 for x in r) for r in parsed.value["actions"])
        assert 1 <= len(parsed.value["actions"]) <= 50
