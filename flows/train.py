"""``train``: the Prefect flow skeleton AE -> motion transformer -> Motion-GRPO, and ``run_training``.

Each stage is a task whose cache key is the shards' fingerprint (names, sizes, mtimes) + the stage
config + the code version + the upstream stage's key (+ the output folder), so a re-run with
nothing changed trains nothing and reports the figures it stored. Results are small JSON dicts
(checkpoint paths and metrics; never tensors) persisted under ``<out>/.prefect-results``. A stage
whose checkpoint has disappeared is recomputed (``refresh_cache``), never "served" from a stale
record. Metrics also go to the Prefect logs and to a markdown artifact linking the loss curves.

``run_training`` returns exactly the JSON object that ``skelgen4d train --json`` prints.
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.context import TaskRunContext
from pydantic import BaseModel, Field

from ..data_schemas.hashing import digest, plain
from ..models.text_encoders import resolve_text_encoder_name
from ..tasks.training import (
    CODE_VERSION,
    STAGE_CHECKPOINTS,
    AETrainConfig,
    GRPOTrainConfig,
    TransformerTrainConfig,
    finished_result,
    shard_files,
    shards_fingerprint,
    train_ae,
    train_grpo,
    train_transformer,
    with_steps,
)

STAGES = ("ae", "transformer", "grpo")


class TrainParams(BaseModel):
    """Parameters of a training run (the form the Prefect UI shows)."""

    shards: str = Field(description="Data root (with shards/) or a folder of Parquet shards")
    out_dir: str = Field(description="Where checkpoints, metrics and curves go")
    stages: list[str] = Field(default_factory=lambda: list(STAGES))
    steps: dict[str, int] = Field(default_factory=dict, description="Steps per stage (missing: the stage default)")
    device: str = "auto"
    text_encoder: str = "auto"
    seed: int = 0
    unseen_creatures: int = Field(
        0, description="Whole creatures (categories) held out of training and evaluated apart"
    )


def stage_configs(params: TrainParams) -> dict[str, object]:
    """The three stage configs for these parameters (defaults plus overrides)."""
    split = {"seed": params.seed, "unseen_creatures": params.unseen_creatures}
    ae = AETrainConfig(**split)
    tf = TransformerTrainConfig(**split, text_encoder=resolve_text_encoder_name(params.text_encoder))
    grpo = GRPOTrainConfig(**split)
    configs = {"ae": ae, "transformer": tf, "grpo": grpo}
    for stage, steps in params.steps.items():
        if stage not in configs:
            raise ValueError(f"unknown stage {stage!r} in steps; expected one of {STAGES}")
        configs[stage] = with_steps(configs[stage], int(steps))
    return configs


def _stage_cache_key(context: TaskRunContext, arguments: dict) -> str:
    """Prefect cache key of a stage task: shards, config, upstream key, code version, output folder."""
    blob = {
        "stage": context.task.name,
        "shards": arguments["fingerprint"],
        "config": plain(arguments["config"]),
        "upstream": (arguments.get("upstream") or {}).get("key", ""),
        "code": CODE_VERSION,
        "out": str(Path(arguments["out_dir"]).resolve()),
    }
    return "skelgen4d-train-" + digest(blob, length=None)


def _logger_fn():
    logger = get_run_logger()
    return logger.info


@task(name="train-ae", cache_key_fn=_stage_cache_key, persist_result=True, result_serializer="json")
def train_ae_task(
    shards: str, fingerprint: str, out_dir: str, config: AETrainConfig, device: str, upstream: dict | None = None
) -> dict:
    """Train the skeleton AE (see :func:`~skelgen4d.tasks.training.train_ae`); returns its result."""
    result = train_ae(shards, out_dir, config, device=device, log=_logger_fn())
    get_run_logger().info("ae metrics: %s", json.dumps(result["metrics"]))
    return result


@task(name="train-transformer", cache_key_fn=_stage_cache_key, persist_result=True, result_serializer="json")
def train_transformer_task(
    shards: str,
    fingerprint: str,
    out_dir: str,
    config: TransformerTrainConfig,
    device: str,
    upstream: dict | None = None,
) -> dict:
    """Train the motion transformer on the upstream AE; returns its result."""
    result = train_transformer(shards, upstream["checkpoint"], out_dir, config, device=device, log=_logger_fn())
    get_run_logger().info("transformer metrics: %s", json.dumps(result["metrics"]))
    return result


@task(name="train-grpo", cache_key_fn=_stage_cache_key, persist_result=True, result_serializer="json")
def train_grpo_task(
    shards: str, fingerprint: str, out_dir: str, config: GRPOTrainConfig, device: str, upstream: dict | None = None
) -> dict:
    """Fine-tune the upstream transformer with Motion-GRPO; returns its result."""
    result = train_grpo(shards, upstream["checkpoint"], out_dir, config, device=device, log=_logger_fn())
    get_run_logger().info("grpo metrics: %s", json.dumps(result["metrics"]))
    return result


_TASKS = {"ae": train_ae_task, "transformer": train_transformer_task, "grpo": train_grpo_task}


def _report_markdown(results: dict[str, dict], cached: dict[str, bool]) -> str:
    lines = ["# Stage-2 training", ""]
    for stage, result in results.items():
        lines.append(f"## {stage}{' (from cache)' if cached.get(stage) else ''}")
        lines.append("")
        lines.append("| metric | value |")
        lines.append("| --- | --- |")
        for k, v in result["metrics"].items():
            lines.append(f"| {k} | {v:.6g} |" if isinstance(v, float) else f"| {k} | {v} |")
        png = result.get("files", {}).get("png")
        if png:
            lines += ["", f"Loss curve: [{Path(png).name}](file://{png})", "", f"![{stage} loss](file://{png})"]
        lines += ["", f"Checkpoint: `{result['checkpoint']}`", ""]
    return "\n".join(lines)


@flow(name="train")
def train_flow(params: TrainParams) -> dict:
    """AE -> transformer -> GRPO on the shards' training split; validation on held-out sequences."""
    logger = get_run_logger()
    stages = [s for s in STAGES if s in params.stages]
    unknown = set(params.stages) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}; expected a subset of {STAGES}")
    files = shard_files(params.shards)
    fingerprint = shards_fingerprint(files)
    configs = stage_configs(params)
    out = Path(params.out_dir)
    storage = (out / ".prefect-results").resolve()
    storage.mkdir(parents=True, exist_ok=True)
    logger.info("training %s on %d shard files (fingerprint %s) into %s", stages, len(files), fingerprint[:12], out)

    results: dict[str, dict] = {}
    cached: dict[str, bool] = {}
    upstream: dict | None = None
    for stage in STAGES:
        if stage not in stages:
            # A later stage needs this one's finished checkpoint from an earlier run.
            if any(STAGES.index(s) > STAGES.index(stage) for s in stages):
                upstream = finished_result(out / STAGE_CHECKPOINTS[stage])
                if upstream is None:
                    raise FileNotFoundError(
                        f"stage {stage!r} has no finished checkpoint in {out}; include it in the stages"
                    )
            continue
        ckpt = out / STAGE_CHECKPOINTS[stage]
        runner = _TASKS[stage].with_options(refresh_cache=not ckpt.exists(), result_storage=storage)
        state = runner(
            str(params.shards), fingerprint, str(out), configs[stage], params.device, upstream, return_state=True
        )
        result = state.result()
        cached[stage] = state.name == "Cached"
        results[stage] = result
        upstream = result
        logger.info(
            "%s %s: %s", stage, "served from cache" if cached[stage] else "trained", json.dumps(result["metrics"])
        )

    create_markdown_artifact(
        key="training-report", markdown=_report_markdown(results, cached), description="Stage-2 training figures"
    )
    return {"results": results, "cached": cached}


def default_out_dir(data_root_or_shards_dir: str | os.PathLike[str]) -> Path:
    """``<data root>/checkpoints/train`` (a shards folder's parent counts as the data root)."""
    path = Path(data_root_or_shards_dir)
    root = path if (path / "shards").is_dir() else path.parent
    return root / "checkpoints" / "train"


def run_training(
    data_root_or_shards_dir: str | os.PathLike[str],
    stages: list[str] | tuple[str, ...] = STAGES,
    steps: int | dict[str, int] | None = None,
    device: str = "auto",
    text_encoder: str = "auto",
    out_dir: str | os.PathLike[str] | None = None,
    seed: int = 0,
    unseen_creatures: int = 0,
) -> dict:
    """Run the ``train`` flow and return the CLI's JSON object.

    ``steps``: one number for every stage, a dict per stage, or None for the defaults.
    Returns ``{"checkpoints": {stage: path}, "ae": {...}, "transformer": {...}, "grpo": {...}}``
    with each stage's validation figures (``val_*``: held-out sequences of seen creatures,
    ``unseen_*``: the ``unseen_creatures`` held-out creatures) plus ``cached`` (served from the
    Prefect cache) and ``loss_curve`` (PNG path).
    """
    per_stage = {s: int(steps) for s in stages} if isinstance(steps, int) else dict(steps or {})
    out = Path(out_dir) if out_dir is not None else default_out_dir(data_root_or_shards_dir)
    params = TrainParams(
        shards=str(data_root_or_shards_dir),
        out_dir=str(out),
        stages=list(stages),
        steps=per_stage,
        device=device,
        text_encoder=text_encoder,
        seed=seed,
        unseen_creatures=unseen_creatures,
    )
    flow_out = train_flow(params)
    payload: dict = {"checkpoints": {}}
    for stage, result in flow_out["results"].items():
        payload["checkpoints"][stage] = result["checkpoint"]
        figures = copy.deepcopy(result["metrics"])
        figures["cached"] = bool(flow_out["cached"].get(stage, False))
        figures["loss_curve"] = result.get("files", {}).get("png")
        payload[stage] = figures
    return json.loads(json.dumps(payload))
