"""User-facing errors, shared by every entry point (a leaf module: it imports nothing of ours).

The CLI prints a :class:`UserError` or :class:`ConfigError` as one line ``mjx-vcf: error: ...``
with exit status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import NoReturn

PREFIX = "mjx-vcf: error: "


class UserError(Exception):
    """An error the user can fix; printed as one line."""


class ConfigError(ValueError):
    """A user-facing configuration problem (printed without a traceback by the CLI)."""


def raise_problems(problems: Sequence[str]) -> None:
    """Raise one ConfigError naming every problem ('; '-separated), if there is any: how every
    config reports what its ``problems()`` found."""
    if problems:
        raise ConfigError("; ".join(problems))


class OneLineParser(argparse.ArgumentParser):
    """argparse, with its usage errors (bad flag, ``--steps lots``) as one line like every other
    user error (argparse itself prints the whole usage block first)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{PREFIX}{self.prog}: {message} (see {self.prog} --help)\n")


NAME_MAX = 255
"""Longest file name (one path component, in bytes) of the usual file systems."""


def check_output_dir(path: str, flag: str) -> None:
    """Raise UserError unless ``path`` can be a directory this process creates files in: not
    empty, not an existing file, no component longer than the file system allows, and the
    nearest existing ancestor writable. Checked before anything is built, since the first write
    otherwise happens after compiling."""
    if not path.strip():
        raise UserError(f"{flag}: expected a directory, got an empty path")
    long = [p for p in path.split(os.sep) if len(os.fsencode(p)) > NAME_MAX]
    if long:
        raise UserError(f"{flag} {path[:60]}...: a path component is longer than {NAME_MAX} bytes")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UserError(f"{flag} {path}: exists and is not a directory")
    parent = os.path.abspath(path)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{flag} {path}: {parent} is not a writable directory")


def parse_set(items: list[str]) -> dict[str, str]:
    """``--set key=value`` items as ``{key: value}`` (values stay strings: the config parses them)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out
