"""The docs speak of the project, and the commands they promise are the ones that run.

Every tracked text file is grepped for words about how the work on this repository was organised
(numbered work sessions, the tools that ran commands on a GPU host, machines lent for it): a
reader of the project needs the machine and the date a figure was measured on, not that history.
The README's test command is pinned to the one `.ci/run` runs, and the `cuda` extras to jax's pin,
so neither pair can drift apart.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tomllib

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
THIS_FILE = os.path.relpath(os.path.abspath(__file__), ROOT)

WORKPLACE_PATTERNS: tuple[tuple[str, str], ...] = (
    # Numbered work sessions ("session 4's checkpoints", "sessions 5 and 6"): a figure is dated instead.
    (r"\bsessions? \d", "a numbered work session"),
    # A session as a period of work. pytest's own word ("scope='session'", "this test session") and
    # the script name gpu_session.sh (a GPU session on any host) do not match.
    (r"\b(first|second|third|next|this|that|previous|earlier|later|last) session\b", "a work session"),
    # The task text a piece of work was started from.
    (r"\bthe brief\b", "the task text"),
    # Names of the workers that edited the repository.
    (r"\bhelper-\d", "a worker's name"),
    # The development machine is "a 2-core CPU", not a sandbox.
    (r"\bsandbox", "the development machine as a sandbox"),
    # The tool that ran commands on a GPU host, by name, and its "calls".
    (r"`device`", "the GPU-host tool's name"),
    (r"\bdevice (call|tool)s?\b", "a GPU-host tool call"),
    # Machines lent for a while ("no multi-GPU machine was lent").
    (r"\b(lent|lending)\b", "a lent machine"),
    (r"\b(got|gets|get) no machine\b|\bno machine was\b", "a machine not lent"),
    # The tool's arguments and states: its carry list, the folder its output lands in, its warm
    # (still-held) machines and the time it counts.
    (r"\bcarry(ing)?:? `?\[|with `carry`", "the GPU-host tool's carry list"),
    (r"\bfiles_at\b", "the GPU-host tool's output folder"),
    (r"\b(still-)?warm machine\b", "a machine the GPU-host tool keeps warm"),
    (r"\bdevice time\b", "the GPU-host tool's time account"),
    # Paths outside the repository (the development machine's shared folder).
    (r"(\.\./|/work/)shared\b", "a path outside the repository"),
)

MACHINE_OUTPUT_DIRS = ("benchmarks/results/", "results/")
MACHINE_OUTPUT_SUFFIXES = (".json", ".jsonl", ".csv", ".log")
"""Files written by the benchmarks and the grid, not by hand; the .md and .txt notes beside them
are prose and are scanned."""


def _tracked_files() -> list[str]:
    if shutil.which("git") is None or not os.path.exists(os.path.join(ROOT, ".git")):
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [p for p in out.decode().split("\0") if p]


def _text(path: str) -> str | None:
    """The file's text, or None for a binary file (a NUL byte, or not UTF-8)."""
    with open(os.path.join(ROOT, path), "rb") as f:
        data = f.read()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _scanned(path: str) -> bool:
    if path == THIS_FILE:  # it holds the patterns themselves
        return False
    return not (path.startswith(MACHINE_OUTPUT_DIRS) and path.endswith(MACHINE_OUTPUT_SUFFIXES))


def workplace_hits(files: list[str]) -> list[str]:
    """``file:line: what (the line)`` for every line of ``files`` that a pattern matches."""
    compiled = [(re.compile(p, re.IGNORECASE), why) for p, why in WORKPLACE_PATTERNS]
    hits = []
    for path in files:
        if not _scanned(path):
            continue
        text = _text(path)
        if text is None:
            continue
        for number, line in enumerate(text.splitlines(), start=1):
            for pattern, why in compiled:
                if pattern.search(line):
                    hits.append(f"{path}:{number}: {why}: {line.strip()[:160]}")
    return hits


def test_no_workplace_words_in_tracked_files() -> None:
    files = _tracked_files()
    assert len(files) > 50
    hits = workplace_hits(files)
    assert not hits, "words about how the work was organised, not about the project:\n" + "\n".join(hits)


def test_every_pattern_catches_what_it_is_for() -> None:
    """Each pattern matches its example, and pytest's own 'session' and the gpu_session names pass."""
    examples = [
        "measured in session 4",
        "the next session runs it",
        "as the brief says",
        "helper-3 moved it",
        "on the 2-core sandbox",
        "one `device` call",
        "a device call of 10 minutes",
        "No multi-GPU machine was lent",
        "sessions 5 and 6 got no machine",
        'carry [".whl", ".devpkgs"]',
        "tar -xf <files_at>/out.tar",
        "on the still-warm machine",
        "Device time: 1,747 s",
        "see ../shared/paper.md",
    ]
    compiled = [re.compile(p, re.IGNORECASE) for p, _ in WORKPLACE_PATTERNS]
    for example in examples:
        assert any(p.search(example) for p in compiled), example
    for fine in (
        '@pytest.fixture(scope="session")',
        "compiled once per test session",
        "bash benchmarks/gpu_session.sh grid",
        "experiments/gpu_session.yaml",
        "a silent change",
        "the carry of a lax.scan",
        "single-device run",
    ):
        assert not any(p.search(fine) for p in compiled), fine


def _readme_test_command() -> str:
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    section = re.search(r"^## Tests\n(.*?)(?=^## |\Z)", readme, re.M | re.S)
    assert section, "README.md has no '## Tests' section"
    block = re.search(r"```(?:bash)?\n(.*?)```", section.group(1), re.S)
    assert block, "README.md's Tests section has no code block"
    lines = [s.strip() for s in block.group(1).splitlines() if s.strip() and not s.strip().startswith("#")]
    assert len(lines) == 1, f"README.md's test block should hold one command: {lines}"
    return lines[0]


def _ci_last_command() -> str:
    with open(os.path.join(ROOT, ".ci", "run")) as f:
        lines = [s.strip() for s in f if s.strip() and not s.strip().startswith("#")]
    return lines[-1]


def test_readme_test_command_is_the_one_ci_runs() -> None:
    assert _readme_test_command() == "python -m pytest -q"
    assert _ci_last_command() == _readme_test_command()


def test_cuda_extras_follow_the_jax_pin() -> None:
    """``pip install -e ".[cuda]"`` asks for JAX's CUDA plugin at exactly the pinned jax."""
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    pins = [d for d in project["dependencies"] if re.match(r"jax==", d)]
    assert len(pins) == 1, pins
    version = pins[0].split("==", 1)[1]
    extras = project["optional-dependencies"]
    assert extras["cuda"] == [f"jax[cuda12]=={version}"]
    assert extras["cuda13"] == [f"jax[cuda13]=={version}"]
