"""The suite's own lists (tests/conftest.py) name real files and tests: a renamed or moved file
would otherwise drop out of the slow marker or the longest-first order without a word."""

from __future__ import annotations

import ast
import os

from tests.conftest import LONGEST_FIRST, SLOW_MODULES, SLOW_TESTS, SPREAD_MODULES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_listed_file_exists() -> None:
    for path in (*LONGEST_FIRST, *SLOW_MODULES, *SPREAD_MODULES):
        assert os.path.isfile(os.path.join(ROOT, path)), path


def test_every_listed_test_exists() -> None:
    for node in SLOW_TESTS:
        path, name = node.split("::")
        with open(os.path.join(ROOT, path), encoding="utf-8") as f:
            tree = ast.parse(f.read())
        names = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
        assert name in names, node
