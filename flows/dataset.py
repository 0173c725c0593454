"""``process_dataset``: the Prefect flow from sources to Parquet pseudo-skeleton shards.

The flow only composes tasks; the tasks are thin wrappers around ``tasks/dataset.py``. Each
sequence is one unit of work (ingest -> rig -> fit, its own completion record, bad input recorded
as its own failure); a task run takes a small batch of them, so Prefect's per-task cost (state
round trips, result persistence) stays a few percent of the work, and batches run in parallel on
the chosen task runner, cached on each source's content hash + stage config + code version; shards,
manifest and report follow.
"""

from __future__ import annotations

import os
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
from ..data_schemas.hashing import digest
from ..tasks import dataset as stage
from ..tasks.ingest.pipeline import sequence_id, source_hash
from ..tasks.ingest.sources import SourceItem, discover

SourceKind = Literal["auto", "zoo", "generic", "truebones", "diffusion4d"]


class DatasetRunParams(BaseModel):
    """Parameters of a dataset run (the form the Prefect UI shows)."""

    source: str = Field(description="Truebones folder, Diffusion4D uid list, a folder of files, or a zoo output folder")
    data_root: str = Field("skelgen4d-data", description="Where sequences, shards, manifest and reports go")
    kind: SourceKind = "auto"
    rig: str = Field("geometric", description="geometric (default), motion, unirig, or source (the file's own skin)")
    solver: str = "fast"
    fps: float = 30.0
    frames: int | None = 24
    success_mse: float = 1e-3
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

    def stage_config(self) -> stage.StageConfig:
        return stage.StageConfig(
            fps=self.fps, frames=self.frames, rig=self.rig, solver=self.solver, success_mse=self.success_mse
        )


class RunSummary(BaseModel):
    run_id: str
    total: int
    succeeded: int
    failed: int
    success_rate: float
    shards: list[str]
    manifest: str
    report: str
    seconds: float


def _discover_items(params: DatasetRunParams) -> tuple[list[SourceItem], list[str]]:
    """Work items of the run, and the source problems that left nothing to discover."""
    kind = "auto" if params.kind == "generic" else params.kind
    try:
        return discover(params.source, kind, None, params.objaverse_cache, params.captions), []
    except InputError as exc:
        return [], [str(exc)]


@task(name="discover", cache_policy=NO_CACHE)
def discover_task(params: DatasetRunParams) -> list[SourceItem]:
    items, problems = _discover_items(params)
    logger = get_run_logger()
    for problem in problems:
        logger.warning("source problem: %s", problem)
    if not items and problems:
        raise InputError(params.source, "; ".join(problems))
    if params.only_failed:
        failed = stage.failed_ids(params.data_root)
        items = [i for i in items if sequence_id(i) in failed]
        logger.info("--only-failed: %d sequences marked failed in the manifest", len(items))
    return items


def _batch_cache_key(context: TaskRunContext, arguments: dict) -> str | None:
    """Each item's source bytes + stage config + code version + data root; None (no caching)
    when an item has no completion record under this data root (a deleted root must not be
    "served") or its source vanished since discovery."""
    root = Path(arguments["data_root"])
    keys = []
    for item in arguments["items"]:
        if not (root / "records" / f"{sequence_id(item)}.json").exists():
            return None
        if item.missing_reason:
            sha = "missing"  # recorded as failed without reading anything; a new source is a new item
        elif Path(item.source).exists() and (not item.mesh or Path(item.mesh).exists()):
            sha = source_hash(item)
        else:
            return None
        keys.append(stage.outcome_cache_key(item, sha, arguments["config"], str(root.resolve())))
    return "skelgen4d-batch-" + digest(keys)


@task(
    name="process-sequences", cache_key_fn=_batch_cache_key, retries=2, retry_delay_seconds=[1, 4], persist_result=True
)
def process_batch_task(
    items: list[SourceItem], data_root: str, config: stage.StageConfig, run_id: str
) -> list[stage.SequenceOutcome]:
    context = TaskRunContext.get()
    attempt = context.task_run.run_count if context and context.task_run else 1
    return stage.process_batch(items, data_root, config, run_id=run_id, attempt=attempt)


@task(name="write-shards", cache_policy=NO_CACHE)
def write_shards_task(
    data_root: str, outcomes: list[stage.SequenceOutcome], run_id: str, target_mb: float
) -> list[str]:
    return stage.write_shards(data_root, outcomes, run_id, int(target_mb * 2**20))


@task(name="manifest-and-report", cache_policy=NO_CACHE)
def report_task(
    data_root: str,
    outcomes: list[stage.SequenceOutcome],
    shards: list[str],
    config: stage.StageConfig,
    seconds: float,
    run_id: str,
) -> tuple[str, str, dict]:
    manifest = stage.write_manifest(data_root, shards)
    report = stage.build_report(outcomes, config, seconds, run_id)
    json_path, md_path = stage.write_report(data_root, report)
    create_markdown_artifact(
        key="success-rate-report", markdown=stage.report_markdown(report), description="Success-rate report"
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
    with stage.data_root_lock(root, wait=params.wait_for_lock):
        if removed := stage.remove_stale_temporaries(root):
            logger.info("removed %d temporary files left by an interrupted run", removed)
        items = discover_task(params)
        config = params.stage_config()
        progress = create_progress_artifact(progress=0.0, key="dataset-progress", description="Sequences processed")
        batches = stage.plan_batches(items, params.workers, params.batch_size)
        outcomes: list[stage.SequenceOutcome] = []
        done = 0
        in_process_workers = params.workers if params.runner == "threads" else 1
        with stage.one_compute_thread_per_worker(in_process_workers):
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
                        stage.outcomes_after_crash(
                            batch, root, run_id, f"task failed after retries ({message})", attempts=3
                        )
                    )
                done += len(batch)
                update_progress_artifact(progress, progress=100.0 * done / max(1, len(items)))
        if params.only_failed:  # shards hold every sequence of the data root, not only this run's
            known = stage.load_outcomes(root)
            known.update({o.id: o for o in outcomes})
            shard_outcomes = list(known.values())
        else:
            shard_outcomes = outcomes
        shards = write_shards_task(str(root), shard_outcomes, run_id, params.shard_target_mb)
        seconds = time.perf_counter() - start
        manifest, report_path, report = report_task(str(root), outcomes, shards, config, seconds, run_id)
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
        failed=overall["total"] - overall["succeeded"],
        success_rate=overall["success_rate"],
        shards=shards,
        manifest=manifest,
        report=report_path,
        seconds=seconds,
    )


def run_dataset(params: DatasetRunParams) -> RunSummary:
    """Run the flow with the task runner the parameters ask for."""
    if params.runner != "threads" and params.workers > 1:
        # Workers share the cores: keep each one's BLAS/torch to one thread (no oversubscription).
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
    return process_dataset.with_options(task_runner=task_runner_for(params))(params)
