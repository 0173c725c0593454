"""Parquet pseudo-skeleton shards: one row per sequence (the contract between stage 1 and stage 2).

The schema is explicit and versioned (:data:`SHARD_SCHEMA_VERSION`); nested lists keep shapes
readable by pyarrow, DuckDB and Polars without this package:

- ``poses``: T x J x 6 (local axis-angle rotation, local translation), float32
- ``global_positions``: T x J x 3, float32
- ``rest_joint_positions``: J x 3, float32
- ``frame_mse`` / ``frame_max_error``: T, float64

All geometry is in the sequence's frame-0 unit-cube frame.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
from pydantic import BaseModel, Field

from .errors import InputError

SHARD_SCHEMA_VERSION = 1


def _vec(n: int, t: pa.DataType = pa.float32()) -> pa.DataType:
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


def rows_to_table(rows: list[dict]) -> pa.Table:
    """Rows (dicts with numpy arrays or lists) -> a table with exactly :data:`SHARD_SCHEMA`."""
    columns = {field.name: [] for field in SHARD_SCHEMA}
    for row in rows:
        for name in columns:
            value = row[name]
            columns[name].append(value.tolist() if isinstance(value, np.ndarray) else value)
    return pa.Table.from_pydict(columns, schema=SHARD_SCHEMA)


def row_arrays(row: dict) -> dict[str, np.ndarray]:
    """The array columns of one row (as read back) as numpy arrays with their shapes."""
    return {
        "parents": np.asarray(row["parents"], dtype=np.int32),
        "rest_joint_positions": np.asarray(row["rest_joint_positions"], dtype=np.float32).reshape(-1, 3),
        "poses": np.asarray(row["poses"], dtype=np.float32).reshape(row["frames"], row["joints"], 6),
        "global_positions": np.asarray(row["global_positions"], dtype=np.float32).reshape(
            row["frames"], row["joints"], 3
        ),
        "frame_mse": np.asarray(row["frame_mse"], dtype=np.float64),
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
    return sorted(folder.glob("*.parquet"))
