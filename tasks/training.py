"""Stage-2 training: data from pseudo-skeleton shards, and the three trainers (AE, transformer, GRPO).

Plain functions, testable without Prefect (``flows/train.py`` wraps them in cached tasks).

Data. :class:`ShardStream` streams rows of the Parquet shards with pyarrow.dataset (fragment by
fragment, a bounded shuffle buffer; never the whole table), keeps ``success == True`` rows and a
deterministic train/validation split by hashing the sequence id. :func:`collate` zero-pads joints to
96 with a validity mask and time to the batch's longest sequence with a time mask, and carries the
joint structure (parent, depth; the index is the slot) for the AE's positional code. Pose
statistics (per-channel mean/std over valid entries of the training split) are computed once and
stored with every checkpoint.

Training. Each trainer is seeded and deterministic on CPU: the batch at step ``s`` depends only on
``(seed, s)``, so a run stopped at any step and resumed from its last checkpoint ends bit-identical
to an uninterrupted one. AdamW, warmup + cosine, gradient clipping; CUDA with bf16 (or fp16 +
GradScaler) autocast when present. Checkpoints (nanoGPT style) hold model, optimiser, config, step,
normalisation and metrics history, written atomically and read with ``weights_only=True``. Metrics go
to ``metrics.csv``/``metrics.json`` and a loss-curve PNG in each stage's folder.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as pads
import torch

from .. import __version__
from ..data_schemas.errors import InputError
from ..data_schemas.shards import SHARD_SCHEMA_VERSION
from ..data_schemas.shards import shard_files as current_shard_files
from ..models.grpo import (
    GRPOConfig,
    RewardConfig,
    gaussian_kl,
    gaussian_log_prob,
    group_advantages,
    grpo_loss,
    motion_rewards,
)
from ..models.kinematics import depth_levels, forward_kinematics, pose_to_local
from ..models.motion_transformer import MotionTransformer, MotionTransformerConfig, generate_motion, latent_losses
from ..models.skeleton_ae import MAX_JOINTS, SkeletonAE, SkeletonAEConfig, joint_depths, masked_pose_mse
from ..models.text_encoders import make_text_encoder, resolve_text_encoder_name

# Bump when a change here or in models/ changes what training produces (part of every cache key).
CODE_VERSION = f"train-1/{__version__}"

Log = Callable[[str], None]


# ==============================================================================================
# Development shards from the procedural zoo's true motions
# ==============================================================================================


def zoo_rows(seed: int = 0, count: int = 10, vertices: int = 300, normalize: bool = True) -> list[dict]:
    """Shard rows (SHARD_SCHEMA dicts) of every zoo creature and action, from the true motions.

    With ``normalize`` the geometry is put into each creature's frame-0 unit cube (its skinned
    frame-0 mesh's bounding box), like stage 1's shards.
    """
    from ..data_schemas.sequence import unit_cube_normalization
    from ..models.fitting import world_to_poses
    from ..models.transforms import skin_rig
    from .zoo import make_zoo

    rows = []
    for creature in make_zoo(seed=seed, count=count, vertices=vertices):
        parents = np.asarray(creature.rig.parents)
        for action, motion in creature.motions.items():
            world = motion.world_transforms().copy()  # (T, J, 4, 4)
            if normalize:
                offset, scale = unit_cube_normalization(skin_rig(creature.rig, world[:1])[0])
                world[..., :3, 3] = (world[..., :3, 3] + offset) * scale
            T, J = world.shape[:2]
            rest = creature.rig.bind_matrices[:, :3, 3]
            rows.append(
                {
                    "id": f"zoo-{creature.name}__{action}",
                    "dataset": "zoo",
                    "category": creature.category,
                    "action": action,
                    "prompt": creature.prompt(action),
                    "fps": float(motion.fps),
                    "frames": T,
                    "joints": J,
                    "joint_names": list(creature.rig.joint_names),
                    "parents": parents.astype(np.int32),
                    "rest_joint_positions": ((rest + offset) * scale if normalize else rest).astype(np.float32),
                    "poses": world_to_poses(world, parents).astype(np.float32),
                    "global_positions": world[..., :3, 3].astype(np.float32),
                    "frame_mse": np.zeros(T),
                    "frame_max_error": np.zeros(T),
                    "mse": 0.0,
                    "max_error": 0.0,
                    "success": True,
                    "failure_reason": "",
                    "rig_problems": [],
                    "rig_method": "zoo",
                    "solver": "ground-truth",
                    "source_sha256": "",
                    "code_version": CODE_VERSION,
                    "schema_version": SHARD_SCHEMA_VERSION,
                }
            )
    return rows


def write_zoo_shards(
    out_dir: str | os.PathLike[str],
    seed: int = 0,
    count: int = 10,
    vertices: int = 300,
    rows_per_file: int = 16,
    normalize: bool = True,
    failed: int = 0,
) -> list[Path]:
    """Write zoo rows as zstd Parquet shards ``part-XXXXX.parquet`` (``failed`` extra rows marked
    ``success=False`` with garbage poses, which the loader must skip)."""
    import pyarrow.parquet as pq

    from ..data_schemas.shards import rows_to_table

    rows = zoo_rows(seed, count, vertices, normalize)
    for i in range(failed):
        bad = dict(rows[i % len(rows)])
        bad.update(
            id=f"{bad['id']}__failed{i}",
            poses=np.full_like(bad["poses"], 1e6),
            success=False,
            failure_reason="synthetic failure",
        )
        rows.append(bad)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(0, len(rows), rows_per_file):
        path = out / f"part-{k // rows_per_file:05d}.parquet"
        pq.write_table(rows_to_table(rows[k : k + rows_per_file]), path, compression="zstd")
        paths.append(path)
    return paths


# ==============================================================================================
# Data
# ==============================================================================================


def shard_files(path: str | os.PathLike[str]) -> list[Path]:
    """:func:`~skelgen4d.data_schemas.shards.shard_files`, which must find at least one file."""
    files = current_shard_files(path)
    if not files:
        raise FileNotFoundError(
            f"{path}: no Parquet shards (expected <data root>/shards/*.parquet or a folder of shards)"
        )
    return files


def shards_fingerprint(files: list[Path]) -> str:
    """sha256 over the shard files' names, sizes and mtimes (cheap; any rewrite changes it)."""
    h = hashlib.sha256()
    for f in sorted(Path(p) for p in files):
        st = f.stat()
        h.update(f"{f.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def split_of(sequence_id: str, val_fraction: float) -> str:
    """'val' or 'train', a pure function of the id (stable across runs, machines, shard layouts)."""
    u = int.from_bytes(hashlib.sha256(sequence_id.encode()).digest()[:8], "big") / 2**64
    return "val" if u < val_fraction else "train"


@dataclass
class SeqRecord:
    """One sequence as the trainers see it (arrays for its J valid joints)."""

    id: str
    prompt: str
    poses: np.ndarray  # (T, J, 6) float32
    positions: np.ndarray  # (T, J, 3) float32
    parents: np.ndarray  # (J,) int64

    @property
    def frames(self) -> int:
        return int(self.poses.shape[0])

    @property
    def joints(self) -> int:
        return int(self.poses.shape[1])


_COLUMNS = ["id", "prompt", "frames", "joints", "parents", "poses", "global_positions"]


def _flat_floats(column, levels: int) -> np.ndarray:
    for _ in range(levels):
        column = column.flatten()
    return column.to_numpy(zero_copy_only=False)


class ShardStream:
    """Streams ``success == True`` rows of one split from Parquet shards, a bounded buffer at a time.

    ``sequences(seed, epoch)`` visits every row of the split once; with a seed the fragment order is
    permuted and rows pass through a shuffle buffer of ``shuffle_buffer`` sequences (a function of
    ``(seed, epoch)`` only).
    """

    def __init__(
        self,
        files: list[Path],
        split: str = "train",
        val_fraction: float = 0.2,
        max_joints: int = MAX_JOINTS,
        rows_per_read: int = 16,
        shuffle_buffer: int = 64,
    ):
        if split not in ("train", "val", "all"):
            raise ValueError(f"split must be train, val or all, not {split!r}")
        self.files = [Path(f) for f in files]
        self.split, self.val_fraction, self.max_joints = split, val_fraction, max_joints
        self.rows_per_read, self.shuffle_buffer = rows_per_read, shuffle_buffer
        self.dataset = pads.dataset([str(f) for f in self.files], format="parquet")
        self._filter = pc.field("success") == True  # noqa: E712 (an Arrow expression)
        self._len: int | None = None

    def _keep(self, seq_id: str) -> bool:
        return self.split == "all" or split_of(seq_id, self.val_fraction) == self.split

    def ids(self) -> list[str]:
        table = self.dataset.to_table(columns=["id"], filter=self._filter)
        return [i for i in table.column("id").to_pylist() if self._keep(i)]

    def __len__(self) -> int:
        if self._len is None:
            self._len = len(self.ids())
        return self._len

    def _read(self, fragment) -> Iterator[SeqRecord]:
        for batch in fragment.to_batches(columns=_COLUMNS, filter=self._filter, batch_size=self.rows_per_read):
            ids = batch.column("id").to_pylist()
            keep = [k for k, i in enumerate(ids) if self._keep(i)]
            if not keep:
                continue
            frames = batch.column("frames").to_numpy().astype(np.int64)
            joints = batch.column("joints").to_numpy().astype(np.int64)
            poses = _flat_floats(batch.column("poses"), 3)
            pos = _flat_floats(batch.column("global_positions"), 3)
            par = _flat_floats(batch.column("parents"), 1)
            po_off = np.concatenate([[0], np.cumsum(frames * joints * 6)])
            x_off = np.concatenate([[0], np.cumsum(frames * joints * 3)])
            j_off = np.concatenate([[0], np.cumsum(joints)])
            prompts = batch.column("prompt").to_pylist()
            for k in keep:
                T, J = int(frames[k]), int(joints[k])
                if self.max_joints < J:
                    raise ValueError(f"{ids[k]}: {J} joints exceed the cap of {self.max_joints}")
                yield SeqRecord(
                    id=ids[k],
                    prompt=prompts[k] or "",
                    poses=poses[po_off[k] : po_off[k + 1]].reshape(T, J, 6).astype(np.float32),
                    positions=pos[x_off[k] : x_off[k + 1]].reshape(T, J, 3).astype(np.float32),
                    parents=par[j_off[k] : j_off[k + 1]].astype(np.int64),
                )

    def sequences(self, seed: int | None = None, epoch: int = 0) -> Iterator[SeqRecord]:
        fragments = sorted(self.dataset.get_fragments(), key=lambda f: f.path)
        if seed is None:
            for fragment in fragments:
                yield from self._read(fragment)
            return
        rng = np.random.default_rng([int(seed), int(epoch), 17])
        buffer: list[SeqRecord] = []
        for i in rng.permutation(len(fragments)):
            for rec in self._read(fragments[i]):
                buffer.append(rec)
                if len(buffer) >= self.shuffle_buffer:
                    yield buffer.pop(int(rng.integers(len(buffer))))
        while buffer:
            yield buffer.pop(int(rng.integers(len(buffer))))

    def batches(self, size: int) -> Iterator[list[SeqRecord]]:
        """The sequences in file order, in lists of at most ``size``: one list in memory at a time."""
        batch: list[SeqRecord] = []
        for rec in self.sequences():
            batch.append(rec)
            if len(batch) == size:
                yield batch
                batch = []
        if batch:
            yield batch


def split_streams(
    files: list[Path], val_fraction: float, need_validation: bool = False
) -> tuple[ShardStream, ShardStream]:
    """The training and validation streams. An empty split is an error naming the shards (figures
    "on held-out sequences" over no sequence would be zeros that look like results), except an empty
    validation split asked for with ``val_fraction=0`` where the stage can do without one."""
    train, val = ShardStream(files, "train", val_fraction), ShardStream(files, "val", val_fraction)
    for name, stream in (("training", train), ("validation", val)):
        if len(stream) == 0 and (name == "training" or val_fraction > 0 or need_validation):
            where = files[0].parent if files else "the shards"
            raise InputError(
                where,
                f"no successful sequence falls in the {name} split ({len(train) + len(val)} in all, val_fraction {val_fraction}): "
                "add sequences or change val_fraction",
            )
    return train, val


@dataclass
class Batch:
    """A padded batch: B sequences, T frames (batch max), J joint slots (96 unless trimmed)."""

    poses: torch.Tensor  # (B, T, J, 6) raw poses, zeros where padded
    positions: torch.Tensor  # (B, T, J, 3)
    joint_mask: torch.Tensor  # (B, J) bool
    time_mask: torch.Tensor  # (B, T) bool
    parents: torch.Tensor  # (B, J) long, -1 for roots and padding
    depth: torch.Tensor  # (B, J) long, 0 for padding
    prompts: list[str]
    ids: list[str]
    records: list[SeqRecord] = field(default_factory=list, repr=False)

    def to(self, device: torch.device) -> Batch:
        moved = {
            f.name: getattr(self, f.name).to(device)
            if isinstance(getattr(self, f.name), torch.Tensor)
            else getattr(self, f.name)
            for f in fields(self)
        }
        return Batch(**moved)

    def trimmed(self) -> Batch:
        """The same batch with joint slots cut to the largest valid count (exact: padding never matters)."""
        J = int(self.joint_mask.sum(-1).max())
        return Batch(
            self.poses[:, :, :J],
            self.positions[:, :, :J],
            self.joint_mask[:, :J],
            self.time_mask,
            self.parents[:, :J],
            self.depth[:, :J],
            self.prompts,
            self.ids,
            self.records,
        )


def collate(
    records: list[SeqRecord],
    max_joints: int = MAX_JOINTS,
    crop: int | None = None,
    rng: np.random.Generator | None = None,
) -> Batch:
    """Pad ``records`` to (B, T, max_joints); with ``crop`` take a window of at most ``crop`` frames
    (random start from ``rng``, else the first frames)."""
    windows = []
    for r in records:
        start = 0
        if crop is not None and r.frames > crop and rng is not None:
            start = int(rng.integers(0, r.frames - crop + 1))
        stop = start + (crop if crop is not None else r.frames)
        windows.append((r.poses[start:stop], r.positions[start:stop]))
    B, T = len(records), max(w[0].shape[0] for w in windows)
    poses = np.zeros((B, T, max_joints, 6), np.float32)
    positions = np.zeros((B, T, max_joints, 3), np.float32)
    joint_mask = np.zeros((B, max_joints), bool)
    time_mask = np.zeros((B, T), bool)
    parents = np.full((B, max_joints), -1, np.int64)
    depth = np.zeros((B, max_joints), np.int64)
    for b, (r, (p, x)) in enumerate(zip(records, windows)):
        t, J = p.shape[:2]
        poses[b, :t, :J], positions[b, :t, :J] = p, x
        joint_mask[b, :J], time_mask[b, :t] = True, True
        parents[b, :J], depth[b, :J] = r.parents, joint_depths(r.parents)
    t = torch.from_numpy
    return Batch(
        t(poses),
        t(positions),
        t(joint_mask),
        t(time_mask),
        t(parents),
        t(depth),
        [r.prompt for r in records],
        [r.id for r in records],
        list(records),
    )


def batch_stream(
    stream: ShardStream, batch_size: int, seed: int, start_step: int = 0, crop: int | None = None
) -> Iterator[tuple[int, Batch]]:
    """Endless (step, batch) pairs over epochs, step numbers from ``start_step + 1``.

    Batch ``s`` depends only on ``(seed, s)``: resuming replays the row order without collating
    the skipped batches (so a resumed run sees exactly the batches an uninterrupted one would).
    """
    if len(stream) == 0:
        raise ValueError(f"no {stream.split} sequences with success == True in {len(stream.files)} shard files")
    step, epoch = 0, 0
    while True:
        pending: list[SeqRecord] = []
        for rec in stream.sequences(seed=seed, epoch=epoch):
            pending.append(rec)
            if len(pending) == batch_size:
                step += 1
                if step > start_step:
                    yield step, collate(pending, stream.max_joints, crop, np.random.default_rng([int(seed), step, 23]))
                pending = []
        if pending:  # the epoch's last, smaller batch
            step += 1
            if step > start_step:
                yield step, collate(pending, stream.max_joints, crop, np.random.default_rng([int(seed), step, 23]))
        epoch += 1


@dataclass
class PoseStats:
    """Per-channel mean/std of poses over valid entries (training split) and the per-slot mean pose."""

    mean: np.ndarray  # (6,)
    std: np.ndarray  # (6,)
    slot_mean: np.ndarray  # (max_joints, 6): mean pose per joint slot (the "mean pose" baseline)
    frames: int

    def to_state(self) -> dict:
        return {
            "mean": torch.from_numpy(self.mean.astype(np.float32)),
            "std": torch.from_numpy(self.std.astype(np.float32)),
            "slot_mean": torch.from_numpy(self.slot_mean.astype(np.float32)),
            "frames": int(self.frames),
        }

    @staticmethod
    def from_state(state: dict) -> PoseStats:
        return PoseStats(state["mean"].numpy(), state["std"].numpy(), state["slot_mean"].numpy(), int(state["frames"]))


def compute_pose_stats(stream: ShardStream, min_std: float = 1e-3) -> PoseStats:
    """One streaming pass (float64 sums) over the stream's sequences."""
    s1, s2, n = np.zeros(6), np.zeros(6), 0
    slot_sum, slot_n = np.zeros((stream.max_joints, 6)), np.zeros(stream.max_joints)
    frames = 0
    for rec in stream.sequences():
        p = rec.poses.astype(np.float64)
        s1 += p.sum((0, 1))
        s2 += (p * p).sum((0, 1))
        n += p.shape[0] * p.shape[1]
        slot_sum[: rec.joints] += p.sum(0)
        slot_n[: rec.joints] += p.shape[0]
        frames += rec.frames
    if n == 0:
        raise ValueError("no sequences to compute pose statistics from")
    mean = s1 / n
    std = np.maximum(np.sqrt(np.maximum(s2 / n - mean**2, 0)), min_std)
    slot_mean = np.where(slot_n[:, None] > 0, slot_sum / np.maximum(slot_n, 1)[:, None], mean)
    return PoseStats(mean, std, slot_mean, frames)


# ==============================================================================================
# Devices, checkpoints, schedules, metrics
# ==============================================================================================


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' requested but CUDA is not available")
    return torch.device(device)


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """bf16 on CUDA when supported, else fp16; none (float32, deterministic) on CPU."""
    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def autocast(device: torch.device):
    dtype = autocast_dtype(device)
    return torch.autocast(device_type="cuda", dtype=dtype) if dtype is not None else contextlib.nullcontext()


def save_checkpoint(path: Path, payload: dict) -> None:
    """Atomic: write a temporary file next to the target, then rename over it."""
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
    return torch.load(path, map_location="cpu", weights_only=True)


def lr_at(step: int, base: float, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warmup, then cosine decay to ``min_ratio * base`` at ``total``."""
    if step <= warmup:
        return base * step / max(warmup, 1)
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def _plain(obj):
    """Dataclasses (nested) -> dicts of JSON-able values."""
    if is_dataclass(obj):
        return {k: _plain(v) for k, v in asdict(obj).items()}
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def stage_key(stage: str, fingerprint: str, config: dict, upstream: str = "") -> str:
    """Identity of a stage's result: shards fingerprint + config + code version + upstream stage key."""
    blob = json.dumps(
        {"stage": stage, "shards": fingerprint, "config": _plain(config), "code": CODE_VERSION, "upstream": upstream},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def write_metrics(folder: Path, history: list[dict], final: dict, title: str, keys: tuple[str, ...]) -> dict[str, str]:
    """metrics.csv (history), metrics.json (history + final figures), loss.png (if matplotlib)."""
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


class _Optim:
    """AdamW + clipping + (on CUDA fp16) a GradScaler; one ``step(loss, lr)``."""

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
        state = {"opt": self.opt.state_dict()}
        if self.scaler is not None:
            state["scaler"] = self.scaler.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.opt.load_state_dict(state["opt"])
        if self.scaler is not None and "scaler" in state:
            self.scaler.load_state_dict(state["scaler"])


def _norm_tensors(stats: PoseStats, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.as_tensor(stats.mean, dtype=torch.float32, device=device), torch.as_tensor(
        stats.std, dtype=torch.float32, device=device
    )


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


@dataclass
class _Prior:
    """What a stage found in its folder: None (start), a resumable state, or a finished result."""

    state: dict | None = None
    finished: dict | None = None


# Where each stage's checkpoint lives under a training output folder (its metrics sit beside it).
STAGE_CHECKPOINTS = {"ae": "ae/ae.pt", "transformer": "transformer/transformer.pt", "grpo": "grpo/grpo.pt"}


def _look_for(ckpt: Path, key: str, resume: bool, log: Log) -> _Prior:
    if not ckpt.exists():
        return _Prior()
    state = load_checkpoint(ckpt)
    if state.get("key") != key:
        log(f"{ckpt}: different shards/config/code (key mismatch); training from scratch")
        return _Prior()
    if state.get("done"):
        return _Prior(finished=json.loads(state["result_json"]))
    if resume:
        log(f"{ckpt}: resuming from step {state['step']}")
        return _Prior(state=state)
    return _Prior()


# ==============================================================================================
# Stage A: skeleton auto-encoder
# ==============================================================================================


@dataclass
class AETrainConfig:
    model: SkeletonAEConfig = field(default_factory=SkeletonAEConfig)
    steps: int = 800
    batch_size: int = 32  # sequences per step (diverse skeletons per step matter more than frames)
    frames_per_step: int = 96  # frames sampled from them
    root_shift: float = 0.25  # augmentation: random horizontal root offset (unit-cube units), +-
    lr: float = 6e-3
    min_lr_ratio: float = 0.05
    warmup: int = 50
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    eval_every: int = 300
    ckpt_every: int = 200
    log_every: int = 20


def build_ae(state: dict) -> SkeletonAE:
    ae = SkeletonAE(SkeletonAEConfig(**state["config"]["model"]))
    ae.load_state_dict(state["model"])
    return ae.eval()


def _frames_of(batch: Batch, pn: torch.Tensor, code: torch.Tensor, limit: int | None, gen: torch.Generator | None):
    """Valid (b, t) frames of a padded batch, optionally a random subset -> (N, J, 6), (N, J, E), (N, J)."""
    b_idx, t_idx = torch.nonzero(batch.time_mask, as_tuple=True)
    if limit is not None and b_idx.numel() > limit:
        pick = torch.randperm(b_idx.numel(), generator=gen)[:limit].to(b_idx.device)
        b_idx, t_idx = b_idx[pick], t_idx[pick]
    return pn[b_idx, t_idx], code[b_idx], batch.joint_mask[b_idx], b_idx, t_idx


def _shift_roots(batch: Batch, amount: float, rng: np.random.Generator) -> torch.Tensor:
    """Raw poses with each sequence's roots moved by one random horizontal (x, z) offset.

    World placement carries no meaning in a unit-cube frame, and travelling creatures would otherwise
    meet root positions in validation that training never showed.
    """
    if amount <= 0:
        return batch.poses
    shift = torch.zeros(batch.poses.shape[0], 1, 1, 6, dtype=batch.poses.dtype)
    shift[:, 0, 0, [3, 5]] = torch.from_numpy(
        rng.uniform(-amount, amount, (batch.poses.shape[0], 2)).astype(np.float32)
    )
    roots = ((batch.parents < 0) & batch.joint_mask)[:, None, :, None].to(batch.poses.dtype)  # (B, 1, J, 1)
    return batch.poses + shift.to(batch.poses.device) * roots


def positions_from_poses(poses: torch.Tensor, parents: np.ndarray) -> torch.Tensor:
    """(..., J, 6) raw local poses -> (..., J, 3) global joint positions (FK)."""
    return forward_kinematics(pose_to_local(poses), parents)[..., :3, 3]


@torch.no_grad()
def evaluate_ae(
    ae: SkeletonAE, stream: ShardStream, stats: PoseStats, device: torch.device, batch_size: int = 8
) -> dict:
    """Masked pose MSE (normalised units) of the AE and of baselines on every frame of ``stream``,
    plus the mean joint-position error (unit-cube units) after FK of the un-normalised poses.

    Baselines: ``mean_pose`` (the training set's mean pose per joint slot), ``channel_mean``
    (per-channel mean, i.e. 0 after normalisation) and ``seq_mean_pose`` (each sequence's own mean
    pose: an oracle that knows the skeleton, the bar for "encodes the motion, not just the rig").
    """
    ae.eval()
    mean, std = _norm_tensors(stats, device)
    slot = (torch.as_tensor(stats.slot_mean, dtype=torch.float32, device=device) - mean) / std
    sums = {"ae": 0.0, "mean_pose": 0.0, "channel_mean": 0.0, "seq_mean_pose": 0.0}
    pos_err = {"ae": 0.0, "mean_pose": 0.0}
    count, joints_n = 0, 0
    for recs in stream.batches(batch_size):
        batch = collate(recs, stream.max_joints).trimmed().to(device)
        pn = (batch.poses - mean) / std
        code = ae.code(batch.parents, batch.depth, batch.joint_mask)
        m = batch.joint_mask[:, None] & batch.time_mask[:, :, None]  # (B, T, J)
        recon = ae.decode(ae.encode(pn, code[:, None], m), code[:, None], m)
        J = pn.shape[2]
        w = m.unsqueeze(-1).float()
        n = float(m.sum()) * 6
        seq_mean = (pn * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp(min=1)
        for name, pred in (
            ("ae", recon),
            ("mean_pose", slot[:J].expand_as(pn)),
            ("channel_mean", torch.zeros_like(pn)),
            ("seq_mean_pose", seq_mean.expand_as(pn)),
        ):
            sums[name] += float(((pred - pn).pow(2) * w).sum())
        count += n
        for b, rec in enumerate(recs):
            T, Jb = rec.frames, rec.joints
            truth = torch.as_tensor(rec.positions, device=device)
            for name, pred in (("ae", recon[b, :T, :Jb]), ("mean_pose", slot[:Jb].expand(T, Jb, 6))):
                x = positions_from_poses(pred * std + mean, rec.parents)
                pos_err[name] += float((x - truth).norm(dim=-1).sum())
            joints_n += T * Jb
    out = {f"{k}_val_loss" if k != "ae" else "val_loss": v / max(count, 1) for k, v in sums.items()}
    out["val_position_error"] = pos_err["ae"] / max(joints_n, 1)
    out["mean_pose_val_position_error"] = pos_err["mean_pose"] / max(joints_n, 1)
    out["val_joint_frames"] = int(count // 6)
    return out


def _finish(ckpt: Path, payload: dict, result: dict) -> dict:
    payload["done"] = True
    payload["result_json"] = json.dumps(result)
    save_checkpoint(ckpt, payload)
    return result


def train_ae(
    shards,
    out_dir: str | os.PathLike[str],
    config: AETrainConfig = AETrainConfig(),
    device: str = "auto",
    resume: bool = True,
    stop_after: int | None = None,
    log: Log = print,
) -> dict:
    """Train the skeleton AE on the training split; returns the result dict (also stored in the checkpoint).

    ``out_dir/ae/ae.pt`` holds the latest state; a finished checkpoint with the same key (shards
    fingerprint + config + code version) is returned as is (``trained: False``). ``stop_after``
    stops after that many steps without a final checkpoint (a stand-in for a crash, for tests).
    """
    files = shard_files(shards) if not isinstance(shards, list) else shards
    fingerprint = shards_fingerprint(files)
    ckpt = Path(out_dir) / STAGE_CHECKPOINTS["ae"]
    folder = ckpt.parent
    key = stage_key("ae", fingerprint, _plain(config))
    prior = _look_for(ckpt, key, resume, log)
    if prior.finished is not None:
        return {**prior.finished, "trained": False}

    dev = resolve_device(device)
    _seed_all(config.seed)
    train, val = split_streams(files, config.val_fraction)
    stats = PoseStats.from_state(prior.state["stats"]) if prior.state else compute_pose_stats(train)
    ae = SkeletonAE(config.model).to(dev)
    optim = _Optim(ae.parameters(), config.lr, config.weight_decay, config.grad_clip, dev)
    start, history = 0, []
    if prior.state:
        ae.load_state_dict(prior.state["model"])
        optim.load_state_dict(prior.state["optimizer"])
        start, history = int(prior.state["step"]), list(prior.state["history"])

    def payload(step: int) -> dict:
        return {
            "model": ae.state_dict(),
            "optimizer": optim.state_dict(),
            "config": _plain(config),
            "step": step,
            "stats": stats.to_state(),
            "history": history,
            "key": key,
            "fingerprint": fingerprint,
            "code_version": CODE_VERSION,
            "done": False,
        }

    mean, std = _norm_tensors(stats, dev)
    t0, n_steps = time.perf_counter(), 0
    for step, batch in batch_stream(train, config.batch_size, config.seed, start):
        if step > config.steps:
            break
        ae.train()
        batch = batch.trimmed().to(dev)
        poses = _shift_roots(batch, config.root_shift, np.random.default_rng([config.seed, step, 29]))
        pn = (poses - mean) / std
        code = ae.code(batch.parents, batch.depth, batch.joint_mask)
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + step)
        frames, codes, masks, _, _ = _frames_of(batch, pn, code, config.frames_per_step, gen)
        lr = lr_at(step, config.lr, config.warmup, config.steps, config.min_lr_ratio)
        with autocast(dev):
            _, loss = ae(frames, codes, masks)
        gnorm = optim.step(loss, lr)
        n_steps += 1
        if step % config.log_every == 0 or step == config.steps:
            history.append({"step": step, "loss": float(loss.detach()), "lr": lr, "grad_norm": gnorm})
        if step % config.eval_every == 0 and step != config.steps:
            history.append({"step": step, "val_loss": evaluate_ae(ae, val, stats, dev)["val_loss"]})
            log(f"ae step {step}: loss {float(loss.detach()):.5f} val {history[-1]['val_loss']:.5f}")
        if stop_after is not None and step >= stop_after:
            return {"stopped_at": step, "checkpoint": str(ckpt)}
        if step % config.ckpt_every == 0:
            save_checkpoint(ckpt, payload(step))
    seconds = time.perf_counter() - t0
    figures = evaluate_ae(ae, val, stats, dev)
    history.append({"step": config.steps, "val_loss": figures["val_loss"]})
    figures.update(
        steps=config.steps,
        train_loss=next((r["loss"] for r in reversed(history) if "loss" in r), None),
        steps_per_second=n_steps / seconds if seconds > 0 else None,
        train_sequences=len(train),
        val_sequences=len(val),
        device=str(dev),
    )
    files_out = write_metrics(folder, history, figures, "skeleton AE", ("loss", "val_loss"))
    log(f"ae done: val {figures['val_loss']:.5f} vs mean pose {figures['mean_pose_val_loss']:.5f}")
    result = {"checkpoint": str(ckpt), "key": key, "metrics": figures, "files": files_out, "trained": True}
    return _finish(ckpt, payload(config.steps), result)


# ==============================================================================================
# Stage B: autoregressive transformer on frozen AE latents
# ==============================================================================================


@dataclass
class TransformerTrainConfig:
    model: MotionTransformerConfig = field(default_factory=MotionTransformerConfig)  # latent/text dims filled in
    text_encoder: str = "auto"
    steps: int = 1000
    batch_size: int = 16
    crop: int = 48  # training window (frames); generation slides beyond block_size
    recon_frames: int = 256  # frames per step that L_recon decodes (an unbiased subsample: decoding is the cost)
    lambda_feat: float = 1.0  # l1
    lambda_recon: float = 1.0  # l2
    input_noise: float = 0.2  # std of Gaussian noise on the history latents (standardised units)
    lr: float = 2e-3
    min_lr_ratio: float = 0.05
    warmup: int = 50
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    eval_every: int = 250
    ckpt_every: int = 200
    log_every: int = 20


class _Frozen:
    """The frozen AE with its normalisation, and the latent standardisation (all on one device)."""

    def __init__(
        self,
        ae: SkeletonAE,
        stats: PoseStats,
        device: torch.device,
        latent_mean: torch.Tensor | None = None,
        latent_std: torch.Tensor | None = None,
    ):
        self.ae = ae.to(device).eval()
        for p in self.ae.parameters():
            p.requires_grad_(False)
        self.stats, self.device = stats, device
        self.mean, self.std = _norm_tensors(stats, device)
        self.latent_mean = latent_mean.to(device) if latent_mean is not None else None
        self.latent_std = latent_std.to(device) if latent_std is not None else None

    def inputs(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> normalised poses (B, T, J, 6), codes (B, 1, J, E), mask (B, T, J)."""
        pn = (batch.poses - self.mean) / self.std
        code = self.ae.code(batch.parents, batch.depth, batch.joint_mask)[:, None]
        return pn, code, batch.joint_mask[:, None] & batch.time_mask[:, :, None]

    @torch.no_grad()
    def latents(self, pn: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Standardised latents (..., D)."""
        return (self.ae.encode(pn, code, mask) - self.latent_mean) / self.latent_std

    def decode(self, zs: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Standardised latents -> normalised poses (gradients flow to ``zs``, not to the AE)."""
        return self.ae.decode(zs * self.latent_std + self.latent_mean, code, mask)

    def raw(self, pn: torch.Tensor) -> torch.Tensor:
        return pn * self.std + self.mean


@torch.no_grad()
def latent_stats(frozen: _Frozen, stream: ShardStream, batch_size: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean/std per latent dimension over all training frames (float64 sums)."""
    s1 = s2 = None
    n = 0
    for recs in stream.batches(batch_size):
        batch = collate(recs, stream.max_joints).trimmed().to(frozen.device)
        pn, code, m = frozen.inputs(batch)
        z = frozen.ae.encode(pn, code, m)[batch.time_mask].double()  # (N, D)
        s1 = z.sum(0) if s1 is None else s1 + z.sum(0)
        s2 = (z * z).sum(0) if s2 is None else s2 + (z * z).sum(0)
        n += z.shape[0]
    mean = s1 / n
    std = (s2 / n - mean**2).clamp(min=1e-8).sqrt().clamp(min=1e-3)
    return mean.float().cpu(), std.float().cpu()


def _pose_sq_err(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> tuple[float, float]:
    """Sum of squared errors over valid entries and their count (6 per joint-frame)."""
    w = mask.unsqueeze(-1).to(pred.dtype)
    return float(((pred - truth).pow(2) * w).sum()), float(mask.sum()) * pred.shape[-1]


@torch.no_grad()
def evaluate_transformer(
    tf: MotionTransformer, frozen: _Frozen, stream: ShardStream, text_encoder, context: int = 2
) -> dict:
    """Validation errors on every held-out sequence (its first ``block_size`` frames): masked pose
    MSE (normalised pose units, like the AE loss) and mean joint-position error (FK, unit-cube units).

    Every predictor is scored against the true poses. The temporal model is compared with the
    baselines through the same frozen decoder (it can only be as exact as the AE):

    - next frame (teacher forcing, frames 3..T): the model's ``z^_t`` vs repeating the last latent
      ``z_{t-1}`` and constant latent velocity ``2 z_{t-1} - z_{t-2}``, all decoded;
    - rollout: from the first ``context`` true frames, the model's greedy autoregressive rollout of
      all remaining frames vs holding latent ``z_context`` and extrapolating its latent velocity.

    For transparency also: the AE floor (decode(encode(true frame))) and the same baselines on the
    raw true poses (``raw_*``), which do not pay the AE's reconstruction error.
    """
    tf.eval()
    sums: dict[str, list[float]] = {}

    def add(name: str, pred_n: torch.Tensor, truth_n: torch.Tensor, rec: SeqRecord, t0: int) -> None:
        se, n = _pose_sq_err(
            pred_n[t0:], truth_n[t0:], torch.ones(pred_n[t0:].shape[:-1], dtype=torch.bool, device=pred_n.device)
        )
        x = positions_from_poses(frozen.raw(pred_n[t0:]), rec.parents)
        truth = torch.as_tensor(rec.positions[t0 : pred_n.shape[0]], device=x.device)
        acc = sums.setdefault(name, [0.0, 0.0, 0.0, 0.0])
        acc[0] += se
        acc[1] += n
        acc[2] += float((x - truth).norm(dim=-1).sum())
        acc[3] += x.shape[0] * x.shape[1]

    def held(seq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Repeat-last and constant-velocity next-frame predictions along ``seq`` (T, ...)."""
        return torch.cat([seq[:1], seq[:-1]]), torch.cat([seq[:2], 2 * seq[1:-1] - seq[:-2]])

    def extrapolated(seq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Hold frame ``context`` / extrapolate its velocity over all later frames."""
        k = (
            torch.arange(seq.shape[0], device=seq.device, dtype=seq.dtype).clamp(min=context - 1) - (context - 1)
        ).view(-1, *[1] * (seq.dim() - 1))
        last, vel = seq[context - 1], seq[context - 1] - seq[context - 2]
        return last.expand_as(seq), last + k * vel

    for rec in stream.sequences():
        T = min(rec.frames, tf.config.block_size)
        if max(context + 1, 3) > T:
            continue
        batch = (
            collate([SeqRecord(rec.id, rec.prompt, rec.poses[:T], rec.positions[:T], rec.parents)])
            .trimmed()
            .to(frozen.device)
        )
        pn, code, m = frozen.inputs(batch)
        z = frozen.latents(pn, code, m)  # (1, T, D)
        text = text_encoder.encode([rec.prompt]).to(frozen.device)
        truth = pn[0]  # (T, J, 6)

        def dec(zs: torch.Tensor) -> torch.Tensor:
            return frozen.decode(zs.view(1, T, -1), code, m)[0]

        add("model", dec(tf(text, z)), truth, rec, 2)
        add("ae_floor", dec(z), truth, rec, 2)
        z_rep, z_cv = held(z[0])
        add("repeat_last", dec(z_rep), truth, rec, 2)
        add("const_velocity", dec(z_cv), truth, rec, 2)
        p_rep, p_cv = held(truth)
        add("raw_repeat_last", p_rep, truth, rec, 2)
        add("raw_const_velocity", p_cv, truth, rec, 2)

        zr, _ = tf.rollout(text, z[:, :context], T - context)
        add("rollout_model", dec(zr), truth, rec, context)
        z_hold, z_ext = extrapolated(z[0])
        add("rollout_hold", dec(z_hold), truth, rec, context)
        add("rollout_const_velocity", dec(z_ext), truth, rec, context)
        p_hold, p_ext = extrapolated(truth)
        add("raw_rollout_hold", p_hold, truth, rec, context)
        add("raw_rollout_const_velocity", p_ext, truth, rec, context)

    names = {
        "model": "val_pose_error",
        "repeat_last": "repeat_last_val_pose_error",
        "const_velocity": "const_velocity_val_pose_error",
        "ae_floor": "ae_floor_val_pose_error",
        "raw_repeat_last": "raw_repeat_last_val_pose_error",
        "raw_const_velocity": "raw_const_velocity_val_pose_error",
        "rollout_model": "rollout_val_pose_error",
        "rollout_hold": "rollout_repeat_last_val_pose_error",
        "rollout_const_velocity": "rollout_const_velocity_val_pose_error",
        "raw_rollout_hold": "raw_rollout_repeat_last_val_pose_error",
        "raw_rollout_const_velocity": "raw_rollout_const_velocity_val_pose_error",
    }
    out: dict[str, float] = {}
    for key, name in names.items():
        se, n, pe, pn_ = sums.get(key, [0.0, 0.0, 0.0, 0.0])
        out[name] = se / max(n, 1)
        out[name.replace("pose_error", "position_error")] = pe / max(pn_, 1)
    return out


@torch.no_grad()
def policy_sigma(
    tf: MotionTransformer, frozen: _Frozen, stream: ShardStream, text_encoder, batch_size: int = 16
) -> float:
    """RMS one-step latent residual on the training split: the MLE of a shared Gaussian std."""
    tf.eval()
    se, n = 0.0, 0
    for recs in stream.batches(batch_size):
        chunk = [
            SeqRecord(r.id, r.prompt, r.poses[: tf.config.block_size], r.positions[: tf.config.block_size], r.parents)
            for r in recs
        ]
        batch = collate(chunk).trimmed().to(frozen.device)
        pn, code, m = frozen.inputs(batch)
        z = frozen.latents(pn, code, m)
        z_hat = tf(text_encoder.encode(batch.prompts).to(frozen.device), z)
        w = batch.time_mask[:, 1:].unsqueeze(-1).float()  # skip frame 1 (predicted from text alone)
        se += float(((z_hat - z)[:, 1:].pow(2) * w).sum())
        n += float(w.sum()) * z.shape[-1]
    return math.sqrt(se / max(n, 1))


def _ae_from_checkpoint(ae_ckpt: str | os.PathLike[str]) -> tuple[dict, SkeletonAE, PoseStats]:
    state = load_checkpoint(ae_ckpt)
    if not state.get("done"):
        raise RuntimeError(f"{ae_ckpt}: the AE stage has not finished")
    return state, build_ae(state), PoseStats.from_state(state["stats"])


def train_transformer(
    shards,
    ae_ckpt: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: TransformerTrainConfig = TransformerTrainConfig(),
    device: str = "auto",
    resume: bool = True,
    stop_after: int | None = None,
    log: Log = print,
) -> dict:
    """Train the latent transformer with l1 L_feat + l2 L_recon against the frozen AE."""
    files = shard_files(shards) if not isinstance(shards, list) else shards
    fingerprint = shards_fingerprint(files)
    ae_state, ae, stats = _ae_from_checkpoint(ae_ckpt)
    encoder_name = resolve_text_encoder_name(config.text_encoder)
    text_encoder = make_text_encoder(encoder_name, Path(out_dir) / "text_embeddings.npz")
    config = copy.deepcopy(config)
    config.text_encoder = encoder_name
    config.model.latent_dim, config.model.text_dim = ae.config.latent_dim, text_encoder.dim
    ckpt = Path(out_dir) / STAGE_CHECKPOINTS["transformer"]
    folder = ckpt.parent
    key = stage_key("transformer", fingerprint, _plain(config), ae_state["key"])
    prior = _look_for(ckpt, key, resume, log)
    if prior.finished is not None:
        return {**prior.finished, "trained": False}

    dev = resolve_device(device)
    _seed_all(config.seed)
    train, val = split_streams(files, config.val_fraction)
    frozen = _Frozen(ae, stats, dev)
    if prior.state:
        lat_mean, lat_std = prior.state["latent_mean"], prior.state["latent_std"]
    else:
        lat_mean, lat_std = latent_stats(frozen, train)
    frozen.latent_mean, frozen.latent_std = lat_mean.to(dev), lat_std.to(dev)
    tf = MotionTransformer(config.model).to(dev)
    optim = _Optim(tf.parameters(), config.lr, config.weight_decay, config.grad_clip, dev)
    start, history = 0, []
    if prior.state:
        tf.load_state_dict(prior.state["model"])
        optim.load_state_dict(prior.state["optimizer"])
        start, history = int(prior.state["step"]), list(prior.state["history"])

    def payload(step: int, sigma: float | None = None) -> dict:
        return {
            "model": tf.state_dict(),
            "optimizer": optim.state_dict(),
            "config": _plain(config),
            "step": step,
            "history": history,
            "stats": stats.to_state(),
            "latent_mean": lat_mean,
            "latent_std": lat_std,
            "sigma": sigma,
            "ae_model": ae.state_dict(),
            "ae_config": _plain(ae.config),
            "ae_key": ae_state["key"],
            "text_encoder_id": text_encoder.name,
            "key": key,
            "fingerprint": fingerprint,
            "code_version": CODE_VERSION,
            "done": False,
        }

    crop = min(config.crop, config.model.block_size)
    t0, n_steps = time.perf_counter(), 0
    for step, batch in batch_stream(train, config.batch_size, config.seed, start, crop=crop):
        if step > config.steps:
            break
        tf.train()
        batch = batch.trimmed().to(dev)
        pn, code, m = frozen.inputs(batch)
        z = frozen.latents(pn, code, m)  # (B, T, D) targets from the frozen encoder
        text = text_encoder.encode(batch.prompts).to(dev)
        lr = lr_at(step, config.lr, config.warmup, config.steps, config.min_lr_ratio)
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + step)
        z_in = z + config.input_noise * torch.randn(z.shape, generator=gen).to(dev) if config.input_noise > 0 else z
        with autocast(dev):
            z_hat, l_feat = latent_losses(tf, text, z, batch.time_mask, z_in)
            b_idx, t_idx = torch.nonzero(batch.time_mask, as_tuple=True)
            pick = torch.randperm(b_idx.numel(), generator=gen)[: config.recon_frames].to(dev)
            b_idx, t_idx = b_idx[pick], t_idx[pick]
            p_hat = frozen.decode(z_hat[b_idx, t_idx], code[b_idx, 0], batch.joint_mask[b_idx])
            l_recon = masked_pose_mse(p_hat.float(), pn[b_idx, t_idx], batch.joint_mask[b_idx])
            loss = config.lambda_feat * l_feat + config.lambda_recon * l_recon
        gnorm = optim.step(loss, lr)
        n_steps += 1
        if step % config.log_every == 0 or step == config.steps:
            history.append(
                {
                    "step": step,
                    "loss": float(loss.detach()),
                    "feat": float(l_feat.detach()),
                    "recon": float(l_recon.detach()),
                    "lr": lr,
                    "grad_norm": gnorm,
                }
            )
        if step % config.eval_every == 0 and step != config.steps:
            ev = evaluate_transformer(tf, frozen, val, text_encoder)
            history.append(
                {
                    "step": step,
                    "val_pose_error": ev["val_pose_error"],
                    "rollout_val_pose_error": ev["rollout_val_pose_error"],
                }
            )
            log(
                f"transformer step {step}: loss {float(loss.detach()):.5f} val {ev['val_pose_error']:.5f} rollout {ev['rollout_val_pose_error']:.5f}"
            )
        if stop_after is not None and step >= stop_after:
            return {"stopped_at": step, "checkpoint": str(ckpt)}
        if step % config.ckpt_every == 0:
            save_checkpoint(ckpt, payload(step))
    seconds = time.perf_counter() - t0
    figures = evaluate_transformer(tf, frozen, val, text_encoder)
    sigma = policy_sigma(tf, frozen, train, text_encoder)
    history.append(
        {
            "step": config.steps,
            "val_pose_error": figures["val_pose_error"],
            "rollout_val_pose_error": figures["rollout_val_pose_error"],
        }
    )
    figures.update(
        steps=config.steps,
        train_loss=next((r["loss"] for r in reversed(history) if "loss" in r), None),
        policy_sigma=sigma,
        steps_per_second=n_steps / seconds if seconds > 0 else None,
        text_encoder=text_encoder.name,
        device=str(dev),
    )
    files_out = write_metrics(
        folder,
        history,
        figures,
        "motion transformer",
        ("loss", "feat", "recon", "val_pose_error", "rollout_val_pose_error"),
    )
    log(
        f"transformer done: next-frame {figures['val_pose_error']:.5f} vs repeat-last {figures['repeat_last_val_pose_error']:.5f} / const-velocity {figures['const_velocity_val_pose_error']:.5f}"
    )
    result = {"checkpoint": str(ckpt), "key": key, "metrics": figures, "files": files_out, "trained": True}
    return _finish(ckpt, payload(config.steps, sigma), result)


# ==============================================================================================
# Stage C: Motion-GRPO
# ==============================================================================================


@dataclass
class GRPOTrainConfig:
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    steps: int = 120
    conditions: int = 4  # conditions (sequences: P_1 + prompt + skeleton) per step
    horizon: int = 24  # generated frames after P_1
    lr: float = 5e-5
    min_lr_ratio: float = 0.5
    warmup: int = 5
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    eval_samples: int = 8  # samples per validation condition
    ckpt_every: int = 20
    log_every: int = 5


def _tf_from_state(state: dict) -> MotionTransformer:
    tf = MotionTransformer(MotionTransformerConfig(**state["config"]["model"]))
    tf.load_state_dict(state["model"])
    return tf


def _frozen_from_state(state: dict, device: torch.device) -> _Frozen:
    ae = SkeletonAE(SkeletonAEConfig(**state["ae_config"]))
    ae.load_state_dict(state["ae_model"])
    return _Frozen(ae, PoseStats.from_state(state["stats"]), device, state["latent_mean"], state["latent_std"])


class _Condition:
    """One condition: a sequence's P_1, prompt embedding and skeleton, ready for sampling."""

    def __init__(self, rec: SeqRecord, frozen: _Frozen, text: torch.Tensor):
        self.rec = rec
        batch = (
            collate([SeqRecord(rec.id, rec.prompt, rec.poses[:1], rec.positions[:1], rec.parents)])
            .trimmed()
            .to(frozen.device)
        )
        pn, self.code, self.mask = frozen.inputs(batch)  # code (1, 1, J, E), mask (1, 1, J)
        self.z1 = frozen.latents(pn, self.code, self.mask)[0]  # (1, D)
        self.text = text  # (C,)
        self.levels = depth_levels(rec.parents)


def _rewards_of(frozen: _Frozen, cond: _Condition, z: torch.Tensor, config: RewardConfig) -> dict[str, torch.Tensor]:
    """Standardised latents (K, T, D) of one condition -> rewards on FK positions of the decoded,
    un-normalised poses."""
    K, T, _ = z.shape
    poses = frozen.raw(frozen.decode(z, cond.code[0], cond.mask[0]))  # (K, T, J, 6)
    x = forward_kinematics(pose_to_local(poses.float()), cond.rec.parents, cond.levels)[..., :3, 3]
    return motion_rewards(x, cond.rec.parents, config)


def _sample_groups(
    policy: MotionTransformer, conds: list[_Condition], k: int, horizon: int, sigma: float, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> text (G*K, C), latents (G*K, 1 + horizon, D), sampling means (G*K, horizon, D)."""
    text = torch.stack([c.text for c in conds]).repeat_interleave(k, 0)
    z1 = torch.stack([c.z1 for c in conds]).repeat_interleave(k, 0)  # (G*K, 1, D)
    z, means = policy.rollout(text, z1, horizon, sigma=sigma, generator=gen)
    return text, z, means


@torch.no_grad()
def evaluate_policy(
    policy: MotionTransformer,
    ref: MotionTransformer | None,
    frozen: _Frozen,
    conds: list[_Condition],
    config: GRPOTrainConfig,
    sigma: float,
    seed: int,
) -> dict:
    """Mean rewards (total and each term) over ``eval_samples`` samples per condition, with fixed
    seeds (the same noise for every policy evaluated), the greedy rollout's total reward, and the KL
    to ``ref`` along the policy's own samples (per sequence, summed over steps)."""
    policy.eval()
    acc: dict[str, float] = {}
    kl_sum, n = 0.0, 0
    greedy = 0.0
    for i, cond in enumerate(conds):
        gen = torch.Generator(device=frozen.device).manual_seed(seed * 7919 + i)
        text, z, means = _sample_groups(policy, [cond], config.eval_samples, config.horizon, sigma, gen)
        r = _rewards_of(frozen, cond, z, config.rewards)
        for name, v in r.items():
            acc[name] = acc.get(name, 0.0) + float(v.mean())
        if ref is not None:
            kl_sum += float(gaussian_kl(policy(text, z)[:, 1:], ref(text, z)[:, 1:], sigma).mean())
        zg, _ = policy.rollout(text[:1], z[:1, :1], config.horizon)
        greedy += float(_rewards_of(frozen, cond, zg, config.rewards)["total"][0])
        n += 1
    out = {f"reward_{k}" if k != "total" else "reward": v / max(n, 1) for k, v in acc.items()}
    out["greedy_reward"] = greedy / max(n, 1)
    out["kl"] = kl_sum / max(n, 1)
    out["kl_per_step"] = out["kl"] / config.horizon
    return out


def _ground_truth_rewards(conds: list[_Condition], config: GRPOTrainConfig) -> dict:
    acc: dict[str, float] = {}
    for cond in conds:
        x = torch.as_tensor(cond.rec.positions[: config.horizon + 1])[None].double()
        for name, v in motion_rewards(x, cond.rec.parents, config.rewards).items():
            acc[name] = acc.get(name, 0.0) + float(v[0])
    return {f"gt_reward_{k}" if k != "total" else "gt_reward": v / max(len(conds), 1) for k, v in acc.items()}


def train_grpo(
    shards,
    transformer_ckpt: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: GRPOTrainConfig = GRPOTrainConfig(),
    device: str = "auto",
    resume: bool = True,
    stop_after: int | None = None,
    log: Log = print,
) -> dict:
    """Fine-tune the transformer with Motion-GRPO against a frozen copy of itself."""
    files = shard_files(shards) if not isinstance(shards, list) else shards
    fingerprint = shards_fingerprint(files)
    tf_state = load_checkpoint(transformer_ckpt)
    if not tf_state.get("done"):
        raise RuntimeError(f"{transformer_ckpt}: the transformer stage has not finished")
    if config.horizon + 1 > tf_state["config"]["model"]["block_size"]:
        raise ValueError(
            "GRPO horizon + 1 must fit the transformer's block_size (log-probs use one teacher-forced pass)"
        )
    if config.grpo.ppo_epochs > 1 and config.grpo.clip_eps is None:
        raise ValueError("ppo_epochs > 1 reuses samples off-policy: set clip_eps")
    ckpt = Path(out_dir) / STAGE_CHECKPOINTS["grpo"]
    folder = ckpt.parent
    key = stage_key("grpo", fingerprint, _plain(config), tf_state["key"])
    prior = _look_for(ckpt, key, resume, log)
    if prior.finished is not None:
        return {**prior.finished, "trained": False}

    dev = resolve_device(device)
    _seed_all(config.seed)
    text_encoder = make_text_encoder(tf_state["config"]["text_encoder"], Path(out_dir) / "text_embeddings.npz")
    if text_encoder.name != tf_state["text_encoder_id"]:
        raise RuntimeError(
            f"text encoder {text_encoder.name} differs from the one the transformer was trained with ({tf_state['text_encoder_id']})"
        )
    frozen = _frozen_from_state(tf_state, dev)
    ref = _tf_from_state(tf_state).to(dev).eval()
    for p in ref.parameters():
        p.requires_grad_(False)
    policy = _tf_from_state(tf_state).to(dev)
    sigma = config.grpo.temperature * float(tf_state["sigma"])
    optim = _Optim(policy.parameters(), config.lr, config.weight_decay, config.grad_clip, dev)
    train, val = split_streams(files, config.val_fraction, need_validation=True)  # the before/after rewards

    def conditions(recs: list[SeqRecord]) -> list[_Condition]:
        text = text_encoder.encode([r.prompt for r in recs]).to(dev)
        return [_Condition(r, frozen, text[i]) for i, r in enumerate(recs)]

    val_conds = conditions(list(val.sequences()))
    start, history = 0, []
    if prior.state:
        policy.load_state_dict(prior.state["model"])
        optim.load_state_dict(prior.state["optimizer"])
        start, history = int(prior.state["step"]), list(prior.state["history"])
        before = prior.state["before"]
    else:
        before = evaluate_policy(ref, None, frozen, val_conds, config, sigma, seed=config.seed + 1)
        history.append({"step": 0, "val_reward": before["reward"], "val_kl": 0.0})

    def payload(step: int) -> dict:
        return {
            "model": policy.state_dict(),
            "optimizer": optim.state_dict(),
            "config": {
                **_plain(config),
                "model": tf_state["config"]["model"],
                "text_encoder": tf_state["config"]["text_encoder"],
            },
            "grpo_config": _plain(config),
            "step": step,
            "history": history,
            "before": before,
            "stats": tf_state["stats"],
            "latent_mean": tf_state["latent_mean"],
            "latent_std": tf_state["latent_std"],
            "sigma": tf_state["sigma"],
            "ae_model": tf_state["ae_model"],
            "ae_config": tf_state["ae_config"],
            "text_encoder_id": tf_state["text_encoder_id"],
            "key": key,
            "fingerprint": fingerprint,
            "code_version": CODE_VERSION,
            "done": False,
        }

    t0, n_steps = time.perf_counter(), 0
    for step, batch in batch_stream(train, config.conditions, config.seed, start):
        if step > config.steps:
            break
        conds = conditions(batch.records)
        G, K = len(conds), config.grpo.group_size
        gen = torch.Generator(device=dev).manual_seed(config.seed * 1_000_003 + step)
        policy.eval()
        text, z, means = _sample_groups(policy, conds, K, config.horizon, sigma, gen)
        with torch.no_grad():
            rewards = [_rewards_of(frozen, c, z[g * K : (g + 1) * K], config.rewards) for g, c in enumerate(conds)]
            total = torch.stack([r["total"] for r in rewards]).float()  # (G, K)
            adv = group_advantages(total, config.grpo.adv_eps)
            logp_old = gaussian_log_prob(z[:, 1:], means, sigma).view(G, K, -1)
            mu_ref = ref(text, z)[:, 1:]
        lr = lr_at(step, config.lr, config.warmup, config.steps, config.min_lr_ratio)
        policy.train()
        for _ in range(config.grpo.ppo_epochs):
            with autocast(dev):
                mu = policy(text, z)[:, 1:]  # teacher-forced means along the sampled latents
                logp = gaussian_log_prob(z[:, 1:].float(), mu.float(), sigma).view(G, K, -1)
                kl = gaussian_kl(mu.float(), mu_ref.float(), sigma).view(G, K)
                loss = grpo_loss(logp, adv, kl, config.grpo.beta, logp_old, config.grpo.clip_eps)
            gnorm = optim.step(loss, lr)
        n_steps += 1
        if step % config.log_every == 0 or step == config.steps:
            row = {
                "step": step,
                "loss": float(loss.detach()),
                "reward": float(total.mean()),
                "kl": float(kl.detach().mean()),
                "lr": lr,
                "grad_norm": gnorm,
            }
            for name in ("smooth", "dyn", "bone"):
                row[f"reward_{name}"] = float(torch.stack([r[name] for r in rewards]).mean())
            history.append(row)
            log(f"grpo step {step}: reward {row['reward']:.5f} kl {row['kl']:.3f}")
        if stop_after is not None and step >= stop_after:
            return {"stopped_at": step, "checkpoint": str(ckpt)}
        if step % config.ckpt_every == 0:
            save_checkpoint(ckpt, payload(step))
    seconds = time.perf_counter() - t0
    after = evaluate_policy(policy, ref, frozen, val_conds, config, sigma, seed=config.seed + 1)
    figures = {
        "reward_before": before["reward"],
        "reward_after": after["reward"],
        "kl": after["kl"],
        "kl_per_step": after["kl_per_step"],
    }
    for name in ("smooth", "dyn", "dyn_raw", "bone", "bone_raw"):
        figures[f"{name}_before"], figures[f"{name}_after"] = before[f"reward_{name}"], after[f"reward_{name}"]
    figures.update(
        greedy_reward_before=before["greedy_reward"],
        greedy_reward_after=after["greedy_reward"],
        **_ground_truth_rewards(val_conds, config),
    )
    figures.update(
        policy_sigma=sigma,
        steps=config.steps,
        steps_per_second=n_steps / seconds if seconds > 0 else None,
        val_conditions=len(val_conds),
        device=str(dev),
    )
    history.append({"step": config.steps, "val_reward": after["reward"], "val_kl": after["kl"]})
    files_out = write_metrics(
        folder,
        history,
        figures,
        "Motion-GRPO (reward, kl: training batches; val_*: held-out)",
        ("reward", "val_reward", "kl", "val_kl"),
    )
    log(
        f"grpo done: val reward {figures['reward_before']:.5f} -> {figures['reward_after']:.5f}, kl {figures['kl']:.3f}"
    )
    result = {"checkpoint": str(ckpt), "key": key, "metrics": figures, "files": files_out, "trained": True}
    return _finish(ckpt, payload(config.steps), result)


def finished_result(ckpt: str | os.PathLike[str]) -> dict | None:
    """The result dict a finished stage stored in its checkpoint, or None."""
    ckpt = Path(ckpt)
    if not ckpt.exists():
        return None
    state = load_checkpoint(ckpt)
    return {**json.loads(state["result_json"]), "trained": False} if state.get("done") else None


# ==============================================================================================
# Generation from a checkpoint
# ==============================================================================================


class MotionGenerator:
    """Generation from a transformer or GRPO checkpoint (both hold the AE, statistics and sigma)."""

    def __init__(self, checkpoint: str | os.PathLike[str], device: str = "auto"):
        state = load_checkpoint(checkpoint)
        self.device = resolve_device(device)
        self.model = _tf_from_state(state).to(self.device).eval()
        self.frozen = _frozen_from_state(state, self.device)
        self.sigma = float(state["sigma"])
        self.text_encoder = make_text_encoder(state["config"]["text_encoder"])

    def generate(
        self,
        first_pose: np.ndarray,
        parents: np.ndarray,
        prompt: str,
        frames: int,
        temperature: float = 0.0,
        seed: int = 0,
        samples: int = 1,
    ) -> np.ndarray:
        """(J, 6) raw P_1 + prompt -> (samples, frames, J, 6) raw poses (frame 1 = P_1)."""
        parents = np.asarray(parents, dtype=np.int64)
        text = self.text_encoder.encode([prompt])[0]
        f = self.frozen
        poses = generate_motion(
            self.model,
            f.ae,
            text,
            torch.as_tensor(first_pose, dtype=torch.float32),
            torch.as_tensor(parents),
            torch.as_tensor(joint_depths(parents)),
            frames,
            f.mean,
            f.std,
            f.latent_mean,
            f.latent_std,
            temperature=temperature,
            sigma=self.sigma,
            seed=seed,
            samples=samples,
        )
        return poses.cpu().numpy()


# ==============================================================================================
# Benchmark
# ==============================================================================================


def bench_training(
    shards=None,
    steps: dict[str, int] | None = None,
    threads: int = 2,
    device: str = "cpu",
    text_encoder: str = "hash",
    log: Log = print,
) -> dict:
    """Training steps per second of each stage with the default model sizes (prints the figures).

    Without ``shards`` it builds zoo shards (20 creatures) in a temporary folder. Evaluation is
    pushed past the run so the figure is the training loop alone. No assertions on time.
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
            quiet: Log = lambda _msg: None  # noqa: E731
            ae = train_ae(shards, out, replace_steps(AETrainConfig(), steps["ae"]), device=device, log=quiet)
            tf = train_transformer(
                shards,
                ae["checkpoint"],
                out,
                replace_steps(TransformerTrainConfig(text_encoder=text_encoder), steps["transformer"]),
                device=device,
                log=quiet,
            )
            gr = train_grpo(
                shards, tf["checkpoint"], out, replace_steps(GRPOTrainConfig(), steps["grpo"]), device=device, log=quiet
            )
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
        "grpo_samples_per_step": f"{GRPOTrainConfig().conditions} conditions x {GRPOConfig().group_size} x {GRPOTrainConfig().horizon} frames",
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    for k, v in figures.items():
        log(f"{k}: {v}")
    return figures


def replace_steps(config, steps: int):
    """``config`` with ``steps`` and no evaluation or checkpoint inside the run."""
    config = copy.deepcopy(config)
    config.steps = steps
    for name in ("eval_every", "ckpt_every"):
        if hasattr(config, name):
            setattr(config, name, 10**9)
    return config
