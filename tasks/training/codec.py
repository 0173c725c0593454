"""The frozen skeleton AE as a motion codec: raw poses <-> the transformer's standardised tokens.

A token of frame ``t`` is ``[z_t, s_t]``: the AE latent of the frame's change ``D_t = P_t - P_{t-1}``
(conditioned on the anchor pose ``P_1`` of the sequence or window) and the root's horizontal step
into the frame, standardised with the training split's statistics. With the AE's ``leak`` < 1 the
non-root joints' rotation channels of ``D_t`` are innovations against a pull toward the anchor,
``P_t - P_1 - leak (P_{t-1} - P_1)`` (:func:`~skelgen4d.models.skeleton_ae.frame_changes`); every
``P_{t-1}`` below then stands for that leaked prediction, and a rollout's errors in those channels
fade as ``leak^k`` instead of adding up.

Predicted tokens are decoded relative to the reconstruction of the previous change:
``P^_t = P_{t-1} + D_{t-1} + dec(z^_t) - dec(z_{t-1})`` under teacher forcing
(:meth:`MotionCodec.decode_next`): copying the last token is then exactly constant velocity, only
a change of the change passes through the decoder, and the decoder's error on a skeleton cancels
where it is the same in consecutive frames. A rollout (:meth:`MotionCodec.decode_rollout`) and
generation from the mesh's rest pose (:meth:`MotionCodec.decode`, the same with ``D_1 = 0``)
integrate the decoder's outputs minus its output for no change from the last given frame, so a
generated motion starts exactly at ``P_1``. An AE trained on absolute poses (``cond_dim = 0``, the
ablation) is served through the same interface.
"""

from __future__ import annotations

from collections import OrderedDict

import torch

from ...models.kinematics import forward_kinematics, pose_to_local
from ...models.skeleton_ae import (
    ROOT_PLANAR,
    SkeletonAE,
    SkeletonAEConfig,
    anchor_code_input,
    assemble_poses,
    frame_changes,
    heading_change,
    leaked,
    leaky_cumsum,
    place_root,
    root_displacements,
    turn_planar,
)
from .data import Batch, PoseStats


def _radial_power(x: torch.Tensor, power: float) -> torch.Tensor:
    """(..., 2) vectors -> ``x |x|^(power - 1)``: the length raised to ``power``, the direction kept."""
    if power == 1.0:
        return x
    return x * x.norm(dim=-1, keepdim=True).clamp(min=1e-12).pow(power - 1.0)


def steps_to_units(steps: torch.Tensor, power: float) -> torch.Tensor:
    """(..., 2) root steps in units of their RMS -> token units ``u |u|^(power - 1)`` (1: ``u`` itself).

    Why: a standing creature's steps are about 0.005 of the RMS step that a gallop sets, so a token
    error that a walk does not notice made an idle glide. With ``power`` < 1 the same token error
    moves a standing root far less than a running one (0.5: an error e at rest is a step e^2), and
    the map grows no faster than linearly back out, so large tokens cannot blow up. The direction is
    kept, so the map does not depend on which way the creature faces.
    """
    return _radial_power(steps, power)


def units_to_steps(units: torch.Tensor, power: float) -> torch.Tensor:
    """Inverse of :func:`steps_to_units`: (..., 2) token units -> steps in units of their RMS."""
    return _radial_power(units, 1.0 / power)


def positions_from_poses(poses: torch.Tensor, parents) -> torch.Tensor:
    """(..., J, 6) raw local poses -> (..., J, 3) global joint positions (FK)."""
    return forward_kinematics(pose_to_local(poses), parents)[..., :3, 3]


class MotionCodec:
    """The frozen AE with its pose statistics and the token standardisation (all on one device)."""

    def __init__(
        self,
        ae: SkeletonAE,
        stats: PoseStats,
        device: torch.device,
        token_mean: torch.Tensor | None = None,
        token_std: torch.Tensor | None = None,
        freeze: bool = True,
        step_power: float = 1.0,
    ):
        self.ae = ae.to(device)
        if freeze:  # the AE stage itself trains through a codec that is not frozen
            self.ae.eval()
            for p in self.ae.parameters():
                p.requires_grad_(False)
        self.stats, self.device = stats, device
        self.step_power = float(step_power)  # :func:`steps_to_units` (1: linear steps, checkpoints from before)

        def t(x):
            return torch.as_tensor(x, dtype=torch.float32, device=device)

        self.mean, self.std = t(stats.mean), t(stats.std)
        self.change_std, self.step_std = t(stats.change_std), t(stats.step_std)
        self.token_mean = token_mean.to(device) if token_mean is not None else None
        self.token_std = token_std.to(device) if token_std is not None else None

    @property
    def anchored(self) -> bool:
        """Whether the AE encodes changes from an anchor pose (else absolute poses)."""
        return self.ae.config.cond_dim > 0

    @property
    def leak(self) -> float:
        """The AE's change definition (:func:`~skelgen4d.models.skeleton_ae.frame_changes`; 1: plain changes)."""
        return float(self.ae.config.leak)

    @property
    def heading(self) -> bool:
        """Whether the root's steps are in its heading frame (:func:`~skelgen4d.models.skeleton_ae.root_displacements`;
        off by default)."""
        return bool(self.ae.config.heading_steps)

    @property
    def token_dim(self) -> int:
        """D + 2 (anchored: latent and root step) or D."""
        return self.ae.config.total_dim + (2 if self.anchored else 0)

    @staticmethod
    def from_state(state: dict, device: torch.device) -> MotionCodec:
        """The codec stored in a transformer or GRPO checkpoint."""
        ae = SkeletonAE(SkeletonAEConfig(**state["ae_config"]))
        ae.load_state_dict(state["ae_model"])
        stats = PoseStats.from_state(state["stats"])
        power = float(state.get("step_power", 1.0))
        return MotionCodec(ae, stats, device, state["token_mean"], state["token_std"], step_power=power)

    # ---- poses <-> AE inputs -----------------------------------------------------------------

    def code(self, parents: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, anchor: torch.Tensor):
        """(..., J) structure and (..., J, 6) raw anchor -> (..., J, E) joint codes."""
        cond = (anchor_code_input(anchor) - self.mean) / self.std if self.anchored else None
        return self.ae.code(parents, depth, mask, cond)

    def frames_in(self, poses: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """(..., T, J, 6) raw poses -> the AE's per-frame inputs (normalised changes or poses)."""
        if self.anchored:
            return frame_changes(poses, self.leak) / self.change_scale(poses.shape[-2])
        return (poses - self.mean) / self.std

    def frames_out(self, out: torch.Tensor, anchor_out: torch.Tensor | None = None) -> torch.Tensor:
        """The AE's per-frame outputs -> raw changes (anchored; minus the anchor's own output) or raw poses."""
        if not self.anchored:
            return out * self.std + self.mean
        change = (out - anchor_out.unsqueeze(-3)) * self.change_scale(out.shape[-2])
        change[..., 0, list(ROOT_PLANAR)] = 0.0
        return change

    def change_scale(self, joints: int) -> torch.Tensor:
        """(J, 6) per-joint scale of frame changes: the root's own, then the other joints'."""
        return torch.cat([self.change_std[:1], self.change_std[1:].expand(joints - 1, 6)])

    # ---- tokens -------------------------------------------------------------------------------

    @torch.no_grad()
    def raw_tokens(self, poses: torch.Tensor, code: torch.Tensor, mask: torch.Tensor, anchor: torch.Tensor):
        """(B, T, J, 6) raw poses, (B, J, E) codes, (B, T, J) mask -> (B, T, token_dim) unstandardised."""
        z = self.ae.encode(self.frames_in(poses, anchor), code.unsqueeze(1), mask)
        if not self.anchored:
            return z
        steps = steps_to_units(root_displacements(poses, self.heading) / self.step_std, self.step_power)
        return torch.cat([z, steps], dim=-1)

    def standardise(self, tokens: torch.Tensor) -> torch.Tensor:
        """Raw tokens -> standardised ones (the transformer's space)."""
        return (tokens - self.token_mean) / self.token_std

    @torch.no_grad()
    def batch_tokens(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """A padded batch -> (standardised tokens (B, T, K), codes (B, J, E), mask (B, T, J), anchors (B, J, 6)).

        The anchor of each sequence is its first frame (of the window).
        """
        anchor = batch.poses[:, 0]
        code = self.code(batch.parents, batch.depth, batch.joint_mask, anchor)
        mask = batch.joint_mask[:, None] & batch.time_mask[:, :, None]
        return self.standardise(self.raw_tokens(batch.poses, code, mask, anchor)), code, mask, anchor

    def decode(
        self,
        tokens: torch.Tensor,
        code: torch.Tensor,
        mask: torch.Tensor,
        anchor: torch.Tensor,
        previous: torch.Tensor | None = None,
        zero_out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Standardised tokens (B, T, K) -> raw poses (B, T, J, 6) (gradients flow to ``tokens``).

        code (B, J, E); mask (B, J) valid joints; anchor (B, J, 6) raw; ``previous`` (B, T, J, 6): each
        frame's previous pose for teacher-forced changes (default: integrate from the anchor);
        ``zero_out`` (B, J, 6): :meth:`zero_change_output` when the caller has it already.
        """
        raw = tokens * self.token_std + self.token_mean
        D = self.ae.config.total_dim
        out = self.ae.decode(raw[..., :D], code.unsqueeze(1), mask.unsqueeze(1))
        if not self.anchored:
            return self.frames_out(out)
        change = self.frames_out(out, self.zero_change_output(code, mask) if zero_out is None else zero_out)
        return assemble_poses(anchor, change, self.raw_steps(raw), previous, self.leak, self.heading)

    def raw_steps(self, raw_tokens: torch.Tensor) -> torch.Tensor:
        """Unstandardised tokens (..., K) -> the root's raw steps (..., 2)."""
        return units_to_steps(raw_tokens[..., self.ae.config.total_dim :], self.step_power) * self.step_std

    def decoded_changes(self, tokens: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Standardised tokens (B, T, K) -> the decoder's raw changes (B, T, J, 6), the root's steps in place.

        Not yet relative to anything: :meth:`decode_next` and :meth:`decode_rollout` take differences
        of these, so the decoder's systematic error on a skeleton cancels. code (B, J, E); mask (B, J).
        """
        raw = tokens * self.token_std + self.token_mean
        D = self.ae.config.total_dim
        out = self.ae.decode(raw[..., :D], code.unsqueeze(1), mask.unsqueeze(1))
        change = out * self.change_scale(out.shape[-2])
        steps = self.raw_steps(raw)
        change[..., 0, ROOT_PLANAR[0]] = steps[..., 0]
        change[..., 0, ROOT_PLANAR[1]] = steps[..., 1]
        return change

    def decode_next(
        self, predicted: torch.Tensor, tokens: torch.Tensor, poses: torch.Tensor, code: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """Teacher-forced next frames of whole sequences (:meth:`relative_next` along time).

        predicted, tokens (B, T, K) standardised (predictions of each frame, true tokens); poses
        (B, T, J, 6) the true raw poses; code (B, J, E); mask (B, J). Returns (B, T, J, 6); frame 1
        is ``P_1`` (nothing precedes it).
        """
        if not self.anchored:
            return self.decode(predicted, code, mask, poses[:, 0])
        changes = frame_changes(poses, self.leak)
        nxt = self.relative_next(
            predicted[:, 1:], tokens[:, :-1], poses[:, :-1], changes[:, :-1], code, mask, poses[:, :1]
        )
        return torch.cat([poses[:, :1], nxt], dim=1)

    def relative_next(
        self,
        predicted: torch.Tensor,
        previous_tokens: torch.Tensor,
        previous: torch.Tensor,
        previous_change: torch.Tensor,
        code: torch.Tensor,
        mask: torch.Tensor,
        anchor: torch.Tensor,
    ) -> torch.Tensor:
        """Next frames decoded relative to the previous true frame's own reconstruction.

        ``P^_t = P_{t-1} + D_{t-1} + dec(z^_t) - dec(z_{t-1})`` with ``D`` the true change: a
        predicted token equal to the previous true token is exactly constant velocity, only the
        predicted change of the change passes through the decoder, and the decoder's error on a
        skeleton cancels as far as it is the same in both frames. The root's step is the predicted
        token's own (steps are carried exactly).

        predicted, previous_tokens (N, T, K) standardised; previous (N, T, J, 6) raw ``P_{t-1}``;
        previous_change (N, T, J, 6) :func:`frame_changes` of ``P_{t-1}`` (root steps zeroed);
        code (N, J, E); mask (N, J); anchor (N, 1, J, 6) raw, the window's first frame (with a leak
        < 1 the changes, and so ``P_{t-1}``'s share of the prediction, are relative to it). Returns (N, T, J, 6).
        """
        dec_hat = self.decoded_changes(predicted, code, mask)
        if self.heading:
            turned = heading_change(previous[..., 0, :3], anchor[:, 0, 0, :3])  # (N, T)
            dec_hat[..., 0, list(ROOT_PLANAR)] = turn_planar(dec_hat[..., 0, list(ROOT_PLANAR)], turned)
        dec_prev = self.decoded_changes(previous_tokens, code, mask)
        dec_prev[..., 0, list(ROOT_PLANAR)] = 0.0
        return leaked(previous, anchor, self.leak) + previous_change + dec_hat - dec_prev

    def decode_rollout(
        self, tokens: torch.Tensor, code: torch.Tensor, mask: torch.Tensor, context: torch.Tensor
    ) -> torch.Tensor:
        """A rollout after ``c`` true frames: the decoded changes integrated from the last of them.

        tokens (B, T, K) standardised, the first ``c`` those of the context; context (B, c, J, 6)
        the true raw poses of the first frames. Frames after the context change by
        ``D_t = dec(z_t) - dec(enc(0))`` (as generation from ``P_1`` alone does), so repeating the
        last context token continues at the AE's reconstruction of its velocity. Not relative to the
        context's own change: ``D_c - dec(z_c)`` (the AE's error on one fitted, jittery frame) would be
        added to every later change and drift linearly (measured: rollout / best trivial 12.8 against
        5 on the demo's data). Returns (B, T, J, 6) with the context frames as given.
        """
        c = context.shape[1]
        if not self.anchored:
            return torch.cat([context, self.decode(tokens[:, c:], code, mask, context[:, 0])], dim=1)
        zero = self.zero_change_output(code, mask) * self.change_scale(code.shape[-2])  # (B, J, 6)
        change = self.decoded_changes(tokens[:, c:], code, mask)
        planar = change[:, :, 0, list(ROOT_PLANAR)]
        change = change - zero.unsqueeze(1)
        change[:, :, 0, list(ROOT_PLANAR)] = planar  # the tokens' steps are exact
        anchor = context[:, :1]  # (B, 1, J, 6): the changes are relative to the window's first frame
        rolled = anchor + leaky_cumsum(change, self.leak, context[:, -1] - context[:, 0])
        if self.heading:
            rolled = place_root(rolled, planar, context[:, 0], context[:, -1])
        return torch.cat([context, rolled], dim=1)

    def zero_change_output(self, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The decoder's output (B, J, 6) for a zero change, given codes (B, J, E) and mask (B, J)."""
        zero = torch.zeros(code.shape[:-1] + (6,), dtype=code.dtype, device=code.device)
        return self.ae.decode(self.ae.encode(zero, code, mask), code, mask)

    def normalised(self, poses: torch.Tensor) -> torch.Tensor:
        """Raw poses -> the per-channel normalised units every pose error is reported in."""
        return (poses - self.mean) / self.std


class WindowTokenCache:
    """Standardised tokens and joint codes of training windows, each encoded once.

    The codec is frozen and a window's tokens depend only on its own frames (anchored at its
    first), so a window drawn again (every from-start window, random ones in later epochs) is
    served from memory instead of re-running the encoder: the encoder was 40% of a transformer
    training step on the demo's data. The least recently used windows go past ``max_bytes``.
    """

    def __init__(self, codec: MotionCodec, max_bytes: int = 256 * 2**20):
        self.codec, self.max_bytes = codec, int(max_bytes)
        self._entries: OrderedDict[tuple[str, int, int], tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self.bytes = self.hits = self.misses = 0

    def tokens(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """A trimmed batch with ``starts`` -> (standardised tokens (B, T, K), codes (B, J, E)).

        Equal to :meth:`MotionCodec.batch_tokens` on each window's valid frames and joints; zero on
        padding (which no prediction or loss reads: attention is causal and losses are masked).
        """
        if len(batch.starts) != len(batch.ids):
            raise ValueError("the batch does not say where its windows start (collate sets Batch.starts)")
        lengths, joints = batch.time_mask.sum(1).tolist(), batch.joint_mask.sum(1).tolist()
        keys = list(zip(batch.ids, batch.starts, lengths))
        found = {b: self._entries.get(k) for b, k in enumerate(keys)}
        missing = [b for b, entry in found.items() if entry is None]
        if missing:
            z, code, _, _ = self.codec.batch_tokens(batch.select(missing))
            for row, b in enumerate(missing):
                found[b] = (z[row, : lengths[b]].clone(), code[row, : joints[b]].clone())
                self._store(keys[b], found[b])
        self.hits += len(keys) - len(missing)
        self.misses += len(missing)
        z_first, code_first = found[0]
        tokens = z_first.new_zeros(batch.time_mask.shape + z_first.shape[-1:])  # (B, T, K)
        codes = code_first.new_zeros(batch.joint_mask.shape + code_first.shape[-1:])  # (B, J, E)
        for b, key in enumerate(keys):
            if key in self._entries:
                self._entries.move_to_end(key)
            z_b, code_b = found[b]
            tokens[b, : z_b.shape[0]], codes[b, : code_b.shape[0]] = z_b, code_b
        return tokens, codes

    def _store(self, key: tuple[str, int, int], entry: tuple[torch.Tensor, torch.Tensor]) -> None:
        size = sum(t.numel() * t.element_size() for t in entry)
        if size > self.max_bytes:
            return
        self._entries[key] = entry
        self.bytes += size
        while self.bytes > self.max_bytes:
            _, old = self._entries.popitem(last=False)
            self.bytes -= sum(t.numel() * t.element_size() for t in old)
