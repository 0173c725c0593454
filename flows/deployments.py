"""Deployments of the dataset flow (and of training, once ``flows/train.py`` has a ``train`` flow).

Two ways to run them, with the same flow code:

- ``serve_deployments(...)`` (``skelgen4d serve``): this process polls the server and runs the
  scheduled runs itself (``prefect.serve``); nothing else to set up.
- ``prefect.yaml`` + ``prefect deploy --all`` + ``prefect worker start --pool skelgen4d-cpu``:
  the runs go to a work pool and any worker of that pool (a laptop, a container, a GPU machine)
  picks them up. ``build_deployments`` and ``prefect.yaml`` declare the same deployments; the
  tests check they agree.

Entrypoints are module paths (``skelgen4d.flows.dataset.process_dataset``): the flow modules use
package-relative imports, so Prefect's file-path loader (``flows/dataset.py:process_dataset``)
cannot import them; the module path works wherever the package is installed.
"""

from __future__ import annotations

import importlib
import logging
import warnings
from pathlib import Path
from typing import Any

from prefect.schedules import Cron
from prefect.types.entrypoint import EntrypointType

from .dataset import DatasetRunParams, process_dataset

DATASET_DEPLOYMENT = "nightly"
TRAINING_DEPLOYMENT = "training"
CPU_POOL = "skelgen4d-cpu"
GPU_POOL = "skelgen4d-gpu"
DEFAULT_CRON = "0 2 * * *"
TAGS = ["skelgen4d"]

logger = logging.getLogger("skelgen4d.deployments")


def training_flow():
    """The ``train`` flow of ``flows/train.py``, or None while that module (or the flow) is absent."""
    if not (Path(__file__).with_name("train.py")).exists():
        return None
    try:
        module = importlib.import_module(f"{__package__}.train")
    except Exception as exc:  # a module being written must not take the dataset deployments down
        warnings.warn(
            f"flows/train.py exists but does not import ({type(exc).__name__}: {exc}); no training deployment",
            stacklevel=2,
        )
        return None
    from prefect import Flow

    candidate = getattr(module, "train", None)
    return candidate if isinstance(candidate, Flow) else None


def dataset_parameters(source: str, data_root: str, **overrides: Any) -> dict[str, Any]:
    """The deployment's parameters: ``{"params": {...}}``, validated, with only what was given.

    Only the fields set here are stored, so the UI's form shows the flow's own defaults for the rest.
    """
    params = DatasetRunParams(
        source=str(source), data_root=str(data_root), **{k: v for k, v in overrides.items() if v is not None}
    )
    return {"params": params.model_dump(mode="json", exclude_unset=True)}


def build_deployments(
    source: str,
    data_root: str,
    cron: str | None = DEFAULT_CRON,
    timezone: str = "UTC",
    *,
    name: str = DATASET_DEPLOYMENT,
    work_pool_name: str | None = None,
    work_queue_name: str | None = None,
    runner: str | None = None,
    workers: int | None = None,
    dask_address: str | None = None,
    frames: int | None = None,
    paused: bool | None = None,
    include_training: bool | None = None,
    training_name: str = TRAINING_DEPLOYMENT,
    training_work_pool_name: str | None = None,
    training_parameters: dict[str, Any] | None = None,
    **params: Any,
) -> list:
    """The deployments: the dataset flow on ``source`` on a cron schedule, and training if present.

    ``cron=None`` gives an unscheduled deployment (runs started from the UI or the CLI).
    ``work_pool_name=None`` is for ``serve_deployments`` (this process runs them); pass a pool
    (``skelgen4d-cpu``) to register them for workers instead. ``runner``/``workers``/
    ``dask_address``/``frames`` and any other ``DatasetRunParams`` field become the stored
    parameters (None leaves the flow's default: ``frames`` 'all' is set in the UI's form).
    ``include_training``: None adds the training deployment when ``flows/train.py`` defines a
    ``train`` flow, True requires it, False leaves it out.
    """
    dataset = process_dataset.to_deployment(
        name=name,
        schedules=[Cron(cron, timezone=timezone, slug=f"{name}-cron")] if cron else None,
        paused=paused,
        parameters=dataset_parameters(
            source, data_root, runner=runner, workers=workers, dask_address=dask_address, frames=frames, **params
        ),
        description=f"Dataset processing of {source} into {data_root}" + (f" ({cron} {timezone})" if cron else ""),
        tags=TAGS + ["dataset"],
        work_pool_name=work_pool_name,
        work_queue_name=work_queue_name,
        entrypoint_type=EntrypointType.MODULE_PATH,
    )
    deployments = [dataset]
    if include_training is not False:
        train = training_flow()
        if train is None:
            if include_training:
                raise LookupError("no training deployment: flows/train.py has no flow named 'train'")
            logger.debug("flows/train.py has no 'train' flow yet: no training deployment")
        else:
            deployments.append(
                train.to_deployment(
                    name=training_name,
                    parameters=training_parameters or {},
                    description="Training (started on demand)",
                    tags=TAGS + ["training"],
                    work_pool_name=training_work_pool_name if work_pool_name is not None else None,
                    entrypoint_type=EntrypointType.MODULE_PATH,
                )
            )
    return deployments


def serve_deployments(
    source: str,
    data_root: str,
    cron: str | None = DEFAULT_CRON,
    timezone: str = "UTC",
    *,
    limit: int | None = None,
    **kwargs: Any,
) -> None:
    """Register the deployments with the server (``PREFECT_API_URL``) and run their runs here.

    Blocks until interrupted (Ctrl-C pauses the schedules). Needs a real server: start one with
    ``skelgen4d server`` and ``export PREFECT_API_URL=http://127.0.0.1:4200/api``. ``limit``: at
    most this many runs at once; ``kwargs`` go to ``build_deployments`` (without a work pool).
    """
    from prefect import serve
    from prefect.settings import PREFECT_API_URL

    if not PREFECT_API_URL.value():
        from ..data_schemas.errors import InputError

        raise InputError(
            "PREFECT_API_URL",
            "not set: serving needs a running server (skelgen4d server; export PREFECT_API_URL=http://127.0.0.1:4200/api)",
        )
    kwargs.pop("work_pool_name", None)  # served deployments run here, not on a pool
    deployments = build_deployments(source, data_root, cron, timezone, **kwargs)
    serve(*deployments, **({"limit": limit} if limit is not None else {}))
