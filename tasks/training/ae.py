"""Stage A: the per-frame skeleton auto-encoder, trained on the training split.

Each step takes ``batch_size`` sequences, picks one anchor frame per sequence at random (at
generation time the anchor is the mesh's rest pose, which need not be any frame of the data, so
the AE learns changes from arbitrary poses) and reconstructs ``frames_per_step`` random frames of
them. Validation reports the reconstruction floor against the trivial answers, on seen-creature
sequences and on unseen creatures separately.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ...models.device import resolve_device
from ...models.kinematics import forward_kinematics_padded, pose_to_local
from ...models.skeleton_ae import SkeletonAE, SkeletonAEConfig, leaked, masked_pose_mse
from .codec import MotionCodec, positions_from_poses
from .data import (
    PoseStats,
    ShardStream,
    batch_stream,
    collate,
    compute_pose_stats,
    shard_files,
    shards_fingerprint,
    split_streams,
)
from .loop import STAGE_CHECKPOINTS, Log, StageRun, autocast, look_for, run_stage, seed_all, stage_key


@dataclass
class AETrainConfig:
    """Skeleton AE training: model, steps, batch, schedule, split."""

    # Changes are innovations against a leak of 0.9 toward the anchor: a rollout's errors in the
    # joints' rotations then fade as 0.9^k instead of adding up (0.95 and 0.9 measured in the README).
    # World-frame root steps: heading-frame ones (``heading_steps``) were measured and not kept (README).
    model: SkeletonAEConfig = field(default_factory=lambda: SkeletonAEConfig(leak=0.9))
    steps: int = 800
    batch_size: int = 32  # sequences per step (diverse skeletons per step matter more than frames)
    frames_per_step: int = 96  # frames sampled from them
    mix: float = 0.5  # std of the random combination weights of frame changes (augmentation; 0: none)
    # Weight of the joint-position loss: FK of (previous pose + change), decoded against true, over
    # the true change's own position motion. Pose-unit errors weigh a root turn like a toe's; positions
    # weigh it by the body it moves.
    position_weight: float = 0.2
    lr: float = 6e-3
    min_lr_ratio: float = 0.05
    warmup: int = 50
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    unseen_creatures: int = 0  # whole categories held out of training (evaluated as "unseen")
    eval_every: int = 300
    ckpt_every: int = 200
    log_every: int = 20


def build_ae(state: dict) -> SkeletonAE:
    """The AE of a finished AE checkpoint's payload, in eval mode."""
    ae = SkeletonAE(SkeletonAEConfig(**state["config"]["model"]))
    ae.load_state_dict(state["model"])
    return ae.eval()


def identity_codec(ae: SkeletonAE, stats: PoseStats, device: torch.device, freeze: bool = True) -> MotionCodec:
    """A codec with unit token standardisation (the AE's own space: for the AE stage's figures)."""
    dim = ae.config.total_dim + (2 if ae.config.cond_dim > 0 else 0)
    return MotionCodec(ae, stats, device, torch.zeros(dim), torch.ones(dim), freeze=freeze)


@torch.no_grad()
def evaluate_ae(codec: MotionCodec, stream: ShardStream, batch_size: int = 8) -> dict:
    """Reconstruction floor of the AE and the trivial answers on every frame after the first.

    Each sequence is anchored on its first frame (as generation is); every later frame's change is
    encoded, decoded and added to the true previous frame (the floor of any next-frame prediction
    through this AE). Errors are pose MSE in per-channel normalised units (``*_pose_error``)
    and mean joint-position error after FK in unit-cube units (``*_position_error``), against:
    ``repeat_last`` (P_{t-1}), ``const_velocity`` (2 P_{t-1} - P_{t-2}) and ``mean_pose`` (the
    training set's mean pose per joint slot). ``floor_over_repeat_last`` is the ratio that must be
    well below 1 for any latent predictor to beat repeating the last frame. ``relative_floor_*``:
    the same true tokens decoded relative to the previous frame's own reconstruction
    (:meth:`~skelgen4d.tasks.training.codec.MotionCodec.decode_next`, how the transformer's
    predictions are decoded), against constant velocity (what copying the last token gives there).
    """
    slot = torch.as_tensor(codec.stats.slot_mean, dtype=torch.float32, device=codec.device)
    sums: dict[str, list[float]] = {}
    for recs in stream.batches(batch_size):
        batch = collate(recs, stream.max_joints).trimmed().to(codec.device)
        tokens, code, mask, anchor = codec.batch_tokens(batch)
        truth = batch.poses
        prev = torch.cat([truth[:, :1], truth[:, :-1]], dim=1)
        recon = codec.decode(tokens, code, batch.joint_mask, anchor, prev)
        prev2 = torch.cat([truth[:, :1], prev[:, :-1]], dim=1)
        J = truth.shape[2]
        preds = {
            "ae": recon,
            "ae_relative": codec.decode_next(tokens, tokens, truth, code, batch.joint_mask),
            "repeat_last": prev,
            "const_velocity": 2 * prev - prev2,
            "mean_pose": slot[:J].expand_as(truth),
        }
        later = mask.clone()
        later[:, 0] = False  # the first frame is the anchor: exact by construction, and has no predecessor
        w = later.unsqueeze(-1).float()
        for name, pred in preds.items():
            acc = sums.setdefault(name, [0.0, 0.0, 0.0, 0.0])
            acc[0] += float(((codec.normalised(pred) - codec.normalised(truth)).pow(2) * w).sum())
            acc[1] += float(later.sum()) * 6
            for b, rec in enumerate(recs):
                T, Jb = rec.frames, rec.joints
                x = positions_from_poses(pred[b, 1:T, :Jb], rec.parents)
                acc[2] += float((x - batch.positions[b, 1:T, :Jb]).norm(dim=-1).sum())
                acc[3] += max(T - 1, 0) * Jb
    out: dict[str, float] = {}
    for name, (se, n, pe, pn) in sums.items():
        prefix = {"ae": "ae_floor", "ae_relative": "relative_floor"}.get(name, name)
        out[f"{prefix}_pose_error"] = se / max(n, 1)
        out[f"{prefix}_position_error"] = pe / max(pn, 1)
    if out:
        out["floor_over_repeat_last"] = out["ae_floor_pose_error"] / max(out["repeat_last_pose_error"], 1e-12)
        out["relative_floor_over_const_velocity"] = out["relative_floor_pose_error"] / max(
            out["const_velocity_pose_error"], 1e-12
        )
    out["joint_frames"] = int(sums.get("ae", [0, 0])[1] // 6)
    return out


class _AETrainer:
    """The AE stage for :func:`~skelgen4d.tasks.training.loop.run_stage`."""

    def __init__(self, config: AETrainConfig, train: ShardStream, evaluation: dict, stats: PoseStats, device):
        self.config, self.train, self.evaluation, self.stats, self.device = config, train, evaluation, stats, device
        self.model = SkeletonAE(config.model).to(device)
        self.codec = identity_codec(self.model, stats, device, freeze=False)

    def batches(self, start: int):
        return batch_stream(self.train, self.config.batch_size, self.config.seed, start)

    def losses(self, step: int, batch):
        c = self.config
        batch = batch.trimmed().to(self.device)
        rng = np.random.default_rng([c.seed, step, 29])
        lengths_t = batch.time_mask.sum(1)
        lengths = lengths_t.cpu().numpy()
        pick = torch.as_tensor(np.floor(rng.random(len(lengths)) * lengths).astype(np.int64), device=self.device)
        anchor = batch.poses[torch.arange(len(lengths), device=self.device), pick]  # (B, J, 6) a random frame
        ae = self.model
        code = self.codec.code(batch.parents, batch.depth, batch.joint_mask, anchor)  # (B, J, E)
        inputs = self.codec.frames_in(batch.poses, anchor)  # (B, T, J, 6)
        gen = torch.Generator().manual_seed(c.seed * 1_000_003 + step)
        b_idx, t_idx = torch.nonzero(batch.time_mask, as_tuple=True)
        if b_idx.numel() > c.frames_per_step:
            keep = torch.randperm(b_idx.numel(), generator=gen)[: c.frames_per_step].to(b_idx.device)
            b_idx, t_idx = b_idx[keep], t_idx[keep]
        frames, masks = inputs[b_idx, t_idx], batch.joint_mask[b_idx]
        if c.mix > 0:
            # Changes of one skeleton combine linearly into changes it could make: train on random
            # combinations of a frame's change with another frame's of the same sequence, so the AE
            # keeps motions it has not seen (other actions, other speeds) instead of only the training clips'.
            other = (torch.rand(len(b_idx), generator=gen) * lengths_t[b_idx].cpu()).long().to(b_idx.device)
            a, b = (c.mix * torch.randn(2, len(b_idx), 1, 1, generator=gen)).to(frames.device)
            frames = frames * (1 + a) + b * inputs[b_idx, other]
        with autocast(self.device):
            recon = ae.decode(ae.encode(frames, code[b_idx], masks), code[b_idx], masks)
            loss = masked_pose_mse(recon, frames, masks)
            if c.position_weight > 0:
                loss = loss + c.position_weight * self._position_loss(batch, b_idx, t_idx, recon, frames, masks)
        yield loss, {}

    def _position_loss(self, batch, b_idx, t_idx, recon, frames, masks) -> torch.Tensor:
        """Squared joint-position error of ``previous + decoded change`` over that of ``previous``
        against ``previous + true change`` (the frame's own position motion), masked joints only."""
        scale = self.codec.change_scale(frames.shape[-2])
        # (N, J, 6) raw: what the change is added to (P_{t-1}, or its leaked prediction)
        previous = leaked(batch.poses[b_idx, (t_idx - 1).clamp(min=0)], batch.poses[b_idx, 0], self.codec.leak)
        parents, depth = batch.parents[b_idx], batch.depth[b_idx]

        def positions(poses):
            return forward_kinematics_padded(pose_to_local(poses.float()), parents, depth)[..., :3, 3]

        target = positions(previous + frames.float() * scale)
        m = masks.unsqueeze(-1).float()
        error = ((positions(previous + recon.float() * scale) - target).pow(2) * m).sum()
        motion = ((positions(previous) - target).pow(2) * m).sum()
        return error / motion.clamp(min=1e-12)

    def validate(self) -> dict:
        self.model.eval()
        return {
            f"{name}_floor_over_repeat_last": evaluate_ae(self.codec, s)["floor_over_repeat_last"]
            for name, s in self.evaluation.items()
        }

    def final(self) -> dict:
        self.model.eval()
        figures: dict = {}
        for name, stream in self.evaluation.items():
            for k, v in evaluate_ae(self.codec, stream).items():
                figures[f"{name}_{k}"] = v
        figures.update(
            train_sequences=len(self.train), **{f"{n}_sequences": len(s) for n, s in self.evaluation.items()}
        )
        return figures

    def state(self) -> dict:
        return {"stats": self.stats.to_state()}


def train_ae(
    shards,
    out_dir: str | os.PathLike[str],
    config: AETrainConfig = AETrainConfig(),
    device: str = "auto",
    resume: bool = True,
    stop_after: int | None = None,
    log: Log = print,
) -> dict:
    """Train the skeleton AE on the training split of ``shards`` (a data root, shards folder or file list).

    ``out_dir/ae/ae.pt`` holds the latest state; a finished checkpoint with the same key (shards
    fingerprint + config + code version) is returned as is (``trained: False``). ``stop_after``
    stops after that many steps without a final checkpoint (a stand-in for a crash, for tests).
    Returns checkpoint path, key, metrics (per evaluation split: ``val_*`` seen creatures'
    held-out sequences, ``unseen_*`` held-out creatures) and the metrics files.
    """
    files = shard_files(shards) if not isinstance(shards, list) else shards
    fingerprint = shards_fingerprint(files)
    run = StageRun(
        "ae",
        Path(out_dir) / STAGE_CHECKPOINTS["ae"],
        stage_key("ae", fingerprint, config),
        fingerprint,
        config,
        "skeleton AE",
        ("loss", "val_floor_over_repeat_last", "unseen_floor_over_repeat_last"),
    )
    prior, finished = look_for(run, resume, log)
    if finished is not None:
        return {**finished, "trained": False}
    dev = resolve_device(device)
    seed_all(config.seed)
    splits = split_streams(files, config.val_fraction, config.unseen_creatures)
    stats = (
        PoseStats.from_state(prior["stats"])
        if prior
        else compute_pose_stats(splits.train, config.model.leak, heading=config.model.heading_steps)
    )
    trainer = _AETrainer(config, splits.train, splits.evaluation(), stats, dev)
    result = run_stage(run, trainer, prior, dev, log, stop_after)
    if "metrics" in result:
        m = result["metrics"]
        log(
            "ae done: reconstruction floor / repeat-last "
            f"{m.get('val_floor_over_repeat_last', float('nan')):.3f} (seen), "
            f"{m.get('unseen_floor_over_repeat_last', float('nan')):.3f} (unseen)"
        )
    return result
