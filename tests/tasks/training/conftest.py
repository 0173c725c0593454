"""Fixtures of the stage-2 tests: zoo shards built here from the procedural zoo's true motions, and
tiny model and trainer configurations (the figures the method is judged by come from
``run_training`` with its defaults)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from skelgen4d.models.grpo import GRPOConfig
from skelgen4d.models.motion_transformer import MotionTransformerConfig
from skelgen4d.models.skeleton_ae import SkeletonAE, SkeletonAEConfig
from skelgen4d.tasks import training

TINY_AE = SkeletonAEConfig(latent_dim=16, hidden=32, enc_layers=2, dec_layers=2, pos_freqs=4, slot_dim=1)
TINY_TF = MotionTransformerConfig(block_size=32, n_layer=1, n_head=2, n_embd=32)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: small models gain nothing from more, and a busy machine loses a lot."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def small_shards(tmp_path_factory) -> Path:
    """Five creatures' true motions as shards."""
    folder = tmp_path_factory.mktemp("small_shards")
    training.write_zoo_shards(folder, seed=1, count=5, vertices=300, rows_per_file=8)
    return folder


@pytest.fixture(scope="session")
def shards(tmp_path_factory) -> Path:
    """Ten creatures' true motions as shards, two rows failed."""
    folder = tmp_path_factory.mktemp("shards")
    training.write_zoo_shards(folder, seed=0, count=10, vertices=300, rows_per_file=8, failed=2)
    return folder


def _ae_config(steps: int = 8, **kw) -> training.AETrainConfig:
    return training.AETrainConfig(
        model=TINY_AE, steps=steps, batch_size=4, frames_per_step=32, warmup=2, eval_every=10**9, ckpt_every=3,
        log_every=1, **kw,
    )  # fmt: skip


def _tf_config(steps: int = 6, **kw) -> training.TransformerTrainConfig:
    return training.TransformerTrainConfig(
        model=TINY_TF, text_encoder="hash", steps=steps, batch_size=4, crop=16, recon_frames=32, warmup=2,
        eval_every=10**9, ckpt_every=3, log_every=1, **kw,
    )  # fmt: skip


def _grpo_config(steps: int = 4, **kw) -> training.GRPOTrainConfig:
    return training.GRPOTrainConfig(
        grpo=GRPOConfig(group_size=4), steps=steps, conditions=2, horizon=8, eval_samples=2, warmup=1, ckpt_every=2,
        log_every=1, **kw,
    )  # fmt: skip


@pytest.fixture
def tiny() -> SimpleNamespace:
    """Tiny model configs (``ae``, ``tf``) and trainer configs on them (``ae_config(steps, **kw)``,
    ``tf_config``, ``grpo_config``) that run in a second or two."""
    return SimpleNamespace(ae=TINY_AE, tf=TINY_TF, ae_config=_ae_config, tf_config=_tf_config, grpo_config=_grpo_config)


@pytest.fixture
def random_codec(shards: Path):
    """``random_codec(leak=1.0, heading=False, step_power=1.0)``: a codec of an untrained tiny AE with
    random token statistics, and a batch of two sequences."""
    from skelgen4d.tasks.training.ae import identity_codec

    def make(leak: float = 1.0, heading: bool = False, step_power: float = 1.0):
        stream = training.ShardStream(training.shard_files(shards), "train")
        torch.manual_seed(0)
        ae = SkeletonAE(replace(TINY_AE, leak=leak, heading_steps=heading)).eval()
        codec = identity_codec(ae, training.compute_pose_stats(stream, leak, heading=heading), torch.device("cpu"))
        codec.token_mean = torch.randn(codec.token_dim)
        codec.token_std = torch.rand(codec.token_dim) + 0.5
        codec.step_power = step_power
        batch = training.collate([r.head(20) for r in list(stream.sequences())[:2]]).trimmed()
        return codec, batch

    return make
