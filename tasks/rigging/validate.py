"""Rig validity (success criterion i): a list of named problems, empty when the rig is usable."""

from __future__ import annotations

import numpy as np

from ...data_schemas.rig import Rig

# Every name validate_rig can return, in the order it reports them.
PROBLEMS = (
    "no_joints",
    "too_many_joints",
    "no_root",
    "multiple_roots",
    "parent_out_of_range",
    "cycle",
    "parent_out_of_order",
    "disconnected",
    "nan",
    "degenerate_bind",
    "zero_length_bone",
    "no_vertices",
    "weight_index_out_of_range",
    "negative_weight",
    "vertex_without_influence",
    "weights_not_normalized",
)


def validate_rig(
    rig: Rig, max_joints: int = 96, weight_tolerance: float = 1e-3, bone_tolerance: float = 1e-6
) -> list[str]:
    """Problems of a rig, by name (see :data:`PROBLEMS`); an empty list means valid.

    Parameters
    ----------
    rig : the rig to check (a file's own rig too: several roots are reported, not fixed)
    max_joints : the joint budget
    weight_tolerance : how far a vertex's weight sum may be from 1
    bone_tolerance : a bone shorter than this fraction of the rest mesh's bounding-box diagonal
        has zero length

    Notes
    -----
    ``cycle``: following parents from some joint never reaches a root.
    ``parent_out_of_order``: a parent listed after its child (the FK and the fitter need
    parents first). ``disconnected``: the joints form more than one tree (several roots).
    """
    found: set[str] = set()
    j = rig.num_joints
    parents = rig.parents.astype(np.int64)
    if j == 0:
        found.add("no_joints")
    if j > max_joints:
        found.add("too_many_joints")
    roots = np.flatnonzero(parents < 0)
    if j and len(roots) == 0:
        found.add("no_root")
    if len(roots) > 1:
        found.update(("multiple_roots", "disconnected"))
    if np.any(parents >= j) or np.any(parents < -1):
        found.add("parent_out_of_range")
    safe = np.where((parents >= 0) & (parents < j), parents, -1)
    if np.any(safe >= np.arange(j)):
        found.add("parent_out_of_order")
    if j and _has_cycle(safe):
        found.add("cycle")
    finite = (
        np.isfinite(rig.bind_matrices).all() and np.isfinite(rig.rest_vertices).all() and np.isfinite(rig.weights).all()
    )
    if not finite:
        found.add("nan")
    if (
        j
        and np.isfinite(rig.bind_matrices).all()
        and np.any(np.abs(np.linalg.det(rig.bind_matrices[:, :3, :3])) < 1e-12)
    ):
        found.add("degenerate_bind")
    if j and np.isfinite(rig.bind_matrices).all():
        pos = rig.rest_joint_positions
        child = np.flatnonzero((safe >= 0) & (safe != np.arange(j)))  # a self-parent is a cycle
        scale = rig_diagonal(rig.rest_vertices, pos)
        if len(child) and np.any(np.linalg.norm(pos[child] - pos[safe[child]], axis=1) <= bone_tolerance * scale):
            found.add("zero_length_bone")
    n = rig.rest_vertices.shape[0]
    if n == 0:
        found.add("no_vertices")
    else:
        idx, w = rig.weight_indices, rig.weights.astype(np.float64)
        bad_index = (idx < 0) | (idx >= j)
        if np.any(bad_index & (w != 0)):
            found.add("weight_index_out_of_range")
        if np.any(w < 0):
            found.add("negative_weight")
        if np.isfinite(w).all():
            live = np.where(bad_index, 0.0, np.clip(w, 0.0, None))
            if np.any(live.sum(axis=1) <= 0):
                found.add("vertex_without_influence")
            if np.any(np.abs(w.sum(axis=1) - 1.0) > weight_tolerance):
                found.add("weights_not_normalized")
    return [p for p in PROBLEMS if p in found]


def _has_cycle(parents: np.ndarray) -> bool:
    """True when walking up from some joint never reaches a root (vectorised pointer jumping)."""
    j = len(parents)
    up = parents.copy()
    root = up < 0
    up = np.where(root, np.arange(j), up)  # roots point at themselves
    for _ in range(int(np.ceil(np.log2(max(j, 2)))) + 1):
        up = up[up]
    return bool(np.any(~root[up]))


def rig_diagonal(vertices: np.ndarray, joints: np.ndarray) -> float:
    """Bounding-box diagonal of the finite (N, 3) ``vertices`` (of the (J, 3) ``joints`` when there
    are none); 1 when it is empty or zero. The length that rig tolerances are fractions of."""
    pts = vertices if len(vertices) else joints
    pts = pts[np.isfinite(pts).all(axis=1)] if len(pts) else pts
    if len(pts) == 0:
        return 1.0
    d = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    return d if d > 0 else 1.0
