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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

MAX_JOINTS = 96
POSE_DIM = 6
CODE_PARTS = 5  # index, depth, parent, child count, joint count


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
        code = CODE_PARTS * 2 * c.pos_freqs
        self.in_pose = nn.Linear(c.pose_dim, c.hidden)
        self.in_code = nn.Linear(code, c.hidden, bias=False)
        self.enc_mlp = _mlp(c.hidden, c.hidden, c.hidden, c.enc_layers)
        self.proj = nn.Sequential(nn.LayerNorm(c.hidden), nn.Linear(c.hidden, c.latent_dim))
        self.dec_mlp = _mlp(c.latent_dim + code, c.hidden, c.pose_dim, c.dec_layers)
        if c.gated:
            r = c.hidden
            self.enc_gate = nn.Linear(code, r)  # joint-specific first layer: W_out (g(pos) * W_in P)
            self.enc_gate_in = nn.Linear(c.pose_dim, r, bias=False)
            self.enc_gate_out = nn.Linear(r, c.hidden, bias=False)
            self.dec_gate = nn.Linear(code, r)  # joint-specific read-out: V_out (g'(pos) * V_in z)
            self.dec_gate_in = nn.Linear(c.latent_dim, r, bias=False)
            self.dec_gate_out = nn.Linear(r, c.pose_dim)

    def code(self, parents: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(..., J) structure -> (..., J, E) joint codes (compute once per skeleton, reuse per frame)."""
        return joint_code(parents, depth, mask, self.config.pos_freqs)

    def encode(self, poses: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """poses (..., J, 6), code (..., J, E) and mask (..., J) broadcastable -> z (..., D)."""
        m = mask.unsqueeze(-1)  # (..., J, 1)
        poses = torch.where(m, poses, torch.zeros((), dtype=poses.dtype, device=poses.device))
        h = self.in_pose(poses) + self.in_code(code)  # (..., J, H)
        if self.config.gated:
            h = h + self.enc_gate_out(self.enc_gate(code) * self.enc_gate_in(poses))
        h = self.enc_mlp(F.gelu(h))
        h = torch.where(m, h, torch.zeros((), dtype=h.dtype, device=h.device))
        pooled = h.sum(-2) / m.sum(-2).clamp(min=1).to(h.dtype)  # (..., H)
        return self.proj(pooled)  # (..., D)

    def decode(self, z: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """z (..., D), code (..., J, E), mask (..., J) -> poses (..., J, 6), zero at padded joints."""
        J = code.shape[-2]
        lead = torch.broadcast_shapes(z.shape[:-1], code.shape[:-2])
        zj = z.unsqueeze(-2).expand(lead + (J, z.shape[-1]))
        cj = code.expand(lead + code.shape[-2:])
        out = self.dec_mlp(torch.cat([zj, cj], dim=-1))  # (..., J, 6)
        if self.config.gated:
            out = out + self.dec_gate_out(self.dec_gate(cj) * self.dec_gate_in(z).unsqueeze(-2))
        return torch.where(mask.unsqueeze(-1), out, torch.zeros((), dtype=out.dtype, device=out.device))

    def forward(self, poses: torch.Tensor, code: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (reconstruction (..., J, 6), masked MSE loss)."""
        recon = self.decode(self.encode(poses, code, mask), code, mask)
        return recon, masked_pose_mse(recon, poses, mask)
