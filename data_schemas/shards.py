"""Parquet pseudo-skeleton shards: one row per sequence (the contract between stage 1 and stage 2).

The schema is explicit and versioned (:data:`SHARD_SCHEMA_VERSION`); nested lists keep shapes
readable by pyarrow, DuckDB and Polars without this package:

- ``poses``: T x J x 6 (local axis-angle rotation, local translation), float32
- ``global_positions``: T x J x 3, float32
- ``rest_joint_positions``: J x 3, float32
- ``frame_mse`` / ``frame_max_error``: T, float64

All geometry is in the sequence's frame-0 unit-cube frame.

A row is either a fit (``kind = "fitted"``: a pseudo-skeleton fitted to a mesh sequence) or
ground-truth skeleton motion (``kind = "skeleton"``: a BVH without a mesh, normalised by its
frame-0 joint positions' bounding box). ``success`` is the dataset run's verdict (the same as its
report and manifest): a fitted row succeeds when its MSE is below the threshold, its RMS vertex
error is at most a stated fraction of the motion's own amplitude (``relative_error``: ``sqrt(mse)``
over ``rms_displacement``, the RMS vertex distance from frame 0 over every vertex and frame), and it
is not ``static`` (``max_displacement``, the largest vertex distance from frame 0, below a
tolerance). Rows are built only by :func:`build_row` and decoded only by :func:`row_arrays` /
:func:`read_shard`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
from pydantic import BaseModel, Field

from .errors import InputError

# 2: kind, clip, window, frames_available, max_displacement, relative_error, static;
# 3: rms_displacement, relative_error = sqrt(mse) / rms_displacement (was max_error / max_displacement)
SHARD_SCHEMA_VERSION = 3


def _vec(n: int, t: pa.DataType = pa.float32()) -> pa.DataType:
    """A fixed-size list type of ``n`` values."""
    return pa.list_(t, n)


SHARD_SCHEMA = pa.schema(
    [
        pa.field("id", pa.string(), nullable=False),
        pa.field("dataset", pa.string()),
        pa.field("category", pa.string()),
        pa.field("action", pa.string()),
        pa.field("prompt", pa.string()),
        pa.field("fps", pa.float64()),
        pa.field("frames", pa.int32()),
        pa.field("joints", pa.int32()),
        pa.field("joint_names", pa.list_(pa.string())),
        pa.field("parents", pa.list_(pa.int32())),
        pa.field("rest_joint_positions", pa.list_(_vec(3))),
        pa.field("poses", pa.list_(pa.list_(_vec(6)))),
        pa.field("global_positions", pa.list_(pa.list_(_vec(3)))),
        pa.field("frame_mse", pa.list_(pa.float64())),
        pa.field("frame_max_error", pa.list_(pa.float64())),
        pa.field("mse", pa.float64()),
        pa.field("max_error", pa.float64()),
        pa.field("success", pa.bool_()),
        pa.field("failure_reason", pa.string()),
        pa.field("rig_problems", pa.list_(pa.string())),
        pa.field("rig_method", pa.string()),
        pa.field("solver", pa.string()),
        pa.field("source_sha256", pa.string()),
        pa.field("code_version", pa.string()),
        pa.field("schema_version", pa.int32()),
        pa.field("kind", pa.string()),
        pa.field("clip", pa.string()),
        pa.field("window", pa.int32()),
        pa.field("frames_available", pa.int32()),
        pa.field("max_displacement", pa.float64()),
        pa.field("rms_displacement", pa.float64()),
        pa.field("relative_error", pa.float64()),
        pa.field("static", pa.bool_()),
    ],
    metadata={b"skelgen4d.shard_schema_version": str(SHARD_SCHEMA_VERSION).encode()},
)


class ShardRow(BaseModel):
    """One sequence's stage-1 result, as stored in a shard row (arrays as nested lists)."""

    id: str
    dataset: str = ""
    category: str = ""
    action: str = ""
    prompt: str = ""
    fps: float = 30.0
    frames: int
    joints: int
    joint_names: list[str]
    parents: list[int]
    rest_joint_positions: list[list[float]]
    poses: list[list[list[float]]]
    global_positions: list[list[list[float]]]
    frame_mse: list[float]
    frame_max_error: list[float]
    mse: float
    max_error: float
    success: bool
    failure_reason: str = ""
    rig_problems: list[str] = Field(default_factory=list)
    rig_method: str = ""
    solver: str = ""
    source_sha256: str = ""
    code_version: str = ""
    schema_version: int = SHARD_SCHEMA_VERSION
    kind: str = "fitted"
    clip: str = ""
    window: int = 0
    frames_available: int = 0
    max_displacement: float = 0.0
    rms_displacement: float = 0.0
    relative_error: float = 0.0
    static: bool = False


ROW_KINDS = ("fitted", "skeleton")
# Columns a row may leave out (rows of schema 1, e.g. training's zoo rows) and what they mean then.
ROW_DEFAULTS = {
    "dataset": "",
    "category": "",
    "action": "",
    "prompt": "",
    "failure_reason": "",
    "rig_problems": [],
    "rig_method": "",
    "solver": "",
    "source_sha256": "",
    "code_version": "",
    "schema_version": SHARD_SCHEMA_VERSION,
    "kind": "fitted",
    "clip": "",
    "window": 0,
    "max_displacement": 0.0,
    "rms_displacement": 0.0,
    "relative_error": 0.0,
    "static": False,
}
_FLOAT_ARRAYS = ("rest_joint_positions", "poses", "global_positions", "frame_mse", "frame_max_error")


def build_row(fields: dict, source: str = "shard row") -> dict:
    """The one shard-row builder: ``fields`` checked, completed and converted for :data:`SHARD_SCHEMA`.

    Parameters
    ----------
    fields : column -> value; arrays may be numpy: ``parents`` (J,), ``rest_joint_positions`` (J, 3),
        ``poses`` (T, J, 6), ``global_positions`` (T, J, 3), ``frame_mse`` and ``frame_max_error`` (T,).
        Columns of :data:`ROW_DEFAULTS` may be missing or None (``frames_available`` defaults to ``frames``).
    source : what to name in an error (the file the row comes from)

    Returns
    -------
    dict with exactly the schema's columns, arrays as nested lists.

    Raises
    ------
    InputError for a missing column, arrays whose shapes disagree with ``frames``/``joints``,
    non-finite geometry or errors, or an unknown ``kind``.
    """
    given = {k: v for k, v in fields.items() if v is not None or k not in ROW_DEFAULTS | {"frames_available": 0}}
    row = {**ROW_DEFAULTS, "frames_available": fields.get("frames"), **given}
    missing = [f.name for f in SHARD_SCHEMA if f.name not in row]
    if missing:
        raise InputError(source, f"shard row {row.get('id', '?')!r} lacks columns {', '.join(missing)}")
    if row["kind"] not in ROW_KINDS:
        raise InputError(source, f"shard row {row['id']!r}: unknown kind {row['kind']!r}")
    frames, joints = int(row["frames"]), int(row["joints"])
    shapes = {
        "parents": (joints,),
        "rest_joint_positions": (joints, 3),
        "poses": (frames, joints, 6),
        "global_positions": (frames, joints, 3),
        "frame_mse": (frames,),
        "frame_max_error": (frames,),
    }
    out = {}
    for field in SHARD_SCHEMA:
        value = row[field.name]
        if field.name in shapes:
            array = np.asarray(value, dtype=np.float64 if field.name in _FLOAT_ARRAYS else np.int64)
            if array.size != int(np.prod(shapes[field.name])):
                raise InputError(
                    source, f"shard row {row['id']!r}: {field.name} has {array.size} values, not {shapes[field.name]}"
                )
            array = array.reshape(shapes[field.name])
            if field.name in _FLOAT_ARRAYS and not np.isfinite(array).all():
                raise InputError(source, f"shard row {row['id']!r}: non-finite values in {field.name}")
            value = array.tolist()
        elif isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        out[field.name] = value
    for name in ("mse", "max_error", "max_displacement", "rms_displacement", "relative_error"):
        if out[name] is None or not np.isfinite(out[name]):
            raise InputError(source, f"shard row {row['id']!r}: {name} is not a finite number ({out[name]})")
    return out


def rows_to_table(rows: list[dict], source: str = "shard rows") -> pa.Table:
    """Rows (dicts with numpy arrays or lists) -> a table with exactly :data:`SHARD_SCHEMA`, each
    row through :func:`build_row` (so rows of schema 1 get the new columns' defaults)."""
    built = [build_row(row, source) for row in rows]
    columns = {field.name: [row[field.name] for row in built] for field in SHARD_SCHEMA}
    return pa.Table.from_pydict(columns, schema=SHARD_SCHEMA)


def read_shard(path: str | os.PathLike[str]) -> list[dict]:
    """The rows of one shard file, checked: the schema, shapes and finite values.

    Returns
    -------
    list of row dicts (arrays as nested lists; :func:`row_arrays` gives numpy arrays)

    Raises
    ------
    InputError naming the file when it is not a readable shard of this schema, or when a row is
    damaged (wrong shapes, non-finite values).
    """
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise InputError(path, f"not a readable shard file ({exc})") from exc
    if not table.schema.equals(SHARD_SCHEMA, check_metadata=False):
        raise InputError(path, "shard file of another schema (re-run the dataset flow to rebuild it)")
    return [build_row(row, str(path)) for row in table.to_pylist()]


def row_arrays(row: dict) -> dict[str, np.ndarray]:
    """The array columns of one row (as read back) as numpy arrays with their shapes.

    Returns
    -------
    parents (J,) int32, rest_joint_positions (J, 3) float32, poses (T, J, 6) float32,
    global_positions (T, J, 3) float32, frame_mse (T,) float64, frame_max_error (T,) float64
    """
    return {
        "parents": np.asarray(row["parents"], dtype=np.int32),
        "rest_joint_positions": np.asarray(row["rest_joint_positions"], dtype=np.float32).reshape(-1, 3),
        "poses": np.asarray(row["poses"], dtype=np.float32).reshape(row["frames"], row["joints"], 6),
        "global_positions": np.asarray(row["global_positions"], dtype=np.float32).reshape(
            row["frames"], row["joints"], 3
        ),
        "frame_mse": np.asarray(row["frame_mse"], dtype=np.float64),
        "frame_max_error": np.asarray(row["frame_max_error"], dtype=np.float64),
    }


def shard_files(path: str | os.PathLike[str]) -> list[Path]:
    """The current shard files of a data root (``<root>/shards``), a shards folder or one file.

    A folder's ``_index.json`` (the dataset flow's list of the current complete set) wins over
    globbing ``*.parquet``. May be empty; a missing path is an :class:`InputError`.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise InputError(path, "no such shard file or folder")
    folder = path / "shards" if (path / "shards").is_dir() else path
    index = folder / "_index.json"
    if index.exists():
        return [folder / name for name in json.loads(index.read_text())["files"]]
    return sorted(p for p in folder.glob("*.parquet") if not p.name.startswith("."))  # not temp files
