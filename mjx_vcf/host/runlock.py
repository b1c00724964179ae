"""One writer per run directory: an OS-level lock (``fcntl.flock``) on a file in the directory.

Two processes writing one run directory mix their log rows under one ``config.json`` and race for
its checkpoints. Every command that writes a run directory (``train``, ``demo``, a grid cell)
holds its lock while it writes; a second writer is refused with one line naming the holder's pid.
The kernel drops a ``flock`` when its holder exits, however it exits (``kill -9`` included), so a
lock is never stale and needs no cleanup: the file that stays behind only records the pid of its
last holder. Locks are re-entrant within a process (the CLI holds a run's lock and the trainer it
starts takes it again). JAX-free.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterator, Sequence

from mjx_vcf.errors import UserError

LOCK_FILE = ".writer.lock"
"""The lock file in a run directory (it holds the pid of its holder, or of its last one)."""
ACQUIRE_S = 1.0
"""How long a writer retries a lock that is taken: a second grid probing a cell
(:func:`holder`) holds it for a moment, which must not pass for a live writer."""


class RunBusy(UserError):
    """The run directory is being written by another live process."""

    def __init__(self, run_dir: str, pid: int | None, flag: str = ""):
        self.run_dir, self.pid = run_dir, pid
        who = f"process {pid}" if pid is not None else "another process"
        where = f"{flag} {run_dir}" if flag else run_dir
        super().__init__(
            f"{where}: {who} is writing this run directory (it holds {LOCK_FILE}); wait for it to "
            "end or stop it, then run this again"
        )


_held: dict[str, tuple[int, int]] = {}
"""Real path of a locked run directory -> (fd of its lock file, re-entry count) in this process."""


def _key(run_dir: str) -> str:
    return os.path.realpath(run_dir)


def _recorded_pid(fd: int) -> int | None:
    """The pid a holder wrote into the lock file (None when it is empty or unreadable)."""
    try:
        text = os.pread(fd, 64, 0).decode(errors="replace").strip()
        return int(text.split()[0]) if text else None
    except (OSError, ValueError):
        return None


def _open(run_dir: str, flag: str) -> int:
    """The lock file's fd, the run directory created first; an unwritable place is one line."""
    where = f"{flag} {run_dir}" if flag else run_dir
    try:
        os.makedirs(run_dir, exist_ok=True)
        return os.open(os.path.join(run_dir, LOCK_FILE), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as e:
        raise UserError(f"{where}: cannot write this run directory ({e.strerror or e})") from None


def acquire(run_dir: str, flag: str = "") -> None:
    """Take ``run_dir``'s lock for this process (again, if it already holds it); :class:`RunBusy`
    if another live process holds it. The directory is created if need be."""
    key = _key(run_dir)
    if key in _held:
        fd, count = _held[key]
        _held[key] = (fd, count + 1)
        return
    fd = _open(run_dir, flag)
    deadline = time.monotonic() + ACQUIRE_S
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() >= deadline:
                pid = _recorded_pid(fd)
                os.close(fd)
                raise RunBusy(run_dir, pid, flag) from None
            time.sleep(0.05)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held[key] = (fd, 1)


def release(run_dir: str) -> None:
    """Undo one :func:`acquire` of this process; the last one drops the lock."""
    key = _key(run_dir)
    fd, count = _held[key]
    if count > 1:
        _held[key] = (fd, count - 1)
        return
    del _held[key]
    os.close(fd)  # closing the last fd of the open file drops the flock


@contextlib.contextmanager
def holding(run_dirs: Sequence[str], flag: str = "") -> Iterator[None]:
    """Hold the lock of every directory in ``run_dirs`` for the block (all or none: a busy one
    releases those already taken before :class:`RunBusy` propagates)."""
    taken: list[str] = []
    try:
        for d in run_dirs:
            acquire(d, flag)
            taken.append(d)
        yield
    finally:
        for d in reversed(taken):
            release(d)


def holder(run_dir: str) -> int | None:
    """The pid of another live process writing ``run_dir`` (None when nobody else does; 0 when
    the holder recorded no pid). Probes without creating anything."""
    if _key(run_dir) in _held:
        return None
    try:
        fd = os.open(os.path.join(run_dir, LOCK_FILE), os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _recorded_pid(fd) or 0
        return None
    finally:
        os.close(fd)
