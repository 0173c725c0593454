"""The one training loop every stage runs, and what it needs: checkpoints, schedules, metrics.

Each stage supplies a :class:`Trainer` (its model, batches, losses, validation figures, extra
checkpoint state); :func:`run_stage` does the rest the same way for all three: the stage key
(shards fingerprint + config + code version + upstream key), returning a finished checkpoint with
the same key without training, resuming from the last checkpoint, AdamW with warmup + cosine and
gradient clipping, CUDA autocast, periodic validation, atomic checkpoints, stopping with a clear
error when a loss turns non-finite (no checkpoint is written then), and the metrics files.

Deterministic on CPU: the batch at step ``s`` depends only on ``(seed, s)``, so a run stopped at any
step and resumed from its last checkpoint ends bit-identical to an uninterrupted one. Checkpoints
(nanoGPT style) hold model, optimiser, config, step, statistics and metrics history, written
atomically and read with ``weights_only=True``.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import json
import math
import os
import pickle
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ... import __version__
from ...data_schemas.errors import InputError
from ...data_schemas.hashing import digest, plain

# Bump when a change here or in models/ changes what training produces (part of every cache key).
CODE_VERSION = f"train-6/{__version__}"

# Where each stage's checkpoint lives under a training output folder (its metrics sit beside it).
STAGE_CHECKPOINTS = {"ae": "ae/ae.pt", "transformer": "transformer/transformer.pt", "grpo": "grpo/grpo.pt"}

Log = Callable[[str], None]


class NonFiniteLossError(RuntimeError):
    """A loss turned NaN or infinite: training stops and keeps the last good checkpoint."""


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """bf16 on CUDA when supported, else fp16; none (float32, deterministic) on CPU."""
    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def autocast(device: torch.device):
    """The autocast context for ``device`` (a no-op on the CPU)."""
    dtype = autocast_dtype(device)
    return torch.autocast(device_type="cuda", dtype=dtype) if dtype is not None else contextlib.nullcontext()


def save_checkpoint(path: Path, payload: dict) -> None:
    """Write ``payload`` to ``path`` atomically (a temporary file next to it, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_checkpoint(path: str | os.PathLike[str]) -> dict:
    """A checkpoint's payload (weights only), on the CPU.

    Raises :class:`InputError` naming the file when it is missing, empty, truncated or not a
    checkpoint of ours.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint file")
    if path.stat().st_size == 0:
        raise InputError(path, "the checkpoint file is empty (an interrupted copy?); train again or restore it")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        raise InputError(path, f"not a readable checkpoint (truncated or damaged: {exc})") from exc
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise InputError(path, "not a skelgen4d training checkpoint (no model or config in it)")
    return state


def finished_state(path: str | os.PathLike[str], stage: str) -> dict:
    """The payload of a finished stage checkpoint; :class:`InputError` when it has not finished."""
    state = load_checkpoint(path)
    if not state.get("done"):
        raise InputError(path, f"the {stage} stage has not finished (train it to the end first)")
    return state


def finished_result(ckpt: str | os.PathLike[str]) -> dict | None:
    """The result dict a finished stage stored in its checkpoint, or None when there is none."""
    ckpt = Path(ckpt)
    if not ckpt.exists():
        return None
    state = load_checkpoint(ckpt)
    return {**json.loads(state["result_json"]), "trained": False} if state.get("done") else None


def lr_at(step: int, base: float, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warmup, then cosine decay to ``min_ratio * base`` at ``total``."""
    if step <= warmup:
        return base * step / max(warmup, 1)
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def stage_key(stage: str, fingerprint: str, config: object, upstream: str = "") -> str:
    """Identity of a stage's result: shards fingerprint + config + code version + upstream stage key."""
    return digest(
        {"stage": stage, "shards": fingerprint, "config": plain(config), "code": CODE_VERSION, "upstream": upstream},
        length=None,
    )


def with_steps(config, steps: int, periodic: str = "within"):
    """A copy of a stage config with ``steps`` training steps.

    ``periodic="within"`` keeps the evaluation and checkpoint periods within the run (a short run
    still checkpoints and validates once); ``"never"`` pushes them past it (benchmarks time the
    training loop alone).
    """
    config = copy.deepcopy(config)
    config.steps = int(steps)
    for name in ("eval_every", "ckpt_every"):
        if hasattr(config, name):
            period = getattr(config, name)
            setattr(config, name, 10**9 if periodic == "never" else min(period, max(int(steps), 1)))
    return config


def write_metrics(folder: Path, history: list[dict], final: dict, title: str, keys: tuple[str, ...]) -> dict[str, str]:
    """metrics.csv (history), metrics.json (history + final figures), loss.png (if matplotlib).

    Returns the written files' paths by kind (csv, json, png).
    """
    folder.mkdir(parents=True, exist_ok=True)
    columns = sorted({k for row in history for k in row}, key=lambda k: (k != "step", k))
    with open(folder / "metrics.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(history)
    (folder / "metrics.json").write_text(json.dumps({"history": history, "final": final}, indent=1))
    out = {"csv": str(folder / "metrics.csv"), "json": str(folder / "metrics.json")}
    png = plot_curves(history, folder / "loss.png", title, keys)
    if png:
        out["png"] = str(png)
    return out


def plot_curves(history: list[dict], path: Path, title: str, keys: tuple[str, ...]) -> Path | None:
    """One panel per metric (log scale where all values are positive); matplotlib's Agg backend."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    series = {k: [(r["step"], r[k]) for r in history if r.get(k) is not None and np.isfinite(r[k])] for k in keys}
    series = {k: v for k, v in series.items() if v}
    if not series:
        return None
    fig, axes = plt.subplots(len(series), 1, figsize=(6, 1.9 * len(series) + 0.6), dpi=100, sharex=True, squeeze=False)
    for ax, (key, pts) in zip(axes[:, 0], series.items()):
        ax.plot(*zip(*pts), marker="." if len(pts) < 30 else None, lw=1)
        if all(v > 0 for _, v in pts):
            ax.set_yscale("log")
        ax.set_ylabel(key, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("step")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


class Optimizer:
    """AdamW (decay on matrices only) + clipping + (on CUDA fp16) a GradScaler; one ``step(loss, lr)``."""

    def __init__(self, params, lr: float, weight_decay: float, grad_clip: float, device: torch.device):
        self.params = [p for p in params if p.requires_grad]
        decay = [p for p in self.params if p.dim() >= 2]
        no_decay = [p for p in self.params if p.dim() < 2]
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=lr,
            betas=(0.9, 0.99),
        )
        self.grad_clip = grad_clip
        self.scaler = torch.amp.GradScaler("cuda") if autocast_dtype(device) == torch.float16 else None

    def step(self, loss: torch.Tensor, lr: float) -> float:
        """Back-propagate ``loss`` and update with learning rate ``lr``; returns the gradient norm."""
        for group in self.opt.param_groups:
            group["lr"] = lr
        self.opt.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.unscale_(self.opt)
        else:
            loss.backward()
        norm = float(torch.nn.utils.clip_grad_norm_(self.params, self.grad_clip)) if self.grad_clip > 0 else 0.0
        if self.scaler is not None:
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            self.opt.step()
        return norm

    def state_dict(self) -> dict:
        """Optimiser (and scaler) state for a checkpoint."""
        state = {"opt": self.opt.state_dict()}
        if self.scaler is not None:
            state["scaler"] = self.scaler.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Inverse of :meth:`state_dict`."""
        self.opt.load_state_dict(state["opt"])
        if self.scaler is not None and "scaler" in state:
            self.scaler.load_state_dict(state["scaler"])


def seed_all(seed: int) -> None:
    """Seed torch and numpy's global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


class Trainer(Protocol):
    """What a stage gives the loop.

    ``model``: the trained module; ``batches(start)``: endless (step, batch) pairs from step
    ``start + 1``; ``losses(step, batch)``: one (loss, logged figures) pair per optimisation pass
    over the batch (the loop steps the optimiser after each); ``validate()``: figures logged every
    ``eval_every`` steps; ``final()``: the stage's final figures; ``state()``: what the checkpoint
    holds besides model, optimiser, history and key (statistics, upstream models).
    """

    model: torch.nn.Module

    def batches(self, start: int) -> Iterator[tuple[int, object]]:
        """Endless (step, batch) pairs from step ``start + 1``."""

    def losses(self, step: int, batch) -> Iterator[tuple[torch.Tensor, dict]]:
        """(loss, logged figures) per optimisation pass over ``batch``."""

    def validate(self) -> dict:
        """Figures logged every ``eval_every`` steps."""

    def final(self) -> dict:
        """The stage's final figures."""

    def state(self) -> dict:
        """Checkpoint entries besides model, optimiser, history and key."""


@dataclass
class StageRun:
    """One stage's identity and output: name, checkpoint path, key, the shards' fingerprint, config."""

    stage: str
    ckpt: Path
    key: str
    fingerprint: str
    config: object
    title: str
    curves: tuple[str, ...]


def look_for(run: StageRun, resume: bool, log: Log) -> tuple[dict | None, dict | None]:
    """What the stage's folder holds: (state to resume from or None, finished result or None)."""
    if not run.ckpt.exists():
        return None, None
    state = load_checkpoint(run.ckpt)
    if state.get("key") != run.key:
        log(f"{run.ckpt}: different shards/config/code (key mismatch); training from scratch")
        return None, None
    if state.get("done"):
        return None, json.loads(state["result_json"])
    if resume:
        log(f"{run.ckpt}: resuming from step {state['step']}")
        return state, None
    return None, None


def _finite(loss: torch.Tensor, run: StageRun, step: int) -> None:
    if not torch.isfinite(loss.detach()).all():
        raise NonFiniteLossError(
            f"{run.stage} step {step}: the loss is {float(loss.detach())}; training stopped "
            f"(last good checkpoint kept: {run.ckpt if run.ckpt.exists() else 'none'}). "
            "Check the shards for damaged poses or lower the learning rate."
        )


def run_stage(
    run: StageRun,
    trainer: Trainer,
    prior: dict | None,
    device: torch.device,
    log: Log = print,
    stop_after: int | None = None,
) -> dict:
    """Train ``trainer`` for ``run.config.steps`` steps (resuming ``prior``) and finish the stage.

    Returns the stage's result (checkpoint, key, metrics, files, ``trained: True``), also stored in
    the finished checkpoint, or ``{"stopped_at", "checkpoint"}`` when ``stop_after`` cut the run (a
    stand-in for a crash, for tests).
    """
    config = run.config
    optim = Optimizer(trainer.model.parameters(), config.lr, config.weight_decay, config.grad_clip, device)
    start, history = 0, []
    if prior is not None:
        trainer.model.load_state_dict(prior["model"])
        optim.load_state_dict(prior["optimizer"])
        start, history = int(prior["step"]), list(prior["history"])

    def payload(step: int, done: bool = False) -> dict:
        return {
            "model": trainer.model.state_dict(),
            "optimizer": optim.state_dict(),
            "config": plain(config),
            "step": step,
            "history": history,
            "key": run.key,
            "fingerprint": run.fingerprint,
            "code_version": CODE_VERSION,
            "done": done,
            **trainer.state(),
        }

    t0, n_steps = time.perf_counter(), 0
    for step, batch in trainer.batches(start):
        if step > config.steps:
            break
        lr = lr_at(step, config.lr, config.warmup, config.steps, config.min_lr_ratio)
        trainer.model.train()
        logged: dict = {}
        for loss, logged in trainer.losses(step, batch):  # noqa: B007 (the last pass's figures are logged)
            _finite(loss, run, step)
            gnorm = optim.step(loss, lr)
        n_steps += 1
        if step % config.log_every == 0 or step == config.steps:
            history.append({"step": step, "loss": float(loss.detach()), **logged, "lr": lr, "grad_norm": gnorm})
        if step % config.eval_every == 0 and step != config.steps:
            figures = trainer.validate()
            history.append({"step": step, **figures})
            log(
                f"{run.stage} step {step}: loss {float(loss.detach()):.5f} "
                + " ".join(f"{k} {v:.5f}" for k, v in figures.items())
            )
        if stop_after is not None and step >= stop_after:
            return {"stopped_at": step, "checkpoint": str(run.ckpt)}
        if step % config.ckpt_every == 0:
            save_checkpoint(run.ckpt, payload(step))
    seconds = time.perf_counter() - t0
    figures = trainer.final()
    history.append({"step": config.steps, **{k: v for k, v in figures.items() if k in run.curves}})
    figures.update(
        steps=config.steps,
        train_loss=next((r["loss"] for r in reversed(history) if "loss" in r), None),
        steps_per_second=n_steps / seconds if seconds > 0 else None,
        device=str(device),
    )
    files = write_metrics(run.ckpt.parent, history, figures, run.title, run.curves)
    result = {"checkpoint": str(run.ckpt), "key": run.key, "metrics": figures, "files": files, "trained": True}
    final = payload(config.steps, done=True)
    final["result_json"] = json.dumps(result)
    save_checkpoint(run.ckpt, final)
    return result
