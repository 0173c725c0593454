"""Completion records (``records/<id>.json``): what each sequence's stages produced, with hashes."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from pydantic import BaseModel, Field

from ...data_schemas.atomic import write_text_atomic
from ...data_schemas.dataroot import in_root, legacy_root_relative, record_path, root_relative

STAGES = ("ingest", "rig", "fit")
# 2: every path in a record is relative to the data root (1 stored the root as the run typed it).
RECORD_VERSION = 2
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
    record_version: int = 1  # records without it are of the first layout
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
    rms_displacement: float | None = None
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


def _with_paths(outcome: SequenceOutcome, change: Callable[[str], str]) -> SequenceOutcome:
    """A copy of ``outcome`` with ``change`` applied to every data-root path it holds."""
    return outcome.model_copy(
        update={
            "outputs": {
                stage: out.model_copy(update={"files": {change(p): sha for p, sha in out.files.items()}})
                for stage, out in outcome.outputs.items()
            },
            **{
                name: change(getattr(outcome, name)) if getattr(outcome, name) else getattr(outcome, name)
                for name in ("fit_row", "rig_path", "sequence_path")
            },
        }
    )


def write_outcome(data_root: str | os.PathLike[str], outcome: SequenceOutcome) -> None:
    """Write the completion record atomically, every path in it relative to ``data_root``.

    ``outcome`` holds its paths resolved against the root (as :func:`read_outcome` returns them).
    """
    stored = _with_paths(outcome, lambda path: root_relative(data_root, path))
    stored = stored.model_copy(update={"record_version": RECORD_VERSION})
    write_text_atomic(record_path(data_root, outcome.id), stored.model_dump_json(indent=1))


def _parse(data_root: str | os.PathLike[str], path: Path) -> SequenceOutcome:
    """The record at ``path`` with its paths resolved against ``data_root`` (either layout).

    Raises
    ------
    OSError, ValueError when the record cannot be read or is not a record of this root's layout.
    """
    outcome = SequenceOutcome.model_validate_json(path.read_bytes())
    if outcome.record_version < RECORD_VERSION:
        outcome = _with_paths(outcome, legacy_root_relative)
    return _with_paths(outcome, lambda recorded: str(in_root(data_root, recorded)))


def read_record(data_root: str | os.PathLike[str], seq_id: str) -> tuple[SequenceOutcome | None, str]:
    """The sequence's completion record (paths resolved against ``data_root``) and, when a record
    file is there but cannot be read, why (``""`` when it reads or there is none)."""
    path = record_path(data_root, seq_id)
    if not path.exists():
        return None, ""
    try:
        return _parse(data_root, path), ""
    except (OSError, ValueError) as exc:
        problem = str(exc).splitlines()[0] if isinstance(exc, OSError) else "not a readable record"
        return None, f"records/{path.name} is damaged ({problem})"


def read_outcome(data_root: str | os.PathLike[str], seq_id: str) -> SequenceOutcome | None:
    """The sequence's completion record, paths resolved against ``data_root``; None when it is
    missing or damaged (then rebuilt)."""
    return read_record(data_root, seq_id)[0]


def load_outcomes(data_root: str | os.PathLike[str]) -> dict[str, SequenceOutcome]:
    """Every readable completion record of the data root, by id, paths resolved against the root
    (damaged ones are left out: the next run rebuilds them)."""
    out = {}
    for path in sorted((Path(data_root) / "records").glob("*.json")):
        try:
            outcome = _parse(data_root, path)
        except (OSError, ValueError):
            continue
        out[outcome.id] = outcome
    return out


def failed_ids(data_root: str | os.PathLike[str]) -> set[str]:
    """Ids the records mark failed (what ``--only-failed`` re-processes)."""
    return {i for i, o in load_outcomes(data_root).items() if o.status == "failed"}
