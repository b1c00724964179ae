"""Versioned prompt templates: the plain-text files in ``prompts/``, rendered with named fields.

Why a custom renderer instead of ``str.format``: the paper's localiser template (Appendix A,
kept verbatim in ``prompts/localise.txt``) contains literal braces (``{0,...,K-1}`` and the JSON
example), so only ``{identifier}`` placeholders that a template declares are substituted and every
other brace is left alone. Each template's version is the sha256 of its file text; it is recorded
in every query, answer, cache entry and cassette, so an edited prompt can never be served a stale
answer.

Goal blindness is structural: templates flagged ``goal_blind`` (every proposer except ALL) raise if
handed the desired goal, so the coordinates cannot leak into ACTION or ACHIEVED_GOAL prompts by
accident; ALL (the teleport-collapse variant) and the JUDGE receive it on purpose.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mjx_vcf.vlm.core.types import canonical_task

PROMPTS_DIR_ENV = "MJX_VCF_PROMPTS_DIR"
"""Environment variable that overrides the template directory (default: ``<repo>/prompts``)."""

DEFAULT_PROMPTS_DIR = Path(__file__).resolve().parents[3] / "prompts"

TEMPLATE_FILES: dict[str, str] = {
    "LOCALISE": "localise.txt",
    "ACTION": "action.txt",
    "ACHIEVED_GOAL": "achieved_goal.txt",
    "NARRATIVE": "narrative.txt",
    "ALL": "all.txt",
    "JUDGE": "judge.txt",
}
"""Template name -> file in the prompts directory."""

GOAL_BLIND: frozenset[str] = frozenset({"LOCALISE", "ACTION", "ACHIEVED_GOAL", "NARRATIVE"})
"""Templates that must never see the desired goal (ALL and JUDGE do, by design)."""

CAPTION_FILE = "frame_caption.txt"
DESCRIPTIONS_FILE = "task_descriptions.txt"
GOAL_FIELDS: frozenset[str] = frozenset({"desired_goal"})

_FIELD = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def format_vec(v: Any, decimals: int = 3) -> str:
    """A position as the prompts show it: ``[1.234, 0.750, 0.425]`` (millimetre precision)."""
    return "[" + ", ".join(f"{float(x):.{decimals}f}" for x in np.asarray(v, np.float64).reshape(-1)) + "]"


@dataclasses.dataclass(frozen=True)
class Template:
    """One prompt template file."""

    name: str
    """Template name, e.g. ``"LOCALISE"``."""
    text: str
    """File text without its final newline: what is rendered."""
    sha256: str
    """sha256 of the file's full text: the template's version."""
    fields: frozenset[str]
    """The ``{identifier}`` placeholders the text declares."""
    goal_blind: bool
    """Whether rendering refuses a desired goal."""

    def render(self, values: Mapping[str, Any]) -> str:
        """Substitute every declared field; missing fields and (for goal-blind templates) goal
        fields raise, because both are programming errors, not model errors."""
        if self.goal_blind and GOAL_FIELDS & set(values):
            raise ValueError(
                f"template {self.name} is goal-blind and must not be given {sorted(GOAL_FIELDS)}"
            )
        missing = self.fields - set(values)
        if missing:
            raise KeyError(f"template {self.name} needs fields {sorted(missing)}")
        return _FIELD.sub(
            lambda m: str(values[m.group(1)]) if m.group(1) in self.fields else m.group(0), self.text
        )


def _load_template(name: str, path: Path, goal_blind: bool) -> Template:
    raw = path.read_text(encoding="utf-8")
    text = raw[:-1] if raw.endswith("\n") else raw
    return Template(
        name=name,
        text=text,
        sha256=sha256_text(raw),
        fields=frozenset(_FIELD.findall(text)),
        goal_blind=goal_blind,
    )


def _parse_descriptions(text: str) -> dict[str, dict[str, str]]:
    sets: dict[str, dict[str, str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        key, _, sentence = line.partition("=")
        set_name, _, task = key.strip().partition(".")
        if not sentence.strip() or not task:
            raise ValueError(f"bad task-description line {line!r} (want '<set>.<env> = <sentence>')")
        sets.setdefault(set_name, {})[task] = sentence.strip()
    return sets


@dataclasses.dataclass(frozen=True)
class PromptLibrary:
    """All templates of one prompts directory, plus the per-env task sentences and frame caption."""

    directory: Path
    templates: Mapping[str, Template]
    caption: Template
    descriptions: Mapping[str, Mapping[str, str]]
    """Description set name ("paper", "scene") -> env name -> sentence."""
    descriptions_sha256: str

    @classmethod
    def load(cls, directory: str | os.PathLike[str] | None = None) -> PromptLibrary:
        d = Path(directory or os.environ.get(PROMPTS_DIR_ENV) or DEFAULT_PROMPTS_DIR)
        templates = {
            name: _load_template(name, d / f, name in GOAL_BLIND) for name, f in TEMPLATE_FILES.items()
        }
        raw = (d / DESCRIPTIONS_FILE).read_text(encoding="utf-8")
        return cls(
            directory=d,
            templates=templates,
            caption=_load_template("CAPTION", d / CAPTION_FILE, True),
            descriptions=_parse_descriptions(raw),
            descriptions_sha256=sha256_text(raw),
        )

    def template(self, name: str) -> Template:
        try:
            return self.templates[name]
        except KeyError:
            raise ValueError(f"unknown template {name!r}; valid: {', '.join(self.templates)}") from None

    def task_description(self, task: str, description_set: str = "paper") -> str:
        task = canonical_task(task)
        try:
            return self.descriptions[description_set][task]
        except KeyError:
            raise ValueError(f"no task description for {task!r} in set {description_set!r}") from None

    def captions(self, steps: Sequence[int], T: int) -> tuple[str, ...]:
        return tuple(self.caption.render({"index": i, "step": s, "T": T}) for i, s in enumerate(steps))

    def version(self) -> dict[str, str]:
        """Every file's hash, for run metadata."""
        out = {name: t.sha256 for name, t in self.templates.items()}
        out["CAPTION"] = self.caption.sha256
        out["TASK_DESCRIPTIONS"] = self.descriptions_sha256
        return out


@functools.cache
def default_library() -> PromptLibrary:
    """The library of the default prompts directory, loaded once per process."""
    return PromptLibrary.load()
