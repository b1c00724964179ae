"""The docs keep their promises: every command in the README's usage table parses, every relative
link in the markdown files resolves, every module docs/architecture.md names exists, the README's
test command is the one `.ci/run` runs, and the `cuda` extras follow jax's pin.

Commands are parsed by the programs' own argparse parsers, stopped right after parsing: no JAX
program runs, so a renamed flag or subcommand fails here in seconds."""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shlex
import shutil
import subprocess
import tomllib
from collections.abc import Callable

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

MACHINE_OUTPUT_DIRS = ("benchmarks/results/", "results/")
"""Folders of files written by the benchmarks and the grid; their RESULTS.md pages link their own
figures, which are checked like any other link."""


def _read(path: str) -> str:
    with open(os.path.join(ROOT, path), encoding="utf-8") as f:
        return f.read()


def _tracked(suffix: str) -> list[str]:
    if shutil.which("git") is None or not os.path.exists(os.path.join(ROOT, ".git")):
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [p for p in out.decode().split("\0") if p.endswith(suffix)]


def _section(text: str, title: str) -> str:
    found = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert found, f"no '## {title}' section"
    return found.group(1)


# -- the README's usage table ------------------------------------------------------------------------


def usage_commands() -> list[str]:
    """The first code span of every row of README's usage table that runs the package."""
    rows = [line for line in _section(_read("README.md"), "Usage").splitlines() if line.startswith("| `")]
    commands = [re.match(r"\| `([^`]+)`", row).group(1) for row in rows]  # type: ignore[union-attr]
    return [c for c in commands if c.startswith(("mjx-vcf ", "python -m mjx_vcf"))]


class Parsed(Exception):
    """Raised by the patched ``parse_args`` once a command line has parsed: nothing more runs."""


def _entry_point(argv: list[str]) -> tuple[Callable[[list[str]], object], list[str]]:
    """The function a command line calls, and its arguments: ``mjx-vcf ...`` is ``mjx_vcf.cli.main``
    (``vlm probe`` hands its arguments to the probe's own parser), ``python -m M ...`` is ``M.main``."""
    if argv[0] == "mjx-vcf":
        if argv[1:3] == ["vlm", "probe"]:
            return importlib.import_module("mjx_vcf.experiments.probe.vlm_probe").main, argv[3:]
        return importlib.import_module("mjx_vcf.cli").main, argv[1:]
    assert argv[:2] == ["python", "-m"], argv
    module = "mjx_vcf.cli" if argv[2] == "mjx_vcf" else argv[2]
    return importlib.import_module(module).main, argv[3:]


def test_the_usage_table_runs_the_package() -> None:
    commands = usage_commands()
    assert len(commands) >= 8 and any(c.startswith("python -m mjx_vcf") for c in commands), commands


@pytest.mark.parametrize("command", usage_commands())
def test_every_usage_command_parses(command: str, monkeypatch) -> None:
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        parsed = original(self, args, namespace)
        if not getattr(parsed, "tool", None):  # `vlm`'s own line: its tool's parser is checked instead
            raise Parsed(parsed)
        return parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    main, args = _entry_point(shlex.split(command))
    with pytest.raises(Parsed):
        main(args)


# -- links --------------------------------------------------------------------------------------------

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
"""A markdown link or image: ``[text](target)`` / ``![alt](target "title")``."""


def relative_links(text: str) -> list[str]:
    """Every link target of ``text`` that is a path (no scheme, not a bare anchor), code blocks and
    code spans left out, anchors cut off."""
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    prose = re.sub(r"`[^`\n]*`", "", prose)
    targets = [m.group(1) for m in LINK.finditer(prose)]
    return [t.split("#", 1)[0] for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:|#", t)]


def test_the_link_finder_finds_what_it_is_for() -> None:
    text = 'see [a](docs/a.md#x), ![f](fig.png "t"), [web](https://x.org), [top](#top), `[no](code.md)`'
    assert relative_links(text) == ["docs/a.md", "fig.png"]


def test_every_relative_link_resolves() -> None:
    files = _tracked(".md")
    assert "README.md" in files and "docs/architecture.md" in files
    broken = []
    for path in files:
        for target in relative_links(_read(path)):
            resolved = os.path.normpath(os.path.join(os.path.dirname(path), target))
            if not os.path.exists(os.path.join(ROOT, resolved)):
                broken.append(f"{path}: {target}")
    assert not broken, "links to nothing:\n" + "\n".join(broken)


# -- docs/architecture.md -----------------------------------------------------------------------------


def architecture_paths() -> list[str]:
    """Every repository path docs/architecture.md names in a code span (``mjx_vcf/program/group.py``,
    ``envs/``), without the trailing ``::name`` of a function or class."""
    spans = re.findall(r"`([^`\n]+)`", _read("docs/architecture.md"))
    paths = [
        s.split("::", 1)[0]
        for s in spans
        if re.fullmatch(r"(mjx_vcf|envs|tests|benchmarks)(/[\w.]+)*/?(::\w+)?", s)
    ]
    return sorted(set(paths))


def test_every_module_the_architecture_page_names_exists() -> None:
    paths = architecture_paths()
    assert len(paths) >= 30, paths
    missing = [p for p in paths if not os.path.exists(os.path.join(ROOT, p))]
    assert not missing, "docs/architecture.md names paths that do not exist:\n" + "\n".join(missing)


def test_the_architecture_page_names_every_package() -> None:
    """A new layer or subpackage gets its line on the map."""
    named = set(architecture_paths())
    packages = sorted(
        os.path.relpath(d, ROOT) + "/"
        for top in ("mjx_vcf", "envs")
        for d, _, files in os.walk(os.path.join(ROOT, top))
        if "__init__.py" in files and "__pycache__" not in d
    )
    unnamed = [p for p in packages if p not in named and p.rstrip("/") not in named]
    assert not unnamed, f"packages docs/architecture.md does not name: {unnamed}"


# -- pins -------------------------------------------------------------------------------------------


def _readme_test_command() -> str:
    block = re.search(r"```(?:bash)?\n(.*?)```", _section(_read("README.md"), "Tests"), re.S)
    assert block, "README.md's Tests section has no code block"
    lines = [s.strip() for s in block.group(1).splitlines() if s.strip() and not s.strip().startswith("#")]
    assert len(lines) == 1, f"README.md's test block should hold one command: {lines}"
    return lines[0]


def _ci_last_command() -> str:
    lines = [s.strip() for s in _read(".ci/run").splitlines() if s.strip() and not s.strip().startswith("#")]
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


# -- the code speaks of the project --------------------------------------------------------------


TRACKER_NUMBER = re.compile(r"\bissues? #?\d+|[(]issue\b", re.IGNORECASE)
"""A reference to a numbered tracker entry: the code and docs say what a thing does instead."""


def test_no_tracker_numbers_in_code_docs_or_scripts() -> None:
    files = [p for s in (".py", ".md", ".sh", ".yaml", ".toml") for p in _tracked(s)]
    hits = [
        f"{path}:{n}: {line.strip()[:120]}"
        for path in files
        if not path.startswith(MACHINE_OUTPUT_DIRS) or path.endswith(".md")
        for n, line in enumerate(_read(path).splitlines(), start=1)
        if TRACKER_NUMBER.search(line)
    ]
    assert not hits, "tracker numbers:\n" + "\n".join(hits)
