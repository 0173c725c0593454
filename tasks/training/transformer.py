"""Stage B: the text-conditioned autoregressive transformer on the frozen AE's tokens.

Loss ``l1 * L_feat + l2 * L_recon``: MSE to the frozen encoder's standardised tokens, plus the
masked pose error of decoded predictions. Trained for its own rollouts: the history it reads is
noised, and a share of it is replaced by the model's own predictions of those frames (scheduled
sampling in one extra pass), so that errors made in a rollout are states it has seen. The loss
backpropagates through those predictions too (``own_rollout_backprop``): each one is trained to be
a history the next step can build on, not only to be close to its own target. Optionally a step
also rolls the model out freely and scores the motion amplitude it keeps and the path it follows
(``free_rollout_frames``; README: "Free rollouts in training"). A share of the batches is read as
generation reads its window once it has slid (``slid_windows``), and a spread head learns each
step's std by the residuals' likelihood (``MotionTransformerConfig.learned_spread``).
"""

from __future__ import annotations

import contextlib
import copy
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ...data_schemas.hashing import plain
from ...models.device import resolve_device
from ...models.motion_transformer import (
    MotionTransformer,
    MotionTransformerConfig,
    free_rollout_losses,
    latent_losses,
    own_history,
)
from ...models.skeleton_ae import frame_changes, masked_pose_mse
from ...models.text_encoders import make_text_encoder, prompt_whitening, resolve_text_encoder_name
from .ae import build_ae
from .codec import MotionCodec, WindowTokenCache, positions_from_poses
from .data import (
    PoseStats,
    SeqRecord,
    ShardStream,
    batch_stream,
    collate,
    shard_files,
    shards_fingerprint,
    split_streams,
)
from .loop import STAGE_CHECKPOINTS, Log, StageRun, autocast, finished_state, look_for, run_stage, seed_all, stage_key


@dataclass
class TransformerTrainConfig:
    """Transformer training: model (token/text sizes and block_size = crop filled in), text encoder, losses,
    schedule, split."""

    model: MotionTransformerConfig = field(default_factory=MotionTransformerConfig)
    text_encoder: str = "auto"
    steps: int = 1000
    batch_size: int = 16
    # Training window (frames), also the model's block_size: every position generation reads is trained
    # (with a larger block_size, positions past the window kept their random init, and every frame
    # generated past it was predicted from them). Generation slides the window beyond it.
    crop: int = 48
    from_start: float = 0.5  # share of training windows that start at the clip's first frame, as generation does
    # Share of training batches read as generation reads its window once it has slid: crops of twice
    # ``crop`` frames, anchored at their first frame, of which the model reads ``crop`` frames from a
    # random later one with the summed tokens before them as its state (:func:`slid_windows`).
    # Without them every window the model is trained on starts at its anchor, and past frame ``crop``
    # generation reads windows unlike any it was trained on.
    slid_windows: float = 0.5
    recon_frames: int = 96  # frames per step that L_recon decodes (an unbiased subsample: decoding is the cost)
    lambda_feat: float = 1.0  # l1
    lambda_recon: float = 1.0  # l2
    lambda_future: float = 0.5  # weight of the multi-step heads' loss (model.future_offsets; none by default)
    input_noise: float = 0.1  # std of Gaussian noise on the history tokens (standardised units)
    own_rollout: float = 0.5  # share of history tokens replaced by the model's own predictions
    # Passes of that replacement (models.motion_transformer.own_history): pass k predicts from
    # pass k-1's mixed history, so its tokens carry up to k steps of the model's own compounding error.
    own_rollout_passes: int = 1
    own_rollout_backprop: bool = True  # gradients flow through the model's own history tokens (False: detached)
    # A step also rolls the model out freely (greedy, with gradients) for this many frames and scores
    # it (models.motion_transformer.free_rollout_losses): the motion amplitude it loses, its MSE.
    free_rollout_frames: int = 0
    lambda_amplitude: float = 1.0
    lambda_free_track: float = 0.0  # MSE of that free rollout to the data's latents (phase tracking)
    free_rollout_from_anchor: bool = (
        False  # from the window's first frame alone, as generation starts (else a random frame)
    )
    free_rollout_every: int = 1  # on every n-th step only (the rollout is sequential: about 0.4 s on 2 cores)
    text_dropout: float = 0.1  # share of sequences trained with a zero text embedding (classifier-free guidance)
    text_whiten: bool = True  # the model reads prompt embeddings whitened over the training prompts
    # The model also reads the running sum of the history's latents (MotionTransformerConfig.state_dims).
    state_input: bool = True
    # The most of the last token the root's steps copy (MotionTransformerConfig.copy_rest_max; 1: as the
    # latent's dimensions, 0: their head alone predicts them).
    step_copy_max: float = 0.9
    # The root's steps enter the tokens as |u|^power along their direction (codec.steps_to_units; 1: linear).
    step_power: float = 0.5
    rollout_frames: int = 120  # evaluation rollouts: up to 4 s at 30 fps
    lr: float = 2e-3
    min_lr_ratio: float = 0.05
    warmup: int = 50
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    unseen_creatures: int = 0
    eval_every: int = 250
    ckpt_every: int = 200
    log_every: int = 20


@torch.no_grad()
def token_stats(codec: MotionCodec, stream: ShardStream, batch_size: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean/std per token dimension over all training frames (float64 sums) -> (K,), (K,)."""
    s1 = s2 = None
    n = 0
    for recs in stream.batches(batch_size):
        batch = collate(recs, stream.max_joints).trimmed().to(codec.device)
        anchor = batch.poses[:, 0]
        code = codec.code(batch.parents, batch.depth, batch.joint_mask, anchor)
        mask = batch.joint_mask[:, None] & batch.time_mask[:, :, None]
        z = codec.raw_tokens(batch.poses, code, mask, anchor)[batch.time_mask].double()  # (N, K)
        s1 = z.sum(0) if s1 is None else s1 + z.sum(0)
        s2 = (z * z).sum(0) if s2 is None else s2 + (z * z).sum(0)
        n += z.shape[0]
    mean = s1 / n
    std = (s2 / n - mean**2).clamp(min=1e-8).sqrt().clamp(min=1e-3)
    return mean.float().cpu(), std.float().cpu()


@torch.no_grad()
def token_autocorrelation(codec: MotionCodec, stream: ShardStream, batch_size: int = 16) -> torch.Tensor:
    """(K,) lag-1 autocorrelation of each standardised token dimension over the training frames.

    The least-squares coefficient of ``z_t,d ~ a_d z_t-1,d``: the transformer's copy gate starts
    there (the AR(1) predictor, which decays toward the mean token in a rollout).
    """
    num = den = None
    for recs in stream.batches(batch_size):
        batch = collate(recs, stream.max_joints).trimmed().to(codec.device)
        z = codec.batch_tokens(batch)[0].double()  # (B, T, K)
        both = (batch.time_mask[:, 1:] & batch.time_mask[:, :-1]).unsqueeze(-1).double()  # consecutive frames
        prod, sq = (z[:, 1:] * z[:, :-1] * both).sum((0, 1)), (z[:, :-1].pow(2) * both).sum((0, 1))
        num, den = (prod, sq) if num is None else (num + prod, den + sq)
    if num is None:
        raise ValueError("no training frames to measure the tokens' autocorrelation on")
    return (num / den.clamp(min=1e-12)).clamp(-1.0, 1.0).float().cpu()


def _held(seq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Repeat-last and constant-velocity next-frame predictions along ``seq`` (T, ...)."""
    return torch.cat([seq[:1], seq[:-1]]), torch.cat([seq[:2], 2 * seq[1:-1] - seq[:-2]])


def _extrapolated(seq: torch.Tensor, context: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Hold frame ``context`` / extrapolate its velocity over all later frames of ``seq`` (T, ...)."""
    k = (torch.arange(seq.shape[0], device=seq.device, dtype=seq.dtype).clamp(min=context - 1) - (context - 1)).view(
        -1, *[1] * (seq.dim() - 1)
    )
    last, vel = seq[context - 1], seq[context - 1] - seq[context - 2]
    return last.expand_as(seq), last + k * vel


def take_windows(x: torch.Tensor, offsets: torch.Tensor, frames: int) -> torch.Tensor:
    """(B, T, ...) -> (B, frames, ...): row b's frames ``offsets[b] .. offsets[b] + frames - 1``
    (indices past T repeat its last frame: mask them)."""
    idx = (offsets[:, None] + torch.arange(frames, device=x.device)).clamp(max=x.shape[1] - 1)  # (B, frames)
    return x[torch.arange(x.shape[0], device=x.device)[:, None], idx]


def slid_windows(time_mask: torch.Tensor, frames: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each row's window of ``frames`` frames starts in a longer crop: uniformly in
    ``1 .. valid - frames`` (a window past the anchor that still fits), 0 where the crop has no room.

    time_mask (B, T) valid frames -> (offsets (B,) long, window time mask (B, frames)).
    """
    room = time_mask.sum(1) - frames  # (B,)
    draw = torch.rand(room.shape, generator=generator).to(room.device)
    offsets = torch.where(room > 0, 1 + (draw * room.clamp(min=1)).long().clamp(max=room.clamp(min=1) - 1), 0)
    inside = offsets[:, None] + torch.arange(frames, device=time_mask.device) < time_mask.shape[1]
    return offsets, take_windows(time_mask, offsets, frames) & inside


class SequenceCondition:
    """One sequence ready for the models: anchor (its first frame), codes, tokens, text embedding."""

    def __init__(self, rec: SeqRecord, codec: MotionCodec, text: torch.Tensor, frames: int | None = None):
        self.rec = rec if frames is None else rec.head(frames)
        batch = collate([self.rec]).trimmed().to(codec.device)
        self.tokens, self.code, self.mask, self.anchor = codec.batch_tokens(batch)  # (1, T, K), (1, J, E), ...
        self.joint_mask = batch.joint_mask
        self.poses = batch.poses[0]  # (T, J, 6) raw
        self.text = text.to(codec.device)  # (C,)


@torch.no_grad()
def evaluate_transformer(
    tf: MotionTransformer,
    codec: MotionCodec,
    stream: ShardStream,
    text_encoder,
    rollout_frames: int = 120,
    context: int = 2,
) -> dict:
    """Next-frame and rollout errors of the model and of the trivial answers on every sequence of ``stream``.

    Errors: pose MSE in per-channel normalised units (``*_pose_error``) and mean joint-position
    error after FK (``*_position_error``, unit-cube units), scored against the true raw poses.

    - next frame (teacher forcing, frames 3..T within ``block_size``): the model's prediction,
      decoded relative to the previous true frame's reconstruction (:meth:`MotionCodec.decode_next`),
      vs ``repeat_last`` P_{t-1} and ``const_velocity`` 2 P_{t-1} - P_{t-2} on the raw poses, and
      the AE's own floor (the true tokens decoded the same way);
    - rollout (from the first ``context`` true frames, greedy, up to ``rollout_frames`` frames,
      :meth:`MotionCodec.decode_rollout`): the model vs holding frame ``context`` (``repeat_last``),
      extrapolating its velocity (``const_velocity``) and the training set's mean pose (``mean_pose``).

    ``*_over_best_baseline`` divide the model's pose error by the best trivial answer's.
    """
    tf.eval()
    sums: dict[str, list[float]] = {}
    evaluated = 0
    slot = torch.as_tensor(codec.stats.slot_mean, dtype=torch.float32, device=codec.device)

    def add(name: str, pred: torch.Tensor, truth: torch.Tensor, rec: SeqRecord, t0: int) -> None:
        se = float((codec.normalised(pred[t0:]) - codec.normalised(truth[t0:])).pow(2).sum())
        x = positions_from_poses(pred[t0:], rec.parents)
        xt = torch.as_tensor(rec.positions[t0 : pred.shape[0]], device=x.device)
        acc = sums.setdefault(name, [0.0, 0.0, 0.0, 0.0])
        acc[0] += se
        acc[1] += pred[t0:].numel()
        acc[2] += float((x - xt).norm(dim=-1).sum())
        acc[3] += x.shape[0] * x.shape[1]

    for rec in stream.sequences():
        text = text_encoder.encode([rec.prompt])[0]
        horizon = min(rec.frames, rollout_frames)
        if horizon < max(context + 1, 3):
            continue
        cond = SequenceCondition(rec, codec, text, horizon)
        evaluated += 1
        T = min(horizon, tf.config.block_size)
        truth = cond.poses[:T]
        z = cond.tokens[:, :T]

        def dec(tokens: torch.Tensor, cond: SequenceCondition = cond, T: int = T) -> torch.Tensor:
            return codec.decode_next(tokens, cond.tokens[:, :T], cond.poses[None, :T], cond.code, cond.joint_mask)[0]

        add("next_frame", dec(tf(cond.text[None], z)), truth, rec, 2)
        add("next_frame_ae_floor", dec(z), truth, rec, 2)
        p_rep, p_cv = _held(truth)
        add("next_frame_repeat_last", p_rep, truth, rec, 2)
        add("next_frame_const_velocity", p_cv, truth, rec, 2)

        full = cond.poses  # (horizon, J, 6)
        zr, _ = tf.rollout(cond.text[None], cond.tokens[:, :context], horizon - context)
        rolled = codec.decode_rollout(zr, cond.code, cond.joint_mask, full[None, :context])[0]
        add("rollout", rolled, full, rec, context)
        p_hold, p_ext = _extrapolated(full, context)
        add("rollout_repeat_last", p_hold, full, rec, context)
        add("rollout_const_velocity", p_ext, full, rec, context)
        add("rollout_mean_pose", slot[: rec.joints].expand_as(full), full, rec, context)

    out: dict[str, float] = {}
    for name, (se, n, pe, pn) in sums.items():
        out[f"{name}_pose_error"] = se / max(n, 1)
        out[f"{name}_position_error"] = pe / max(pn, 1)
    for kind, baselines in (
        ("next_frame", ("repeat_last", "const_velocity")),
        ("rollout", ("repeat_last", "const_velocity", "mean_pose")),
    ):
        if f"{kind}_pose_error" in out:
            best = min(out[f"{kind}_{b}_pose_error"] for b in baselines)
            out[f"{kind}_over_best_baseline"] = out[f"{kind}_pose_error"] / max(best, 1e-12)
    out["sequences"] = evaluated
    return out


@torch.no_grad()
def prompt_reliance(
    tf: MotionTransformer,
    codec: MotionCodec,
    stream: ShardStream,
    text_encoder,
    prompts: dict[str, set[str]],
    frames: int | None = None,
    early: int = 8,
) -> dict[str, float]:
    """How much the teacher-forced predictions need their prompt: the latent MSE when each sequence is
    read with another prompt of its creature, over the MSE with its own, minus 1.

    prompts : creature (``SeqRecord.category``) -> its distinct prompts (over every split); the other
    prompt is the one after the sequence's own in their sorted order. frames : the first frames scored (default the
    model's block size). Positions 1 .. ``early`` - 1 (``prompt_reliance_early``; the frames
    generation decides the action in) and all positions from 1 (``prompt_reliance``); position 0
    predicts the anchor, which no prompt changes. 0: the prediction ignores the prompt. Returns {}
    when no sequence's creature has a second prompt.
    """
    tf.eval()
    frames = frames or tf.config.block_size
    sums = torch.zeros(2, 2, dtype=torch.float64)  # (own / other prompt, all / early positions)
    for rec in stream.sequences():
        names = sorted(prompts.get(rec.category, []))
        if rec.prompt not in names or len(names) < 2 or rec.frames < 3:
            continue
        wrong = names[(names.index(rec.prompt) + 1) % len(names)]
        cond = SequenceCondition(rec, codec, text_encoder.encode([rec.prompt])[0], min(rec.frames, frames))
        z = cond.tokens  # (1, T, K)
        texts = torch.stack([cond.text, text_encoder.encode([wrong])[0].to(codec.device)])  # (2, C)
        err = (tf(texts, z.expand(2, -1, -1)) - z).pow(2).mean(-1)[:, 1:].double()  # (2, T - 1)
        sums += torch.stack([err.sum(1), err[:, : early - 1].sum(1)], dim=1).cpu()
    if sums[0, 0] == 0:
        return {}
    ratio = (sums[1] / sums[0].clamp(min=1e-12) - 1.0).tolist()
    return {"prompt_reliance": ratio[0], "prompt_reliance_early": ratio[1]}


NOISE_SCALE_FLOOR = 0.05  # of sigma: a dimension predicted exactly still gets some std (finite log-probs)


@torch.no_grad()
def policy_noise(
    tf: MotionTransformer, codec: MotionCodec, stream: ShardStream, text_encoder, batch_size: int = 16
) -> tuple[float, torch.Tensor]:
    """One-step token residuals on the training split -> (sigma, noise_scale (D,)).

    The RMS residual of each dimension is the MLE of a diagonal Gaussian's std; ``sigma`` is their
    RMS over dimensions (the shared std's MLE) and ``noise_scale`` each dimension's share of it (RMS
    1 before the floor of ``NOISE_SCALE_FLOOR``). With a spread head each residual is first divided
    by its step's predicted std ratio, so ``sigma * noise_scale * spread`` is the MLE of each step's std.
    """
    tf.eval()
    se, n = None, 0.0
    for recs in stream.batches(batch_size):
        batch = collate([r.head(tf.config.block_size) for r in recs]).trimmed().to(codec.device)
        z, _, _, _ = codec.batch_tokens(batch)
        out = tf.outputs(text_encoder.encode(batch.prompts).to(codec.device), z)
        w = batch.time_mask[:, 1:].unsqueeze(-1).double()  # skip frame 1 (the anchor, predicted from text alone)
        residual = (out.mean - z) / out.log_spread.exp()
        part = (residual[:, 1:].double().pow(2) * w).sum((0, 1))
        se = part if se is None else se + part
        n += float(w.sum())
    if se is None or n == 0:
        raise ValueError("no training frames to measure the policy's noise on")
    per_dim = (se / n).sqrt()  # (D,)
    sigma = float(per_dim.pow(2).mean().sqrt())
    scale = (per_dim / max(sigma, 1e-12)).clamp(min=NOISE_SCALE_FLOOR)
    return sigma, scale.float().cpu()


class _TransformerTrainer:
    """The transformer stage for :func:`~skelgen4d.tasks.training.loop.run_stage`."""

    def __init__(self, config, codec: MotionCodec, splits, text_encoder, ae_state: dict, device):
        self.config, self.codec, self.splits, self.text_encoder = config, codec, splits, text_encoder
        self.ae_state, self.device = ae_state, device
        self.model = MotionTransformer(config.model).to(device)
        self.sigma: float | None = None
        self.window_tokens = WindowTokenCache(codec)

    def batches(self, start: int):
        c = self.config
        for step, batch in batch_stream(self.splits.train, c.batch_size, c.seed, start, c.crop, c.from_start):
            rng = np.random.default_rng([int(c.seed), step, 29])
            if c.slid_windows > 0 and rng.random() < c.slid_windows:  # decided by (seed, step): resumable
                batch = collate(batch.records, self.splits.train.max_joints, 2 * c.crop, rng, c.from_start)
            yield step, batch

    def losses(self, step: int, batch):
        c, codec, dev = self.config, self.codec, self.device
        batch = batch.trimmed().to(dev)
        z, code = self.window_tokens.tokens(batch)  # (B, T, K) targets from the frozen encoder
        text = self.text_encoder.encode(batch.prompts).to(dev)
        gen = torch.Generator().manual_seed(c.seed * 1_000_003 + step)
        anchor, poses, time_mask = batch.poses[:, 0], batch.poses, batch.time_mask
        changes = frame_changes(batch.poses, codec.leak)  # relative to the crop's first frame, the anchor
        offset, feat_mask, slid = None, time_mask, z.shape[1] > c.crop
        if slid:  # the window starts past the anchor
            starts, time_mask = slid_windows(batch.time_mask, c.crop, gen)
            S = self.model.config.state_dims
            if S:
                summed = torch.cat([torch.zeros_like(z[:, :1, :S]), torch.cumsum(z[..., :S], dim=1)], dim=1)
                offset = summed[torch.arange(z.shape[0], device=dev), starts]  # (B, S): the tokens before it
            z, poses, changes = (take_windows(x, starts, c.crop) for x in (z, poses, changes))
            feat_mask = time_mask.clone()
            feat_mask[starts > 0, 0] = False  # nothing in the window precedes its first token
        if c.text_dropout > 0:
            keep = (torch.rand(text.shape[0], generator=gen) >= c.text_dropout).to(dev)
            text = text * keep.unsqueeze(-1).to(text.dtype)
        z_in = z
        if c.own_rollout > 0:
            swap = (torch.rand(z.shape[:2], generator=gen) < c.own_rollout).to(dev)
            swap[:, 0] = False  # the window's first frame is always given
            with contextlib.nullcontext() if c.own_rollout_backprop else torch.no_grad():
                z_in = own_history(self.model, text, z, swap, c.own_rollout_passes, offset)
        if c.input_noise > 0:
            z_in = z_in + c.input_noise * torch.randn(z.shape, generator=gen).to(dev)
        with autocast(dev):
            z_hat, l_feat, l_future, l_spread = latent_losses(self.model, text, z, feat_mask, z_in, offset)
            later = time_mask.clone()
            later[:, 0] = False  # the window's first frame: given, never decoded
            b_idx, t_idx = torch.nonzero(later, as_tuple=True)
            pick = torch.randperm(b_idx.numel(), generator=gen)[: c.recon_frames].to(dev)
            b_idx, t_idx = b_idx[pick], t_idx[pick]
            pred = codec.relative_next(
                z_hat[b_idx, t_idx][:, None].float(),
                z[b_idx, t_idx - 1][:, None],
                poses[b_idx, t_idx - 1][:, None],
                changes[b_idx, t_idx - 1][:, None],
                code[b_idx],
                batch.joint_mask[b_idx],
                anchor[b_idx][:, None],
            )[:, 0]
            truth = poses[b_idx, t_idx]
            l_recon = masked_pose_mse(codec.normalised(pred), codec.normalised(truth), batch.joint_mask[b_idx])
            loss = c.lambda_feat * l_feat + c.lambda_recon * l_recon
            logs = {"feat": float(l_feat.detach()), "recon": float(l_recon.detach())}
            if c.model.future_offsets:
                loss = loss + c.lambda_future * l_future
                logs["future"] = float(l_future.detach())
            if c.model.learned_spread:  # trains the spread head alone (it reads detached features)
                loss = loss + l_spread
                logs["spread"] = float(l_spread.detach())
            K = min(c.free_rollout_frames, z.shape[1] - 1)
            if K > 0 and not slid and step % c.free_rollout_every == 0:  # free rollouts start at the anchor
                t0 = 1 if c.free_rollout_from_anchor else int(torch.randint(1, z.shape[1] - K + 1, (1,), generator=gen))
                l_amp, l_track = free_rollout_losses(self.model, text, z, time_mask, t0, K)
                loss = loss + c.lambda_amplitude * l_amp + c.lambda_free_track * l_track
                logs |= {"amplitude": float(l_amp.detach()), "free_track": float(l_track.detach())}
        yield loss, logs

    def validate(self) -> dict:
        out = {}
        for name, stream in self.splits.evaluation().items():
            ev = evaluate_transformer(self.model, self.codec, stream, self.text_encoder, self.config.rollout_frames)
            out[f"{name}_next_frame_over_best_baseline"] = ev.get("next_frame_over_best_baseline", float("nan"))
            out[f"{name}_rollout_over_best_baseline"] = ev.get("rollout_over_best_baseline", float("nan"))
        return out

    def final(self) -> dict:
        figures: dict = {}
        for name, stream in self.splits.evaluation().items():
            ev = evaluate_transformer(self.model, self.codec, stream, self.text_encoder, self.config.rollout_frames)
            figures.update({f"{name}_{k}": v for k, v in ev.items()})
        streams = {"train": self.splits.train, **self.splits.evaluation()}
        prompts: dict[str, set[str]] = {}
        for stream in streams.values():
            for rec in stream.sequences():
                prompts.setdefault(rec.category, set()).add(rec.prompt)
        for name, stream in streams.items():
            reliance = prompt_reliance(self.model, self.codec, stream, self.text_encoder, prompts)
            figures.update({f"{name}_{k}": v for k, v in reliance.items()})
        self.sigma, scale = policy_noise(self.model, self.codec, self.splits.train, self.text_encoder)
        self.model.noise_scale.copy_(scale.to(self.device))
        figures.update(
            policy_sigma=self.sigma,
            noise_scale_min=float(scale.min()),
            noise_scale_max=float(scale.max()),
            noise_scale_root_steps=scale[-2:].tolist() if self.codec.anchored else None,
            text_encoder=self.text_encoder.name,
        )
        return figures

    def state(self) -> dict:
        return {
            "stats": self.codec.stats.to_state(),
            "token_mean": self.codec.token_mean.cpu(),
            "token_std": self.codec.token_std.cpu(),
            "step_power": self.codec.step_power,
            "sigma": self.sigma,
            "ae_model": self.codec.ae.state_dict(),
            "ae_config": plain(self.codec.ae.config),
            "ae_key": self.ae_state["key"],
            "text_encoder_id": self.text_encoder.name,
        }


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
    """Train the transformer with l1 L_feat + l2 L_recon against the frozen AE of ``ae_ckpt``.

    Returns checkpoint, key, metrics (``val_*`` seen creatures, ``unseen_*`` held-out creatures)
    and files; a finished checkpoint with the same key is returned as is (``trained: False``).
    """
    files = shard_files(shards) if not isinstance(shards, list) else shards
    fingerprint = shards_fingerprint(files)
    ae_state = finished_state(ae_ckpt, "AE")
    ae, stats = build_ae(ae_state), PoseStats.from_state(ae_state["stats"])
    encoder_name = resolve_text_encoder_name(config.text_encoder)
    text_encoder = make_text_encoder(encoder_name, Path(out_dir) / "text_embeddings.npz")
    config = copy.deepcopy(config)
    config.text_encoder = encoder_name
    dev = resolve_device(device)
    codec = MotionCodec(ae, stats, dev, step_power=config.step_power)
    config.model.latent_dim, config.model.text_dim = codec.token_dim, text_encoder.dim
    config.model.block_size = config.crop
    if config.state_input:  # the state sums the frame-change latents, not the root's steps (where it stands)
        config.model.state_dims = codec.ae.config.total_dim
    if config.step_copy_max < 1.0:
        config.model.copy_dims, config.model.copy_rest_max = codec.ae.config.total_dim, config.step_copy_max
    run = StageRun(
        "transformer",
        Path(out_dir) / STAGE_CHECKPOINTS["transformer"],
        stage_key("transformer", fingerprint, config, ae_state["key"]),
        fingerprint,
        config,
        "motion transformer",
        ("loss", "feat", "recon", "val_next_frame_over_best_baseline", "val_rollout_over_best_baseline"),
    )
    prior, finished = look_for(run, resume, log)
    if finished is not None:
        return {**finished, "trained": False}
    seed_all(config.seed)
    splits = split_streams(files, config.val_fraction, config.unseen_creatures)
    if prior:
        codec.token_mean, codec.token_std = prior["token_mean"].to(dev), prior["token_std"].to(dev)
    else:
        mean, std = token_stats(codec, splits.train)
        codec.token_mean, codec.token_std = mean.to(dev), std.to(dev)
    trainer = _TransformerTrainer(config, codec, splits, text_encoder, ae_state, dev)
    if not prior and trainer.model.copy is not None:
        trainer.model.copy.data.copy_(token_autocorrelation(codec, splits.train).to(dev))
    if not prior and config.text_whiten:
        prompts = sorted({rec.prompt for rec in splits.train.sequences()})
        mean, whiten = prompt_whitening(text_encoder.encode(prompts))
        trainer.model.text_mean.copy_(mean.to(dev))
        trainer.model.text_whiten.copy_(whiten.to(dev))
    result = run_stage(run, trainer, prior, dev, log, stop_after)
    if "metrics" in result:
        m = result["metrics"]
        log(
            "transformer done: next frame / best trivial "
            f"{m.get('val_next_frame_over_best_baseline', float('nan')):.3f}, "
            f"rollout / best trivial {m.get('val_rollout_over_best_baseline', float('nan')):.3f} (seen creatures)"
        )
    return result
