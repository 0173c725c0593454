"""The ``source`` rig: the skin a file already has (glTF / FBX), tidied of redundant joints."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.rig import Rig
from ..ingest.base import ReadResult


def source_rig(source: ReadResult | Rig | str | os.PathLike[str] | None, name: str = "file") -> Rig:
    """The file's own rig.

    Parameters
    ----------
    source : a reader's result, a rig, a path to a rigged GLB/glTF/FBX, or None
    name : what to call the source in an error

    Raises
    ------
    InputError ``<name>: the file has no skin`` when there is no rig. Several roots (separate
    skeletons, helper nodes) are joined under one new root (:func:`join_roots`). Joints that move no
    vertex and sit exactly on their parent (or, for a root, on its only child) are dropped: files
    often carry such helper nodes (Fox's ``_rootJoint``), and they only add zero-length bones.
    """
    if isinstance(source, (str, os.PathLike)):
        from ..ingest.pipeline import read_mesh_with_rig  # local: pulls in every reader

        name = str(source)
        source = read_mesh_with_rig(Path(source))
    rig = source.rig if isinstance(source, ReadResult) else source
    if rig is None:
        raise InputError(name, "the file has no skin (no rig of its own to use as the source rig)")
    return join_roots(drop_redundant_joints(rig))


def drop_redundant_joints(rig: Rig, tolerance: float = 1e-6) -> Rig:
    """Remove unweighted joints that coincide with their parent or, as a root, with their one child."""
    pos = rig.rest_joint_positions
    scale = max(float(np.ptp(rig.rest_vertices, axis=0).max()) if len(rig.rest_vertices) else 1.0, 1e-12)
    weighted = np.zeros(rig.num_joints, dtype=bool)
    weighted[rig.weight_indices[rig.weights > 0]] = True
    children = [np.flatnonzero(rig.parents == j) for j in range(rig.num_joints)]
    drop = np.zeros(rig.num_joints, dtype=bool)
    for j in range(rig.num_joints):
        p = rig.parents[j]
        if weighted[j]:
            continue
        if (p >= 0 and np.linalg.norm(pos[j] - pos[p]) <= tolerance * scale) or (p < 0 and len(children[j]) == 1 and np.linalg.norm(pos[j] - pos[children[j][0]]) <= tolerance * scale):
            drop[j] = True
    if not drop.any():
        return rig
    # New parent: the nearest kept ancestor (parents precede children, so one pass suffices).
    new_parent = rig.parents.copy()
    for j in range(rig.num_joints):
        p = new_parent[j]
        while p >= 0 and drop[p]:
            p = new_parent[p]
        new_parent[j] = p
    keep = np.flatnonzero(~drop)
    remap = -np.ones(rig.num_joints, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    parents = np.where(new_parent[keep] >= 0, remap[np.maximum(new_parent[keep], 0)], -1)
    indices = np.where(rig.weights > 0, remap[rig.weight_indices], 0)
    return Rig(
        [rig.joint_names[j] for j in keep],
        parents,
        rig.bind_matrices[keep],
        rig.rest_vertices,
        indices,
        rig.weights,
        method=rig.method,
        extra={**rig.extra, "dropped_joints": ",".join(rig.joint_names[j] for j in np.flatnonzero(drop))},
    )


def join_roots(rig: Rig, name: str = "root") -> Rig:
    """One tree from a rig with several roots: a new root joint (no weights) above them all.

    The new joint sits at the mean of the old roots' bind positions with an identity rotation,
    nudged off any old root it would coincide with; indices shift by one.
    """
    roots = np.flatnonzero(rig.parents < 0)
    if len(roots) <= 1:
        return rig
    pos = rig.rest_joint_positions[roots].mean(axis=0)
    gaps = np.linalg.norm(rig.rest_joint_positions[roots] - pos, axis=1)
    if gaps.min() < 1e-9:
        span = np.ptp(rig.rest_vertices, axis=0).max() if len(rig.rest_vertices) else 1.0
        pos = pos + np.array([0.0, -1e-3 * (span or 1.0), 0.0])
    top = np.eye(4)
    top[:3, 3] = pos
    parents = np.concatenate([[-1], np.where(rig.parents < 0, 0, rig.parents + 1)])
    names = [name if name not in rig.joint_names else f"{name}_joined"] + list(rig.joint_names)
    return Rig(
        joint_names=names,
        parents=parents,
        bind_matrices=np.concatenate([top[None], rig.bind_matrices]),
        rest_vertices=rig.rest_vertices,
        weight_indices=rig.weight_indices + 1,
        weights=rig.weights,
        method=rig.method,
        extra={**rig.extra, "joined_roots": str(len(roots))},
    )
