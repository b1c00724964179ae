"""Prompt templates: the paper's localiser verbatim, versioning, and goal blindness."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mjx_vcf.vlm.core.prompts import (
    DEFAULT_PROMPTS_DIR,
    TEMPLATE_FILES,
    PromptLibrary,
    default_library,
    format_vec,
)
from mjx_vcf.vlm.core.query import RawAnswer
from mjx_vcf.vlm.core.types import Proposal
from mjx_vcf.vlm.providers.provider import QueryConfig, VLMProvider

from .conftest import synthetic_record

PAPER_LOCALISER = """You are an expert robotics analyst. The robot is attempting the
following task: {task_description}. Examine the {K} keyframes of
a failed episode shown below. Identify the single keyframe index
in {0,...,K-1} at which the failure became inevitable, and a 1-2
sentence reasoning. Return strict JSON: {"failure_frame_index": i,
"reasoning": s}."""

PAPER_TASKS = {
    "FetchPush": "push the red cube to the green target on the table",
    "FetchPickAndPlace": "pick up the red cube and place it at the floating green target",
    "FetchSlide": "strike the red puck so it slides to the green target",
}


class _NoCall:
    provider, model = "test", "none"

    def complete(self, query):  # pragma: no cover - never called
        return RawAnswer(None)


def _provider() -> VLMProvider:
    return VLMProvider(_NoCall(), QueryConfig(), env_for={})


def test_localiser_is_appendix_a_verbatim() -> None:
    lib = default_library()
    assert lib.template("LOCALISE").text == PAPER_LOCALISER
    for task, sentence in PAPER_TASKS.items():
        assert lib.task_description(task, "paper") == sentence
        assert lib.task_description(task + "-v4", "paper") == sentence
    assert lib.task_description("FetchReach", "paper")  # ours, in the same style


def test_render_keeps_literal_braces_and_substitutes_fields() -> None:
    text = default_library().template("LOCALISE").render({"task_description": "push it", "K": 5})
    assert "Examine the 5 keyframes" in text and "task: push it." in text
    assert "{0,...,K-1}" in text and '{"failure_frame_index": i,' in text
    with pytest.raises(KeyError):
        default_library().template("LOCALISE").render({"K": 5})


def test_every_template_is_hashed_and_recorded_in_queries() -> None:
    lib = default_library()
    for name, filename in TEMPLATE_FILES.items():
        raw = (DEFAULT_PROMPTS_DIR / filename).read_bytes()
        assert lib.template(name).sha256 == hashlib.sha256(raw).hexdigest()
    q = _provider().build_query("LOCALISE", synthetic_record())
    assert q.template_hash == lib.template("LOCALISE").sha256
    assert q.keyframe_steps == (0, 12, 25, 38, 50) and q.K == 5
    assert set(q.aux_hashes) == {"caption", "task_descriptions"}


def test_edited_template_changes_version(tmp_path) -> None:
    for f in [*TEMPLATE_FILES.values(), "frame_caption.txt", "task_descriptions.txt"]:
        (tmp_path / f).write_text((DEFAULT_PROMPTS_DIR / f).read_text())
    (tmp_path / "action.txt").write_text((DEFAULT_PROMPTS_DIR / "action.txt").read_text() + "Be brief.\n")
    edited = PromptLibrary.load(tmp_path)
    assert edited.template("ACTION").sha256 != default_library().template("ACTION").sha256
    assert edited.template("LOCALISE").sha256 == default_library().template("LOCALISE").sha256


def test_goal_blind_templates_refuse_the_goal() -> None:
    for name in ("LOCALISE", "ACTION", "ACHIEVED_GOAL", "NARRATIVE"):
        t = default_library().template(name)
        assert "desired_goal" not in t.fields
        with pytest.raises(ValueError, match="goal-blind"):
            t.render({f: 1 for f in t.fields} | {"desired_goal": "[1, 2, 3]"})
    assert "desired_goal" in default_library().template("ALL").fields


def _goal_strings(goal: np.ndarray) -> list[str]:
    g = np.asarray(goal, np.float64)
    out = [format_vec(g), format_vec(g, 2), format_vec(g, 4), ", ".join(f"{x:.3f}" for x in g)]
    for x in g:
        out += [f"{x:.3f}", f"{x:.4f}", f"{x:.5f}"]
        r = repr(float(np.float32(x)))
        if len(r) >= 5:  # shorter reprs ("1.2") are substrings of too many honest numbers
            out.append(r)
    return out


coords = st.tuples(
    st.floats(1.05, 1.95, allow_nan=False),
    st.floats(0.45, 1.05, allow_nan=False),
    st.floats(0.45, 0.85, allow_nan=False),
)


@settings(max_examples=15, deadline=None)
@given(goal=coords)
def test_action_and_achieved_goal_prompts_never_contain_the_goal(goal: tuple[float, float, float]) -> None:
    record = synthetic_record(desired_goal=goal)
    achieved = record.achieved_goal[-1]
    if np.min(np.abs(np.subtract.outer(np.asarray(goal), achieved))) < 0.01:
        return  # keep every goal number distinguishable from every achieved-goal number
    p = _provider()
    for variant in ("ACTION", "ACHIEVED_GOAL", "NARRATIVE", "LOCALISE"):
        q = p.build_query(variant, record, fork_step=30)
        text = q.prompt + "".join(q.captions)
        for s in _goal_strings(record.desired_goal):
            assert s not in text, (variant, s)
    assert format_vec(record.desired_goal) in p.build_query("ALL", record).prompt
    proposal = Proposal("ACTION", 30, actions=np.zeros((3, 4), np.float32), text="nudge")
    judge = p.build_query("JUDGE", record, fork_step=30, proposal=proposal)
    assert format_vec(record.desired_goal) in judge.prompt and "Action sequence (3 steps" in judge.prompt


def test_achieved_goal_prompt_hands_the_achieved_goal_and_fork_frame() -> None:
    record = synthetic_record()
    q = _provider().build_query("ACHIEVED_GOAL", record, fork_step=30)
    assert format_vec(record.achieved_goal[-1]) in q.prompt
    assert 30 in q.keyframe_steps
    assert f"keyframe {q.keyframe_steps.index(30)} (env step 30 of 50)" in q.prompt
