"""Training data: shard rows as sequences, the seen/unseen split, padded batches and pose statistics.

:class:`ShardStream` reads the Parquet shards one file at a time, decodes rows through the shard
contract (:func:`~skelgen4d.data_schemas.shards.row_arrays`), refuses damaged rows and non-finite
poses naming the file, keeps ``success == True`` rows and a deterministic split:

- ``unseen``: every sequence of the ``unseen_creatures`` categories that come first in the order of
  their names' digests (whole creatures the models never see: the paper's claim is about them);
- ``val``: held-out sequences of the other creatures (a pure function of the sequence id);
- ``train``: the rest; ``all``: every successful row.

:func:`collate` zero-pads joints to 96 with a validity mask and time to the batch's longest sequence
with a time mask, and carries the joint structure (parent, depth; the index is the slot).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from ...data_schemas.errors import InputError
from ...data_schemas.hashing import digest
from ...data_schemas.shards import SHARD_SCHEMA_VERSION, row_arrays, rows_to_table
from ...data_schemas.shards import shard_files as current_shard_files
from ...models.rotations import unwrap_axis_angle
from ...models.skeleton_ae import MAX_JOINTS, joint_depths, leaked, root_displacements

SPLITS = ("train", "val", "unseen", "all")


def zoo_rows(seed: int = 0, count: int = 10, vertices: int = 300, normalize: bool = True) -> list[dict]:
    """Shard rows (SHARD_SCHEMA dicts) of every zoo creature and action, from the true motions.

    With ``normalize`` the geometry is put into each creature's frame-0 unit cube (its skinned
    frame-0 mesh's bounding box), like stage 1's shards.
    """
    from ...data_schemas.sequence import unit_cube_normalization
    from ...models.fitting import world_to_poses
    from ...models.transforms import skin_rig
    from ..zoo import make_zoo
    from .loop import CODE_VERSION

    rows = []
    for creature in make_zoo(seed=seed, count=count, vertices=vertices):
        parents = np.asarray(creature.rig.parents)
        for action, motion in creature.motions.items():
            world = motion.world_transforms().copy()  # (T, J, 4, 4)
            offset, scale = np.zeros(3), 1.0
            if normalize:
                offset, scale = unit_cube_normalization(skin_rig(creature.rig, world[:1])[0])
                world[..., :3, 3] = (world[..., :3, 3] + offset) * scale
            frames = world.shape[0]
            rest = creature.rig.bind_matrices[:, :3, 3]
            rows.append(
                {
                    "id": f"zoo-{creature.name}__{action}",
                    "dataset": "zoo",
                    "category": creature.category,
                    "action": action,
                    "prompt": creature.prompt(action),
                    "fps": float(motion.fps),
                    "frames": frames,
                    "joints": world.shape[1],
                    "joint_names": list(creature.rig.joint_names),
                    "parents": parents.astype(np.int32),
                    "rest_joint_positions": ((rest + offset) * scale).astype(np.float32),
                    "poses": world_to_poses(world, parents).astype(np.float32),
                    "global_positions": world[..., :3, 3].astype(np.float32),
                    "frame_mse": np.zeros(frames),
                    "frame_max_error": np.zeros(frames),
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
    """Write :func:`zoo_rows` as zstd Parquet shards ``out_dir/part-XXXXX.parquet``.

    ``failed`` extra rows are marked ``success=False`` with garbage poses, which the loader must skip.
    Returns the shard paths.
    """
    import pyarrow.parquet as pq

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


def shard_files(path: str | os.PathLike[str]) -> list[Path]:
    """:func:`~skelgen4d.data_schemas.shards.shard_files` of a data root or shards folder, at least one.

    Raises :class:`InputError` naming ``path`` when it holds no shard.
    """
    files = current_shard_files(path)
    if not files:
        raise InputError(path, "no Parquet shards (expected <data root>/shards/*.parquet or a folder of shards)")
    return files


def shards_fingerprint(files: list[Path]) -> str:
    """Digest of the shard files' names, sizes and mtimes (cheap; any rewrite changes it)."""
    stats = sorted((Path(f).name, Path(f).stat().st_size, Path(f).stat().st_mtime_ns) for f in files)
    return digest(stats, length=None)


def split_of(sequence_id: str, val_fraction: float) -> str:
    """'val' or 'train' for a sequence of a seen creature: a pure function of the id."""
    u = int(digest(sequence_id, length=16), 16) / 16**16
    return "val" if u < val_fraction else "train"


def unseen_categories(categories: set[str] | list[str], count: int) -> set[str]:
    """The ``count`` categories held out whole: first in the order of their names' digests."""
    return set(sorted(set(categories), key=lambda c: digest(["unseen", c]))[: max(count, 0)])


@dataclass
class SeqRecord:
    """One sequence as the trainers see it (arrays for its J valid joints)."""

    id: str
    prompt: str
    poses: np.ndarray  # (T, J, 6) float32
    positions: np.ndarray  # (T, J, 3) float32
    parents: np.ndarray  # (J,) int64
    category: str = ""
    action: str = ""

    @property
    def frames(self) -> int:
        """T, the number of frames."""
        return int(self.poses.shape[0])

    @property
    def joints(self) -> int:
        """J, the number of joints."""
        return int(self.poses.shape[1])

    def head(self, frames: int) -> SeqRecord:
        """The same sequence cut to its first ``frames`` frames."""
        return SeqRecord(
            self.id,
            self.prompt,
            self.poses[:frames],
            self.positions[:frames],
            self.parents,
            self.category,
            self.action,
        )


# Decoded shard files, most recently used last: decoding a row costs far more than a training step
# on small data, so files are kept in memory up to this many bytes of arrays (then streamed).
CACHE_BYTES = 512 * 2**20
_decoded: OrderedDict[tuple[str, int, int], list[SeqRecord]] = OrderedDict()


def _records(path: Path, max_joints: int) -> list[SeqRecord]:
    """The successful rows of one shard file as records (checked by the shard contract; cached by
    path, size and mtime within :data:`CACHE_BYTES`)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key in _decoded:
        _decoded.move_to_end(key)
        records = _decoded[key]
    else:
        records = _decode(path)
        _decoded[key] = records
        while (
            len(_decoded) > 1
            and sum(r.poses.nbytes + r.positions.nbytes for v in _decoded.values() for r in v) > CACHE_BYTES
        ):
            _decoded.popitem(last=False)
    for rec in records:
        if rec.joints > max_joints:
            raise InputError(path, f"row {rec.id!r}: {rec.joints} joints exceed the cap of {max_joints}")
    return records


_COLUMNS = ["id", "prompt", "category", "action", "success", "frames", "joints", "parents"] + [
    "rest_joint_positions",
    "poses",
    "global_positions",
    "frame_mse",
    "frame_max_error",
]


def _decode(path: Path) -> list[SeqRecord]:
    """The successful rows of one shard file as records; a damaged file or row is an
    :class:`InputError` naming the file (non-finite poses are refused, never trained on)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path, columns=_COLUMNS)
    except (OSError, pa.ArrowException) as exc:
        raise InputError(path, f"not a readable shard file ({exc})") from exc
    out = []
    for row in table.to_pylist():
        if row["success"] is not True:
            continue
        try:
            arrays = row_arrays(row)
        except (ValueError, TypeError) as exc:
            raise InputError(path, f"row {row['id']!r}: arrays do not match frames/joints ({exc})") from exc
        for name in ("poses", "global_positions"):
            if not np.isfinite(arrays[name]).all():
                raise InputError(path, f"row {row['id']!r}: non-finite values in {name}")
        poses = arrays["poses"].copy()
        poses[..., :3] = unwrap_axis_angle(poses[..., :3])  # the same rotations, continuous in time
        out.append(
            SeqRecord(
                id=row["id"],
                prompt=row["prompt"] or "",
                poses=poses,
                positions=arrays["global_positions"],
                parents=arrays["parents"].astype(np.int64),
                category=row["category"] or "",
                action=row["action"] or "",
            )
        )
    return out


class ShardStream:
    """Streams ``success == True`` rows of one split from Parquet shards, one file at a time.

    ``sequences(seed, epoch)`` visits every row of the split once; with a seed the file order is
    permuted and rows pass through a shuffle buffer of ``shuffle_buffer`` sequences (a function of
    ``(seed, epoch)`` only). ``unseen_creatures`` whole categories form the ``unseen`` split.
    """

    def __init__(
        self,
        files: list[Path],
        split: str = "train",
        val_fraction: float = 0.2,
        max_joints: int = MAX_JOINTS,
        shuffle_buffer: int = 64,
        unseen_creatures: int = 0,
    ):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, not {split!r}")
        self.files = sorted(Path(f) for f in files)
        self.split, self.val_fraction, self.max_joints = split, val_fraction, max_joints
        self.shuffle_buffer, self.unseen_creatures = shuffle_buffer, unseen_creatures
        self._index: list[tuple[str, str]] | None = None  # (id, category) of every successful row
        self._unseen: set[str] | None = None

    def _catalogue(self) -> list[tuple[str, str]]:
        if self._index is None:
            self._index = [(r.id, r.category) for f in self.files for r in _records(f, self.max_joints)]
            self._unseen = unseen_categories({c for _, c in self._index}, self.unseen_creatures)
        return self._index

    @property
    def unseen(self) -> set[str]:
        """The categories held out whole."""
        self._catalogue()
        return set(self._unseen or ())

    def split_of(self, seq_id: str, category: str) -> str:
        """'unseen', 'val' or 'train' for one row."""
        if category in self.unseen:
            return "unseen"
        return split_of(seq_id, self.val_fraction)

    def _keep(self, rec: SeqRecord) -> bool:
        return self.split == "all" or self.split_of(rec.id, rec.category) == self.split

    def ids(self) -> list[str]:
        """The split's sequence ids, in file order."""
        return [i for i, c in self._catalogue() if self.split == "all" or self.split_of(i, c) == self.split]

    def __len__(self) -> int:
        return len(self.ids())

    def _read(self, path: Path) -> Iterator[SeqRecord]:
        for rec in _records(path, self.max_joints):
            if self._keep(rec):
                yield rec

    def sequences(self, seed: int | None = None, epoch: int = 0) -> Iterator[SeqRecord]:
        """Every sequence of the split once: file order without ``seed``, else shuffled by (seed, epoch)."""
        if seed is None:
            for path in self.files:
                yield from self._read(path)
            return
        rng = np.random.default_rng([int(seed), int(epoch), 17])
        buffer: list[SeqRecord] = []
        for i in rng.permutation(len(self.files)):
            for rec in self._read(self.files[i]):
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


@dataclass
class Splits:
    """The training stream and the two evaluation streams (seen-creature sequences, unseen creatures)."""

    train: ShardStream
    val: ShardStream
    unseen: ShardStream

    def evaluation(self) -> dict[str, ShardStream]:
        """Evaluation streams by report name, non-empty ones only: ``val`` (seen) and ``unseen``."""
        return {name: s for name, s in (("val", self.val), ("unseen", self.unseen)) if len(s) > 0}


def split_streams(
    files: list[Path], val_fraction: float, unseen_creatures: int = 0, need_validation: bool = False
) -> Splits:
    """The training, validation and unseen-creature streams.

    An empty training split, or an empty validation split while ``val_fraction > 0`` (or
    ``need_validation``), is an :class:`InputError` naming the shards: figures "on held-out
    sequences" over no sequence would be zeros that look like results.
    """
    kw = {"val_fraction": val_fraction, "unseen_creatures": unseen_creatures}
    splits = Splits(*(ShardStream(files, s, **kw) for s in ("train", "val", "unseen")))
    total = len(ShardStream(files, "all", **kw))
    for name, stream in (("training", splits.train), ("validation", splits.val)):
        if len(stream) == 0 and (name == "training" or val_fraction > 0 or need_validation):
            where = files[0].parent if files else "the shards"
            raise InputError(
                where,
                f"no successful sequence falls in the {name} split ({total} in all, val_fraction {val_fraction}, "
                f"{unseen_creatures} creatures held out): add sequences or change val_fraction",
            )
    return splits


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
    starts: list[int] = field(default_factory=list)  # each window's first frame in its sequence

    def to(self, device: torch.device) -> Batch:
        """The batch with its tensors on ``device``."""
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
            self.starts,
        )

    def select(self, rows: list[int]) -> Batch:
        """The sub-batch of ``rows`` (in that order), trimmed."""
        index = torch.as_tensor(rows, dtype=torch.long, device=self.poses.device)
        picked = {}
        for f in fields(self):
            value = getattr(self, f.name)
            picked[f.name] = (
                value[index] if isinstance(value, torch.Tensor) else [value[i] for i in rows] if value else []
            )
        return Batch(**picked).trimmed()


def collate(
    records: list[SeqRecord],
    max_joints: int = MAX_JOINTS,
    crop: int | None = None,
    rng: np.random.Generator | None = None,
    from_start: float = 0.0,
) -> Batch:
    """Pad ``records`` to (B, T, max_joints); with ``crop`` take a window of at most ``crop`` frames
    (random start from ``rng``, else the first frames; a share ``from_start`` of the windows starts
    at the clip's first frame, where generation starts)."""
    windows, starts = [], []
    for r in records:
        start = 0
        if crop is not None and r.frames > crop and rng is not None:
            start = int(rng.integers(0, r.frames - crop + 1))
            if from_start > 0 and rng.random() < from_start:
                start = 0
        stop = start + (crop if crop is not None else r.frames)
        starts.append(start)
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
    return Batch(
        torch.from_numpy(poses),
        torch.from_numpy(positions),
        torch.from_numpy(joint_mask),
        torch.from_numpy(time_mask),
        torch.from_numpy(parents),
        torch.from_numpy(depth),
        [r.prompt for r in records],
        [r.id for r in records],
        list(records),
        starts,
    )


def batch_stream(
    stream: ShardStream,
    batch_size: int,
    seed: int,
    start_step: int = 0,
    crop: int | None = None,
    from_start: float = 0.0,
) -> Iterator[tuple[int, Batch]]:
    """Endless (step, batch) pairs over epochs, step numbers from ``start_step + 1``.

    Batch ``s`` depends only on ``(seed, s)``: resuming replays the row order without collating
    the skipped batches (so a resumed run sees exactly the batches an uninterrupted one would).
    """
    if len(stream) == 0:
        raise ValueError(f"no {stream.split} sequences with success == True in {len(stream.files)} shard files")

    def batch(step: int, records: list[SeqRecord]) -> Batch:
        return collate(records, stream.max_joints, crop, np.random.default_rng([int(seed), step, 23]), from_start)

    step, epoch = 0, 0
    while True:
        pending: list[SeqRecord] = []
        for rec in stream.sequences(seed=seed, epoch=epoch):
            pending.append(rec)
            if len(pending) == batch_size:
                step += 1
                if step > start_step:
                    yield step, batch(step, pending)
                pending = []
        if pending:  # the epoch's last, smaller batch
            step += 1
            if step > start_step:
                yield step, batch(step, pending)
        epoch += 1


@dataclass
class PoseStats:
    """Pose statistics of the training split (float64 sums over valid entries).

    mean, std : (6,) per channel of the raw poses (the units every pose error is reported in)
    change_std : (2, 6) per channel of ``P_t - P_{t-1}``, of the root and of the other joints (the AE's scale)
    step_std : (2,) of the root's horizontal step per frame
    slot_mean : (max_joints, 6) mean pose per joint slot (the "mean pose" baseline)
    """

    mean: np.ndarray
    std: np.ndarray
    change_std: np.ndarray
    step_std: np.ndarray
    slot_mean: np.ndarray
    frames: int

    def to_state(self) -> dict:
        """Tensors for a checkpoint."""
        state = {k: torch.from_numpy(np.asarray(getattr(self, k), np.float32)) for k in self._arrays}
        return {**state, "frames": int(self.frames)}

    _arrays = ("mean", "std", "change_std", "step_std", "slot_mean")

    @staticmethod
    def from_state(state: dict) -> PoseStats:
        """Inverse of :meth:`to_state`."""
        return PoseStats(*(state[k].numpy() for k in PoseStats._arrays), int(state["frames"]))


def compute_pose_stats(
    stream: ShardStream, leak: float = 1.0, min_std: float = 1e-3, heading: bool = False
) -> PoseStats:
    """One streaming pass over the stream's sequences (float64 sums).

    Changes are frame-to-frame (``P_t - P_{t-1}``; with ``leak`` < 1 the innovations of
    :func:`~skelgen4d.models.skeleton_ae.frame_changes`, anchored at each sequence's first frame), with
    the root's horizontal channels excluded (they travel as steps).
    """
    s1, s2, n = np.zeros(6), np.zeros(6), 0
    c2, cn = np.zeros((2, 6)), np.zeros((2, 6))
    d2, dn = np.zeros(2), 0
    slot_sum, slot_n = np.zeros((stream.max_joints, 6)), np.zeros(stream.max_joints)
    frames = 0
    for rec in stream.sequences():
        p = rec.poses.astype(np.float64)
        s1 += p.sum((0, 1))
        s2 += (p * p).sum((0, 1))
        n += p.shape[0] * p.shape[1]
        change = p[1:] - leaked(torch.from_numpy(p[:-1]), torch.from_numpy(p[0]), leak).numpy()  # (T-1, J, 6)
        c2[0] += (change[:, 0] ** 2).sum(0)
        cn[0] += change.shape[0]
        c2[1] += (change[:, 1:] ** 2).sum((0, 1))
        cn[1] += change.shape[0] * (change.shape[1] - 1)
        step = root_displacements(torch.from_numpy(p), heading)[1:].numpy()  # (T-1, 2)
        d2 += (step * step).sum(0)
        dn += step.shape[0]
        slot_sum[: rec.joints] += p.sum(0)
        slot_n[: rec.joints] += p.shape[0]
        frames += rec.frames
    if n == 0:
        raise ValueError("no sequences to compute pose statistics from")
    mean = s1 / n
    std = np.maximum(np.sqrt(np.maximum(s2 / n - mean**2, 0)), min_std)
    change_std = np.maximum(np.sqrt(c2 / np.maximum(cn, 1)), min_std)
    step_std = np.maximum(np.sqrt(d2 / max(dn, 1)), min_std)
    slot_mean = np.where(slot_n[:, None] > 0, slot_sum / np.maximum(slot_n, 1)[:, None], mean)
    return PoseStats(mean, std, change_std, step_std, slot_mean, frames)
