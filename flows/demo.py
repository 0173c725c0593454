"""``demo``: the whole system on built-in data in one flow, with no server, GPU or network.

procedural zoo -> ``process-dataset`` (Truebones layout; pseudo-skeletons from the default
geometric rigger fitted to the meshes, the paper's setting) -> ``train`` (small models, one
creature of the dataset held out whole for the unseen-creature figures) -> ``evaluate`` (report)
-> animate a zoo creature no training sequence shows, from a prompt (geometric rig, GLB + BVH +
preview with the ground and the root's path, and the animation's quality figures).
Subflows share the parent's ephemeral Prefect server;
each stage is cached, so a re-run with nothing changed only re-animates.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from pydantic import BaseModel, Field

from ..tasks.animate import animate_mesh
from ..tasks.demo import DemoData, prepare_demo_data
from .dataset import DatasetRunParams, run_dataset
from .evaluate import EvaluateParams, evaluate_flow
from .train import TrainParams, train_flow

DEMO_STEPS = {"ae": 400, "transformer": 1200, "grpo": 20}


class DemoParams(BaseModel):
    """Parameters of the demo (the form the Prefect UI shows)."""

    out: str = Field("skelgen4d-data/demo", description="Everything the demo writes goes under here")
    creatures: int = Field(10, description="Zoo creatures to train on (one more is held out and animated)")
    seconds: float = Field(4.0, description="Zoo clips are continued to about this long (travel, turns, speed changes)")
    vertices: int = 1500
    steps: dict[str, int] = Field(default_factory=lambda: dict(DEMO_STEPS), description="Training steps per stage")
    frames: int = Field(120, description="Frames of the generated animation")
    samples: int = Field(20, description="Generated motions per character for AnyTop's metrics")
    workers: int = 2
    seed: int = 0
    rig: str = Field("geometric", description="Rigger of the dataset stage (geometric: the default pseudo-skeletons)")
    unseen_creatures: int = Field(1, description="Dataset creatures held out of training, evaluated as unseen")


@task(name="demo-data", cache_policy=NO_CACHE)
def demo_data_task(params: DemoParams) -> DemoData:
    """Write the zoo and the held-out mesh (see :func:`~skelgen4d.tasks.demo.prepare_demo_data`)."""
    return prepare_demo_data(params.out, params.creatures, params.vertices, params.seed, seconds=params.seconds)


@task(name="animate", cache_policy=NO_CACHE)
def animate_task(data: DemoData, checkpoints: str, out_dir: str, frames: int, seed: int) -> dict:
    """Animate the held-out mesh from its prompt (see :func:`~skelgen4d.tasks.animate.animate_mesh`)."""
    out = Path(out_dir)
    name = data.held_out_name
    return animate_mesh(
        data.held_out_mesh,
        data.prompt,
        checkpoints,
        out / f"{name}.glb",
        rig="geometric",
        frames=frames,
        seed=seed,
        bvh=out / f"{name}.bvh",
        preview=out / f"{name}.gif",
        device="cpu",
    )


@flow(name="demo", validate_parameters=True)
def demo_flow(params: DemoParams) -> dict:
    """Zoo -> dataset flow -> training -> evaluation -> animation of a held-out creature."""
    logger = get_run_logger()
    out = Path(params.out)
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    data = demo_data_task(params)
    seconds["zoo"] = time.perf_counter() - start

    mark = time.perf_counter()
    dataset = DatasetRunParams(
        source=data.truebones,
        kind="truebones",
        data_root=str(out / "data"),
        rig=params.rig,
        frames=None,
        workers=params.workers,
    )
    run = run_dataset(dataset)
    seconds["dataset"] = time.perf_counter() - mark

    mark = time.perf_counter()
    checkpoints = out / "checkpoints"
    trained = train_flow(
        TrainParams(
            shards=dataset.data_root,
            out_dir=str(checkpoints),
            steps=params.steps,
            device="cpu",
            seed=params.seed,
            unseen_creatures=params.unseen_creatures,
        )
    )
    seconds["train"] = time.perf_counter() - mark

    mark = time.perf_counter()
    evaluation = evaluate_flow(
        EvaluateParams(
            data_root=dataset.data_root,
            checkpoints=str(checkpoints),
            samples=params.samples,
            seed=params.seed,
            device="cpu",
        )
    )
    seconds["evaluate"] = time.perf_counter() - mark

    mark = time.perf_counter()
    animation = animate_task(data, str(checkpoints), str(out / "animation"), params.frames, params.seed)
    seconds["animate"] = time.perf_counter() - mark

    outputs = {
        **animation["outputs"],
        "evaluation_report": evaluation["markdown"],
        "evaluation_json": evaluation["json"],
        "dataset_report": str(Path(run.report).with_suffix(".md")),
        "shards": str(out / "data" / "shards"),
        "held_out_mesh": data.held_out_mesh,
    }
    logger.info(
        "demo: %d/%d sequences fitted, animated %s (%r); outputs: %s",
        run.succeeded,
        run.total,
        data.held_out_name,
        data.prompt,
        outputs,
    )
    return {
        "checkpoints": {stage: result["checkpoint"] for stage, result in trained["results"].items()},
        "outputs": outputs,
        "seconds": round(time.perf_counter() - start, 2),
        "stage_seconds": {k: round(v, 2) for k, v in seconds.items()},
        "held_out": {
            "name": data.held_out_name,
            "prompt": data.prompt,
            "joints": animation["joints"],
            "frames": animation["frames"],
            "quality": animation["quality"],
        },
        "dataset": {
            "total": run.total,
            "succeeded": run.succeeded,
            "served_from_cache": json.loads(Path(run.report).read_text())["throughput"]["fully_cached"],
        },
        "training_cached": trained["cached"],
        "evaluation": {k: v for k, v in evaluation.items() if k not in ("json", "markdown")},
    }


def run_demo(params: DemoParams | None = None) -> dict:
    """Run the demo flow; returns what ``skelgen4d demo --json`` prints."""
    return demo_flow(params or DemoParams())
