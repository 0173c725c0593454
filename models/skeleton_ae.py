"""Per-frame skeleton auto-encoder (SkelGen4D stage 2, DESIGN.md section 1).

A pose frame ``P_t`` is a set of joints, each a 6-vector (local axis-angle, local translation),
zero-padded to ``max_joints`` with a validity mask ``m``:

    z_t   = Proj( sum_j m_j MLP(P_t^(j) + pos^(j)) / sum_j m_j )        (masked mean pooling)
    P^_t  = Dec(z_t; J, m):  MLP([z_t, pos^(j)]) for each valid joint j

``pos^(j)`` is a sinusoidal code of the joint's identity and structure: index, depth, parent index,
child count, and the skeleton's joint count ``J`` (which the paper's ``Dec(z; J, m)`` receives).
``MLP(P + pos)`` is implemented as ``MLP(W_p P + W_pos pos)``: the first layer of an MLP on the
concatenation, i.e. the sum of the two embeddings, without forcing the 6-vector into the code's width.

Padded joints never influence anything: inputs are zeroed by ``torch.where`` before the MLP (so even
NaN padding is harmless), pooling weights them 0 and the decoder writes 0 there.
Poses are expected already normalised (the trainer stores the mean/std with the checkpoint).

**Frame changes** (``cond_dim = 6``, the default). The AE reads and writes a frame's change
``P_t - P_{t-1}`` of every joint (its velocity), and both the encoder and the decoder see an
anchor pose of the sequence (``P_1`` at generation time) as part of each joint's code. The root's
horizontal translation is not compressed at all: it is carried beside the latent as a per-frame
displacement (:func:`root_displacements`), so a walk's travel is not limited to the ranges of
training. Decoding subtracts the decoder's output for a zero change, so "no change" decodes to
exactly no change and a generated motion starts at ``P_1`` without a jump. The ablation in the
README compares this with encoding absolute poses (``cond_dim = 0``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .rotations import axis_angle_to_matrix, matrix_to_yaw

MAX_JOINTS = 96
POSE_DIM = 6
CODE_PARTS = 5  # index, depth, parent, child count, joint count
ROOT_PLANAR = (3, 5)  # the root's x/z translation channels: carried as displacements, outside the AE


@dataclass
class SkeletonAEConfig:
    max_joints: int = MAX_JOINTS
    pose_dim: int = POSE_DIM
    latent_dim: int = 64  # D
    hidden: int = 128  # width of the per-joint MLPs
    enc_layers: int = 3
    dec_layers: int = 3
    pos_freqs: int = 16  # sin/cos pairs per structural quantity (index, depth, parent)
    gated: bool = True  # joint-code-gated (FiLM-like) linear paths in the first encoder layer and the read-out
    cond_dim: int = POSE_DIM  # per-joint anchor-pose channels appended to the joint code (0: absolute poses)
    slot_dim: int = 8  # per-joint-slot latent channels beside the pooled latent (0: the pooled latent only)
    # < 1: a frame's change is its innovation against a prediction that pulls every non-root joint's
    # rotation toward the anchor, P_t - A - leak (P_{t-1} - A) (1: the plain change P_t - P_{t-1}).
    leak: float = 1.0
    # True: the root's horizontal steps are taken in its heading frame (turned back by how far the root
    # has turned about +Y since the anchor, :func:`root_displacements`), so the path follows the body's
    # turns by construction. False (the default, and checkpoints from before): world-frame steps.
    heading_steps: bool = False

    @property
    def total_dim(self) -> int:
        """Size of a frame's latent: the pooled part plus ``slot_dim`` per joint slot."""
        return self.latent_dim + self.max_joints * self.slot_dim


def joint_depths(parents: np.ndarray) -> np.ndarray:
    """(J,) parents (-1 root, parents first) -> (J,) depth (root 0)."""
    depth = np.zeros(len(parents), dtype=np.int64)
    for j, p in enumerate(parents):
        depth[j] = 0 if p < 0 else depth[p] + 1
    return depth


def sinusoidal(x: torch.Tensor, freqs: int, max_period: float = 2.0 * MAX_JOINTS) -> torch.Tensor:
    """(...) integer-valued positions -> (..., 2 * freqs) sin/cos code (transformer-style periods)."""
    k = torch.arange(freqs, dtype=torch.float32, device=x.device)
    # Periods from 2 (neighbours alternate) to max_period, geometric; period 1 would be constant on integers.
    omega = 2 * math.pi / (2.0 * (max_period / 2.0) ** (k / max(freqs - 1, 1)))
    angle = x.float().unsqueeze(-1) * omega  # (..., F)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def joint_code(parents: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, freqs: int) -> torch.Tensor:
    """Structure code pos^(j): sinusoids of the joint's index, depth, parent index and child count,
    and of the skeleton's joint count J (the decoder's ``Dec(z; J, m)`` argument).

    parents, depth : (..., J) long (parents -1 for roots and padding); mask : (..., J) bool
    returns        : (..., J, 10 * freqs)
    """
    J = parents.shape[-1]
    index = torch.arange(J, device=parents.device).expand_as(parents)
    valid_parent = torch.where(mask, parents, torch.full_like(parents, -1))
    onehot = valid_parent.unsqueeze(-1) == torch.arange(J, device=parents.device)  # (..., J, J): j's parent is k
    children = onehot.sum(-2)  # (..., J)
    count = mask.sum(-1, keepdim=True).expand_as(parents)
    parts = [index, depth, parents + 1, children, count]
    return torch.cat([sinusoidal(x, freqs) for x in parts], dim=-1)


def _mlp(d_in: int, hidden: int, d_out: int, layers: int) -> nn.Sequential:
    dims = [d_in] + [hidden] * (layers - 1) + [d_out]
    mods: list[nn.Module] = []
    for i in range(len(dims) - 1):
        mods.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            mods.append(nn.GELU())
    return nn.Sequential(*mods)


def masked_pose_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked MSE: mean over valid (frame, joint) entries of the squared 6-vector error / 6.

    pred, target : (..., J, 6); mask : (..., J) bool, broadcastable
    """
    mask = mask.expand(pred.shape[:-1])
    diff = pred.float() - target.float()  # float32 sums even under bf16/fp16 autocast
    err = torch.where(mask.unsqueeze(-1), diff, torch.zeros((), dtype=diff.dtype, device=diff.device))
    return err.pow(2).sum() / (mask.sum().clamp(min=1) * pred.shape[-1])


class SkeletonAE(nn.Module):
    def __init__(self, config: SkeletonAEConfig):
        super().__init__()
        self.config = config
        c = config
        code = CODE_PARTS * 2 * c.pos_freqs + c.cond_dim
        self.in_pose = nn.Linear(c.pose_dim, c.hidden)
        self.in_code = nn.Linear(code, c.hidden, bias=False)
        self.enc_mlp = _mlp(c.hidden, c.hidden, c.hidden, c.enc_layers)
        self.proj = nn.Sequential(nn.LayerNorm(c.hidden), nn.Linear(c.hidden, c.latent_dim))
        self.dec_mlp = _mlp(c.latent_dim + code + c.slot_dim, c.hidden, c.pose_dim, c.dec_layers)
        if c.slot_dim:
            self.slot_proj = nn.Sequential(nn.LayerNorm(c.hidden), nn.Linear(c.hidden, c.slot_dim))
        if c.gated:
            r = c.hidden
            self.enc_gate = nn.Linear(code, r)  # joint-specific first layer: W_out (g(pos) * W_in P)
            self.enc_gate_in = nn.Linear(c.pose_dim, r, bias=False)
            self.enc_gate_out = nn.Linear(r, c.hidden, bias=False)
            self.dec_gate = nn.Linear(code, r)  # joint-specific read-out: V_out (g'(pos) * V_in z)
            self.dec_gate_in = nn.Linear(c.latent_dim, r, bias=False)
            self.dec_gate_out = nn.Linear(r, c.pose_dim)

    def code(
        self, parents: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, anchor: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(..., J) structure (+ (..., J, cond_dim) normalised anchor pose) -> (..., J, E) joint codes.

        Computed once per skeleton (and anchor), reused for every frame.
        """
        code = joint_code(parents, depth, mask, self.config.pos_freqs)
        if self.config.cond_dim == 0:
            return code
        if anchor is None:
            raise ValueError("an anchored AE (cond_dim > 0) needs the anchor pose for its joint codes")
        anchor = torch.where(mask.unsqueeze(-1), anchor, torch.zeros((), dtype=anchor.dtype, device=anchor.device))
        return torch.cat([code, anchor.to(code.dtype)], dim=-1)

    def encode(self, poses: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """poses (..., J, 6), code (..., J, E) and mask (..., J) broadcastable -> z (..., total_dim).

        The latent is the masked mean-pooled projection (D) followed by ``slot_dim`` channels per
        joint slot (zero for padded slots), so per-joint detail need not squeeze through the pool.
        """
        m = mask.unsqueeze(-1)  # (..., J, 1)
        poses = torch.where(m, poses, torch.zeros((), dtype=poses.dtype, device=poses.device))
        h = self.in_pose(poses) + self.in_code(code)  # (..., J, H)
        if self.config.gated:
            h = h + self.enc_gate_out(self.enc_gate(code) * self.enc_gate_in(poses))
        h = self.enc_mlp(F.gelu(h))
        h = torch.where(m, h, torch.zeros((), dtype=h.dtype, device=h.device))
        pooled = h.sum(-2) / m.sum(-2).clamp(min=1).to(h.dtype)  # (..., H)
        z = self.proj(pooled)  # (..., D)
        if not self.config.slot_dim:
            return z
        slots = torch.where(m, self.slot_proj(h), torch.zeros((), dtype=h.dtype, device=h.device))  # (..., J, S)
        pad = self.config.max_joints - slots.shape[-2]
        slots = F.pad(slots, (0, 0, 0, pad))  # (..., max_joints, S): a fixed size whatever J is
        return torch.cat([z, slots.flatten(-2)], dim=-1)

    def decode(self, z: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """z (..., total_dim), code (..., J, E), mask (..., J) -> poses (..., J, 6), zero at padded joints."""
        c = self.config
        J = code.shape[-2]
        lead = torch.broadcast_shapes(z.shape[:-1], code.shape[:-2])
        z, slots = z[..., : c.latent_dim], z[..., c.latent_dim :]
        zj = z.unsqueeze(-2).expand(lead + (J, z.shape[-1]))
        cj = code.expand(lead + code.shape[-2:])
        parts = [zj, cj]
        if c.slot_dim:
            parts.append(slots.unflatten(-1, (c.max_joints, c.slot_dim))[..., :J, :].expand(lead + (J, c.slot_dim)))
        out = self.dec_mlp(torch.cat(parts, dim=-1))  # (..., J, 6)
        if self.config.gated:
            out = out + self.dec_gate_out(self.dec_gate(cj) * self.dec_gate_in(z).unsqueeze(-2))
        return torch.where(mask.unsqueeze(-1), out, torch.zeros((), dtype=out.dtype, device=out.device))

    def forward(self, poses: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (reconstruction (..., J, 6), masked MSE loss)."""
        recon = self.decode(self.encode(poses, code, mask), code, mask)
        return recon, masked_pose_mse(recon, poses, mask)


def heading_change(root_rotation: torch.Tensor, anchor_rotation: torch.Tensor) -> torch.Tensor:
    """How far the root has turned about +Y since the anchor (the twist of ``R_t R_A^T``, radians).

    root_rotation (..., T, 3) axis-angles; anchor_rotation (..., 3). Returns (..., T); 0 where the twist
    is undefined (the root upside down about a horizontal axis).
    """
    return matrix_to_yaw(
        axis_angle_to_matrix(root_rotation) @ axis_angle_to_matrix(anchor_rotation).transpose(-1, -2).unsqueeze(-3)
    )


def turn_planar(xz: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(..., 2) horizontal (x, z) vectors turned by (...) ``angle`` about +Y, as a root rotated by it
    turns them: ``x' = cos x + sin z``, ``z' = -sin x + cos z``."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, z = xz[..., 0], xz[..., 1]
    return torch.stack([c * x + s * z, c * z - s * x], dim=-1)


def root_displacements(poses: torch.Tensor, heading: bool = False) -> torch.Tensor:
    """(..., T, J, 6) raw poses -> (..., T, 2) the root's horizontal step into each frame (frame 1: 0).

    The root is joint 0 (joints are listed parents first, so joint 0 is always a root). ``heading``:
    each step is turned back by the root's heading change since frame 1 at the frame it starts from
    (:func:`heading_change`), so a walk is the same steps whichever way it has turned.
    """
    planar = poses[..., 0, list(ROOT_PLANAR)]  # (..., T, 2)
    steps = torch.cat([torch.zeros_like(planar[..., :1, :]), planar[..., 1:, :] - planar[..., :-1, :]], dim=-2)
    if not heading:
        return steps
    turned = heading_change(poses[..., :-1, 0, :3], poses[..., 0, 0, :3])  # (..., T - 1): heading of each step's start
    return torch.cat([steps[..., :1, :], turn_planar(steps[..., 1:, :], -turned)], dim=-2)


def place_root(poses: torch.Tensor, steps: torch.Tensor, anchor: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    """Integrate heading-frame root steps along a motion whose rotations are already final.

    poses (..., T, J, 6) raw, every channel but the root's x/z final; steps (..., T, 2) as
    :func:`root_displacements` with ``heading``; anchor (..., J, 6) the frame headings are measured
    from; before (..., J, 6) the frame before the first. Returns the poses with the root's x/z at
    ``before``'s plus the running sum of the steps, each turned by the heading of the frame it starts from.
    """
    start = torch.cat([before[..., None, 0, :3], poses[..., :-1, 0, :3]], dim=-2)  # (..., T, 3)
    world = turn_planar(steps, heading_change(start, anchor[..., 0, :3]))
    out = poses.clone()
    out[..., 0, list(ROOT_PLANAR)] = before[..., None, 0, list(ROOT_PLANAR)] + torch.cumsum(world, dim=-2)
    return out


def leaked(previous: torch.Tensor, anchor: torch.Tensor, leak: float) -> torch.Tensor:
    """The prediction a change is taken against: ``A + leak (P - A)`` on the non-root joints' rotation
    channels, ``P`` elsewhere. previous (..., J, 6) raw; anchor broadcastable to it."""
    if leak == 1.0:
        return previous
    out = previous.clone()
    out[..., 1:, :3] = anchor[..., 1:, :3] + leak * (previous[..., 1:, :3] - anchor[..., 1:, :3])
    return out


def frame_changes(poses: torch.Tensor, leak: float = 1.0) -> torch.Tensor:
    """(..., T, J, 6) raw poses -> (..., T, J, 6) changes ``P_t - leaked(P_{t-1})`` (frame 1: 0) with the
    root's horizontal channels zeroed (they travel as :func:`root_displacements`).

    The anchor of :func:`leaked` is frame 1; ``leak`` 1 gives ``P_t - P_{t-1}``.
    """
    previous = torch.cat([poses[..., :1, :, :], poses[..., :-1, :, :]], dim=-3)
    change = poses - leaked(previous, poses[..., :1, :, :], leak)
    change[..., 0, list(ROOT_PLANAR)] = 0.0
    return change


def leaky_cumsum(x: torch.Tensor, leak: float, start: torch.Tensor | None = None) -> torch.Tensor:
    """Running sums along time of (..., T, J, 6): ``S_t = leak S_{t-1} + x_t`` on the non-root joints'
    rotation channels and ``S_t = S_{t-1} + x_t`` elsewhere, from ``S_0 = start`` (..., J, 6; default 0).

    The inverse of :func:`frame_changes` relative to the anchor: ``P_t - A = leaky_cumsum(D)_t``.
    """
    s = torch.cumsum(x, dim=-3)
    if start is not None:
        s = s + start.unsqueeze(-3)
    if leak == 1.0:
        return s
    t = torch.arange(x.shape[-3], device=x.device, dtype=x.dtype)
    powers = torch.tril(leak ** (t[:, None] - t[None, :]).clamp(min=0))  # (T, T): leak^(t-k) for k <= t
    rotations = torch.einsum("tk,...kjc->...tjc", powers, x[..., 1:, :3])
    if start is not None:
        rotations = rotations + (leak ** (t + 1))[:, None, None] * start[..., 1:, :3].unsqueeze(-3)
    out = s.clone()
    out[..., 1:, :3] = rotations
    return out


def anchor_code_input(anchor: torch.Tensor) -> torch.Tensor:
    """(..., J, 6) raw anchor -> the same with the root's horizontal position zeroed (the code must not
    depend on where in the world the creature stands)."""
    anchor = anchor.clone()
    anchor[..., 0, list(ROOT_PLANAR)] = 0.0
    return anchor


def assemble_poses(
    anchor: torch.Tensor,
    change: torch.Tensor,
    steps: torch.Tensor,
    previous: torch.Tensor | None = None,
    leak: float = 1.0,
    heading: bool = False,
) -> torch.Tensor:
    """Inverse of the change representation: raw poses from the anchor, per-frame changes and root steps.

    anchor (..., J, 6) raw ``P_1``; change (..., T, J, 6) raw per-frame changes (root horizontal
    channels ignored); steps (..., T, 2) root displacements. ``previous`` (..., T, J, 6) gives each
    frame's previous pose (teacher forcing: the true previous frame); without it the changes are
    integrated from the anchor (a rollout; frame 1 is the anchor when its change is 0). ``leak``:
    see :func:`frame_changes`; ``heading``: the steps are in the root's heading frame
    (:func:`root_displacements`). Returns (..., T, J, 6).
    """
    change = change.clone()
    if heading and previous is not None:
        steps = turn_planar(steps, heading_change(previous[..., 0, :3], anchor[..., 0, :3]))
    change[..., 0, ROOT_PLANAR[0]] = steps[..., 0]
    change[..., 0, ROOT_PLANAR[1]] = steps[..., 1]
    if previous is not None:
        return leaked(previous, anchor.unsqueeze(-3), leak) + change
    poses = anchor.unsqueeze(-3) + leaky_cumsum(change, leak)
    return place_root(poses, steps, anchor, anchor) if heading else poses
