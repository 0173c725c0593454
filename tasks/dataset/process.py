"""One sequence through ingest -> rig -> fit -> shard row, with a cache that verifies what it serves.

Each stage's output is recorded in the sequence's completion record with its cache key and the
SHA-256 of every file. A re-run serves a stage only when the key is the same and every recorded
file is still there with the recorded hash; anything else (missing, damaged, swapped, a record
that cannot be read) is rebuilt, and the stage record says why (``rebuilt``).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq

from ...data_schemas.atomic import atomic_path
from ...data_schemas.dataroot import LOCK_NAME
from ...data_schemas.errors import InputError
from ...data_schemas.hashing import digest
from ...data_schemas.ingest import IngestedSequence
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence, SequenceMeta, load_sequence, sidecar_path
from ...data_schemas.shards import read_shard, rows_to_table
from ..ingest.pipeline import ingest_item, output_sha256, sequence_id, verify_outputs
from ..ingest.sources import Discovery, SourceItem, discover_source
from .records import SequenceOutcome, StageOutput, StageRecord, read_outcome, read_record, write_outcome
from .stages import Amplitude, StageConfig, fit_stage, fitted_row, judge_fit, motion_amplitude, rig_stage, skeleton_row


def discover_items(
    source: str | os.PathLike[str],
    kind: str,
    config: StageConfig,
    objaverse_cache: str | None = None,
    captions: str | None = None,
) -> Discovery:
    """A run's work items (every clip; every window with ``config.windows == "all"``) and the
    entries not taken, with reasons. ``kind="generic"``: every readable file and frame folder,
    recursively. Raises :class:`InputError` when the source itself cannot be expanded.

    The source is resolved to an absolute path first: each item's ingest key holds its source path,
    so the same files reached from another working directory (``../in`` vs ``in``) share their cache.
    """
    return discover_source(
        Path(source).resolve(), kind, None, objaverse_cache, captions, False, config.fps, config.frames, config.windows
    )


@contextlib.contextmanager
def one_compute_thread_per_worker(workers: int) -> Iterator[None]:
    """With several worker threads in this process, each BLAS/torch call gets one thread.

    Every sequence's solver calls BLAS; with the default of one BLAS thread per core, two worker
    threads oversubscribe two cores and OpenBLAS's spinning threads slow small factorisations by
    orders of magnitude. A no-op for one worker.
    """
    if workers <= 1:
        yield
        return
    import torch
    from threadpoolctl import threadpool_limits

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        torch.set_num_threads(previous)


def remove_stale_temporaries(data_root: str | os.PathLike[str]) -> int:
    """Delete temp files that a killed run left (``atomic_path`` names them ``.<target>.*``).

    Only call with the data-root lock held: no other writer can own them then. Returns the count.
    """
    count = 0
    for path in Path(data_root).rglob(".*"):
        if path.is_file() and path.name != LOCK_NAME:
            path.unlink()
            count += 1
    return count


def _served(
    previous: SequenceOutcome | None, stage: str, key: str, damaged: str = ""
) -> tuple[StageOutput | None, str]:
    """The recorded output of ``stage`` when its key is ``key`` and every file verifies; else None and
    why a recorded output with that key could not be served ("" when there was none). ``damaged``:
    why the completion record could not be read (every stage it would have served is rebuilt)."""
    if previous is None and damaged:
        return None, damaged
    output = previous.outputs.get(stage) if previous else None
    if output is None or output.key != key:
        return None, ""
    problem = verify_outputs(output.files)
    return (None, problem) if problem else (output, "")


def _new_outcome(item: SourceItem, seq_id: str, config: StageConfig, run_id: str, attempt: int) -> SequenceOutcome:
    return SequenceOutcome(
        id=seq_id,
        source=item.source,
        dataset=item.dataset,
        category=item.category,
        action=item.action,
        clip=item.clip or "",
        window=item.window,
        status="failed",
        run_id=run_id,
        attempts=attempt,
        config_key=digest(config.model_dump()),
    )


def _ingest(item: SourceItem, root: Path, config: StageConfig, outcome: SequenceOutcome) -> IngestedSequence:
    start = time.perf_counter()
    record = ingest_item(item, root, config.spec())
    outcome.stages["ingest"] = StageRecord(
        status="succeeded", seconds=time.perf_counter() - start, cached=record.cached, rebuilt=record.rebuilt
    )
    outcome.outputs["ingest"] = StageOutput(key=record.key, files=record.outputs)
    outcome.kind, outcome.frames, outcome.frames_available = record.kind, record.frames, record.frames_available
    outcome.vertices, outcome.clip = record.vertices, record.clip or outcome.clip
    outcome.sequence_path = record.path
    return record


def _write_row(path: Path, row: dict) -> dict[str, str]:
    with atomic_path(path) as tmp:
        pq.write_table(rows_to_table([row], str(path)), tmp, compression="zstd")
    return {str(path): output_sha256(path)}


def _skeleton(
    record: IngestedSequence,
    root: Path,
    config: StageConfig,
    outcome: SequenceOutcome,
    previous: SequenceOutcome | None,
    damaged: str = "",
) -> SequenceOutcome:
    """A BVH without a mesh: its ground-truth motion becomes a ``skeleton`` row (no rig, no fit)."""
    for stage in ("rig", "fit"):
        outcome.stages[stage] = StageRecord(status="skipped", reason="skeleton-only motion (no mesh to rig or fit)")
    key = digest({"inputs": sorted(outcome.outputs["ingest"].files.values()), "config": config, "kind": "skeleton"})
    served, rebuilt = _served(previous, "row", key, damaged)
    path = root / "fits" / f"{outcome.id}.{key}.parquet"
    if served is None:
        _, meta = load_sequence_meta(record)
        row = skeleton_row(
            outcome.id, meta, SkeletonMotion.load(record.path), config, record.frames_available, outcome.window
        )
        served = StageOutput(key=key, files=_write_row(path, row))
    else:
        row = read_shard(path)[0]
    if rebuilt:
        outcome.stages["fit"].rebuilt = rebuilt
    outcome.outputs["row"] = served
    outcome.fit_row = str(path)
    outcome.max_displacement, outcome.rms_displacement = row["max_displacement"], row["rms_displacement"]
    outcome.static = row["static"]
    outcome.mse, outcome.max_error, outcome.relative_error = 0.0, 0.0, 0.0
    outcome.joints, outcome.success = row["joints"], row["success"]
    outcome.status = "static" if row["static"] else "skeleton"
    outcome.reason = row["failure_reason"]
    return outcome


def load_sequence_meta(record: IngestedSequence) -> tuple[MeshSequence | None, SequenceMeta]:
    """(sequence or None, meta) of an ingested record (skeleton-only records have no mesh)."""
    npz = Path(record.path).with_name(f"{record.id}.npz")
    meta = SequenceMeta.model_validate_json(sidecar_path(npz).read_bytes())
    return (load_sequence(npz)[0] if record.kind == "mesh" else None), meta


def process_item(
    item: SourceItem, data_root: str | os.PathLike[str], config: StageConfig, run_id: str = "", attempt: int = 1
) -> SequenceOutcome:
    """Ingest, rig and fit one sequence (or keep its skeleton motion); bad input becomes a failed
    outcome, never an exception.

    Parameters
    ----------
    item : the work item (file, clip, window)
    data_root : where every stage output and the completion record go
    config : the stage settings and success thresholds
    run_id, attempt : recorded in the completion record

    Returns
    -------
    SequenceOutcome (also written to ``records/<id>.json``) with the verdict and its numbers.

    Each stage reuses its recorded output when its key (inputs' hashes + settings + code) is the
    same and every recorded file verifies; otherwise it is rebuilt and says why. Exceptions other
    than bad input (transient I/O, bugs) propagate so the caller can retry.
    """
    root = Path(data_root)
    seq_id = sequence_id(item)
    previous, damaged = read_record(root, seq_id)
    outcome = _new_outcome(item, seq_id, config, run_id, attempt)
    stage = "ingest"
    try:
        record = _ingest(item, root, config, outcome)
        if record.kind != "mesh":
            outcome = _skeleton(record, root, config, outcome, previous, damaged)
            write_outcome(root, outcome)
            return outcome
        stage = "rig"
        start = time.perf_counter()
        sequence, meta = load_sequence_meta(record)
        amplitude = motion_amplitude(sequence.normalized_vertices())
        if amplitude.max < config.static_tolerance:  # nothing moves: no motion to rig or fit
            verdict = judge_fit(0.0, 0.0, amplitude, config)
            for name in ("rig", "fit"):
                outcome.stages[name] = StageRecord(status="skipped", reason=verdict.reason)
            outcome.status, outcome.static, outcome.reason = "static", True, verdict.reason
            outcome.max_displacement, outcome.rms_displacement = amplitude
            write_outcome(root, outcome)
            return outcome
        ingest_files = outcome.outputs["ingest"].files
        rig_key = config.rig_key(ingest_files)
        rig_path = root / "rigs" / f"{seq_id}.{rig_key}.npz"
        served, rebuilt = _served(previous, "rig", rig_key, damaged)
        rig_cached = served is not None
        if rig_cached:
            rig = Rig.load(rig_path)
        else:
            file_rig = Rig.load(record.rig_path) if record.rig_path else None
            rig, _ = rig_stage(sequence, file_rig, config.rig, item.source)
            rig.save(rig_path)
            served = StageOutput(key=rig_key, files={str(rig_path): output_sha256(rig_path)})
        outcome.outputs["rig"] = served
        outcome.rig_path, outcome.joints = str(rig_path), rig.num_joints
        from ..rigging import validate_rig

        problems = validate_rig(rig)
        outcome.rig_valid, outcome.rig_problems = not problems, problems
        outcome.stages["rig"] = StageRecord(
            status="failed" if problems else "succeeded",
            reason=", ".join(problems),
            seconds=time.perf_counter() - start,
            cached=rig_cached,
            rebuilt=rebuilt,
        )
        if problems:  # an invalid rig cannot give a success: spend nothing on fitting it
            raise InputError(record.path, "invalid rig: " + ", ".join(problems))
        stage = "fit"
        start = time.perf_counter()
        fit_key = config.fit_key({**ingest_files, **served.files})
        fit_path = root / "fits" / f"{seq_id}.{fit_key}.parquet"
        fit_served, rebuilt = _served(previous, "fit", fit_key, damaged)
        fit_cached = fit_served is not None
        if fit_cached:
            row = read_shard(fit_path)[0]
        else:
            track = fit_stage(sequence, rig, config, item.source)
            verdict = judge_fit(track.mse, track.max_vertex_error, amplitude, config)
            row = fitted_row(seq_id, meta, sequence, rig, track, verdict, config, record.frames_available, item.window)
            fit_served = StageOutput(key=fit_key, files=_write_row(fit_path, row))
        outcome.outputs["fit"] = fit_served
        # The verdict is cheap: judge again so a changed threshold needs no re-fit.
        verdict = judge_fit(
            row["mse"], row["max_error"], Amplitude(row["max_displacement"], row["rms_displacement"]), config
        )
        outcome.stages["fit"] = StageRecord(
            status="succeeded" if verdict.success else "failed",
            reason=verdict.reason,
            seconds=time.perf_counter() - start,
            cached=fit_cached,
            rebuilt=rebuilt,
        )
        outcome.fit_row = str(fit_path)
        outcome.mse, outcome.max_error = verdict.mse, verdict.max_error
        outcome.max_displacement, outcome.rms_displacement = verdict.max_displacement, verdict.rms_displacement
        outcome.relative_error = verdict.relative_error
        outcome.static, outcome.success, outcome.frames = verdict.static, verdict.success, row["frames"]
        outcome.status = "succeeded" if verdict.success else "static" if verdict.static else "failed"
        outcome.failed_stage = None if verdict.success or verdict.static else "fit"
        outcome.reason = verdict.reason
    except InputError as exc:
        if stage not in outcome.stages:
            outcome.stages[stage] = StageRecord(status="failed", reason=exc.problem)
        outcome.status = "failed"
        outcome.failed_stage, outcome.reason = stage, exc.problem if exc.problem.startswith("invalid rig") else str(exc)
    write_outcome(root, outcome)
    return outcome


MAX_BATCH = 32  # sequences per task: ~10 s of work at the zoo's ~0.3 s per sequence; Prefect costs ~0.1-0.2 s a task


def plan_batches(items: list[SourceItem], workers: int, batch_size: int | None = None) -> list[list[SourceItem]]:
    """Consecutive batches of ``items``: ``batch_size`` each, or by default about eight batches per
    worker (load balance) and at most :data:`MAX_BATCH` sequences per batch (per-task cost)."""
    if not items:
        return []
    size = batch_size or max(1, min(MAX_BATCH, -(-len(items) // (8 * max(1, workers)))))
    return [items[i : i + size] for i in range(0, len(items), size)]


class BatchError(RuntimeError):
    """Some sequences of a batch raised something other than bad input (retried by the flow)."""


def process_batch(
    items: list[SourceItem], data_root: str | os.PathLike[str], config: StageConfig, run_id: str = "", attempt: int = 1
) -> list[SequenceOutcome]:
    """:func:`process_item` for each item. An unexpected error in one item does not stop the
    others: they finish (and keep their records), then :class:`BatchError` names the failures so a
    retry redoes the batch, where the finished items come back from their stage caches."""
    outcomes, errors = [], []
    for item in items:
        try:
            outcomes.append(process_item(item, data_root, config, run_id=run_id, attempt=attempt))
        except Exception as exc:
            errors.append(f"{item.source}: {type(exc).__name__}: {exc}")
    if errors:
        raise BatchError(f"{len(errors)} of {len(items)} sequences raised: " + "; ".join(errors[:3]))
    return outcomes


def outcomes_after_crash(
    items: list[SourceItem], data_root: str | os.PathLike[str], run_id: str, reason: str, attempts: int
) -> list[SequenceOutcome]:
    """The outcomes of a batch whose task failed for good: each item's record from this run if it
    finished, else a crash record with ``reason``."""
    out = []
    for item in items:
        outcome = read_outcome(data_root, sequence_id(item))
        if outcome is None or outcome.run_id != run_id:
            outcome = crashed_outcome(item, data_root, f"{item.source}: {reason}", attempts, run_id)
        out.append(outcome)
    return out


def crashed_outcome(
    item: SourceItem, data_root: str | os.PathLike[str], reason: str, attempts: int, run_id: str
) -> SequenceOutcome:
    """Record a sequence whose task failed after its retries (a bug or a persistent I/O error)."""
    outcome = SequenceOutcome(
        id=sequence_id(item),
        source=item.source,
        dataset=item.dataset,
        category=item.category,
        action=item.action,
        status="failed",
        failed_stage="crash",
        reason=reason,
        attempts=attempts,
        run_id=run_id,
    )
    write_outcome(data_root, outcome)
    return outcome
