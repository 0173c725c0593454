"""The motions AnyTop's metrics compare: folders of ``.npy`` joint positions, and dataset shards
(successful rows, one character per category on its most common skeleton).
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.shards import read_shard, row_arrays, shard_files

log = logging.getLogger(__name__)


def character_of(relative: str | os.PathLike[str]) -> str:
    """Character of a motion file, from its path relative to the motion folder.

    A file in a subfolder belongs to the first subfolder's name. A top-level file belongs to its
    name's prefix before the first ``__`` when the name has one, else before the first ``_``
    (AnyTop uses ``name.split('_')[0]``; the ``__`` rule keeps names such as ``Mousey_m__Walk``
    whole), else to the whole stem.
    """
    rel = Path(relative)
    if len(rel.parts) > 1:
        return rel.parts[0]
    stem = rel.stem
    prefix = stem.split("__")[0] if "__" in stem else stem.split("_")[0]
    return prefix or stem


def load_motion_dir(path: str | os.PathLike[str]) -> dict[str, list[np.ndarray]]:
    """Read a folder of ``.npy`` motions, grouped by character (:func:`character_of`).

    Files are read in sorted relative-path order (recursively). Each file holds (F, J, 3) joint
    positions, or (N, F, J, 3) for N motions (AnyTop splits batched files too); an (F, J, 13)
    AnyTop feature file gives its first 3 channels, AnyTop's root-invariant positions (evaluate
    those with ``raw=True``).

    Returns
    -------
    character -> list of (F, J, 3) float64 arrays, characters in sorted order.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, "not a folder")
    out: dict[str, list[np.ndarray]] = {}
    for file in sorted(root.rglob("*.npy"), key=lambda p: p.relative_to(root).as_posix()):
        arr = np.load(file)
        if arr.ndim >= 3 and arr.shape[-1] == 13:
            arr = arr[..., :3]
        if arr.ndim == 3 and arr.shape[-1] == 3:
            motions = [arr]
        elif arr.ndim == 4 and arr.shape[-1] == 3:
            motions = list(arr)
        else:
            raise InputError(file, f"expected (F, J, 3) or (N, F, J, 3) joint positions, got {arr.shape}")
        out.setdefault(character_of(file.relative_to(root)), []).extend(m.astype(np.float64) for m in motions)
    return dict(sorted(out.items()))


@dataclass
class ShardCharacter:
    """The successful shard rows of one character (``category``) on its most common skeleton.

    Attributes
    ----------
    parents : (J,) int32
    ids, prompts : per row, sorted by id
    positions : per row (T, J, 3) float32 global joint positions (frame-0 unit cube)
    first_poses : per row (J, 6) float32 local axis-angle + translation of frame 0 (P_1)
    """

    parents: np.ndarray
    ids: list[str]
    prompts: list[str]
    positions: list[np.ndarray]
    first_poses: list[np.ndarray]


def successful_rows(
    shards_dir: str | os.PathLike[str],
) -> list[tuple[str, str, str, np.ndarray, np.ndarray, tuple[int, ...], str]]:
    """Every successful shard row as (category, id, prompt, positions (T, J, 3), first pose (J, 6), parents,
    action).

    Rows come through the checked shard reader (:func:`~skelgen4d.data_schemas.shards.read_shard`), so a
    damaged shard is an InputError naming it; a row whose ``success`` is not true (null included) is left out.
    """
    rows: list[tuple[str, str, str, np.ndarray, np.ndarray, tuple[int, ...], str]] = []
    for file in shard_files(shards_dir):
        for rec in read_shard(file):
            if rec["success"] is not True:
                continue
            arrays = row_arrays(rec)
            rows.append(
                (
                    rec["category"] or "",
                    rec["id"],
                    rec["prompt"] or "",
                    arrays["global_positions"],
                    arrays["poses"][0],
                    tuple(int(p) for p in arrays["parents"]),
                    rec["action"] or "",
                )
            )
    return rows


def characters_from_shards(shards_dir: str | os.PathLike[str]) -> dict[str, ShardCharacter]:
    """Successful rows of pseudo-skeleton shards, one character per ``category``.

    Reads the files named by ``_index.json`` (else every ``*.parquet``, sorted); a data root with a
    ``shards/`` folder or a single file also works. Rows are taken in sorted ``id`` order within a
    category. Our rigs are per sequence, so one category may hold several skeletons: the most
    common ``parents`` array (ties: the first in id order) is the category's skeleton and rows on
    other skeletons are left out, with a warning.

    Returns
    -------
    category -> :class:`ShardCharacter`, categories in sorted order.
    """
    return characters_from_rows(successful_rows(shards_dir))


def characters_from_rows(rows: list[tuple]) -> dict[str, ShardCharacter]:
    """:func:`characters_from_shards` of rows already read by :func:`successful_rows` (one read of the
    shards serves both); ``rows`` is not modified."""
    rows = sorted(rows, key=lambda r: (r[0], r[1]))
    characters: dict[str, ShardCharacter] = {}
    for category in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == category]
        counts = Counter(r[5] for r in mine)
        top = max(counts.values())
        skeleton = next(r[5] for r in mine if counts[r[5]] == top)
        kept = [r for r in mine if r[5] == skeleton]
        if len(kept) < len(mine):
            log.warning(
                "category %r: %d of %d rows are on other skeletons and are left out",
                category,
                len(mine) - len(kept),
                len(mine),
            )
        characters[category] = ShardCharacter(
            parents=np.asarray(skeleton, dtype=np.int32),
            ids=[r[1] for r in kept],
            prompts=[r[2] for r in kept],
            positions=[r[3] for r in kept],
            first_poses=[r[4] for r in kept],
        )
    return characters


def motions_from_shards(
    shards_dir: str | os.PathLike[str],
) -> tuple[dict[str, list[np.ndarray]], dict[str, np.ndarray]]:
    """:func:`characters_from_shards` as AnyTop's inputs.

    Returns
    -------
    motions : category -> list of (T, J, 3) float32.
    parents : category -> (J,) int32.
    """
    characters = characters_from_shards(shards_dir)
    return {c: ch.positions for c, ch in characters.items()}, {c: ch.parents for c, ch in characters.items()}
