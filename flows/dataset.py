"""``process_dataset``: the Prefect flow from sources to Parquet pseudo-skeleton shards.

The flow only composes tasks; the tasks are thin wrappers around ``tasks/dataset.py``. Each
sequence is one unit of work (ingest -> rig -> fit, its own completion record, bad input recorded
as its own failure); a task run takes a small batch of them, so Prefect's per-task cost (state
round trips, result persistence) stays a few percent of the work, and batches run in parallel on
the chosen task runner. Caching is the stage functions' own (every output verified against the hash
its completion record holds), not Prefect's result cache, which would serve outcomes without
looking at the files; shards, manifest and report follow.
"""

from __future__ import annotations

import errno
import os
import tempfile
import time
import uuid
from pathlib import Path
from typing import Literal

from prefect import flow, get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.cache_policies import NO_CACHE
from prefect.context import TaskRunContext
from pydantic import BaseModel, Field

from ..data_schemas.errors import InputError
from ..data_schemas.ingest import SkippedEntry
from ..tasks import dataset
from ..tasks.ingest.pipeline import sequence_id
from ..tasks.ingest.sources import Discovery, SourceItem

SourceKind = Literal["auto", "zoo", "generic", "truebones", "diffusion4d"]


class DatasetRunParams(BaseModel):
    """Parameters of a dataset run (the form the Prefect UI shows)."""

    source: str = Field(description="Truebones folder, Diffusion4D uid list, a folder of files, or a zoo output folder")
    data_root: str = Field("skelgen4d-data", description="Where sequences, shards, manifest and reports go")
    kind: SourceKind = "auto"
    rig: str = Field("geometric", description="geometric (default), motion, unirig, or source (the file's own skin)")
    solver: str = "fast"
    fps: float = 30.0
    frames: int | None = Field(24, description="Frames per window ('all' on the CLI: each clip whole)")
    windows: Literal["all", "first"] = Field(
        "all", description="Every window of --frames frames of a long clip (all), or only its first"
    )
    success_mse: float = 1e-3
    success_ratio: float = Field(
        0.1, description="RMS vertex error / the motion's RMS displacement from frame 0, at most"
    )
    runner: Literal["threads", "processes", "dask"] = "threads"
    workers: int = 2
    dask_address: str | None = None
    only_failed: bool = False
    objaverse_cache: str | None = None
    captions: str | None = None
    shard_target_mb: float = 64.0
    batch_size: int | None = Field(
        None,
        ge=1,
        description="Sequences per task (default: enough tasks to balance the workers, at most 32 sequences each)",
    )
    wait_for_lock: bool = Field(False, description="Wait for another run on the same data root instead of refusing")

    def stage_config(self) -> dataset.StageConfig:
        """The stage settings and thresholds these parameters ask for."""
        return dataset.StageConfig(
            fps=self.fps,
            frames=self.frames,
            windows=self.windows,
            rig=self.rig,
            solver=self.solver,
            success_mse=self.success_mse,
            success_ratio=self.success_ratio,
        )


class RunSummary(BaseModel):
    """What a run did, in counts (``failed`` excludes static clips and skeleton-only rows)."""

    run_id: str
    total: int
    succeeded: int
    failed: int
    static: int = 0
    skeleton_motion: int = 0
    success_rate: float
    frames_used: int = 0
    frames_available: int = 0
    rebuilt: int = 0
    skipped: list[SkippedEntry] = []
    shards: list[str]
    manifest: str
    report: str
    seconds: float


@task(name="discover", cache_policy=NO_CACHE)
def discover_task(params: DatasetRunParams) -> Discovery:
    """The run's work items and the entries not taken (:func:`skelgen4d.tasks.dataset.discover_items`)."""
    found = dataset.discover_items(
        params.source, params.kind, params.stage_config(), params.objaverse_cache, params.captions
    )
    logger = get_run_logger()
    for entry in found.skipped:
        logger.info("not taken: %s (%s)", entry.path, entry.reason)
    if params.only_failed:
        failed = dataset.failed_ids(params.data_root)
        found = found.model_copy(update={"items": [i for i in found.items if sequence_id(i) in failed]})
        logger.info("--only-failed: %d sequences marked failed in the records", len(found.items))
    return found


@task(name="process-sequences", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[1, 4])
def process_batch_task(
    items: list[SourceItem], data_root: str, config: dataset.StageConfig, run_id: str
) -> list[dataset.SequenceOutcome]:
    """:func:`skelgen4d.tasks.dataset.process_batch` (its stage caches verify what they serve)."""
    context = TaskRunContext.get()
    attempt = context.task_run.run_count if context and context.task_run else 1
    return dataset.process_batch(items, data_root, config, run_id=run_id, attempt=attempt)


@task(name="write-shards", cache_policy=NO_CACHE)
def write_shards_task(
    data_root: str, outcomes: list[dataset.SequenceOutcome], run_id: str, target_mb: float
) -> list[str]:
    """:func:`skelgen4d.tasks.dataset.write_shards`."""
    return dataset.write_shards(data_root, outcomes, run_id, int(target_mb * 2**20))


@task(name="manifest-and-report", cache_policy=NO_CACHE)
def report_task(
    data_root: str,
    outcomes: list[dataset.SequenceOutcome],
    shards: list[str],
    config: dataset.StageConfig,
    seconds: float,
    run_id: str,
    skipped: list[SkippedEntry],
) -> tuple[str, str, dict]:
    """Manifest, report (JSON + Markdown) and the run's Prefect artifacts; returns their paths and the report."""
    manifest = dataset.write_manifest(data_root, shards)
    report = dataset.build_report(outcomes, config, seconds, run_id, skipped)
    json_path, _ = dataset.write_report(data_root, report)
    create_markdown_artifact(
        key="success-rate-report", markdown=dataset.report_markdown(report), description="Success-rate report"
    )
    table = [
        {"scope": name, **{k: round(v, 4) if isinstance(v, float) else v for k, v in rate.items()}}
        for name, rate in [("overall", report["overall"])] + list(report["per_category"].items())
    ]
    create_table_artifact(key="success-rate", table=table, description="Success rate overall and per category")
    return str(manifest), str(json_path), report


def task_runner_for(params: DatasetRunParams):
    """threads (default), processes, or Dask (an existing cluster's address or a LocalCluster)."""
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    if params.runner == "threads":
        return ThreadPoolTaskRunner(max_workers=params.workers)
    if params.runner == "processes":
        return ProcessPoolTaskRunner(max_workers=params.workers)
    try:
        from prefect_dask import DaskTaskRunner
    except ImportError as exc:
        raise InputError(
            "--runner dask", "needs the 'prefect-dask' package (a dependency of skelgen4d: reinstall it)"
        ) from exc
    if params.dask_address:
        return DaskTaskRunner(address=params.dask_address)
    return DaskTaskRunner(cluster_kwargs={"n_workers": params.workers, "threads_per_worker": 1, "processes": True})


@flow(name="process-dataset", log_prints=True, validate_parameters=True)
def process_dataset(params: DatasetRunParams) -> RunSummary:
    """Discover -> (ingest -> rig -> fit per sequence, in parallel) -> shards -> manifest -> report."""
    logger = get_run_logger()
    run_id = time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
    start = time.perf_counter()
    root = Path(params.data_root)
    with dataset.data_root_lock(root, wait=params.wait_for_lock):
        if removed := dataset.remove_stale_temporaries(root):
            logger.info("removed %d temporary files left by an interrupted run", removed)
        found = discover_task(params)
        items = found.items
        config = params.stage_config()
        progress = create_progress_artifact(progress=0.0, key="dataset-progress", description="Sequences processed")
        batches = dataset.plan_batches(items, params.workers, params.batch_size)
        outcomes: list[dataset.SequenceOutcome] = []
        done = 0
        in_process_workers = params.workers if params.runner == "threads" else 1
        with dataset.one_compute_thread_per_worker(in_process_workers):
            futures = [process_batch_task.submit(batch, str(root), config, run_id) for batch in batches]
            for batch, future in zip(batches, futures):
                future.wait()
                if future.state.is_completed():
                    outcomes.extend(future.result())
                else:
                    # Prefect does not fail a flow for unreturned failed futures: record them
                    # ourselves. Items of the batch that finished in this run keep their outcome.
                    message = future.state.message or "task failed"
                    logger.error("a batch of %d sequences failed after retries: %s", len(batch), message)
                    outcomes.extend(
                        dataset.outcomes_after_crash(
                            batch, root, run_id, f"task failed after retries ({message})", attempts=3
                        )
                    )
                done += len(batch)
                update_progress_artifact(progress, progress=100.0 * done / max(1, len(items)))
        if params.only_failed:  # shards hold every sequence of the data root, not only this run's
            known = dataset.load_outcomes(root)
            known.update({o.id: o for o in outcomes})
            shard_outcomes = list(known.values())
        else:
            shard_outcomes = outcomes
        shards = write_shards_task(str(root), shard_outcomes, run_id, params.shard_target_mb)
        seconds = time.perf_counter() - start
        manifest, report_path, report = report_task(str(root), outcomes, shards, config, seconds, run_id, found.skipped)
    overall = report["overall"]
    logger.info(
        "run %s: %d/%d succeeded (%.1f%%) in %.1fs",
        run_id,
        overall["succeeded"],
        overall["total"],
        100 * overall["success_rate"],
        seconds,
    )
    return RunSummary(
        run_id=run_id,
        total=overall["total"],
        succeeded=overall["succeeded"],
        failed=overall["failed"],
        static=overall["static"],
        skeleton_motion=overall["skeleton_motion"],
        success_rate=overall["success_rate"],
        frames_used=report["frames"]["frames_used"],
        frames_available=report["frames"]["frames_available"],
        rebuilt=report["rebuilt"]["outputs"],
        skipped=found.skipped,
        shards=shards,
        manifest=manifest,
        report=report_path,
        seconds=seconds,
    )


# Errors that mean the data root cannot take writes: one clear error, not a traceback.
UNWRITABLE = {errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EEXIST, errno.ENOTDIR}


def check_writable_root(root: Path) -> None:
    """Create ``root`` and write (then remove) a probe file in it, before any flow starts.

    A root that cannot be written (read-only, full, not a folder, a file where a folder must be) is
    then one :class:`InputError` naming it, not a failed flow run with Prefect's tracebacks.
    """
    try:
        root.mkdir(parents=True, exist_ok=True)
        for name in ("records", "sequences", "shards"):
            if (root / name).exists() and not (root / name).is_dir():
                raise InputError(root / name, "is a file where the data root needs a folder")
        with tempfile.NamedTemporaryFile(dir=root, prefix=".write-probe-"):
            pass
    except OSError as exc:
        raise InputError(root, f"cannot write the data root ({exc.strerror or exc})") from exc


def run_dataset(params: DatasetRunParams) -> RunSummary:
    """Run the flow with the task runner the parameters ask for.

    Raises
    ------
    InputError naming the data root when it cannot be written (full disk, read-only, no permission);
    what was written before stays complete (atomic writes), and a re-run continues from it.
    """
    if params.runner != "threads" and params.workers > 1:
        # Workers share the cores: keep each one's BLAS/torch to one thread (no oversubscription).
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
    try:
        check_writable_root(Path(params.data_root))
        return process_dataset.with_options(task_runner=task_runner_for(params))(params)
    except OSError as exc:
        if exc.errno not in UNWRITABLE:
            raise
        raise InputError(params.data_root, f"cannot write the data root ({exc.strerror or exc})") from exc
