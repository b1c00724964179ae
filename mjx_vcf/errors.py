"""User-facing errors, shared by every entry point (a leaf module: it imports nothing of ours).

The CLI prints a :class:`UserError` or :class:`ConfigError` as one line ``mjx-vcf: error: ...``
with exit status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
from collections.abc import Sequence
from typing import NoReturn

PREFIX = "mjx-vcf: error: "


class UserError(Exception):
    """An error the user can fix; printed as one line."""


class ConfigError(ValueError):
    """A user-facing configuration problem (printed without a traceback by the CLI)."""


class Terminated(Exception):
    """The process received a termination signal (SIGTERM from ``timeout``, a scheduler, a user)
    where it stops cleanly; the CLI prints one line and exits with the shell's status for it."""

    def __init__(self, signum: int, hint: str = ""):
        self.signum, self.hint = signum, hint
        super().__init__(f"signal {signum}")


STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG})
"""``OSError`` numbers of a run folder that cannot take what is written to it (full, over quota,
read-only, not permitted): a machine's state, printed as one line, never a bug's traceback."""


def storage_errno(error: BaseException) -> int | None:
    """The :data:`STORAGE_ERRNOS` number behind ``error`` (an ``OSError``, its causes, or the text
    of a library's own error: tensorstore's carry no errno), or None for any other error."""
    seen: BaseException | None = error
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in STORAGE_ERRNOS:
            return seen.errno
        seen = seen.__cause__ or seen.__context__
    text = str(error)
    return next((code for code in sorted(STORAGE_ERRNOS) if os.strerror(code) in text), None)


def storage_problem(error: BaseException) -> str | None:
    """One line (the file and the system's reason) for an error of the storage, or None."""
    code = storage_errno(error)
    if code is None:
        return None
    filename = getattr(error, "filename", None)
    reason = getattr(error, "strerror", None) or os.strerror(code)
    return f"{filename}: {reason}" if filename else reason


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


def make_output_dir(path: str, flag: str) -> None:
    """:func:`check_output_dir`, then create ``path``: a place no check can foresee (``/proc``,
    a read-only mount seen as writable by root) fails here as one line, before anything runs."""
    check_output_dir(path, flag)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UserError(f"{flag} {path}: cannot create it ({e.strerror or e})") from None


def check_seconds(value: float | None, flag: str) -> None:
    """Raise UserError unless ``value`` (when given) is a finite number of seconds > 0: ``nan``
    compares false with everything and would pass a plain ``<= 0`` test."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UserError(f"{flag} must be a finite number of seconds > 0, got {value}")


def parse_set(items: list[str]) -> dict[str, str]:
    """``--set key=value`` items as ``{key: value}`` (values stay strings: the config parses them)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out
