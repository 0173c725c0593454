"""The stage-2 trainers on tiny models: losses fall, optional losses log, resume equals an
uninterrupted run, bad inputs and non-finite losses are clear errors, the AE's position loss."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from skelgen4d.tasks import training

quiet = lambda _msg: None  # noqa: E731


def test_losses_go_down_on_a_tiny_overfit_set(tmp_path: Path, tiny) -> None:
    import pyarrow.parquet as pq

    from skelgen4d.data_schemas.shards import rows_to_table

    rows = [
        r for r in training.zoo_rows(seed=0, count=1, vertices=300) if r["action"] in ("walk", "wag")
    ]  # 2 dog sequences
    pq.write_table(rows_to_table(rows), tmp_path / "part-00000.parquet", compression="zstd")
    files = training.shard_files(tmp_path)
    model = replace(tiny.ae, hidden=64, latent_dim=32)
    ae = training.train_ae(
        files,
        tmp_path / "out",
        replace(
            tiny.ae_config(150),
            model=model,
            batch_size=2,
            frames_per_step=64,
            lr=5e-3,
            val_fraction=0.0,
        ),
        device="cpu",
        log=quiet,
    )
    losses = [r["loss"] for r in json.loads(Path(ae["files"]["json"]).read_text())["history"] if "loss" in r]
    assert np.mean(losses[-5:]) < 0.3 * np.mean(losses[:5])
    tf = training.train_transformer(
        files,
        ae["checkpoint"],
        tmp_path / "out",
        replace(
            tiny.tf_config(120),
            model=replace(tiny.tf, copy_gate=False),  # from the mean token: the gate starts near the optimum
            batch_size=2,
            lr=3e-3,
            val_fraction=0.0,
            own_rollout=0.0,
            input_noise=0.0,
        ),
        device="cpu",
        log=quiet,
    )
    history = json.loads(Path(tf["files"]["json"]).read_text())["history"]
    # The total includes L_recon, floored by the AE's own error; L_recon scores the change from the
    # previous frame's reconstruction, which pulls on the tokens other than L_feat does (feat 0.52 x at 120 steps).
    for key, factor in (("feat", 0.6), ("loss", 0.8)):
        values = [r[key] for r in history if key in r]
        assert np.mean(values[-5:]) < factor * np.mean(values[:5]), key
    assert Path(tf["files"]["png"]).stat().st_size > 1000 and Path(tf["files"]["csv"]).read_text().startswith("step")


def test_free_rollout_training_logs_its_losses(small_shards: Path, tmp_path: Path, tiny) -> None:
    """With ``free_rollout_frames`` the trainer also rolls out from each window's anchor on every
    ``free_rollout_every``-th step, and logs both free-rollout losses on those steps only."""
    files = training.shard_files(small_shards)
    ae = training.train_ae(files, tmp_path, tiny.ae_config(4), device="cpu", log=quiet)
    config = tiny.tf_config(4, free_rollout_frames=5, free_rollout_from_anchor=True, free_rollout_every=2)
    tf = training.train_transformer(files, ae["checkpoint"], tmp_path, config, device="cpu", log=quiet)
    history = [r for r in json.loads(Path(tf["files"]["json"]).read_text())["history"] if "loss" in r]
    logged = {r["step"]: r for r in history}
    assert all(("free_track" in logged[s]) == (s % 2 == 0) for s in logged) and len(logged) >= 4
    assert all(np.isfinite(r["amplitude"]) and r["free_track"] > 0 for r in history if "free_track" in r)
    # The root's steps (the tokens past the AE latent) copy at most step_copy_max of their last value.
    model = training.load_checkpoint(tf["checkpoint"])["config"]["model"]
    assert model["copy_rest_max"] == pytest.approx(config.step_copy_max) and config.step_copy_max < 1.0
    assert model["copy_dims"] == model["latent_dim"] - 2  # a token: the AE latent, then the two steps


def test_the_multi_step_heads_train_and_generation_loads_without_them(small_shards: Path, tmp_path: Path, tiny) -> None:
    """With ``future_offsets`` the trainer logs the future heads' loss, the checkpoint keeps the heads
    and generates; without them (the default) it logs none."""
    files = training.shard_files(small_shards)
    ae = training.train_ae(files, tmp_path, tiny.ae_config(4), device="cpu", log=quiet)
    runs = {}
    for name, offsets in (("heads", (2, 4)), ("none", ())):
        config = replace(tiny.tf_config(3), model=replace(tiny.tf, future_offsets=offsets))
        runs[name] = training.train_transformer(
            files, ae["checkpoint"], tmp_path / name, config, device="cpu", log=quiet
        )
    history = {
        k: [r for r in json.loads(Path(v["files"]["json"]).read_text())["history"] if "loss" in r]
        for k, v in runs.items()
    }
    assert all(r["future"] > 0 for r in history["heads"]) and not any("future" in r for r in history["none"])
    state = training.load_checkpoint(runs["heads"]["checkpoint"])
    assert any(k.startswith("future_heads.") for k in state["model"]) and list(
        state["config"]["model"]["future_offsets"]
    ) == [2, 4]
    rec = next(iter(training.ShardStream(files).sequences()))
    poses = training.MotionGenerator(runs["heads"]["checkpoint"], "cpu").generate(
        rec.poses[0], rec.parents, rec.prompt, 5
    )
    assert poses.shape[1] == 5 and np.isfinite(poses).all()


def test_slid_windows_and_the_spread_head_train_and_generate(small_shards: Path, tmp_path: Path, tiny) -> None:
    """With ``slid_windows`` 1 every batch is read from past its crops' anchors, with companded root
    steps and a spread head: the losses stay finite, the spread's is logged, the checkpoint carries
    the head and the steps' power, and sampled generation from it is finite and seeded."""
    files = training.shard_files(small_shards)
    ae = training.train_ae(files, tmp_path, tiny.ae_config(4), device="cpu", log=quiet)
    config = replace(tiny.tf_config(4, slid_windows=1.0, step_power=0.5), model=replace(tiny.tf, learned_spread=True))
    tf = training.train_transformer(files, ae["checkpoint"], tmp_path, config, device="cpu", log=quiet)
    history = [r for r in json.loads(Path(tf["files"]["json"]).read_text())["history"] if "loss" in r]
    assert len(history) >= 4 and all(np.isfinite(r["loss"]) and np.isfinite(r["spread"]) for r in history)
    state = training.load_checkpoint(tf["checkpoint"])
    assert state["step_power"] == 0.5 and any(k.startswith("spread_head.") for k in state["model"])
    rec = next(iter(training.ShardStream(files).sequences()))
    gen = training.MotionGenerator(tf["checkpoint"], "cpu")
    assert gen.codec.step_power == 0.5
    a, b = (gen.generate(rec.poses[0], rec.parents, rec.prompt, 40, temperature=1.0, seed=s) for s in (0, 1))
    assert np.isfinite(a).all() and not np.array_equal(a, b)


def test_an_empty_validation_split_is_a_clear_error(small_shards: Path, tmp_path: Path, tiny) -> None:
    from skelgen4d.data_schemas.errors import InputError

    files = training.shard_files(small_shards)
    with pytest.raises(InputError, match="no successful sequence falls in the validation split"):
        training.train_ae(files, tmp_path, tiny.ae_config(2, val_fraction=1e-12), device="cpu", log=quiet)
    with pytest.raises(InputError, match="training split"):
        training.train_ae(files, tmp_path, tiny.ae_config(2, val_fraction=1.0), device="cpu", log=quiet)


def _same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def _history(state: dict) -> list[dict]:
    return [{k: v for k, v in row.items()} for row in state["history"]]


def test_resume_after_a_crash_equals_an_uninterrupted_run(shards: Path, tmp_path: Path, tiny) -> None:
    files = training.shard_files(shards)
    whole, crashed = tmp_path / "whole", tmp_path / "crashed"
    a = training.train_ae(files, whole, tiny.ae_config(8), device="cpu", log=quiet)
    stopped = training.train_ae(
        files, crashed, tiny.ae_config(8), device="cpu", stop_after=5, log=quiet
    )  # last checkpoint: step 3
    assert stopped["stopped_at"] == 5 and training.load_checkpoint(crashed / "ae" / "ae.pt")["step"] == 3
    b = training.train_ae(files, crashed, tiny.ae_config(8), device="cpu", log=quiet)
    sa, sb = training.load_checkpoint(a["checkpoint"]), training.load_checkpoint(b["checkpoint"])
    _same_state(sa["model"], sb["model"])
    assert (
        _history(sa) == _history(sb)
        and a["metrics"]["val_ae_floor_pose_error"] == b["metrics"]["val_ae_floor_pose_error"]
    )
    assert sa["optimizer"]["opt"]["state"][0]["step"] == sb["optimizer"]["opt"]["state"][0]["step"]

    # The same for the transformer and GRPO (whose sampling noise must replay too), on the same AE.
    tf_a = training.train_transformer(files, a["checkpoint"], whole, tiny.tf_config(6), device="cpu", log=quiet)
    # The model's positions are the training window's: none is left at its random init for generation.
    assert training.load_checkpoint(tf_a["checkpoint"])["config"]["model"]["block_size"] == tiny.tf_config().crop
    training.train_transformer(
        files, a["checkpoint"], crashed, tiny.tf_config(6), device="cpu", stop_after=4, log=quiet
    )
    tf_b = training.train_transformer(files, a["checkpoint"], crashed, tiny.tf_config(6), device="cpu", log=quiet)
    _same_state(
        training.load_checkpoint(tf_a["checkpoint"])["model"], training.load_checkpoint(tf_b["checkpoint"])["model"]
    )
    g_a = training.train_grpo(files, tf_a["checkpoint"], whole, tiny.grpo_config(4), device="cpu", log=quiet)
    training.train_grpo(files, tf_a["checkpoint"], crashed, tiny.grpo_config(4), device="cpu", stop_after=3, log=quiet)
    g_b = training.train_grpo(files, tf_a["checkpoint"], crashed, tiny.grpo_config(4), device="cpu", log=quiet)
    ga, gb = training.load_checkpoint(g_a["checkpoint"]), training.load_checkpoint(g_b["checkpoint"])
    _same_state(ga["model"], gb["model"])
    assert _history(ga) == _history(gb)
    assert g_a["metrics"]["reward_after"] == g_b["metrics"]["reward_after"]

    # A finished stage with the same key is returned without training; the checkpoint loads weights-only.
    again = training.train_ae(files, whole, tiny.ae_config(8), device="cpu", log=quiet)
    assert again["trained"] is False and again["metrics"] == a["metrics"]

    # Generation: any length (sliding window past block_size), seeded sampling, greedy determinism.
    gen = training.MotionGenerator(g_a["checkpoint"], device="cpu")
    rec = next(training.ShardStream(files, "val").sequences())
    out = gen.generate(
        rec.poses[0], rec.parents, rec.prompt, frames=tiny.tf.block_size + 20, temperature=1.0, seed=7, samples=2
    )
    assert out.shape == (2, tiny.tf.block_size + 20, rec.joints, 6) and np.isfinite(out).all()
    assert np.array_equal(out[:, 0], np.broadcast_to(rec.poses[0], out[:, 0].shape))
    assert np.array_equal(
        out,
        gen.generate(
            rec.poses[0], rec.parents, rec.prompt, frames=tiny.tf.block_size + 20, temperature=1.0, seed=7, samples=2
        ),
    )
    assert not np.array_equal(
        out,
        gen.generate(
            rec.poses[0], rec.parents, rec.prompt, frames=tiny.tf.block_size + 20, temperature=1.0, seed=8, samples=2
        ),
    )
    greedy = gen.generate(rec.poses[0], rec.parents, rec.prompt, frames=10, samples=2)
    np.testing.assert_allclose(greedy[0], greedy[1], atol=1e-5)  # equal up to batched float summation order
    # A batch of different conditions (first pose, prompt) gives each row what it gives alone (greedy).
    other = next(
        r for r in training.ShardStream(files, "train").sequences() if r.parents.tolist() == rec.parents.tolist()
    )
    first = np.stack([rec.poses[0], other.poses[3]])
    both = gen.generate_batch(first, rec.parents, [rec.prompt, other.prompt], frames=tiny.tf.block_size + 4)
    for row, prompt in enumerate([rec.prompt, other.prompt]):
        alone = gen.generate(first[row], rec.parents, prompt, frames=tiny.tf.block_size + 4)[0]
        np.testing.assert_allclose(both[row], alone, atol=1e-4)
    assert not np.allclose(both[0], both[1], atol=1e-3)


def test_damaged_shards_and_checkpoints_are_clear_errors(tmp_path: Path, tiny) -> None:
    import pyarrow.parquet as pq

    from skelgen4d.data_schemas.errors import InputError
    from skelgen4d.data_schemas.shards import SHARD_SCHEMA

    rows = training.zoo_rows(seed=0, count=1, vertices=300)
    good = tmp_path / "shards"
    training.write_zoo_shards(good, seed=0, count=1, vertices=300)
    # A shard whose poses hold NaN (written around the row builder, as a damaged file would be).
    import pyarrow as pa

    damaged = pq.read_table(good / "part-00000.parquet").to_pylist()
    damaged[0]["poses"][0][0][0] = float("nan")
    bad = tmp_path / "bad"
    bad.mkdir()
    pq.write_table(pa.Table.from_pylist(damaged, schema=SHARD_SCHEMA), bad / "part-00000.parquet")
    with pytest.raises(InputError, match=r"part-00000\.parquet.*non-finite"):
        training.train_ae(bad, tmp_path / "out-bad", tiny.ae_config(2), device="cpu", log=quiet)
    assert not (tmp_path / "out-bad" / "ae" / "ae.pt").exists()
    assert len(rows) > 1

    # Empty and truncated checkpoints name the file.
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty\.pt: the checkpoint file is empty"):
        training.load_checkpoint(empty)
    result = training.train_ae(good, tmp_path / "out", tiny.ae_config(2, val_fraction=0.0), device="cpu", log=quiet)
    data = Path(result["checkpoint"]).read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"truncated\.pt: not a readable checkpoint"):
        training.load_checkpoint(truncated)
    with pytest.raises(InputError, match=r"truncated\.pt"):
        training.MotionGenerator(truncated, device="cpu")


def test_a_non_finite_loss_stops_training_without_a_checkpoint(small_shards: Path, tmp_path: Path, tiny) -> None:
    # A learning rate that overflows the weights within a few steps: the loss turns non-finite.
    config = replace(tiny.ae_config(30), lr=1e30, warmup=0, grad_clip=0.0, ckpt_every=1000)
    with pytest.raises(training.NonFiniteLossError, match=r"ae step \d+: the loss is (nan|inf)"):
        training.train_ae(small_shards, tmp_path, config, device="cpu", log=quiet)
    assert not (tmp_path / "ae" / "ae.pt").exists()


def test_the_ae_position_loss_is_zero_for_an_exact_change_and_one_for_none(small_shards: Path, tiny) -> None:
    """The AE's position term is the decoded change's joint-position error over the true change's
    own motion: 0 when the change is reproduced, 1 when nothing moves, and it reaches the weights."""
    from skelgen4d.tasks.training.ae import _AETrainer
    from skelgen4d.tasks.training.data import compute_pose_stats

    files = training.shard_files(small_shards)
    splits = training.split_streams(files, 0.0, 0)
    config = replace(tiny.ae_config(1), position_weight=1.0)
    trainer = _AETrainer(config, splits.train, {}, compute_pose_stats(splits.train), torch.device("cpu"))
    batch = training.collate(list(splits.train.sequences())[:3], splits.train.max_joints)
    b_idx, t_idx = torch.nonzero(batch.time_mask, as_tuple=True)
    keep = t_idx > 0
    b_idx, t_idx = b_idx[keep][:40], t_idx[keep][:40]
    anchor = batch.poses[:, 0]
    frames = trainer.codec.frames_in(batch.poses, anchor)[b_idx, t_idx]
    masks = batch.joint_mask[b_idx]
    exact = trainer._position_loss(batch, b_idx, t_idx, frames.clone(), frames, masks)
    still = trainer._position_loss(batch, b_idx, t_idx, torch.zeros_like(frames), frames, masks)
    assert float(exact) < 1e-10 and float(still) == pytest.approx(1.0, rel=1e-5)
    wrong = (frames + 0.1 * torch.randn_like(frames)).requires_grad_(True)
    trainer._position_loss(batch, b_idx, t_idx, wrong, frames, masks).backward()
    assert wrong.grad is not None and wrong.grad.abs().sum() > 0
