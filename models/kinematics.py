"""Differentiable forward kinematics and sparse linear blend skinning (torch).

FK walks the tree one depth level at a time, so a frame batch costs ``depth`` batched matmuls rather
than ``J``. LBS gathers only each vertex's top-k joints: memory O(T N k), never the dense ``N x J``.
"""

from __future__ import annotations

import numpy as np
import torch

from .rotations import axis_angle_to_matrix


def depth_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Joint indices grouped by depth (roots first); parents must precede children."""
    parents = np.asarray(parents)
    depth = np.zeros(len(parents), dtype=np.int64)
    for j, p in enumerate(parents):
        depth[j] = 0 if p < 0 else depth[p] + 1
    return [np.flatnonzero(depth == d) for d in range(int(depth.max(initial=0)) + 1)]


def rigid_matrix(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) and (..., 3) -> (..., 4, 4)."""
    top = torch.cat([rotation, translation.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def forward_kinematics(
    local: torch.Tensor, parents: np.ndarray, levels: list[np.ndarray] | None = None
) -> torch.Tensor:
    """World transforms from local ones.

    Parameters
    ----------
    local : (..., J, 4, 4) local joint transforms
    parents : (J,) parent indices, -1 for roots, parents before children

    Returns
    -------
    (..., J, 4, 4) joint-to-world transforms
    """
    levels = depth_levels(parents) if levels is None else levels
    parents_t = torch.as_tensor(np.asarray(parents), dtype=torch.long, device=local.device)
    world = local.clone()
    for level in levels[1:]:
        idx = torch.as_tensor(level, dtype=torch.long, device=local.device)
        # Out-of-place update keeps autograd happy; each level reads only finished parents.
        world = world.index_copy(-3, idx, world.index_select(-3, parents_t[idx]) @ local.index_select(-3, idx))
    return world


def forward_kinematics_padded(local: torch.Tensor, parents: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """World transforms of a batch of different skeletons padded to one joint count.

    Parameters
    ----------
    local : (B, J, 4, 4) local joint transforms
    parents : (B, J) long parent indices (-1 for roots and padding), parents before children
    depth : (B, J) long joint depths (root 0)

    Returns
    -------
    (B, J, 4, 4) joint-to-world transforms (:func:`forward_kinematics` per skeleton, in one pass
    per depth level of the deepest skeleton)
    """
    world = local
    gather = parents.clamp(min=0)[..., None, None].expand_as(local)  # (B, J, 4, 4)
    for level in range(1, int(depth.max()) + 1 if depth.numel() else 1):
        posed = torch.gather(world, 1, gather) @ local
        world = torch.where((depth == level)[..., None, None], posed, world)
    return world


def pose_to_local(pose: torch.Tensor) -> torch.Tensor:
    """The paper's per-joint pose (..., J, 6) = (axis-angle, translation) -> (..., J, 4, 4)."""
    return rigid_matrix(axis_angle_to_matrix(pose[..., :3]), pose[..., 3:])


def skin(
    rest: torch.Tensor, skin_matrices: torch.Tensor, weight_indices: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Sparse LBS: ``v_i = sum_k w_ik S_{j_ik} r_i``.

    Parameters
    ----------
    rest : (N, 3) rest vertices
    skin_matrices : (..., J, 4, 4) world-from-rest transforms ``G_j B_j^-1``
    weight_indices : (N, K) long; weights : (N, K)

    Returns
    -------
    (..., N, 3)
    """
    mats = skin_matrices[..., :3, :]  # (..., J, 3, 4)
    blended = None
    for k in range(weight_indices.shape[1]):
        term = weights[:, k, None, None] * mats.index_select(-3, weight_indices[:, k])  # (..., N, 3, 4)
        blended = term if blended is None else blended + term
    return (blended[..., :3] @ rest.unsqueeze(-1)).squeeze(-1) + blended[..., 3]
