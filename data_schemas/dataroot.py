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
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from .errors import InputError

LOCK_NAME = ".lock"


def record_path(data_root: str | os.PathLike[str], seq_id: str) -> Path:
    """``<data_root>/records/<seq_id>.json``, a sequence's completion record."""
    return Path(data_root) / "records" / f"{seq_id}.json"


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
