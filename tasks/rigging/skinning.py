"""Skinning weights: bone heat (Baran & Popovic 2007) and sparse top-k weight tables."""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from .mesh import VoxelGrid, connected_parts, cotangent_laplacian


def bones_of(positions: np.ndarray, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bone segments of a joint tree: one per non-root joint, driven by its parent.

    Returns
    -------
    start, end : (B, 3) segment end points (parent joint, child joint)
    owner : (B,) joint index whose transform moves the bone (the parent)
    """
    child = np.flatnonzero(parents >= 0)
    return positions[parents[child]], positions[child], parents[child]


def point_segment_distance(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances from (N, 3) points to (B,) segments, and the closest points.

    Returns
    -------
    dist : (N, B); closest : (N, B, 3)
    """
    d = end - start  # (B, 3)
    len2 = np.maximum(np.einsum("bi,bi->b", d, d), 1e-300)
    t = np.clip(((points[:, None, :] - start[None]) * d[None]).sum(-1) / len2, 0.0, 1.0)
    closest = start[None] + t[..., None] * d[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1), closest


def bone_heat(
    vertices: np.ndarray,
    faces: np.ndarray,
    positions: np.ndarray,
    parents: np.ndarray,
    grid: VoxelGrid | None,
    candidates: int = 4,
    samples: int = 12,
) -> np.ndarray:
    """Bone-heat weights: solve (L + M H) w_j = M H p_j on the surface for every joint j.

    ``H_ii = 1 / d_i^2`` with ``d_i`` the distance from vertex i to its nearest *visible* bone
    (the segment to it stays inside the solid ``grid``) and ``p_ij = 1`` when that bone is
    driven by joint j. Vertices that see no bone get no heat source and take their weights by
    diffusion alone; a connected part where no vertex sees a bone falls back to plain nearest
    bones, so every part gets weights.

    Parameters
    ----------
    vertices : (M, 3); faces : (F, 3)
    positions : (J, 3) joint positions; parents : (J,)
    grid : solid voxels for the visibility test (None: every bone is visible)
    candidates : nearest bones tried per vertex for visibility

    Returns
    -------
    (M, J) dense weights, rows summing to 1 (leaf joints drive no bone and get 0)
    """
    m, j = len(vertices), len(parents)
    if j == 1 or not np.any(parents >= 0):
        return np.ones((m, 1)) if j == 1 else np.eye(j)[np.zeros(m, dtype=np.int64)]
    start, end, owner = bones_of(positions, parents)
    dist, closest = point_segment_distance(vertices, start, end)
    k = min(candidates, len(owner))
    order = np.argsort(dist, axis=1)[:, :k]  # (M, k) nearest bones first
    rows = np.arange(m)
    chosen = np.full(m, -1, dtype=np.int64)
    if grid is None:
        chosen = order[:, 0]
    else:
        # One-voxel dilation: surface vertices and bones on thin parts sit in boundary voxels.
        solid = _dilate(grid.solid)
        u = np.linspace(0.0, 1.0, samples)[1:]  # the vertex end is on the surface anyway
        for c in range(k):
            todo = chosen < 0
            if not todo.any():
                break
            b = order[todo, c]
            a = vertices[todo]
            q = closest[rows[todo], b]
            pts = a[:, None, :] + u[None, :, None] * (q - a)[:, None, :]
            visible = grid.contains(pts, solid).all(axis=1)
            chosen[np.flatnonzero(todo)[visible]] = b[visible]
    n_parts, part = connected_parts(m, faces)
    blind_parts = np.flatnonzero(np.bincount(part[chosen >= 0], minlength=n_parts) == 0)
    if len(blind_parts):
        blind = np.isin(part, blind_parts)
        chosen[blind] = order[blind, 0]
    seen = chosen >= 0
    d = np.where(seen, dist[rows, np.maximum(chosen, 0)], np.inf)
    scale = np.median(d[seen]) if seen.any() else 1.0
    heat = np.where(seen, 1.0 / np.maximum(d, 1e-3 * scale) ** 2, 0.0)
    lap, mass = cotangent_laplacian(vertices, faces)
    mh = mass * heat
    # Isolated vertices (no faces) have no Laplacian row: give them their own heat source.
    lonely = np.asarray(abs(lap).sum(axis=1)).ravel() == 0
    mh = np.where(lonely & (mh == 0), 1.0, mh)
    system = (lap + scipy.sparse.diags(mh)).tocsc()
    rhs = np.zeros((m, j))
    src = np.flatnonzero(seen | lonely)
    own = owner[np.where(chosen[src] >= 0, chosen[src], order[src, 0])]
    rhs[src, own] = mh[src]
    used = np.unique(own)
    weights = np.zeros((m, j))
    lu = scipy.sparse.linalg.splu(system, permc_spec="MMD_AT_PLUS_A")  # symmetric ordering
    for joint in used:  # one right-hand side at a time: SuperLU's blocked solve is slower
        weights[:, joint] = lu.solve(rhs[:, joint])
    weights = np.clip(weights, 0.0, None)
    total = weights.sum(axis=1, keepdims=True)
    fallback = total[:, 0] <= 1e-12
    if fallback.any():
        weights[fallback] = 0.0
        weights[fallback, owner[order[fallback, 0]]] = 1.0
        total = weights.sum(axis=1, keepdims=True)
    return weights / total


def _dilate(solid: np.ndarray) -> np.ndarray:
    """Dilation by the full 3x3x3 box, as three one-voxel dilations along the axes (the box is
    separable; same result as ``scipy.ndimage.binary_dilation``, several times faster)."""
    out = solid
    for axis in range(3):
        grown = np.moveaxis(out.copy(), axis, 0)
        view = np.moveaxis(out, axis, 0)
        grown[1:] |= view[:-1]
        grown[:-1] |= view[1:]
        out = np.moveaxis(grown, 0, axis)
    return out


def top_k(dense: np.ndarray, k: int, min_weight: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Dense (N, J) weights -> the ``k`` largest per row, tiny ones dropped, renormalised.

    Returns
    -------
    indices : (N, k) int32 (unused slots repeat the row's strongest joint with weight 0)
    weights : (N, k) float32, rows sum to 1
    """
    j = dense.shape[1]
    k = max(1, min(int(k), j))
    idx = np.argsort(-dense, axis=1)[:, :k]
    w = np.take_along_axis(dense, idx, axis=1)
    w = np.where(w >= min_weight * w[:, :1], w, 0.0)
    w[:, 0] = np.maximum(w[:, 0], 1e-12)  # every row keeps its strongest joint
    w = w / w.sum(axis=1, keepdims=True)
    idx = np.where(w > 0, idx, idx[:, :1])
    return idx.astype(np.int32), w.astype(np.float32)
