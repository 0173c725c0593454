"""Canonical mesh sequences: the ``.npz`` arrays and their JSON sidecar (DESIGN.md section 3).

Arrays in ``<id>.npz``:

- ``vertices (T, N, 3) float32``: world positions in the source's own units.
- ``faces (F, 3) int32``: triangles, indices into N (may be empty for point sets).
- ``times (T,) float64``: seconds.
- ``normalize_offset (3,) float64`` and ``normalize_scale () float64``: ``(v + offset) * scale`` puts
  frame 0's bounding box in a unit cube at the origin (Diffusion4D's normalisation), the frame the
  fitting and every reported error use.

``<id>.json`` holds :class:`SequenceMeta`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from .atomic import write_text_atomic
from .errors import InputError
from .npz import load_npz_record, save_npz_record

SEQUENCE_FORMAT_VERSION = 1


class SequenceMeta(BaseModel):
    """Sidecar of a canonical sequence: where it came from and what it shows."""

    id: str
    dataset: str = "generic"
    category: str = ""
    action: str = ""
    prompt: str = ""
    fps: float = 30.0
    frames: int = 0
    vertices: int = 0
    faces: int = 0
    clip: str | None = None
    source_path: str = ""
    source_sha256: str = ""
    reader: str = ""
    reader_version: int = 1
    format_version: int = SEQUENCE_FORMAT_VERSION
    extra: dict[str, str] = Field(default_factory=dict)


def unit_cube_normalization(frame0: np.ndarray) -> tuple[np.ndarray, float]:
    """Offset and scale that fit ``frame0``'s bounding box into a unit cube at the origin.

    Parameters
    ----------
    frame0 : (N, 3) array

    Returns
    -------
    offset : (3,) float64, minus the box centre
    scale : float, one over the box's longest side (1 for a degenerate box)
    """
    lo = frame0.min(axis=0).astype(np.float64)
    hi = frame0.max(axis=0).astype(np.float64)
    extent = float((hi - lo).max())
    return -(lo + hi) / 2.0, (1.0 / extent if extent > 0 else 1.0)


@dataclass
class MeshSequence:
    """An animated triangle mesh with fixed topology.

    Attributes
    ----------
    vertices : (T, N, 3) float32
    faces : (F, 3) int32
    times : (T,) float64
    """

    vertices: np.ndarray
    faces: np.ndarray
    times: np.ndarray

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(np.asarray(self.faces, dtype=np.int64).reshape(-1, 3), dtype=np.int32)
        self.times = np.asarray(self.times, dtype=np.float64).reshape(-1)

    def check(self, source: str | os.PathLike[str]) -> None:
        """Raise :class:`InputError` naming ``source`` if the arrays do not form a valid sequence."""
        v = self.vertices
        if v.ndim != 3 or v.shape[2] != 3:
            raise InputError(source, f"vertices must be (T, N, 3), got {v.shape}")
        if v.shape[0] == 0 or v.shape[1] == 0:
            raise InputError(source, f"empty sequence ({v.shape[0]} frames, {v.shape[1]} vertices)")
        if self.times.shape != (v.shape[0],):
            raise InputError(source, f"{self.times.shape[0]} times for {v.shape[0]} frames")
        if not np.isfinite(v).all():
            bad = np.argwhere(~np.isfinite(v).all(axis=2))[0]
            raise InputError(source, f"non-finite vertex position (frame {bad[0]}, vertex {bad[1]})")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= v.shape[1]):
            raise InputError(source, f"face index out of range [0, {v.shape[1]})")

    @property
    def frames(self) -> int:
        """T, the number of frames."""
        return int(self.vertices.shape[0])

    @property
    def num_vertices(self) -> int:
        """N, the number of vertices."""
        return int(self.vertices.shape[1])

    def normalization(self) -> tuple[np.ndarray, float]:
        """Offset (3,) and scale of the frame-0 unit cube (:func:`unit_cube_normalization`)."""
        return unit_cube_normalization(self.vertices[0])

    def normalized_vertices(self) -> np.ndarray:
        """(T, N, 3) float32 vertices in the frame-0 unit-cube frame."""
        offset, scale = self.normalization()
        return ((self.vertices + offset) * scale).astype(np.float32)


def sidecar_path(npz_path: str | os.PathLike[str]) -> Path:
    """The JSON sidecar next to a canonical ``<id>.npz``."""
    return Path(npz_path).with_suffix(".json")


def save_sequence(npz_path: str | os.PathLike[str], sequence: MeshSequence, meta: SequenceMeta) -> Path:
    """Write ``<id>.npz`` and its ``<id>.json`` sidecar atomically (arrays first, sidecar last)."""
    npz_path = Path(npz_path)
    offset, scale = sequence.normalization()
    meta = meta.model_copy(
        update={"frames": sequence.frames, "vertices": sequence.num_vertices, "faces": int(sequence.faces.shape[0])}
    )
    save_npz_record(
        npz_path,
        {
            "vertices": sequence.vertices,
            "faces": sequence.faces,
            "times": sequence.times,
            "normalize_offset": offset,
            "normalize_scale": np.float64(scale),
        },
    )
    write_text_atomic(sidecar_path(npz_path), meta.model_dump_json(indent=2))
    return npz_path


def load_sequence(npz_path: str | os.PathLike[str]) -> tuple[MeshSequence, SequenceMeta]:
    """Read a canonical sequence; the sidecar is optional (a bare ``.npz`` gets default metadata)."""
    npz_path = Path(npz_path)
    arrays, _ = load_npz_record(npz_path, ("vertices", "faces", "times"), "canonical sequence file", with_info=False)
    sequence = MeshSequence(arrays["vertices"], arrays["faces"], arrays["times"])
    side = sidecar_path(npz_path)
    if side.exists():
        try:
            meta = SequenceMeta.model_validate_json(side.read_bytes())
        except ValueError as exc:
            raise InputError(side, f"not a sequence sidecar ({str(exc).splitlines()[0]})") from exc
    else:
        meta = SequenceMeta(id=npz_path.stem, frames=sequence.frames, vertices=sequence.num_vertices)
    return sequence, meta
