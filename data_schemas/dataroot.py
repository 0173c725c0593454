"""The data root's layout and its lock: what every command that writes a data root shares.

Layout::

    .lock                                           held by the one writer (flock)
    sequences/<id>.npz|.json|.rig.npz|.motion.npz   canonical sequences (ingest)
    rigs/<id>.<key>.npz                             rigs, keyed by the ingest outputs + rig settings
    fits/<id>.<key>.parquet                         one shard row, keyed by the rig + fit settings
    records/<id>.json                               per-sequence completion record (outputs + hashes)
    shards/part-*.parquet + shards/_index.json      the pseudo-skeleton shards
    manifest.parquet                                one row per sequence and stage
    reports/report.json, reports/report.md          success-rate report

Every path that the root records about itself (completion records, sidecars, the shard index, the
manifest) is relative to the root, so a copied, moved or differently addressed root (relative or
absolute, from another working directory) is served from its own files, never another root's.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from .errors import InputError

LOCK_NAME = ".lock"
# The folders that hold stage outputs: every recorded output is ``<folder>/<file>`` under the root.
OUTPUT_DIRS = ("sequences", "rigs", "fits", "shards")


def record_path(data_root: str | os.PathLike[str], seq_id: str) -> Path:
    """``<data_root>/records/<seq_id>.json``, a sequence's completion record."""
    return Path(data_root) / "records" / f"{seq_id}.json"


def root_relative(data_root: str | os.PathLike[str], path: str | os.PathLike[str]) -> str:
    """``path`` (a file under ``data_root``) as the root records it: relative to the root, POSIX.

    Raises
    ------
    ValueError when ``path`` is not under ``data_root`` (nothing outside the root is recorded).
    """
    root, target = Path(data_root), Path(path)
    try:
        return target.relative_to(root).as_posix()
    except ValueError:
        return target.resolve().relative_to(root.resolve()).as_posix()


def in_root(data_root: str | os.PathLike[str], recorded: str) -> Path:
    """A root-relative recorded path resolved against the root as this run addresses it."""
    return Path(data_root) / recorded


def legacy_root_relative(recorded: str) -> str:
    """A path that the previous record layout stored with the root as typed (``r7/rigs/x.npz``,
    ``/abs/root/fits/x.parquet``), relative to its root: the layout puts every output at
    ``<folder>/<file>``, so its last two parts are the root-relative path.

    Raises
    ------
    ValueError when the path is not an output of the layout (the record is then rebuilt).
    """
    parts = Path(recorded).parts
    if len(parts) < 2 or parts[-2] not in OUTPUT_DIRS:
        raise ValueError(f"{recorded} is not a data-root output path")
    return f"{parts[-2]}/{parts[-1]}"


@contextlib.contextmanager
def data_root_lock(
    data_root: str | os.PathLike[str], wait: bool = False, command: str = "dataset run"
) -> Iterator[None]:
    """Hold ``<data_root>/.lock`` while writing the root; a second writer refuses (or waits) clearly.

    Parameters
    ----------
    data_root : created if missing
    wait : block until the lock is free instead of refusing
    command : what holds the lock (written into the file, named in the refusal)

    Raises
    ------
    InputError naming the root and the holder when another process holds the lock and not ``wait``;
    naming the root when it cannot be written (read-only, full disk).
    """
    root = Path(data_root)
    try:
        root.mkdir(parents=True, exist_ok=True)
        handle = (root / LOCK_NAME).open("a+")
    except OSError as exc:
        raise InputError(root, f"cannot write the data root ({exc.strerror or exc})") from exc
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError as exc:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise InputError(root, f"another run holds the lock ({holder}); wait for it or pass --wait") from exc
        handle.seek(0)
        handle.truncate()
        handle.write(f"{command}, pid {os.getpid()}")
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
