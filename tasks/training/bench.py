"""Training speed benchmark: steps per second of each stage with the default model sizes."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from ...models.grpo import GRPOConfig
from .ae import AETrainConfig, train_ae
from .data import write_zoo_shards
from .grpo import GRPOTrainConfig, train_grpo
from .loop import Log, with_steps
from .transformer import TransformerTrainConfig, train_transformer


def bench_training(
    shards=None,
    steps: dict[str, int] | None = None,
    threads: int = 2,
    device: str = "cpu",
    text_encoder: str = "hash",
    log: Log = print,
) -> dict:
    """Training steps per second of each stage (prints the figures and returns them).

    Without ``shards`` it builds zoo shards (20 creatures) in a temporary folder. Evaluation and
    checkpoints are pushed past the run so the figure is the training loop alone. No assertions on time.
    """
    steps = {"ae": 40, "transformer": 30, "grpo": 6, **(steps or {})}
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            if shards is None:
                write_zoo_shards(Path(tmp) / "shards", seed=0, count=20, vertices=300)
                shards = Path(tmp) / "shards"
            out = Path(tmp) / "bench"

            def quiet(_msg: str) -> None:
                pass

            ae = train_ae(shards, out, with_steps(AETrainConfig(), steps["ae"], "never"), device=device, log=quiet)
            tf_config = with_steps(TransformerTrainConfig(text_encoder=text_encoder), steps["transformer"], "never")
            tf = train_transformer(shards, ae["checkpoint"], out, tf_config, device=device, log=quiet)
            grpo_config = with_steps(GRPOTrainConfig(), steps["grpo"], "never")
            gr = train_grpo(shards, tf["checkpoint"], out, grpo_config, device=device, log=quiet)
    finally:
        torch.set_num_threads(previous)
    figures = {
        "threads": threads,
        "device": device,
        "ae_steps_per_second": ae["metrics"]["steps_per_second"],
        "transformer_steps_per_second": tf["metrics"]["steps_per_second"],
        "grpo_steps_per_second": gr["metrics"]["steps_per_second"],
        "steps": steps,
        "ae_frames_per_step": AETrainConfig().frames_per_step,
        "transformer_batch": f"{TransformerTrainConfig().batch_size} x {TransformerTrainConfig().crop} frames",
        "grpo_samples_per_step": f"{GRPOTrainConfig().conditions} conditions x {GRPOConfig().group_size} x "
        f"{GRPOTrainConfig().horizon} frames",
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    for k, v in figures.items():
        log(f"{k}: {v}")
    return figures
