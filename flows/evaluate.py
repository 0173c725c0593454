"""``evaluate``: the evaluation report (stage-1 figures, GRPO reward terms, AnyTop's metrics) as a
Prefect flow with a markdown artifact, and ``run_evaluation`` for the CLI."""

from __future__ import annotations

import os
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from pydantic import Field

from ..data_schemas.dataroot import data_root_lock
from ..tasks.evaluation_report import (
    EvaluationConfig,
    evaluation_report,
    report_markdown,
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


@task(name="evaluation-report", cache_policy=NO_CACHE)
def evaluation_report_task(params: EvaluateParams) -> dict:
    """Build and write the report; returns its paths and headline figures."""
    report = evaluation_report(params.data_root, params.checkpoints, params.config(), device=params.device)
    json_path, md_path = write_evaluation_report(params.output_dir(), report)
    create_markdown_artifact(
        key="evaluation-report",
        markdown=report_markdown(report),
        description="Stage-1 figures, GRPO reward terms, AnyTop metrics",
    )
    return {"json": str(json_path), "markdown": str(md_path), **summary(report)}


@flow(name="evaluate", validate_parameters=True)
def evaluate_flow(params: EvaluateParams) -> dict:
    """One evaluation report of a dataset run and the models trained on it."""
    result = evaluation_report_task(params)
    get_run_logger().info("evaluation report: %s", result["markdown"])
    return result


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
