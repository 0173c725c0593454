"""Stage-2 data: the shard loader and its splits, batch streams, window crops, the window-token
cache, padding masks, and creatures held out whole."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from skelgen4d.models.motion_transformer import MotionTransformer
from skelgen4d.models.skeleton_ae import SkeletonAE, masked_pose_mse
from skelgen4d.tasks import training


def test_loader_filters_splits_and_pads(shards: Path) -> None:
    files = training.shard_files(shards)
    assert len(files) >= 4  # several fragments: streaming crosses files
    train, val, every = (training.ShardStream(files, s) for s in ("train", "val", "all"))
    train_ids, val_ids, all_ids = set(train.ids()), set(val.ids()), set(every.ids())
    assert train_ids and val_ids and not train_ids & val_ids and train_ids | val_ids == all_ids
    assert not any("failed" in i for i in all_ids)  # success == False rows never appear
    assert all(training.split_of(i, 0.2) == "val" for i in val_ids)
    # The same rows, whatever the order: shuffled epochs are permutations, and a function of (seed, epoch).
    order = [r.id for r in train.sequences(seed=3, epoch=1)]
    assert sorted(order) == sorted(train_ids) and order == [r.id for r in train.sequences(seed=3, epoch=1)]
    assert order != [r.id for r in train.sequences(seed=3, epoch=2)]

    recs = list(every.sequences())[:3]
    batch = training.collate(recs)
    B, Tmax = 3, max(r.frames for r in recs)
    assert batch.poses.shape == (B, Tmax, 96, 6) and batch.positions.shape == (B, Tmax, 96, 3)
    for b, r in enumerate(recs):
        assert batch.joint_mask[b].sum() == r.joints and batch.time_mask[b].sum() == r.frames
        assert torch.all(batch.poses[b, r.frames :] == 0) and torch.all(batch.poses[b, :, r.joints :] == 0)
        assert torch.all(batch.parents[b, r.joints :] == -1)
    assert batch.trimmed().poses.shape[2] == max(r.joints for r in recs)

    stats = training.compute_pose_stats(train)
    assert stats.mean.shape == (6,) and np.all(stats.std > 0) and stats.slot_mean.shape == (96, 6)

    fingerprint = training.shards_fingerprint(files)
    assert fingerprint == training.shards_fingerprint(list(reversed(files)))
    os.utime(files[0], ns=(time.time_ns(), time.time_ns() + 10**9))
    assert training.shards_fingerprint(files) != fingerprint


def test_batch_stream_resume_replays_the_same_batches(shards: Path) -> None:
    stream = training.ShardStream(training.shard_files(shards), "train")
    full = [(s, b.ids, b.poses) for _, (s, b) in zip(range(9), training.batch_stream(stream, 5, seed=1, crop=12))]
    resumed = [
        (s, b.ids, b.poses)
        for _, (s, b) in zip(range(5), training.batch_stream(stream, 5, seed=1, start_step=4, crop=12))
    ]
    assert [s for s, _, _ in full] == list(range(1, 10)) and [s for s, _, _ in resumed] == list(range(5, 10))
    for (_, ids, poses), (_, ids2, poses2) in zip(full[4:], resumed):
        assert ids == ids2 and torch.equal(poses, poses2)  # same rows, same random crops
    assert len({tuple(ids) for _, ids, _ in full}) > 1


def test_a_share_of_training_windows_starts_at_the_clip_start(shards: Path) -> None:
    """``from_start``: that share of cropped windows starts at frame 1 (where generation starts), the
    rest anywhere; 0 keeps random starts only."""
    recs = [r for r in training.ShardStream(training.shard_files(shards), "all").sequences() if r.frames > 12]
    assert recs

    def first_frame_share(from_start: float) -> float:
        hits = total = 0
        for seed in range(40):
            batch = training.collate(recs, crop=12, rng=np.random.default_rng(seed), from_start=from_start)
            for b, r in enumerate(recs):
                hits += bool(np.array_equal(batch.poses[b, :12, : r.joints].numpy(), r.poses[:12]))
                total += 1
        return hits / total

    assert first_frame_share(1.0) == 1.0
    low, half = first_frame_share(0.0), first_frame_share(0.5)
    assert low < 0.3 and 0.4 < half - low < 0.6, (low, half)


def test_cached_window_tokens_equal_freshly_encoded_ones(shards: Path, random_codec) -> None:
    """The trainer's window cache serves a window drawn again from memory: tokens and joint codes
    equal the encoder's on every valid frame and joint, windows of one batch mixing hits and misses;
    a cache too small for one window stores nothing and still answers."""
    from skelgen4d.tasks.training.codec import WindowTokenCache

    codec, _ = random_codec(leak=0.9)
    recs = [r for r in training.ShardStream(training.shard_files(shards), "all").sequences() if r.frames > 12]
    cache, too_small = WindowTokenCache(codec), WindowTokenCache(codec, max_bytes=16)
    for seed in (0, 1, 0, 2):  # seed 0 again: every window a hit
        batch = training.collate(recs, crop=12, rng=np.random.default_rng(seed), from_start=0.5).trimmed()
        fresh_z, fresh_code, _, _ = codec.batch_tokens(batch)
        for served in (cache.tokens(batch), too_small.tokens(batch)):
            z, code = served
            torch.testing.assert_close(z[batch.time_mask], fresh_z[batch.time_mask], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(code[batch.joint_mask], fresh_code[batch.joint_mask], atol=1e-5, rtol=1e-5)
    assert cache.hits >= len(recs) and cache.misses < 4 * len(recs)
    assert too_small.hits == 0 and too_small.bytes == 0
    with pytest.raises(ValueError, match="where its windows start"):
        cache.tokens(replace(batch, starts=[]))


# ---------------------------------------------------------------------------------------------
# Masks


def test_padded_joints_and_frames_never_change_outputs(shards: Path, tiny) -> None:
    torch.manual_seed(0)
    recs = list(training.ShardStream(training.shard_files(shards), "all").sequences())[:3]
    batch = training.collate(recs)
    ae = SkeletonAE(replace(tiny.ae, latent_dim=24)).eval()
    mask = batch.joint_mask[:, None] & batch.time_mask[:, :, None]  # (B, T, J)

    def run(poses, parents, depth):
        code = ae.code(parents, depth, batch.joint_mask, poses[:, 0])[:, None]
        z = ae.encode(poses, code, mask)
        return z, ae.decode(z, code, mask)

    z0, rec0 = run(batch.poses, batch.parents, batch.depth)
    pad = ~batch.joint_mask  # (B, J)
    noisy = torch.where(pad[:, None, :, None], torch.randn_like(batch.poses) * 100, batch.poses)
    noisy = torch.where(
        pad[:, None, :, None] & (torch.rand_like(batch.poses) < 0.01), torch.full_like(batch.poses, float("nan")), noisy
    )
    parents = torch.where(pad, torch.randint(0, 5, batch.parents.shape), batch.parents)
    depth = torch.where(pad, torch.randint(0, 9, batch.depth.shape), batch.depth)
    z1, rec1 = run(noisy, parents, depth)
    valid = batch.time_mask
    assert torch.equal(z0[valid], z1[valid])
    assert torch.equal(rec0, rec1) and torch.all(rec1[~mask] == 0)
    loss0 = masked_pose_mse(rec0, batch.poses, mask)
    assert torch.equal(loss0, masked_pose_mse(rec1, noisy, mask))

    # Trimming the padding to the batch's joint count is exact up to summation order.
    trimmed = batch.trimmed()
    J = trimmed.poses.shape[2]
    code_t = ae.code(trimmed.parents, trimmed.depth, trimmed.joint_mask, trimmed.poses[:, 0])[:, None]
    torch.testing.assert_close(ae.encode(trimmed.poses, code_t, mask[..., :J]), z0, rtol=1e-5, atol=1e-6)

    # Time padding: causal attention keeps frames after a sequence's end out of its predictions.
    tf = MotionTransformer(replace(tiny.tf, latent_dim=z0.shape[-1], text_dim=8, block_size=64)).eval()
    text = torch.randn(3, 8)
    out0 = tf(text, z0)
    z_pad = torch.where(valid[..., None], z0, torch.randn_like(z0) * 50)
    out1 = tf(text, z_pad)
    for b, r in enumerate(recs):
        assert torch.equal(out0[b, : r.frames], out1[b, : r.frames])


def test_unseen_creatures_are_held_out_whole(shards: Path) -> None:
    files = training.shard_files(shards)
    splits = training.split_streams(files, 0.2, unseen_creatures=2)
    unseen = splits.unseen.unseen
    assert len(unseen) == 2
    records = {s: list(getattr(splits, s).sequences()) for s in ("train", "val", "unseen")}
    assert records["unseen"] and all(r.category in unseen for r in records["unseen"])
    assert not any(r.category in unseen for r in records["train"] + records["val"])
    assert {r.category for r in records["val"]} <= {r.category for r in records["train"]}


def test_slid_windows_start_past_the_anchor_and_fit_inside_each_crop() -> None:
    """slid_windows: a row with room gets a window starting in 1 .. valid - frames (every start
    drawn), a row without room starts at 0; take_windows is slicing, and the window's mask says
    which of its frames are real."""
    from skelgen4d.tasks.training.transformer import slid_windows, take_windows

    valid = torch.tensor([30, 12, 10, 11])
    time_mask = torch.arange(30)[None] < valid[:, None]  # (4, 30)
    gen = torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(300):
        offsets, mask = slid_windows(time_mask, 10, gen)
        assert 1 <= int(offsets[0]) <= 20 and int(offsets[1]) in (1, 2) and int(offsets[2]) == 0
        assert int(offsets[3]) == 1
        torch.testing.assert_close(mask, take_windows(time_mask, offsets, 10))
        assert bool(mask.all())  # every window fits in its crop's valid frames
        seen.add(int(offsets[0]))
    assert seen == set(range(1, 21))
    x = torch.arange(4 * 30 * 2).view(4, 30, 2)
    offsets = torch.tensor([3, 0, 25, 7])
    got = take_windows(x, offsets, 8)
    for b, o in enumerate(offsets.tolist()):
        n = min(8, 30 - o)
        assert torch.equal(got[b, :n], x[b, o : o + n])
        assert torch.equal(got[b, n:], x[b, -1:].expand(8 - n, -1))  # past the end: the last frame (masked)
