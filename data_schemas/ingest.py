"""Records that the ingest stage returns: small, JSON-ready, safe to pass between tasks."""

from __future__ import annotations

from pydantic import BaseModel


class IngestedSequence(BaseModel):
    """One canonical sequence written under the data root (``path`` is its ``.npz``)."""

    id: str
    path: str
    kind: str = "mesh"  # "mesh", or "skeleton" for BVH-only sequences (path is then a motion file)
    frames: int
    vertices: int
    faces: int
    fps: float
    dataset: str
    category: str
    action: str
    prompt: str
    source_sha256: str
    rig_path: str | None = None
    motion_path: str | None = None


class IngestFailure(BaseModel):
    """An input that could not be ingested, with one line saying why."""

    source: str
    error: str


class IngestReport(BaseModel):
    sequences: list[IngestedSequence]
    failures: list[IngestFailure]
