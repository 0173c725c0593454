"""``evaluate``: the evaluation report (stage-1 figures, GRPO reward terms, AnyTop's metrics) as a
Prefect flow with a markdown artifact, and ``run_evaluation`` for the CLI."""

from __future__ import annotations

import json
import os
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from prefect.context import TaskRunContext
from pydantic import Field

from ..data_schemas.atomic import write_text_atomic
from ..data_schemas.dataroot import data_root_lock
from ..data_schemas.hashing import digest
from ..tasks.evaluation_report import (
    EvaluationConfig,
    evaluation_report,
    model_figures,
    model_figures_key,
    report_markdown,
    stage1_figures,
    summary,
    write_evaluation_report,
)


class EvaluateParams(EvaluationConfig):
    """Parameters of an evaluation (the form the Prefect UI shows)."""

    data_root: str = Field(description="Data root of a dataset run (reports/ and shards/)")
    checkpoints: str = Field(description="Training output folder (ae/, transformer/, grpo/)")
    out_dir: str | None = Field(None, description="Where evaluation.json/.md go (default: <data root>/reports)")
    device: str = "auto"

    def config(self) -> EvaluationConfig:
        """The evaluation settings alone."""
        return EvaluationConfig(**self.model_dump(include=set(EvaluationConfig.model_fields)))

    def output_dir(self) -> Path:
        """Where the report goes: ``out_dir`` or ``<data root>/reports``."""
        return Path(self.out_dir) if self.out_dir else Path(self.data_root) / "reports"


def figures_path(out_dir: str | os.PathLike[str], key: str) -> Path:
    """Where the model figures of inputs with this key go: ``<out>/.model-figures/<key>.json``."""
    return Path(out_dir) / ".model-figures" / f"{key}.json"


def _figures_cache_key(context: TaskRunContext, arguments: dict) -> str:
    """Prefect cache key of the model figures: :func:`model_figures_key` of the inputs, and the folder."""
    return f"skelgen4d-eval-{arguments['key']}-{digest(str(Path(arguments['out_dir']).resolve()))}"


@task(name="model-figures", cache_key_fn=_figures_cache_key, persist_result=True, result_serializer="json")
def model_figures_task(params: EvaluateParams, key: str, out_dir: str) -> str:
    """Generate and score the trained models' motions (:func:`model_figures`) into a JSON file named by
    the inputs' key; returns its path."""
    figures = model_figures(params.data_root, params.checkpoints, params.config(), device=params.device)
    path = figures_path(out_dir, key)
    write_text_atomic(path, json.dumps(figures))
    return str(path)


@task(name="evaluation-report", cache_policy=NO_CACHE)
def evaluation_report_task(params: EvaluateParams, figures_file: str) -> dict:
    """Assemble the report (stage 1 read afresh) and write it; returns its paths and headline figures."""
    figures = json.loads(Path(figures_file).read_text())
    report = evaluation_report(params.data_root, params.checkpoints, params.config(), params.device, figures)
    json_path, md_path = write_evaluation_report(params.output_dir(), report)
    create_markdown_artifact(
        key="evaluation-report",
        markdown=report_markdown(report),
        description="Stage-1 figures, GRPO reward terms, AnyTop metrics",
    )
    return {"json": str(json_path), "markdown": str(md_path), **summary(report)}


@flow(name="evaluate", validate_parameters=True)
def evaluate_flow(params: EvaluateParams) -> dict:
    """One evaluation report of a dataset run and the models trained on it. The models' figures come
    from the cache when the shards, checkpoints, settings and code are those of an earlier report
    into the same folder; ``cached`` in the result says so."""
    stage1_figures(params.data_root)  # no dataset report: one clear error before any motion is generated
    out = params.output_dir().resolve()
    storage = out / ".prefect-results"  # a Path: a string would name a storage block
    storage.mkdir(parents=True, exist_ok=True)
    key = model_figures_key(params.data_root, params.checkpoints, params.config(), params.device)
    runner = model_figures_task.with_options(refresh_cache=not figures_path(out, key).exists(), result_storage=storage)
    state = runner(params, key, str(out), return_state=True)
    result = evaluation_report_task(params, state.result())
    get_run_logger().info("evaluation report: %s", result["markdown"])
    return result | {"cached": state.name == "Cached"}


def run_evaluation(data_root: str | os.PathLike[str], checkpoints: str | os.PathLike[str], **options) -> dict:
    """Run the ``evaluate`` flow; returns the CLI's JSON object (paths + headline figures).

    When the report goes into the data root (no ``out_dir``), the run holds the root's lock, as every
    command that writes a data root does: a dataset run in progress makes it refuse, naming the holder.
    """
    params = EvaluateParams(data_root=str(data_root), checkpoints=str(checkpoints), **options)
    if params.out_dir:
        return evaluate_flow(params)
    with data_root_lock(params.data_root, command="eval report"):
        return evaluate_flow(params)
