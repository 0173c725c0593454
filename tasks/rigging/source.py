"""The ``source`` rig: the skin a file already has (glTF / FBX), cleaned so that it is one valid tree.

Files as people ship them carry joints that are not part of the deforming skeleton (IK targets,
pole targets, end sites, an armature node on top of the hips), several roots (IK chains kept
outside the hierarchy, separate skeletons) and joints that sit on their parent (a zero-length
bone). Cleaning never changes the deformation: every joint that keeps its weights keeps its bind
matrix, so with the same joint world transforms (:func:`carry_poses`) the cleaned rig's LBS is the
file's, to rounding.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.rig import Rig
from ..ingest.base import ReadResult
from .validate import rig_diagonal

# Joints closer than this fraction of the rest mesh's bounding-box diagonal coincide (the
# ``zero_length_bone`` tolerance of :func:`validate_rig`).
COINCIDENT = 1e-6


def source_rig(source: ReadResult | Rig | str | os.PathLike[str] | None, name: str = "file") -> Rig:
    """The file's own rig, cleaned into one valid tree (:func:`clean_source_rig`).

    Parameters
    ----------
    source : a reader's result, a rig, a path to a rigged GLB/glTF/FBX, or None
    name : what to call the source in an error

    Returns
    -------
    Rig with the file's rest vertices and weights; ``extra`` says what was dropped, re-hung, joined

    Raises
    ------
    InputError ``<name>: the file has no skin`` when there is no rig, or when no joint carries weight.
    """
    if isinstance(source, (str, os.PathLike)):
        from ..ingest.pipeline import read_mesh_with_rig  # local: pulls in every reader

        name = str(source)
        source = read_mesh_with_rig(Path(source))
    rig = source.rig if isinstance(source, ReadResult) else source
    if rig is None:
        raise InputError(name, "the file has no skin (no rig of its own to use as the source rig)")
    if not np.any(rig.weights > 0):
        raise InputError(name, "the file's skin gives no vertex any weight")
    return clean_source_rig(rig)


def joint_weights(rig: Rig) -> np.ndarray:
    """(J,) total skin weight of every joint over all vertices (0: the joint moves no vertex)."""
    live = (rig.weights > 0) & (rig.weight_indices >= 0) & (rig.weight_indices < rig.num_joints)
    return np.bincount(rig.weight_indices[live], weights=rig.weights[live], minlength=rig.num_joints)


def unweighted_subtrees(parents: np.ndarray, weighted: np.ndarray) -> np.ndarray:
    """(J,) bool: joints whose whole subtree moves no vertex.

    Parameters
    ----------
    parents : (J,) parents first; weighted : (J,) bool, the joint itself moves some vertex
    """
    subtree = np.asarray(weighted, dtype=bool).copy()
    for j in range(len(parents) - 1, -1, -1):  # children come after their parents
        if subtree[j] and parents[j] >= 0:
            subtree[parents[j]] = True
    return ~subtree


def drop_unweighted_subtrees(rig: Rig) -> Rig:
    """The rig without the joints whose whole subtree moves no vertex (their poses would be free).

    Parameters
    ----------
    rig : (J joints, parents first)

    Returns
    -------
    Rig with J' <= J joints (the root is kept), renumbered parents first, weights unchanged;
    ``extra["dropped_joints"]`` counts the dropped ones.
    """
    drop = unweighted_subtrees(rig.parents.astype(np.int64), joint_weights(rig) > 0)
    drop[rig.parents < 0] = False
    if not drop.any():
        return rig
    extra = dict(rig.extra) | {"dropped_joints": str(int(drop.sum()))}
    return _subset(rig, ~drop, rig.parents.astype(np.int64), extra)


def clean_source_rig(rig: Rig, tolerance: float = COINCIDENT) -> Rig:
    """One tree of the joints that matter, with the file's skinning unchanged.

    In order:

    1. joints whose whole subtree moves no vertex are dropped (IK and pole targets, end sites,
       helper nodes);
    2. joints that move no vertex and sit on their parent (or, as a root, on their only child) are
       dropped, their children hang from the dropped joint's parent;
    3. a weighted joint that sits on its parent is re-hung from its nearest ancestor that does not
       (or becomes a root): merging it into the parent would be exact only if it never turned
       against the parent, re-hanging it is exact for any motion;
    4. several roots: every root that does not sit on the root of the main tree (the most
       weighted joints, then the most weight) hangs from that root; when one does, all hang from
       a new unweighted root (:func:`join_roots`);
    5. joints are renumbered parents first and weight rows renormalised to sum 1 (as viewers do).

    Parameters
    ----------
    rig : (J joints, N vertices) a file's rig; ``tolerance`` : coincidence distance as a fraction of
        the rest mesh's bounding-box diagonal

    Returns
    -------
    Rig with J' <= J + 1 joints (names and bind matrices of kept joints unchanged), the same N
    vertices, ``extra`` keys ``dropped_joints``, ``rehung_joints``, ``joined_roots`` where they apply.
    """
    file_names = list(rig.joint_names)
    # Joints travel by their index in the file (as their name) so that carry_poses can find them.
    rig = _parents_first(_renamed(rig, [str(i) for i in range(rig.num_joints)]))
    count = rig.num_joints
    parents = rig.parents.astype(np.int64).copy()
    pos = rig.rest_joint_positions
    limit = tolerance * rig_diagonal(rig.rest_vertices, pos)
    own = joint_weights(rig) > 0
    drop = unweighted_subtrees(parents, own)
    children = np.bincount(parents[(parents >= 0) & ~drop], minlength=count)
    for j in range(count):
        if drop[j] or own[j]:
            continue
        p = parents[j]
        if p >= 0 and np.linalg.norm(pos[j] - pos[p]) <= limit:
            drop[j] = True
        elif p < 0 and children[j] == 1:
            only = next(c for c in range(j + 1, count) if parents[c] == j and not drop[c])
            if np.linalg.norm(pos[j] - pos[only]) <= limit:
                drop[j] = True
    new_parent = np.array([_kept_ancestor(parents, drop, j) for j in range(count)])
    rehung = []
    for j in np.flatnonzero(~drop):
        p = new_parent[j]
        if p >= 0 and np.linalg.norm(pos[j] - pos[p]) <= limit:
            while p >= 0 and np.linalg.norm(pos[j] - pos[p]) <= limit:
                p = new_parent[p]
            new_parent[j] = p
            rehung.append(file_names[int(rig.joint_names[j])])
    extra = dict(rig.extra)
    if drop.any():
        extra["dropped_joints"] = ",".join(file_names[int(rig.joint_names[j])] for j in np.flatnonzero(drop))
    if rehung:
        extra["rehung_joints"] = ",".join(rehung)
    cleaned = _normalized(_hang_roots(_subset(rig, ~drop, new_parent, extra), limit))
    source = [int(n) if n.isdigit() else -1 for n in cleaned.joint_names]
    added = "root" if "root" not in file_names else "root_joined"
    cleaned.extra["source_joints"] = ",".join(map(str, source))
    if "root" in cleaned.extra and not cleaned.extra["root"].isdigit():
        cleaned.extra["root"] = added
    elif "root" in cleaned.extra:
        cleaned.extra["root"] = file_names[int(cleaned.extra["root"])]
    return _renamed(cleaned, [file_names[s] if s >= 0 else added for s in source])


def _renamed(rig: Rig, names: list[str]) -> Rig:
    """The same rig with other joint names."""
    return Rig(
        names,
        rig.parents,
        rig.bind_matrices,
        rig.rest_vertices,
        rig.weight_indices,
        rig.weights,
        method=rig.method,
        extra=dict(rig.extra),
    )


def _kept_ancestor(parents: np.ndarray, drop: np.ndarray, joint: int) -> int:
    """The nearest ancestor of ``joint`` that is not dropped (-1: none)."""
    p = parents[joint]
    while p >= 0 and drop[p]:
        p = parents[p]
    return int(p)


def _subset(rig: Rig, keep: np.ndarray, parents: np.ndarray, extra: dict[str, str]) -> Rig:
    """The rig of the ``keep`` joints, hung from ``parents`` (old indices, kept joints only)."""
    if keep.all() and np.array_equal(parents, rig.parents):
        return Rig(
            rig.joint_names,
            parents,
            rig.bind_matrices,
            rig.rest_vertices,
            rig.weight_indices,
            rig.weights,
            method=rig.method,
            extra=extra,
        )
    index = np.flatnonzero(keep)
    remap = -np.ones(rig.num_joints, dtype=np.int64)
    remap[index] = np.arange(len(index))
    new_parents = np.where(parents[index] >= 0, remap[np.maximum(parents[index], 0)], -1)
    return _parents_first(
        Rig(
            [rig.joint_names[j] for j in index],
            new_parents,
            rig.bind_matrices[index],
            rig.rest_vertices,
            _remapped_indices(rig, remap),
            rig.weights,
            method=rig.method,
            extra=extra,
        )
    )


def _remapped_indices(rig: Rig, remap: np.ndarray) -> np.ndarray:
    """(N, K) weight indices through ``remap`` (old joint -> new, -1: gone). Unused slots (weight 0)
    point at joint 0; an index that was out of range, or a weight that is not zero on a joint that is
    gone, becomes -1 so that :func:`validate_rig` still names it (nothing bad is mended in silence)."""
    idx = rig.weight_indices.astype(np.int64)
    inside = (idx >= 0) & (idx < rig.num_joints)
    mapped = np.where(inside, remap[np.where(inside, idx, 0)], -1)
    return np.where(rig.weights == 0, 0, mapped)


def _parents_first(rig: Rig) -> Rig:
    """The same rig renumbered so that parents precede children (unchanged when they already do).

    A rig whose parents form a cycle is returned unchanged (:func:`validate_rig` names the cycle).
    """
    parents = rig.parents.astype(np.int64)
    count = len(parents)
    if np.all(parents < np.arange(count)):
        return rig
    children: list[list[int]] = [[] for _ in range(count)]
    for j, p in enumerate(parents):
        if 0 <= p < count and p != j:
            children[p].append(j)
    order = [int(j) for j in np.flatnonzero((parents < 0) | (parents >= count))]
    head = 0
    while head < len(order):
        order.extend(children[order[head]])
        head += 1
    if len(order) != count:
        return rig
    order_arr = np.array(order)
    remap = np.empty(count, dtype=np.int64)
    remap[order_arr] = np.arange(count)
    new_parents = np.where((parents[order_arr] >= 0) & (parents[order_arr] < count), remap[parents[order_arr]], -1)
    return Rig(
        [rig.joint_names[j] for j in order_arr],
        new_parents,
        rig.bind_matrices[order_arr],
        rig.rest_vertices,
        _remapped_indices(rig, remap),
        rig.weights,
        method=rig.method,
        extra=dict(rig.extra),
    )


def _hang_roots(rig: Rig, limit: float) -> Rig:
    """One root: the other roots hang from the root of the heaviest tree, or from a new root when
    one of them sits on it (a zero-length bone)."""
    roots = np.flatnonzero(rig.parents < 0)
    if len(roots) <= 1:
        return rig
    top = rig.parents.astype(np.int64).copy()
    for j in range(rig.num_joints):  # parents first: each joint's tree root
        top[j] = j if rig.parents[j] < 0 else top[rig.parents[j]]
    weights = joint_weights(rig)
    # The skeleton is the tree with the most weighted joints (a rigid part's joint can carry
    # more weight than the whole body), then the most weight.
    joints = np.bincount(top, weights=weights > 0, minlength=rig.num_joints)[roots]
    mass = np.bincount(top, weights=weights, minlength=rig.num_joints)[roots]
    main = int(roots[np.lexsort((-mass, -joints))[0]])
    pos = rig.rest_joint_positions
    others = roots[roots != main]
    if np.any(np.linalg.norm(pos[others] - pos[main], axis=1) <= limit):
        return join_roots(rig, tolerance=limit / rig_diagonal(rig.rest_vertices, pos))
    parents = rig.parents.astype(np.int64).copy()
    parents[others] = main
    extra = {**rig.extra, "joined_roots": str(len(roots)), "root": rig.joint_names[main]}
    return _parents_first(
        Rig(
            rig.joint_names,
            parents,
            rig.bind_matrices,
            rig.rest_vertices,
            rig.weight_indices,
            rig.weights,
            method=rig.method,
            extra=extra,
        )
    )


def _normalized(rig: Rig) -> Rig:
    """Weight rows scaled to sum 1, as three.js and Blender do at draw time (rows of 0 stay 0)."""
    sums = rig.weights.astype(np.float64).sum(axis=1, keepdims=True)
    off = (sums > 0) & (np.abs(sums - 1.0) > 1e-6)
    if not off.any():
        return rig
    weights = np.where(off, rig.weights / np.where(sums > 0, sums, 1.0), rig.weights)
    extra = {**rig.extra, "renormalized_vertices": str(int(off.sum()))}
    return Rig(
        rig.joint_names,
        rig.parents,
        rig.bind_matrices,
        rig.rest_vertices,
        rig.weight_indices,
        weights,
        method=rig.method,
        extra=extra,
    )


def join_roots(rig: Rig, name: str = "root", tolerance: float = COINCIDENT) -> Rig:
    """One tree from a rig with several roots: a new root joint (no weights) above them all.

    The new joint sits at the mean of the old roots' bind positions with an identity rotation,
    moved 1e-3 of the diagonal down when an old root would sit on it; indices shift by one.

    Parameters
    ----------
    rig : (J joints) a rig with several roots; name : the new joint's name (made unique)
    tolerance : coincidence distance as a fraction of the bounding-box diagonal

    Returns
    -------
    Rig with J + 1 joints, the new root first (unchanged when ``rig`` has one root)
    """
    roots = np.flatnonzero(rig.parents < 0)
    if len(roots) <= 1:
        return rig
    diagonal = rig_diagonal(rig.rest_vertices, rig.rest_joint_positions)
    pos = rig.rest_joint_positions[roots].mean(axis=0)
    if np.linalg.norm(rig.rest_joint_positions[roots] - pos, axis=1).min() <= tolerance * diagonal:
        pos = pos + np.array([0.0, -1e-3 * diagonal, 0.0])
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
        extra={**rig.extra, "joined_roots": str(len(roots)), "root": names[0]},
    )


def carry_poses(file_rig: Rig, rig: Rig, world: np.ndarray) -> np.ndarray:
    """The file's joint world transforms, carried over to the joints of its cleaned rig.

    Kept joints keep their bind matrices, so they take their own world transforms; a root that
    cleaning added moves no vertex and stays at its bind transform.

    Parameters
    ----------
    file_rig : (J joints) the file's rig; rig : (J' joints) ``clean_source_rig(file_rig)``
    world : (T, J, 4, 4) joint world transforms of ``file_rig`` (e.g. ``ReadResult.motion``)

    Returns
    -------
    (T, J', 4, 4) world transforms with ``skin_rig(rig, out) == skin_rig(file_rig, world)``
    """
    world = np.asarray(world, dtype=np.float64)
    if world.shape[1:] != (file_rig.num_joints, 4, 4):
        raise ValueError(f"world transforms {world.shape} do not fit the file rig's {file_rig.num_joints} joints")
    if "source_joints" in rig.extra:
        source = np.array([int(s) for s in rig.extra["source_joints"].split(",")])
    else:  # a rig cleaning left as it was
        source = np.arange(file_rig.num_joints) if rig.num_joints == file_rig.num_joints else None
    if source is None or len(source) != rig.num_joints or source.max(initial=-1) >= file_rig.num_joints:
        raise ValueError("the rig is not a cleaned copy of file_rig (no matching source_joints)")
    out = np.broadcast_to(rig.bind_matrices, world.shape[:1] + rig.bind_matrices.shape).copy()
    kept = source >= 0
    out[:, kept] = world[:, source[kept]]
    return out
