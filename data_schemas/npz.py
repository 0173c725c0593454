"""The one way stage records are stored as ``.npz``: named arrays plus a JSON ``info`` entry.

``Rig``, ``SkeletonMotion``, ``PoseTrack`` and canonical sequences all go through
:func:`save_npz_record` (atomic: a reader never sees a partial file) and :func:`load_npz_record`
(a damaged or foreign file is an :class:`InputError` naming it, never a raw numpy/zip error).
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import InputError


def save_npz_record(path: str | os.PathLike[str], arrays: dict[str, np.ndarray], info: dict | None = None) -> Path:
    """Write ``arrays`` (and ``info`` as JSON, when given) to ``path`` atomically.

    Parameters
    ----------
    path : the ``.npz`` to write
    arrays : name -> array (any shape; strings as numpy unicode arrays)
    info : JSON-able metadata stored under the ``info`` key

    Returns
    -------
    ``path`` as a :class:`~pathlib.Path`
    """
    path = Path(path)
    payload = dict(arrays)
    if info is not None:
        payload["info"] = np.array(json.dumps(info))
    with atomic_path(path) as tmp:
        np.savez(tmp, **payload)
    return path


def load_npz_record(
    path: str | os.PathLike[str], names: tuple[str, ...], what: str, with_info: bool = True
) -> tuple[dict[str, np.ndarray], dict]:
    """Read the arrays ``names`` (and the JSON ``info``) of an npz record.

    Parameters
    ----------
    path : the ``.npz`` file
    names : array names that must be present (all are loaded eagerly, so a truncated member fails here)
    what : what the file should be, for the error ("rig file", "pose track file", ...)
    with_info : whether an ``info`` entry is required

    Returns
    -------
    (arrays, info): name -> array, and the decoded ``info`` dict (empty without ``with_info``)

    Raises
    ------
    InputError ``<path>: not a <what> (...)`` for a missing, truncated or foreign file.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: np.array(data[name]) for name in names}
            info = json.loads(str(data["info"])) if with_info else {}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise InputError(path, f"not a {what} ({exc})") from exc
    if with_info and not isinstance(info, dict):
        raise InputError(path, f"not a {what} (its info entry is not an object)")
    return arrays, info
