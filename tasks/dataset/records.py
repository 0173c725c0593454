"""Completion records (``records/<id>.json``): what each sequence's stages produced, with hashes."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import BaseModel, Field

from ...data_schemas.atomic import write_text_atomic
from ...data_schemas.dataroot import record_path

STAGES = ("ingest", "rig", "fit")
# Outcome statuses: a fit that explains its motion, one that does not (or a stage that failed), a
# clip that does not move, and ground-truth skeleton motion (kept as rows, not fitted).
STATUSES = ("succeeded", "failed", "static", "skeleton")


class StageRecord(BaseModel):
    """One stage of one sequence: how it ended, how long it took, whether it was served from cache."""

    status: str  # "succeeded", "failed" or "skipped"
    reason: str = ""
    seconds: float = 0.0
    cached: bool = False
    rebuilt: str = ""  # why a recorded output with the same key could not be served


class StageOutput(BaseModel):
    """What a stage wrote: its cache key and the SHA-256 of each file (path -> hash)."""

    key: str
    files: dict[str, str]


class SequenceOutcome(BaseModel):
    """Completion record of one sequence (``records/<id>.json``)."""

    id: str
    source: str
    dataset: str = ""
    category: str = ""
    action: str = ""
    clip: str = ""
    window: int = 0
    kind: str = "mesh"  # "mesh" or "skeleton"
    status: str  # one of STATUSES
    failed_stage: str | None = None
    reason: str = ""
    attempts: int = 1
    stages: dict[str, StageRecord] = Field(default_factory=dict)
    outputs: dict[str, StageOutput] = Field(default_factory=dict)
    rig_valid: bool | None = None
    rig_problems: list[str] = Field(default_factory=list)
    joints: int = 0
    vertices: int = 0
    mse: float | None = None
    max_error: float | None = None
    max_displacement: float | None = None
    relative_error: float | None = None
    static: bool = False
    success: bool = False
    frames: int = 0
    frames_available: int = 0
    fit_row: str | None = None
    rig_path: str | None = None
    sequence_path: str | None = None
    run_id: str = ""
    config_key: str = ""

    @property
    def rebuilt(self) -> list[str]:
        """Stages whose recorded output could not be served (and were rebuilt)."""
        return [name for name, rec in self.stages.items() if rec.rebuilt]


def write_outcome(data_root: str | os.PathLike[str], outcome: SequenceOutcome) -> None:
    """Write the completion record atomically."""
    write_text_atomic(record_path(data_root, outcome.id), outcome.model_dump_json(indent=1))


def read_outcome(data_root: str | os.PathLike[str], seq_id: str) -> SequenceOutcome | None:
    """The sequence's completion record, or None when it is missing or damaged (then rebuilt)."""
    path = record_path(data_root, seq_id)
    try:
        return SequenceOutcome.model_validate_json(path.read_bytes())
    except (OSError, ValueError):
        return None


def load_outcomes(data_root: str | os.PathLike[str]) -> dict[str, SequenceOutcome]:
    """Every readable completion record of the data root, by id (damaged ones are left out)."""
    out = {}
    for path in sorted((Path(data_root) / "records").glob("*.json")):
        try:
            outcome = SequenceOutcome.model_validate_json(path.read_bytes())
        except (OSError, ValueError):
            continue
        out[outcome.id] = outcome
    return out


def failed_ids(data_root: str | os.PathLike[str]) -> set[str]:
    """Ids the records mark failed (what ``--only-failed`` re-processes)."""
    return {i for i, o in load_outcomes(data_root).items() if o.status == "failed"}
