"""The token codec and the transformer at initialisation: generation starts at P_1, a copied token
is constant velocity, the leak's innovations, the residual head, the copy gate, the policy noise,
the prompt's share of the teacher-forced predictions."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from skelgen4d.models.motion_transformer import MotionTransformer
from skelgen4d.models.skeleton_ae import SkeletonAE, frame_changes
from skelgen4d.models.text_encoders import (
    HashingTextEncoder,
    make_text_encoder,
)
from skelgen4d.tasks import training
from skelgen4d.tasks.training.transformer import NOISE_SCALE_FLOOR


def test_generated_motion_starts_at_p1_and_a_zero_change_decodes_to_no_change(shards: Path, tiny) -> None:
    """The change representation: frame 1 is P_1 exactly; true tokens decoded under teacher forcing
    give back the frames up to the AE's error; the root's steps are carried exactly."""
    from skelgen4d.tasks.training.ae import identity_codec

    files = training.shard_files(shards)
    stream = training.ShardStream(files, "train")
    ae = SkeletonAE(tiny.ae).eval()
    codec = identity_codec(ae, training.compute_pose_stats(stream), torch.device("cpu"))
    batch = training.collate(list(stream.sequences())[:2]).trimmed()
    tokens, code, _, anchor = codec.batch_tokens(batch)
    rolled = codec.decode(tokens, code, batch.joint_mask, anchor)
    assert torch.allclose(rolled[:, 0], anchor, atol=1e-5)  # the anchor frame is the anchor
    root = batch.poses[:, :, 0][..., [3, 5]]
    valid = batch.time_mask
    torch.testing.assert_close(rolled[:, :, 0][..., [3, 5]][valid], root[valid], atol=1e-5, rtol=0)


def test_companded_steps_invert_keep_their_direction_and_shrink_errors_at_rest() -> None:
    """steps_to_units: power 1 is the identity; otherwise units_to_steps inverts it, the direction is
    kept, the length is |u|^power, and at power 0.5 a token error e at rest is a step of length e^2."""
    from skelgen4d.tasks.training.codec import steps_to_units, units_to_steps

    torch.manual_seed(0)
    u = torch.randn(500, 2, dtype=torch.float64) * torch.logspace(-5, 1, 500, dtype=torch.float64)[:, None]
    assert torch.equal(steps_to_units(u, 1.0), u) and torch.equal(units_to_steps(u, 1.0), u)
    t = steps_to_units(u, 0.5)
    torch.testing.assert_close(units_to_steps(t, 0.5), u, atol=1e-12, rtol=1e-9)
    cos = (t * u).sum(-1) / (t.norm(dim=-1) * u.norm(dim=-1))
    torch.testing.assert_close(cos, torch.ones_like(cos))
    torch.testing.assert_close(t.norm(dim=-1), u.norm(dim=-1).sqrt())
    error = torch.tensor([[0.03, -0.04]], dtype=torch.float64)  # length 0.05
    torch.testing.assert_close(units_to_steps(error, 0.5).norm(dim=-1), torch.tensor([0.0025], dtype=torch.float64))
    assert torch.equal(steps_to_units(torch.zeros(1, 2), 0.5), torch.zeros(1, 2))


def test_companded_step_tokens_carry_the_roots_path_exactly(random_codec) -> None:
    """With companded steps, the true tokens decoded from the anchor still put the root where the data has it."""
    codec, batch = random_codec(step_power=0.5)
    tokens, code, _, anchor = codec.batch_tokens(batch)
    rolled = codec.decode(tokens, code, batch.joint_mask, anchor)
    valid = batch.time_mask
    root = batch.poses[:, :, 0][..., [3, 5]]
    torch.testing.assert_close(rolled[:, :, 0][..., [3, 5]][valid], root[valid], atol=1e-5, rtol=0)
    linear, _ = random_codec()
    assert (linear.batch_tokens(batch)[0][..., -2:] - tokens[..., -2:]).abs().max() > 1e-2  # the map acts


def _leak_twin(leak: float, joints: int) -> torch.Tensor:
    """(J, 6) per-channel leak: ``leak`` on the non-root joints' rotations, 1 elsewhere."""
    lam = torch.ones(joints, 6, dtype=torch.float64)
    lam[1:, :3] = leak
    return lam


@pytest.mark.parametrize("step_power", [1.0, 0.5])
def test_a_copied_token_decodes_to_constant_velocity_exactly(random_codec, step_power: float) -> None:
    """Relative decoding: predicting the previous token is constant velocity, teacher-forced and in a
    rollout; only a difference of tokens passes through the decoder. Companded steps too: a copied
    token repeats its step."""
    codec, batch = random_codec(step_power=step_power)
    tokens, code, _, _ = codec.batch_tokens(batch)
    P = batch.poses.double()
    copied = torch.cat([tokens[:, :1], tokens[:, :-1]], dim=1)  # z^_t = z_{t-1}
    nxt = codec.decode_next(copied, tokens, batch.poses, code, batch.joint_mask).double()
    valid = batch.joint_mask[:, None, :, None].expand_as(P)
    const_velocity = 2 * P[:, 1:-1] - P[:, :-2]
    torch.testing.assert_close(nxt[:, 2:][valid[:, 2:]], const_velocity[valid[:, 2:]], atol=1e-5, rtol=0)
    torch.testing.assert_close(nxt[:, 1][valid[:, 1]], P[:, 0][valid[:, 1]], atol=1e-5, rtol=0)  # D_1 = 0

    # A rollout that repeats the last context token goes on at that token's decoded velocity.
    c = 3
    repeated = torch.cat([tokens[:, :c], tokens[:, c - 1 : c].expand(-1, 10, -1)], dim=1)
    rolled = codec.decode_rollout(repeated, code, batch.joint_mask, batch.poses[:, :c]).double()
    torch.testing.assert_close(rolled[:, :c], P[:, :c])
    velocity = codec.decode(tokens[:, c - 1 : c], code, batch.joint_mask, batch.poses[:, c - 1]).double()
    velocity = velocity[:, 0] - P[:, c - 1]  # dec(z_c) - dec(enc(0)), the root's step exact
    k = torch.arange(1, 11, dtype=torch.float64).view(1, -1, 1, 1)
    v = valid[:, :10]
    expected = P[:, c - 1 : c] + k * velocity[:, None]
    torch.testing.assert_close(rolled[:, c:][v], expected[v], atol=1e-4, rtol=0)

    # Any other token moves the frame away from constant velocity.
    other = codec.decode_next(copied + torch.randn_like(copied), tokens, batch.poses, code, batch.joint_mask)
    assert (other[:, 2:].double() - nxt[:, 2:])[valid[:, 2:]].abs().max() > 1e-2


def test_with_a_leak_a_copied_token_repeats_the_innovation_and_a_rollout_fades_toward_the_anchor(random_codec) -> None:
    """Leak 0.9: predicting the previous token is the leaked prediction plus the previous innovation,
    teacher-forced; a rollout repeating a token follows the twin's recursion from the last context
    frame, so the joints' rotations stay bounded instead of growing linearly."""
    leak = 0.9
    codec, batch = random_codec(leak)
    tokens, code, _, _ = codec.batch_tokens(batch)
    P = batch.poses.double()
    J = P.shape[2]
    lam = _leak_twin(leak, J)
    valid = batch.joint_mask[:, None, :, None].expand_as(P)
    D = frame_changes(P, leak)
    copied = torch.cat([tokens[:, :1], tokens[:, :-1]], dim=1)
    nxt = codec.decode_next(copied, tokens, batch.poses, code, batch.joint_mask).double()
    expected = P[:, :1] + lam * (P[:, 1:-1] - P[:, :1]) + D[:, 1:-1]
    expected[:, :, 0, [3, 5]] = (2 * P[:, 1:-1] - P[:, :-2])[:, :, 0][..., [3, 5]]  # steps: constant velocity
    torch.testing.assert_close(nxt[:, 2:][valid[:, 2:]], expected[valid[:, 2:]], atol=1e-5, rtol=0)

    c, steps = 3, 40
    repeated = torch.cat([tokens[:, :c], tokens[:, c - 1 : c].expand(-1, steps, -1)], dim=1)
    rolled = codec.decode_rollout(repeated, code, batch.joint_mask, batch.poses[:, :c]).double()
    velocity = codec.decode(tokens[:, c - 1 : c], code, batch.joint_mask, batch.poses[:, c - 1]).double()
    change = velocity[:, 0] - P[:, c - 1]  # dec(z_c) - dec(enc(0)): no leak on the anchor itself
    pose, twin = P[:, c - 1], []
    for _ in range(steps):
        pose = P[:, 0] + lam * (pose - P[:, 0]) + change
        twin.append(pose)
    v = batch.joint_mask[:, None, :, None].expand(-1, steps, -1, 6)
    torch.testing.assert_close(rolled[:, c:][v], torch.stack(twin, 1)[v], atol=1e-4, rtol=0)
    rotations = (rolled[:, -1, 1:, :3] - P[:, 0, 1:, :3]).abs().max()
    assert rotations <= (P[:, c - 1, 1:, :3] - P[:, 0, 1:, :3]).abs().max() + change[:, 1:, :3].abs().max() / (1 - leak)


def test_heading_frame_steps_turn_with_the_decoded_root(random_codec) -> None:
    """Root steps in the heading frame: teacher-forced, a copied token repeats the last step turned by
    how far the true root has turned since; a rollout integrates each step turned by the heading of
    the decoded frame it starts from; the rotations are those of world-frame steps."""
    from skelgen4d.models.skeleton_ae import heading_change, root_displacements, turn_planar

    codec, batch = random_codec(0.9, heading=True)
    plain, _ = random_codec(0.9)
    T = batch.poses.shape[1]
    batch.poses[:, :, 0, 1] += 0.05 * torch.arange(T, dtype=batch.poses.dtype)  # the root turns about +Y
    batch.poses[:, :, 0, 3] += 0.02 * torch.arange(T, dtype=batch.poses.dtype)  # while it travels along x
    tokens, code, _, _ = codec.batch_tokens(batch)
    P = batch.poses.double()
    copied = torch.cat([tokens[:, :1], tokens[:, :-1]], dim=1)
    nxt = codec.decode_next(copied, tokens, batch.poses, code, batch.joint_mask).double()
    turned = heading_change(P[:, :, 0, :3], P[:, 0, 0, :3])  # (B, T)
    step = root_displacements(P, heading=True)  # (B, T, 2)
    expected = P[:, 1:-1, 0][..., [3, 5]] + turn_planar(step[:, 1:-1], turned[:, 1:-1])
    torch.testing.assert_close(nxt[:, 2:, 0][..., [3, 5]], expected, atol=1e-5, rtol=0)
    assert (step[:, 2:] - (P[:, 2:, 0] - P[:, 1:-1, 0])[..., [3, 5]]).abs().max() > 1e-4  # the root does turn
    plain_tokens, plain_code, _, _ = plain.batch_tokens(batch)
    plain_nxt = plain.decode_next(torch.cat([plain_tokens[:, :1], plain_tokens[:, :-1]], 1), plain_tokens, batch.poses,
                                  plain_code, batch.joint_mask).double()  # fmt: skip
    valid = batch.joint_mask[:, None, :, None].expand_as(P)[:, 2:]
    rotations = torch.zeros_like(valid)
    rotations[..., :3] = True
    torch.testing.assert_close(nxt[:, 2:][valid & rotations], plain_nxt[:, 2:][valid & rotations], atol=1e-5, rtol=0)

    c = 3
    rolled = codec.decode_rollout(tokens, code, batch.joint_mask, batch.poses[:, :c]).double()
    steps = (tokens[:, c:] * codec.token_std + codec.token_mean)[..., -2:].double() * codec.step_std.double()
    start = torch.cat([P[:, c - 1 : c, 0, :3], rolled[:, c:-1, 0, :3]], dim=1)
    world = turn_planar(steps, heading_change(start, P[:, 0, 0, :3]))
    expected = P[:, c - 1 : c, 0][..., [3, 5]] + torch.cumsum(world, dim=1)
    torch.testing.assert_close(rolled[:, c:, 0][..., [3, 5]], expected, atol=1e-5, rtol=0)


def test_an_untrained_residual_transformer_is_constant_velocity(shards: Path, tiny, random_codec) -> None:
    """The residual head (the ablation) starts at zero: next-frame errors equal constant velocity's."""
    codec, _ = random_codec()
    tf = MotionTransformer(replace(tiny.tf, latent_dim=codec.token_dim, text_dim=64, residual=True)).eval()
    stream = training.ShardStream(training.shard_files(shards), "val")
    ev = training.evaluate_transformer(tf, codec, stream, HashingTextEncoder(dim=64), rollout_frames=24)
    assert ev["sequences"] > 0
    assert ev["next_frame_pose_error"] == pytest.approx(ev["next_frame_const_velocity_pose_error"], rel=1e-4)


def test_the_copy_gate_starts_at_each_token_dimensions_autocorrelation(shards: Path, tiny, random_codec) -> None:
    """The gate starts at the least-squares AR(1) coefficient of each token dimension: an untrained
    model then predicts ``a_d z_t-1,d``, whose token error is the AR(1) residual, below both the
    mean token's (gate closed) and the last token's (gate fully open)."""
    codec, _ = random_codec()
    train = training.ShardStream(training.shard_files(shards), "train")
    a = training.token_autocorrelation(codec, train)
    assert a.shape == (codec.token_dim,) and torch.all(a.abs() <= 1)
    errors = {}
    for name, gate in (("ar1", a), ("closed", torch.zeros_like(a)), ("open", torch.ones_like(a))):
        se = n = 0.0
        for recs in train.batches(8):
            batch = training.collate(recs, train.max_joints).trimmed()
            z = codec.batch_tokens(batch)[0]
            both = (batch.time_mask[:, 1:] & batch.time_mask[:, :-1]).unsqueeze(-1)
            se += float(((z[:, 1:] - gate * z[:, :-1]).pow(2) * both).sum())
            n += float(both.sum())
        errors[name] = se / n
    assert errors["ar1"] < errors["closed"] and errors["ar1"] < errors["open"], errors
    tf = MotionTransformer(replace(tiny.tf, latent_dim=codec.token_dim, text_dim=64))
    assert tf.copy is not None and torch.all(tf.copy == 0)


def test_the_policy_noise_is_each_token_dimensions_own_residual(shards: Path, tiny, random_codec) -> None:
    """``policy_noise``: sigma is the shared std's MLE (the RMS residual over all dimensions) and
    ``noise_scale`` each dimension's RMS residual over it (a reference twin: the residuals summed
    frame by frame); a rollout's samples then spread by ``sigma * noise_scale`` per dimension."""
    codec, _ = random_codec()
    train = training.ShardStream(training.shard_files(shards), "train")
    encoder = make_text_encoder("hash")
    torch.manual_seed(0)
    tf = MotionTransformer(replace(tiny.tf, latent_dim=codec.token_dim, text_dim=encoder.dim)).eval()
    torch.nn.init.normal_(tf.head.weight, std=0.3)
    sigma, scale = training.policy_noise(tf, codec, train, encoder)
    se, n = torch.zeros(codec.token_dim, dtype=torch.float64), 0
    for rec in train.sequences():
        batch = training.collate([rec.head(tf.config.block_size)]).trimmed()
        z = codec.batch_tokens(batch)[0][0]  # (T, K)
        z_hat = tf(encoder.encode([rec.prompt]), z[None])[0].detach()
        for t in range(1, int(batch.time_mask.sum())):
            se += (z_hat[t] - z[t]).double().pow(2)
            n += 1
    per_dim = (se / n).sqrt()
    assert sigma == pytest.approx(float(per_dim.pow(2).mean().sqrt()), rel=1e-5)
    expected = (per_dim / sigma).clamp(min=NOISE_SCALE_FLOOR).float()
    torch.testing.assert_close(scale, expected, rtol=1e-4, atol=1e-6)
    assert float(scale.max() / scale.min()) > 1.5  # the dimensions do differ: one std would not fit them
    tf.noise_scale.copy_(scale)
    text = encoder.encode(["a dog walks"]).expand(4000, -1)
    z, means = tf.rollout(
        text, torch.zeros(4000, 1, codec.token_dim), 1, sigma=0.5, generator=torch.Generator().manual_seed(0)
    )
    spread = (z[:, 1] - means[:, 0]).std(0)
    torch.testing.assert_close(spread, 0.5 * scale, rtol=0.08, atol=1e-4)


def test_with_a_spread_head_the_policy_noise_is_measured_against_each_steps_spread(
    shards: Path, tiny, random_codec
) -> None:
    """A spread head that predicts twice the pooled std everywhere halves sigma and leaves each
    dimension's share as it was: sigma * noise_scale * spread is the residuals' std either way."""
    codec, _ = random_codec()
    train = training.ShardStream(training.shard_files(shards), "train")
    encoder = make_text_encoder("hash")
    torch.manual_seed(0)
    cfg = replace(tiny.tf, latent_dim=codec.token_dim, text_dim=encoder.dim)
    plain = MotionTransformer(replace(cfg, learned_spread=False)).eval()
    torch.nn.init.normal_(plain.head.weight, std=0.3)
    wide = MotionTransformer(replace(cfg, learned_spread=True)).eval()
    wide.load_state_dict(plain.state_dict(), strict=False)
    torch.nn.init.constant_(wide.spread_head.bias, math.log(2.0))
    sigma, scale = training.policy_noise(plain, codec, train, encoder)
    sigma_wide, scale_wide = training.policy_noise(wide, codec, train, encoder)
    assert sigma_wide == pytest.approx(sigma / 2, rel=1e-5)
    torch.testing.assert_close(scale_wide, scale)


def test_prompt_reliance_is_zero_for_a_model_that_ignores_the_prompt(shards: Path, tiny, random_codec) -> None:
    """``prompt_reliance``: reading each sequence with another prompt of its creature changes nothing
    for a model whose prompt path is zero (0 exactly), and raises the error of one that reads it;
    creatures with one prompt are skipped, and so is a stream where no creature has two."""
    codec, _ = random_codec()
    train = training.ShardStream(training.shard_files(shards), "train")
    encoder = make_text_encoder("hash")
    prompts: dict[str, set[str]] = {}
    for rec in train.sequences():
        prompts.setdefault(rec.category, set()).add(rec.prompt)
    assert any(len(v) >= 2 for v in prompts.values())
    torch.manual_seed(0)
    tf = MotionTransformer(replace(tiny.tf, latent_dim=codec.token_dim, text_dim=encoder.dim)).eval()
    torch.nn.init.normal_(tf.head.weight, std=0.3)
    torch.nn.init.zeros_(tf.psi.weight)
    deaf = training.prompt_reliance(tf, codec, train, encoder, prompts)
    assert deaf == {"prompt_reliance": 0.0, "prompt_reliance_early": 0.0}
    torch.nn.init.normal_(tf.psi.weight, std=2.0)
    heard = training.prompt_reliance(tf, codec, train, encoder, prompts)
    assert heard["prompt_reliance"] != 0.0 and heard["prompt_reliance_early"] != 0.0
    assert (
        training.prompt_reliance(tf, codec, train, encoder, {k: set(sorted(v)[:1]) for k, v in prompts.items()}) == {}
    )
