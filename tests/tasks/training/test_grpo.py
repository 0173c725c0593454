"""Motion-GRPO's trainer (tasks/training/grpo.py): the policy learns its std, the checkpoint stores
it, and generation from the GRPO checkpoint samples with it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from skelgen4d.models.grpo import GRPOConfig, RewardConfig
from skelgen4d.models.motion_transformer import MotionTransformerConfig
from skelgen4d.models.skeleton_ae import SkeletonAEConfig
from skelgen4d.tasks import training
from skelgen4d.tasks.training.grpo import GaussianPolicy, transformer_from_state

quiet = lambda _msg: None  # noqa: E731


@pytest.fixture(scope="module")
def transformer_ckpt(tmp_path_factory) -> tuple[Path, Path]:
    """A tiny AE and transformer on a 5-creature zoo: (shards folder, transformer checkpoint)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("grpo")
    training.write_zoo_shards(root / "shards", seed=1, count=5, vertices=300, rows_per_file=8)
    files = training.shard_files(root / "shards")
    ae = training.train_ae(
        files,
        root / "out",
        training.AETrainConfig(
            model=SkeletonAEConfig(latent_dim=16, hidden=32, enc_layers=2, dec_layers=2, pos_freqs=4, slot_dim=1),
            steps=8,
            batch_size=4,
            frames_per_step=32,
            warmup=2,
        ),
        device="cpu",
        log=quiet,
    )
    tf = training.train_transformer(
        files,
        ae["checkpoint"],
        root / "out",
        training.TransformerTrainConfig(
            model=MotionTransformerConfig(block_size=32, n_layer=1, n_head=2, n_embd=32),
            text_encoder="hash",
            steps=6,
            batch_size=4,
            crop=16,
            recon_frames=32,
            warmup=2,
        ),
        device="cpu",
        log=quiet,
    )
    yield root / "shards", Path(tf["checkpoint"])
    torch.set_num_threads(previous)


def _grpo(learn_sigma: bool, steps: int = 6) -> training.GRPOTrainConfig:
    # Smoothness alone: sampling noise can only roughen motion, so a learned std must fall.
    return training.GRPOTrainConfig(
        grpo=GRPOConfig(group_size=4, learn_sigma=learn_sigma),
        rewards=RewardConfig(l_dyn=0.0, l_bone=0.0),
        steps=steps,
        conditions=2,
        horizon=8,
        eval_samples=4,
        warmup=1,
    )


def test_the_policy_learns_a_smaller_std_for_smoother_samples_and_generation_uses_it(transformer_ckpt, tmp_path):
    shards, tf_ckpt = transformer_ckpt
    files = training.shard_files(shards)
    learned = training.train_grpo(files, tf_ckpt, tmp_path / "learned", _grpo(True), device="cpu", log=quiet)
    m = learned["metrics"]
    reference = float(training.load_checkpoint(tf_ckpt)["sigma"])
    assert m["reference_sigma"] == pytest.approx(reference)
    assert m["policy_sigma"] < 0.9 * reference
    assert m["smooth_after"] > m["smooth_before"]  # same noise, smaller std: smoother samples

    state = training.load_checkpoint(learned["checkpoint"])
    assert state["sigma"] == pytest.approx(m["policy_sigma"]) and state["reference_sigma"] == pytest.approx(reference)
    assert "log_scale" in state["model"]
    generator = training.MotionGenerator(learned["checkpoint"], device="cpu")
    assert generator.sigma == pytest.approx(m["policy_sigma"])
    policy = GaussianPolicy(transformer_from_state(state), reference, GRPOConfig())
    policy.load_state_dict(state["model"])  # the stored policy is the whole GaussianPolicy
    torch.testing.assert_close(policy.sigma, torch.tensor(m["policy_sigma"]), rtol=1e-5, atol=0)

    fixed = training.train_grpo(files, tf_ckpt, tmp_path / "fixed", _grpo(False), device="cpu", log=quiet)
    assert fixed["metrics"]["policy_sigma"] == pytest.approx(reference)
    assert training.load_checkpoint(fixed["checkpoint"])["sigma"] == pytest.approx(reference)
