"""The dataset stage logic: one sequence through ingest -> rig -> fit, shards, manifest, reports.

Everything here is plain Python (the Prefect flow in ``flows/dataset.py`` only composes it).
Layout under the data root::

    sequences/<id>.npz|.json|.rig.npz|.motion.npz   canonical sequences (ingest)
    rigs/<id>.<key>.npz                             rigs, keyed by source hash + rig config
    fits/<id>.<key>.parquet                         one shard row, keyed by rig key + fit config
    records/<id>.json                               per-sequence outcome (the completion record)
    shards/part-*.parquet + shards/_index.json      the pseudo-skeleton shards
    manifest.parquet                                one row per sequence and stage
    reports/report.json, reports/report.md          success-rate report
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import BaseModel, Field

from .. import __version__
from ..data_schemas.atomic import atomic_path, write_text_atomic
from ..data_schemas.errors import InputError
from ..data_schemas.hashing import digest
from ..data_schemas.rig import Rig
from ..data_schemas.sequence import load_sequence
from ..data_schemas.shards import SHARD_SCHEMA, SHARD_SCHEMA_VERSION, rows_to_table
from ..models.fitting import FitConfig, FitProblem, fit
from .ingest.base import SampleSpec
from .ingest.pipeline import ingest_item, sequence_id
from .ingest.sources import SourceItem

# Bump when a stage's output for the same input and config changes.
CODE_VERSION = f"{__version__}+stage1.2"  # 1.2: the compiled fast solver
STAGES = ("ingest", "rig", "fit")


class StageConfig(BaseModel):
    """What decides a sequence's stage outputs (and so its cache keys)."""

    fps: float = 30.0
    frames: int | None = 24
    rig: str = "source"
    solver: str = "fast"
    device: str = "cpu"
    success_mse: float = Field(1e-3, description="criterion ii: sequence MSE (frame-0 unit cube) below this")

    def rig_key(self) -> str:
        return digest({"rig": self.rig, "code": CODE_VERSION})

    def fit_key(self) -> str:
        return digest({"solver": self.solver, "code": CODE_VERSION})


class StageRecord(BaseModel):
    status: str  # "succeeded", "failed" or "skipped"
    reason: str = ""
    seconds: float = 0.0
    cached: bool = False


class SequenceOutcome(BaseModel):
    """Completion record of one sequence (``records/<id>.json``)."""

    id: str
    source: str
    dataset: str = ""
    category: str = ""
    action: str = ""
    status: str  # "succeeded" or "failed"
    failed_stage: str | None = None
    reason: str = ""
    attempts: int = 1
    stages: dict[str, StageRecord] = Field(default_factory=dict)
    rig_valid: bool | None = None
    rig_problems: list[str] = Field(default_factory=list)
    mse: float | None = None
    max_error: float | None = None
    frames: int = 0
    fit_row: str | None = None
    rig_path: str | None = None
    sequence_path: str | None = None
    run_id: str = ""
    config_key: str = ""


def outcome_cache_key(item: SourceItem, source_sha256: str, config: StageConfig, data_root: str) -> str:
    """Source content + stage config + code version (+ data root): the flow's task cache key."""
    return digest(
        {
            "item": item.model_dump(exclude={"missing_reason"}),
            "sha": source_sha256,
            "config": config.model_dump(),
            "code": CODE_VERSION,
            "root": data_root,
        }
    )


# ----------------------------------------------------------------------------------------------
# Locking: one run per data root


@contextlib.contextmanager
def data_root_lock(data_root: Path, wait: bool = False) -> Iterator[None]:
    """Hold ``<data_root>/.lock``; a second run on the same root refuses (or waits) clearly."""
    data_root.mkdir(parents=True, exist_ok=True)
    path = data_root / ".lock"
    with path.open("a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError as exc:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise InputError(
                data_root, f"another dataset run holds the lock ({holder}); wait for it or pass --wait"
            ) from exc
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}")
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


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


def remove_stale_temporaries(data_root: Path) -> int:
    """Delete temp files that a killed run left (``atomic_path`` names them ``.<target>.*``).

    Only call with the data-root lock held: no other writer can own them then.
    """
    count = 0
    for path in data_root.rglob(".*"):
        if path.is_file() and path.name != ".lock":
            path.unlink()
            count += 1
    return count


# ----------------------------------------------------------------------------------------------
# One sequence


def _rig_for(record_npz: Path, config: StageConfig, rigs_dir: Path, seq_id: str) -> tuple[Rig, Path, bool]:
    """The sequence's rig for ``config.rig``; cached under rigs/ by source hash and rig config."""
    sequence, meta = load_sequence(record_npz)
    path = rigs_dir / f"{seq_id}.{meta.source_sha256[:16]}.{config.rig_key()}.npz"
    if path.exists():
        return Rig.load(path), path, True
    if config.rig == "source":
        own = record_npz.with_suffix(".rig.npz")
        if not own.exists():
            raise InputError(record_npz, "the source has no rig of its own (use a rigger: --rig geometric)")
        rig = Rig.load(own)
    else:
        from .rigging import rig_mesh

        rig = rig_mesh(sequence.vertices[0], sequence.faces, config.rig, sequence=sequence)
    rig.save(path)
    return rig, path, False


def _fit_row(seq_id: str, record_npz: Path, rig: Rig, config: StageConfig) -> dict:
    sequence, meta = load_sequence(record_npz)
    problem = FitProblem.from_sequence(sequence, rig, str(record_npz))
    track = fit(problem, FitConfig(solver=config.solver, device=config.device))
    if not np.isfinite(track.frame_mse).all():
        raise InputError(record_npz, f"fit diverged (non-finite error) with solver {config.solver}")
    below = track.mse < config.success_mse
    reason = "" if below else f"reconstruction MSE {track.mse:.3g} >= {config.success_mse:g}"
    offset, scale = sequence.normalization()
    return {
        "id": seq_id,
        "dataset": meta.dataset,
        "category": meta.category,
        "action": meta.action,
        "prompt": meta.prompt,
        "fps": meta.fps,
        "frames": track.frames,
        "joints": rig.num_joints,
        "joint_names": rig.joint_names,
        "parents": rig.parents.astype(np.int32),
        "rest_joint_positions": ((rig.rest_joint_positions + offset) * scale).astype(np.float32),
        "poses": track.poses,
        "global_positions": track.global_positions,
        "frame_mse": track.frame_mse,
        "frame_max_error": track.frame_max_error,
        "mse": track.mse,
        "max_error": track.max_vertex_error,
        "success": bool(below),
        "failure_reason": reason,
        "rig_problems": [],
        "rig_method": config.rig,
        "solver": config.solver,
        "source_sha256": meta.source_sha256,
        "code_version": CODE_VERSION,
        "schema_version": SHARD_SCHEMA_VERSION,
    }


def process_item(
    item: SourceItem, data_root: str | os.PathLike[str], config: StageConfig, run_id: str = "", attempt: int = 1
) -> SequenceOutcome:
    """Ingest, rig and fit one sequence; bad input becomes a failed outcome, never an exception.

    Each stage reuses its earlier output when the source bytes and that stage's config are
    unchanged, so changing only the fit config re-fits without re-ingesting or re-rigging.
    Other exceptions (transient I/O, bugs) propagate so the caller can retry.
    """
    from .rigging import validate_rig

    root = Path(data_root)
    seq_id = sequence_id(item)
    outcome = SequenceOutcome(
        id=seq_id,
        source=item.source,
        dataset=item.dataset,
        category=item.category,
        action=item.action,
        status="failed",
        run_id=run_id,
        attempts=attempt,
        config_key=digest(config.model_dump()),
    )
    stage = "ingest"
    try:
        start = time.perf_counter()
        before = (
            (root / "sequences" / f"{seq_id}.json").stat().st_mtime_ns
            if (root / "sequences" / f"{seq_id}.json").exists()
            else None
        )
        record = ingest_item(item, root, SampleSpec(fps=config.fps, frames=config.frames))
        after = Path(record.path).with_suffix(".json").stat().st_mtime_ns if record.kind == "mesh" else None
        outcome.stages["ingest"] = StageRecord(
            status="succeeded", seconds=time.perf_counter() - start, cached=before is not None and before == after
        )
        if record.kind != "mesh":
            raise InputError(item.source, "skeleton-only sequence (no mesh to fit); kept as ground-truth motion")
        stage = "rig"
        start = time.perf_counter()
        outcome.sequence_path = record.path
        rig, rig_path, rig_cached = _rig_for(Path(record.path), config, root / "rigs", seq_id)
        outcome.rig_path = str(rig_path)
        problems = validate_rig(rig)
        outcome.rig_valid, outcome.rig_problems = not problems, problems
        outcome.stages["rig"] = StageRecord(
            status="succeeded" if not problems else "failed",
            reason=", ".join(problems),
            seconds=time.perf_counter() - start,
            cached=rig_cached,
        )
        if problems:  # criterion i fails: fitting cannot make it a success, so spend nothing on it
            raise InputError(record.path, "invalid rig: " + ", ".join(problems))
        stage = "fit"
        start = time.perf_counter()
        fit_path = root / "fits" / f"{seq_id}.{record.source_sha256[:16]}.{config.rig_key()}.{config.fit_key()}.parquet"
        cached = fit_path.exists()
        if cached:
            row = pq.read_table(fit_path).to_pylist()[0]
        else:
            row = _fit_row(seq_id, Path(record.path), rig, config)
            with atomic_path(fit_path) as tmp:
                pq.write_table(rows_to_table([row]), tmp, compression="zstd")
        # The success criterion is cheap: recompute it so a changed threshold needs no re-fit.
        success = bool(row["mse"] < config.success_mse)
        reason = "" if success else f"reconstruction MSE {row['mse']:.3g} >= {config.success_mse:g}"
        outcome.stages["fit"] = StageRecord(
            status="succeeded" if success else "failed",
            reason=reason,
            seconds=time.perf_counter() - start,
            cached=cached,
        )
        outcome.mse, outcome.max_error, outcome.frames, outcome.fit_row = (
            row["mse"],
            row["max_error"],
            row["frames"],
            str(fit_path),
        )
        outcome.status, outcome.failed_stage, outcome.reason = (
            ("succeeded", None, "") if success else ("failed", "fit", reason)
        )
    except InputError as exc:
        if stage not in outcome.stages:
            outcome.stages[stage] = StageRecord(status="failed", reason=exc.problem)
        outcome.failed_stage, outcome.reason = stage, exc.problem if exc.problem.startswith("invalid rig") else str(exc)
    write_text_atomic(root / "records" / f"{seq_id}.json", outcome.model_dump_json(indent=1))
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
        record = Path(data_root) / "records" / f"{sequence_id(item)}.json"
        outcome = SequenceOutcome.model_validate_json(record.read_text()) if record.exists() else None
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
    write_text_atomic(Path(data_root) / "records" / f"{outcome.id}.json", outcome.model_dump_json(indent=1))
    return outcome


def load_outcomes(data_root: str | os.PathLike[str]) -> dict[str, SequenceOutcome]:
    out = {}
    for path in sorted((Path(data_root) / "records").glob("*.json")):
        outcome = SequenceOutcome.model_validate_json(path.read_text())
        out[outcome.id] = outcome
    return out


def failed_ids(data_root: str | os.PathLike[str]) -> set[str]:
    """Ids the manifest marks failed (what ``--only-failed`` re-processes)."""
    return {i for i, o in load_outcomes(data_root).items() if o.status == "failed"}


# ----------------------------------------------------------------------------------------------
# Shards and manifest


def write_shards(
    data_root: str | os.PathLike[str], outcomes: list[SequenceOutcome], run_id: str, target_bytes: int = 64 << 20
) -> list[str]:
    """Gather the fit rows of ``outcomes`` (sorted by id) into zstd shards of about ``target_bytes``.

    New shard files get run-unique names; ``shards/_index.json`` (written last, atomically) names the
    current set, and files outside it are removed, so a kill at any point leaves either the old or
    the new complete set listed, never a mix or a partial file. When the fit rows are the ones the
    current set was made from, the set is kept as it is.
    """
    root = Path(data_root)
    shard_dir = root / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    paths = [Path(o.fit_row) for o in sorted(outcomes, key=lambda o: o.id) if o.fit_row and Path(o.fit_row).exists()]
    # The same fit rows as the current set: keep it (a cached re-run rewrites nothing, so what
    # reads the shards, e.g. training's fingerprint, sees them unchanged).
    inputs = digest(
        [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in paths] + [target_bytes, SHARD_SCHEMA_VERSION]
    )
    index_path = shard_dir / "_index.json"
    if index_path.exists():
        index = json.loads(index_path.read_text())
        if index.get("inputs") == inputs and all((shard_dir / n).exists() for n in index["files"]):
            return [str(shard_dir / n) for n in index["files"]]
    written: list[str] = []
    batch: list[pa.Table] = []
    size = 0

    def flush() -> None:
        nonlocal batch, size
        if not batch:
            return
        name = f"part-{run_id}-{len(written):05d}.parquet"
        with atomic_path(shard_dir / name) as tmp:
            pq.write_table(pa.concat_tables(batch), tmp, compression="zstd")
        written.append(name)
        batch, size = [], 0

    for path in paths:
        table = pq.read_table(path, schema=SHARD_SCHEMA)
        batch.append(table)
        size += table.nbytes
        if size >= target_bytes:
            flush()
    flush()
    write_text_atomic(
        index_path,
        json.dumps(
            {"run_id": run_id, "schema_version": SHARD_SCHEMA_VERSION, "files": written, "inputs": inputs}, indent=1
        ),
    )
    for stale in shard_dir.glob("*.parquet"):
        if stale.name not in written:
            stale.unlink()
    return [str(shard_dir / n) for n in written]


def current_shards(data_root: str | os.PathLike[str]) -> list[Path]:
    index = Path(data_root) / "shards" / "_index.json"
    if not index.exists():
        return []
    return [index.parent / name for name in json.loads(index.read_text())["files"]]


MANIFEST_SCHEMA = pa.schema(
    [
        ("id", pa.string()),
        ("source", pa.string()),
        ("dataset", pa.string()),
        ("category", pa.string()),
        ("stage", pa.string()),
        ("status", pa.string()),
        ("reason", pa.string()),
        ("attempts", pa.int32()),
        ("seconds", pa.float64()),
        ("cached", pa.bool_()),
        ("shard", pa.string()),
        ("run_id", pa.string()),
    ]
)


def write_manifest(data_root: str | os.PathLike[str], shards: list[str]) -> Path:
    """One row per sequence and stage, from the completion records (the truth for re-runs)."""
    root = Path(data_root)
    shard_of: dict[str, str] = {}
    for shard in shards:
        for seq_id in pq.read_table(shard, columns=["id"]).column("id").to_pylist():
            shard_of[seq_id] = Path(shard).name
    rows = []
    for outcome in load_outcomes(root).values():
        for stage in STAGES:
            rec = outcome.stages.get(stage)
            if rec is None:
                status = "failed" if outcome.failed_stage in (stage, "crash") else "not_run"
                rec = StageRecord(status=status, reason=outcome.reason if status == "failed" else "")
            rows.append(
                {
                    "id": outcome.id,
                    "source": outcome.source,
                    "dataset": outcome.dataset,
                    "category": outcome.category,
                    "stage": stage,
                    "status": rec.status,
                    "reason": rec.reason,
                    "attempts": outcome.attempts,
                    "seconds": rec.seconds,
                    "cached": rec.cached,
                    "shard": shard_of.get(outcome.id, "") if stage == "fit" else "",
                    "run_id": outcome.run_id,
                }
            )
    path = root / "manifest.parquet"
    with atomic_path(path) as tmp:
        pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA), tmp)
    return path


# ----------------------------------------------------------------------------------------------
# Success-rate report


def _reason_kind(outcome: SequenceOutcome) -> str:
    """A failure reason without the file name, so equal problems count together."""
    text = (
        outcome.reason.split(": ", 1)[1]
        if ": " in outcome.reason and outcome.reason.startswith(("/", "."))
        else outcome.reason
    )
    if outcome.failed_stage == "fit" and text.startswith("reconstruction MSE"):
        return "fit: reconstruction error above threshold"
    if text.startswith("invalid rig"):
        return f"rig: {text}"
    return f"{outcome.failed_stage}: {text[:80]}"


def _rate(items: list[SequenceOutcome]) -> dict:
    n = len(items)
    ok = sum(o.status == "succeeded" for o in items)
    rig_ok = sum(o.rig_valid is True for o in items)
    err_ok = sum(
        o.mse is not None and o.stages.get("fit") is not None and o.stages["fit"].status == "succeeded" for o in items
    )
    return {
        "total": n,
        "succeeded": ok,
        "success_rate": ok / n if n else 0.0,
        "valid_rig_rate": rig_ok / n if n else 0.0,
        "error_below_threshold_rate": err_ok / n if n else 0.0,
    }


def build_report(outcomes: list[SequenceOutcome], config: StageConfig, seconds: float, run_id: str) -> dict:
    groups: dict[str, dict[str, list[SequenceOutcome]]] = {"dataset": defaultdict(list), "category": defaultdict(list)}
    for o in outcomes:
        groups["dataset"][o.dataset or "-"].append(o)
        groups["category"][f"{o.dataset}/{o.category}" if o.category else o.dataset or "-"].append(o)
    mses = np.array([o.mse for o in outcomes if o.mse is not None], dtype=np.float64)
    quantiles = (
        {f"p{q}": float(np.quantile(mses, q / 100)) for q in (50, 90, 99)} | {"max": float(mses.max())}
        if len(mses)
        else {}
    )
    cached = sum(bool(o.stages) and all(s.cached for s in o.stages.values()) for o in outcomes)
    return {
        "run_id": run_id,
        "config": config.model_dump(),
        "overall": _rate(outcomes),
        "per_dataset": {k: _rate(v) for k, v in sorted(groups["dataset"].items())},
        "per_category": {k: _rate(v) for k, v in sorted(groups["category"].items())},
        "failure_reasons": dict(Counter(_reason_kind(o) for o in outcomes if o.status == "failed").most_common()),
        "mse_quantiles": quantiles,
        "throughput": {
            "seconds": seconds,
            "sequences_per_second": len(outcomes) / seconds if seconds > 0 else None,
            "fully_cached": int(cached),
        },
    }


def report_markdown(report: dict) -> str:
    o = report["overall"]
    lines = [
        f"# Dataset run {report['run_id']}",
        "",
        f"**{o['succeeded']} / {o['total']} sequences succeeded ({100 * o['success_rate']:.1f}%)**: valid rig {100 * o['valid_rig_rate']:.1f}%, "
        f"reconstruction MSE below {report['config']['success_mse']:g}: {100 * o['error_below_threshold_rate']:.1f}%.",
        "",
        "## Success rate per category",
        "",
        "| category | total | succeeded | rate | chart |",
        "|---|---:|---:|---:|---|",
    ]
    for name, r in report["per_category"].items():
        bar = "█" * round(20 * r["success_rate"]) + "░" * (20 - round(20 * r["success_rate"]))
        lines.append(f"| {name} | {r['total']} | {r['succeeded']} | {100 * r['success_rate']:.1f}% | `{bar}` |")
    lines += ["", "## Failure reasons", "", "| reason | count |", "|---|---:|"]
    lines += [f"| {reason} | {count} |" for reason, count in report["failure_reasons"].items()] or ["| (none) | 0 |"]
    if report["mse_quantiles"]:
        q = report["mse_quantiles"]
        lines += [
            "",
            "## Reconstruction MSE (frame-0 unit cube)",
            "",
            "| p50 | p90 | p99 | max |",
            "|---:|---:|---:|---:|",
            f"| {q['p50']:.3g} | {q['p90']:.3g} | {q['p99']:.3g} | {q['max']:.3g} |",
        ]
    t = report["throughput"]
    lines += [
        "",
        f"Throughput: {t['sequences_per_second'] or 0:.2f} sequences/s over {t['seconds']:.1f} s ({t['fully_cached']} served from earlier runs).",
    ]
    return "\n".join(lines) + "\n"


def write_report(data_root: str | os.PathLike[str], report: dict) -> tuple[Path, Path]:
    reports = Path(data_root) / "reports"
    write_text_atomic(reports / "report.json", json.dumps(report, indent=1))
    write_text_atomic(reports / "report.md", report_markdown(report))
    return reports / "report.json", reports / "report.md"
