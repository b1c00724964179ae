"""Orbax checkpoints of the whole training state (learners, replay buffers, RNG, counters).

Writes are synchronous (the next training chunk donates the arrays being saved). A checkpoint is
*complete* once orbax has renamed its temporary directory into place (``commit_success.txt``)
and ``meta.json`` (counters, config and a CRC-32 of every array) has been renamed in beside it;
both renames are atomic, so a kill at any moment leaves either a complete checkpoint or one that
:func:`restore_latest` recognises as incomplete. Older checkpoints are deleted only after a newer
one is complete, so a kill during a save costs at most one checkpoint interval, whatever
``keep``. ``meta.json`` also holds a CRC-32 of every file orbax wrote and of itself.
:func:`restore_latest` walks back from the newest step and skips, saying why, any directory that
is partial or proven damaged: its metadata, files or arrays differ from their checksums (bit rot
that orbax itself would restore silently). A checkpoint is deleted only so proven; one saved by
another config (:func:`refuse_foreign`) or unreadable with intact files is refused and kept.
orbax's leftover temporary directories are reported and removed. A step saved again (the run
resumed from an earlier checkpoint) replaces whatever an interrupted save left there.

Test-only kill points (``MJX_VCF_FAULT=kill_ckpt_{write,commit,meta}@ROUND``) live in
:mod:`mjx_vcf.program.faults`.
"""

from __future__ import annotations

import contextlib
import gc
import inspect
import json
import logging
import os
import re
import shutil
import sys
import warnings
import zlib
from collections.abc import Iterator
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mjx_vcf.config.compare import field_diff
from mjx_vcf.errors import UserError, storage_errno
from mjx_vcf.program import faults

CHECKPOINT_DIR = "checkpoints"


class NoCheckpointError(RuntimeError):
    """The run directory holds no readable checkpoint."""


STATE_LAYOUT = 2
"""The layout of the training state this version saves (``meta.json``'s ``state_layout``; absent:
1). 2: a pack's seeds are members of one vmapped learner, whose sampler and replay state carry
per-member parameters and fields that layout 1 did not have. A checkpoint of another layout is
refused before it is read (:func:`refuse_foreign`)."""


class ForeignCheckpoint(UserError):
    """A checkpoint saved by another config than the run's: refused by name, never deleted."""


class UnprovenDamage(UserError):
    """A checkpoint that cannot be restored although its files match their checksums (or it has
    none): not proven damaged, so kept, and the run is refused rather than restarted over it."""


def _manager(run_dir: str, writer: bool = True) -> ocp.CheckpointManager:
    # Retention is ours (_prune, after meta.json is written), not orbax's: orbax would delete the
    # previous checkpoint before this one is complete by our definition. Only the run's writer
    # removes orbax's temporary directories: a reader's (eval, rollout) may be a live save's.
    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(run_dir, CHECKPOINT_DIR)),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=None, enable_async_checkpointing=False, create=writer, cleanup_tmp_directories=writer
        ),
    )


META_FILE = "meta.json"
UNCHECKED_FILES = (META_FILE, META_FILE + ".tmp", "commit_success.txt", "_CHECKPOINT_METADATA")
"""Files of a checkpoint directory outside its file checksums: our metadata (checksummed itself),
orbax's commit marker (its absence marks an interrupted save) and orbax's step metadata, which a
restore does not need."""


def _crc32_file(path: str) -> int:
    crc = 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            crc = zlib.crc32(chunk, crc)
    return crc


def file_checksums(path: str) -> dict[str, str]:
    """``{relative path: "size crc32"}`` of every file orbax wrote for the checkpoint at ``path``."""
    out = {}
    for root, _, names in os.walk(path):
        for name in names:
            full = os.path.join(root, name)
            rel = os.path.relpath(full, path)
            if rel not in UNCHECKED_FILES:
                out[rel] = f"{os.path.getsize(full)} {_crc32_file(full):08x}"
    return out


def _file_damage(path: str, saved: dict[str, str] | None) -> list[str]:
    """Files of the checkpoint at ``path`` that differ from the checksums saved with them
    (missing, changed or added); [] when they all match or none were saved."""
    if saved is None:
        return []
    now = file_checksums(path)
    return [k for k in sorted(set(now) | set(saved)) if now.get(k) != saved.get(k)]


def _meta_crc(meta: dict[str, Any]) -> str:
    body = {k: v for k, v in meta.items() if k != "meta_crc32"}
    return f"{zlib.crc32(json.dumps(body, sort_keys=True).encode()):08x}"


def read_meta(path: str) -> dict[str, Any] | None:
    """The ``meta.json`` of the checkpoint at ``path``; None when it is damaged: unparseable, or
    not the content its own checksum was taken of (it is written whole and fsynced, then renamed
    into place, so neither happens to an intact file)."""
    try:
        with open(os.path.join(path, META_FILE)) as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or meta.get("meta_crc32", _meta_crc(meta)) != _meta_crc(meta):
        return None
    return meta


def refuse_foreign(run_dir: str, config: dict[str, Any], may_differ: frozenset[str]) -> None:
    """Raise :class:`ForeignCheckpoint` if a complete checkpoint of ``run_dir`` was saved with a
    config that differs from ``config`` in a field outside ``may_differ``; the message names the
    fields (checkpoint's value -> run's), or one saved with another :data:`STATE_LAYOUT`. Damaged
    metadata is :func:`restore_latest`'s to judge."""
    for step in reversed(steps(run_dir)):
        path = _path(run_dir, step)
        meta = read_meta(path) if is_complete(path) else None
        layout = meta.get("state_layout", 1) if meta is not None else STATE_LAYOUT
        if layout != STATE_LAYOUT:
            raise ForeignCheckpoint(
                f"{path} was saved by another version of mjx-vcf (training-state layout {layout}; this "
                f"version reads layout {STATE_LAYOUT}); it is kept. Resume it with the version that saved "
                f"it, or move {os.path.join(run_dir, CHECKPOINT_DIR)} away to start this run afresh"
            )
        saved = meta.get("config") if meta is not None else None
        if not isinstance(saved, dict):
            continue
        diff = field_diff(saved, config, may_differ)
        if diff:
            more = f" and {len(diff) - 6} more" if len(diff) > 6 else ""
            raise ForeignCheckpoint(
                f"{path} was saved by another config than this run's (checkpoint -> run: "
                f"{'; '.join(diff[:6])}{more}); it is kept. Resume it with the config it was saved "
                f"with, or move {os.path.join(run_dir, CHECKPOINT_DIR)} away to start this run afresh"
            )


def _say(message: str) -> None:
    print(f"[checkpoint] {message}", file=sys.stderr, flush=True)


_skipped: dict[str, str] = {}
"""Checkpoint path -> why :func:`restore_latest` skipped it, so that :func:`save`, replacing it
later in the same process, says what it found there."""


_ORPHANED = re.compile(r"^_?\w*(Future|Task) exception was never retrieved")
"""asyncio's line for a collected future whose exception nobody read (``Future``, ``Task``,
``_GatheringFuture``, ...)."""
_UNAWAITED_READ = "coroutine '_read_array_index_and_device_put' was never awaited"
"""The RuntimeWarning an orbax read coroutine closed unfinished by a failed restore leaves."""


class _DropOrphanedReads(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not _ORPHANED.match(str(record.msg))


_quiet_installed = False


def _is_orphaned_read(u: Any) -> bool:
    """Whether an unraisable report is the echo of a failed orbax read: tensorstore's callback on a
    closed loop, or an orbax read coroutine closed unfinished, which re-raises its read error
    (a foreign checkpoint's shape mismatch printed ~1,900 lines of these)."""
    if isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed":
        return True
    code = getattr(u.object, "cr_code", None)
    return inspect.iscoroutine(u.object) and code is not None and f"{os.sep}orbax{os.sep}" in code.co_filename


@contextlib.contextmanager
def _quiet_failed_reads() -> Iterator[None]:
    """Drop the echoes of a failed orbax read, which otherwise bury the one ``skipping step`` line.

    When a restore fails, the other pending reads of that restore fail too, after orbax closed
    their asyncio loop: tensorstore's callbacks report ``RuntimeError('Event loop is closed')``
    through ``sys.unraisablehook``, orbax's read coroutines closed unfinished re-raise their read
    error there too, and asyncio logs each orphaned future as "Future exception was never
    retrieved" when it is collected (hundreds of tracebacks for a trainer state). Only those are
    dropped (:func:`_is_orphaned_read`). They are installed before a restore's first read (the siblings of a failing
    read echo while it is still failing) and stay for the rest of the process: tensorstore's
    callbacks can still fire on its own threads after the restore returned (about one run in four
    leaked such lines when the filters came on at the first failure and went off at the end)."""
    global _quiet_installed
    if not _quiet_installed:
        previous = sys.unraisablehook

        def hook(u: Any) -> None:
            if not _is_orphaned_read(u):
                previous(u)

        sys.unraisablehook = hook
        logging.getLogger("asyncio").addFilter(_DropOrphanedReads())
        warnings.filterwarnings("ignore", message=re.escape(_UNAWAITED_READ), category=RuntimeWarning)
        _quiet_installed = True
    try:
        yield
    finally:
        gc.collect()  # the orphaned futures log when collected: most of them here


def fingerprint(tree: Any) -> dict[str, str] | None:
    """``{tree path: "dtype shape crc32"}`` of every leaf; None when some array is not fully
    addressable from this process (multi-host), where a host-side checksum cannot be taken."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    if any(isinstance(x, jax.Array) and not x.is_fully_addressable for _, x in leaves):
        return None
    out = {}
    for path, x in leaves:
        a = np.asarray(jax.device_get(x))
        crc = zlib.crc32(np.ascontiguousarray(a).reshape(-1).view(np.uint8))
        out[jax.tree_util.keystr(path)] = f"{a.dtype.str} {a.shape} {crc:08x}"
    return out


class _DropStorageEchoes(logging.Filter):
    """orbax logs each failed write of a save (a traceback per writer thread) before the save
    raises; for a storage error the raised one, as one line, says it all."""

    def filter(self, record: logging.LogRecord) -> bool:
        return storage_errno(Exception(record.getMessage())) is None


@contextlib.contextmanager
def _storage_errors(where: str) -> Iterator[None]:
    """A full, read-only or forbidden disk under a save raises ``OSError`` (one line at the CLI;
    the previous checkpoints are intact) instead of orbax's wrapped errors and their echoes."""
    absl = logging.getLogger("absl")
    echoes = _DropStorageEchoes()
    absl.addFilter(echoes)
    try:
        yield
    except Exception as e:
        code = storage_errno(e)
        if code is None:
            raise
        raise OSError(code, f"{os.strerror(code)} (saving a checkpoint)", where) from None
    finally:
        absl.removeFilter(echoes)


def save(run_dir: str, step: int, tree: Any, meta: dict[str, Any], keep: int = 2) -> str:
    """Save ``tree`` as checkpoint ``step`` with JSON metadata beside it; returns its path."""
    root = os.path.abspath(os.path.join(run_dir, CHECKPOINT_DIR))
    path = os.path.join(root, str(step))
    if os.path.exists(path) and jax.process_index() == 0:
        # Only a step after the one resumed from is ever saved: one restore_latest skipped (say
        # why), or one newer than the round a pack resumed from, or what an interrupted save left.
        found = _skipped.pop(path, None)
        if found is None:
            found = (
                "a complete checkpoint newer than the step resumed from"
                if is_complete(path)
                else "incomplete, left by an interrupted save"
            )
        _say(f"replacing step {step}, which held: {found}")
        shutil.rmtree(path)
    mngr = _manager(run_dir)
    faults.checkpoint_phase("write", step, root)
    with _storage_errors(root):
        mngr.save(step, args=ocp.args.StandardSave(tree), force=True)
        mngr.wait_until_finished()
    mngr.close()
    faults.checkpoint_phase("commit", step, root)
    meta = {
        **meta,
        "state_layout": STATE_LAYOUT,
        "checksums": fingerprint(tree),
        "files": file_checksums(path),
    }
    meta["meta_crc32"] = _meta_crc(meta)
    with open(os.path.join(path, "meta.json.tmp"), "w") as f:
        json.dump(meta, f)
        f.flush()
        os.fsync(f.fileno())
    faults.checkpoint_phase("meta", step, root)
    os.replace(os.path.join(path, "meta.json.tmp"), os.path.join(path, "meta.json"))
    if jax.process_index() == 0:
        _prune(run_dir, keep)
    return path


def _prune(run_dir: str, keep: int) -> None:
    """Delete complete checkpoints beyond the newest ``keep`` and incomplete ones older than the
    newest complete one (leftovers of interrupted saves)."""
    all_steps = steps(run_dir)
    complete = [s for s in all_steps if is_complete(_path(run_dir, s))]
    if not complete:
        return
    kept = set(complete[-keep:])
    for s in all_steps:
        if s not in kept and s < complete[-1]:
            shutil.rmtree(_path(run_dir, s), ignore_errors=True)


def _path(run_dir: str, step: int) -> str:
    return os.path.join(run_dir, CHECKPOINT_DIR, str(step))


def is_complete(path: str) -> bool:
    return os.path.exists(os.path.join(path, "commit_success.txt")) and os.path.exists(
        os.path.join(path, "meta.json")
    )


def steps(run_dir: str) -> list[int]:
    root = os.path.join(run_dir, CHECKPOINT_DIR)
    if not os.path.isdir(root):
        return []
    return sorted(int(n) for n in os.listdir(root) if n.isdigit())


def _mismatches(tree: Any, checksums: dict[str, str] | None) -> list[str]:
    """Tree paths whose restored bytes differ from the checksums saved with them."""
    if checksums is None:  # saved without checksums (multi-host, or an older checkpoint)
        return []
    now = fingerprint(tree) or {}
    return [k for k in sorted(set(now) | set(checksums)) if now.get(k) != checksums.get(k)]


def restore_latest(
    run_dir: str, abstract_tree: Any, max_step: int | None = None, writer: bool = False
) -> tuple[int, Any, dict[str, Any]]:
    """(step, tree, meta) of the newest complete, readable checkpoint whose arrays match their
    checksums (and whose step is <= ``max_step``, if given); every directory skipped on the way is
    reported on stderr with the reason.

    A checkpoint is passed over only when it is incomplete (an interrupted save) or proven
    damaged: its ``meta.json`` or a file or array differs from the checksums written at save.
    ``writer`` (the run's trainer, holding its lock) deletes a proven-damaged one, which would
    otherwise outrank the checkpoints saved after it at pruning. One that cannot be restored
    although nothing proves it damaged raises :class:`UnprovenDamage` and is kept."""
    root = os.path.join(run_dir, CHECKPOINT_DIR)
    for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        if faults.ORBAX_TMP_MARKER in name:
            what = "partial write of an interrupted save (removed)" if writer else "partial write of a save"
            _say(f"ignoring {os.path.join(root, name)}: {what}")
    candidates = [s for s in steps(run_dir) if max_step is None or s <= max_step]
    if not candidates:
        raise NoCheckpointError(
            f"no checkpoint in {root}" + (f" at step <= {max_step}" if max_step is not None else "")
        )

    def skip(step: int, path: str, why: str, damaged: bool = False) -> None:
        if damaged and writer:
            shutil.rmtree(path, ignore_errors=True)
            why += " (deleted: proven damaged by its checksums)"
        else:
            _skipped[os.path.abspath(path)] = why
        _say(f"skipping step {step} ({path}): {why}")

    mngr = _manager(run_dir, writer)
    quiet = contextlib.ExitStack()
    # On before the first read: a failed read's sibling reads echo while it is still failing.
    quiet.enter_context(_quiet_failed_reads())
    try:
        for step in reversed(candidates):
            path = _path(run_dir, step)
            if not is_complete(path):
                missing = [
                    n
                    for n in ("commit_success.txt", "meta.json")
                    if not os.path.exists(os.path.join(path, n))
                ]
                skip(step, path, f"incomplete, interrupted save (no {' or '.join(missing)})")
                continue
            meta = read_meta(path)
            if meta is None:
                skip(step, path, "corrupt, meta.json is unreadable or differs from its checksum", True)
                continue
            # Every file against its checksum first: a damaged byte that the restore does not read
            # (or reads without noticing) still proves the checkpoint damaged.
            bad_files = _file_damage(path, meta.get("files"))
            if bad_files:
                skip(
                    step,
                    path,
                    f"corrupt, files differ from their checksums: {', '.join(bad_files[:3])}",
                    True,
                )
                continue
            try:
                tree = mngr.restore(step, args=ocp.args.StandardRestore(abstract_tree))
            except Exception as e:  # a checkpoint this run cannot read, its files intact
                error = f"{type(e).__name__}: {str(e)[:300]}"
                proof = "its files match their checksums" if "files" in meta else "it has no file checksums"
                raise UnprovenDamage(
                    f"{path} cannot be restored into this run's state ({error.splitlines()[0][:200]}), "
                    f"but {proof}: it is kept, not deleted; move it away to resume from an older one"
                ) from None
            bad = _mismatches(tree, meta.get("checksums"))
            if bad:
                skip(step, path, f"corrupt, checksum mismatch in {', '.join(bad[:3])}", True)
                continue
            if step != candidates[-1]:
                _say(f"restored step {step}, the newest usable checkpoint")
            return step, tree, meta
    finally:
        mngr.close()
        quiet.close()
    raise NoCheckpointError(f"no readable checkpoint among steps {candidates} in {root}")


def abstract(tree: Any) -> Any:
    """Shape/dtype skeleton of a pytree, for restoring into."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)
