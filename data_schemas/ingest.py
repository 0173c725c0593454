"""Records that the ingest stage returns: small, JSON-ready, safe to pass between tasks."""

from __future__ import annotations

from pydantic import BaseModel


class IngestedSequence(BaseModel):
    """One canonical sequence written under the data root (``path`` is its ``.npz``)."""

    id: str
    path: str
    kind: str = "mesh"  # "mesh", or "skeleton" for BVH-only sequences (path is then a motion file)
    frames: int
    frames_available: int = 0  # frames of the whole clip at ``fps`` (all windows together)
    vertices: int
    faces: int
    fps: float
    dataset: str
    category: str
    action: str
    prompt: str
    clip: str = ""
    source_sha256: str
    key: str = ""  # the ingest key the outputs were made with
    outputs: dict[str, str] = {}  # path -> SHA-256 of every file written
    cached: bool = False  # served from an earlier run (every output verified)
    rebuilt: str = ""  # why an earlier output with the same key was not served (missing, damaged)
    rig_path: str | None = None
    motion_path: str | None = None


class IngestFailure(BaseModel):
    """An input that could not be ingested, with one line saying why."""

    source: str
    error: str


class SkippedEntry(BaseModel):
    """A file or folder of a source that discovery did not take, and why."""

    path: str
    reason: str


class IngestReport(BaseModel):
    """What ``ingest`` did: the sequences written, the inputs that failed, the entries not taken."""

    sequences: list[IngestedSequence]
    failures: list[IngestFailure]
    skipped: list[SkippedEntry] = []
