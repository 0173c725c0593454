"""Curve-skeleton extraction from a solid voxelisation: a geodesic level-set (Reeb-graph) tree.

Geodesic distance from a root voxel near the centre of mass is cut into bands; every connected
piece of a band is a node at its centroid (on a tube, a band piece is a cross-section slab, so its
centroid lies on the tube's axis). A node's parent is the piece that holds the shortest-path
predecessor of its closest voxel, which makes the node graph a tree rooted at the root voxel's
piece. The tree is then pruned of short side branches and resampled into joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from scipy.spatial import cKDTree

from .mesh import VoxelGrid, voxel_graph


@dataclass
class Skeleton:
    """A rooted joint tree.

    Attributes
    ----------
    positions : (J, 3) float64 joint positions
    parents : (J,) int64, -1 for the root; parents precede their children
    radii : (J,) local thickness (distance to the surface) at each joint
    """

    positions: np.ndarray
    parents: np.ndarray
    radii: np.ndarray

    @property
    def num_joints(self) -> int:
        """J, the joint count."""
        return len(self.parents)


def reeb_tree(grid: VoxelGrid, band: float = 2.0, root_hint: np.ndarray | None = None) -> Skeleton:
    """The level-set tree of the solid (one node per band piece), before simplification.

    Parameters
    ----------
    grid : solid voxels
    band : band width in voxels
    root_hint : (3,) point the root should be near (default: the solid's centre of mass)
    """
    index, graph = voxel_graph(grid)
    centres = grid.centres(index)
    from .voxel_kernels import distance_transform, same_label_components  # numba: where the geometric rigger runs

    depth_grid = distance_transform(grid.solid) * grid.size
    depth = depth_grid[index[:, 0], index[:, 1], index[:, 2]]
    graph = _bridge_components(graph, centres)
    target = centres.mean(axis=0) if root_hint is None else np.asarray(root_hint, dtype=np.float64)
    # Prefer a deep voxel near the centre of mass (the centre of mass of a bent body can be
    # outside it, or on a thin part).
    root = int(np.argmin(np.linalg.norm(centres - target, axis=1) - 0.5 * depth))
    dist, pred = scipy.sparse.csgraph.dijkstra(graph, directed=False, indices=root, return_predecessors=True)
    reach = np.isfinite(dist)
    dist = np.where(reach, dist, dist[reach].max())
    band_of = np.floor(dist / (band * grid.size)).astype(np.int64)
    # Pieces: connected components of the edges inside one band.
    n_nodes, piece = same_label_components(graph.indptr, graph.indices, band_of)
    counts = np.bincount(piece, minlength=n_nodes).astype(np.float64)
    positions = (
        np.stack([np.bincount(piece, weights=centres[:, a], minlength=n_nodes) for a in range(3)], -1) / counts[:, None]
    )
    # Thickness of a piece: its deepest voxel, or the radius of a disc with its cross-section
    # (a slab of one band's width); the second is what tells a shell of a ball from a thin tube.
    radii = np.zeros(n_nodes)
    np.maximum.at(radii, piece, depth)
    radii = np.maximum(radii, np.sqrt(counts * grid.size**2 / (band * np.pi)))
    # The closest voxel of each piece, and the piece of its predecessor.
    order = np.lexsort((dist, piece))
    first = order[np.r_[0, np.flatnonzero(np.diff(piece[order])) + 1]]
    parent = np.full(n_nodes, -1, dtype=np.int64)
    p = pred[first]
    has = p >= 0
    parent[piece[first[has]]] = piece[p[has]]
    parent[piece[root]] = -1
    # Pieces whose predecessor chain fails (unreachable voxels) hang from the root.
    orphan = (parent < 0) & (np.arange(n_nodes) != piece[root])
    parent[orphan] = piece[root]
    return _topological(positions, parent, radii, piece[root])


def _bridge_components(graph: scipy.sparse.csr_matrix, centres: np.ndarray) -> scipy.sparse.csr_matrix:
    """Join every voxel component to the largest one by its closest voxel pair (separate parts)."""
    from .voxel_kernels import same_label_components

    one_label = np.zeros(graph.shape[0], dtype=np.int64)  # every edge counts: plain connected components
    n, label = same_label_components(graph.indptr, graph.indices, one_label)
    if n == 1:
        return graph
    main = int(np.argmax(np.bincount(label)))
    main_idx = np.flatnonzero(label == main)
    others = np.flatnonzero(label != main)
    d, j = cKDTree(centres[main_idx]).query(centres[others])
    # Per component, its voxel closest to the main component.
    order = np.lexsort((d, label[others]))
    first = order[np.r_[0, np.flatnonzero(np.diff(label[others][order])) + 1]]
    extra = scipy.sparse.coo_matrix(
        (np.maximum(d[first], 1e-12), (others[first], main_idx[j[first]])), shape=graph.shape
    )
    return (graph + extra).tocsr()


def _topological(positions: np.ndarray, parent: np.ndarray, radii: np.ndarray, root: int) -> Skeleton:
    """Renumber a parent array so that parents precede children (breadth-first from ``root``)."""
    n = len(parent)
    children = _children(parent)
    order = [root]
    seen = np.zeros(n, dtype=bool)
    seen[root] = True
    head = 0
    while head < len(order):
        node = order[head]
        head += 1
        for c in children[node]:
            if not seen[c]:
                seen[c] = True
                order.append(c)
    order = np.array(order, dtype=np.int64)
    new = np.full(n, -1, dtype=np.int64)
    new[order] = np.arange(len(order))
    par = np.where(parent[order] >= 0, new[np.maximum(parent[order], 0)], -1)
    par[0] = -1
    return Skeleton(positions[order], par, radii[order])


def _children(parent: np.ndarray) -> list[list[int]]:
    children: list[list[int]] = [[] for _ in range(len(parent))]
    for c, p in enumerate(parent):
        if p >= 0:
            children[int(p)].append(c)
    return children


def prune(tree: Skeleton, ratio: float, min_length: float) -> Skeleton:
    """Remove side branches shorter than ``ratio`` x the radius at their fork plus ``min_length``.

    A branch's length is the longest path from the fork to a leaf below it; the longest child of
    a fork is always kept, so pruning never shortens a limb, it only removes bumps.
    """
    parent = tree.parents
    n = len(parent)
    seg = np.zeros(n)
    seg[1:] = np.linalg.norm(tree.positions[1:] - tree.positions[parent[1:]], axis=1)
    height = np.zeros(n)
    for j in range(n - 1, 0, -1):  # children come after parents
        p = parent[j]
        height[p] = max(height[p], height[j] + seg[j])
    keep = np.ones(n, dtype=bool)
    children = _children(parent)
    for j in range(n):
        if not keep[j] or len(children[j]) < 2:
            continue
        lengths = np.array([height[c] + seg[c] for c in children[j]])
        limit = ratio * tree.radii[j] + min_length
        longest = int(np.argmax(lengths))
        for k, c in enumerate(children[j]):
            if k != longest and lengths[k] < limit:
                keep[c] = False
    for j in range(1, n):  # a dropped node drops its subtree
        if not keep[parent[j]]:
            keep[j] = False
    return _subset(tree, keep)


def _subset(tree: Skeleton, keep: np.ndarray) -> Skeleton:
    new = np.cumsum(keep) - 1
    par = tree.parents[keep]
    par = np.where(par >= 0, new[np.maximum(par, 0)], -1)
    return Skeleton(tree.positions[keep], par, tree.radii[keep])


@dataclass
class _Paths:
    """A tree cut at its key nodes (root, forks, leaves) into polylines, in the order
    :func:`resample` numbers their joints; independent of the spacing, so the bisection in
    :func:`simplify` cuts the tree once.

    Attributes
    ----------
    root_position : (3,); root_radius : float
    start, end : key node each path starts and ends at (tree node indices)
    points : (L_k, 3) node centroids along path k; radii : (L_k,); cum : (L_k,) arc length
    """

    root_position: np.ndarray
    root_radius: float
    start: list[int]
    end: list[int]
    points: list[np.ndarray]
    radii: list[np.ndarray]
    cum: list[np.ndarray]


def _cut(tree: Skeleton) -> _Paths:
    parent = tree.parents
    n = len(parent)
    children = _children(parent)
    key = np.array([j == 0 or len(children[j]) != 1 for j in range(n)])
    paths = _Paths(tree.positions[0], float(tree.radii[0]), [], [], [], [], [])
    # Walk every path that starts at a key node and runs down to the next key node.
    stack = [0]
    while stack:
        start = stack.pop()
        for c in children[start]:
            path = [start, c]
            while not key[path[-1]]:
                path.append(children[path[-1]][0])
            pts = tree.positions[path]
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            paths.start.append(start)
            paths.end.append(path[-1])
            paths.points.append(pts)
            paths.radii.append(tree.radii[path])
            paths.cum.append(np.concatenate([[0.0], np.cumsum(seg)]))
            stack.append(path[-1])
    return paths


def _place(paths: _Paths, spacing: float) -> Skeleton:
    """Joints every ``spacing`` along the cut paths (see :func:`resample`)."""
    positions: list[np.ndarray] = [paths.root_position[None]]
    radii: list[np.ndarray] = [np.array([paths.root_radius])]
    parents: list[np.ndarray] = [np.array([-1])]
    joint_of = {0: 0}
    count_so_far = 1
    for start, end, pts, rad, cum in zip(paths.start, paths.end, paths.points, paths.radii, paths.cum, strict=True):
        length = cum[-1]
        count = max(round(length / spacing), 1)
        s = length * np.arange(1, count + 1) / count
        positions.append(np.stack([np.interp(s, cum, pts[:, a]) for a in range(3)], axis=-1))
        radii.append(np.interp(s, cum, rad))
        # The path's joints form a chain hanging from the joint at its start.
        chain = np.arange(count_so_far - 1, count_so_far + count - 1)
        chain[0] = joint_of[start]
        parents.append(chain)
        count_so_far += count
        joint_of[end] = count_so_far - 1
    return Skeleton(np.concatenate(positions), np.concatenate(parents).astype(np.int64), np.concatenate(radii))


def resample(tree: Skeleton, spacing: float) -> Skeleton:
    """Joints at the root, the forks and the leaves, and every ``spacing`` along the paths between.

    Intermediate joints are placed by arc length on the polyline of node centroids, so they stay
    on the medial path.
    """
    return _place(_cut(tree), spacing)


def merge_close(tree: Skeleton, distance: float) -> Skeleton:
    """Collapse every joint that lies within ``distance`` of its parent into the parent."""
    parent = tree.parents.copy()
    n = len(parent)
    # Sequential (a joint merges into where its parent went); Python floats, not per-joint numpy calls.
    pos = tree.positions.tolist()
    parent_list = parent.tolist()
    target_list = list(range(n))
    for j in range(1, n):
        p = target_list[parent_list[j]]
        if math.dist(pos[j], pos[p]) < distance:
            target_list[j] = p
    target = np.array(target_list, dtype=np.int64)
    keep = target == np.arange(n)
    par = np.where(parent >= 0, target[np.maximum(parent, 0)], -1)
    new = np.cumsum(keep) - 1
    out_par = np.where(par[keep] >= 0, new[np.maximum(par[keep], 0)], -1)
    return Skeleton(tree.positions[keep], out_par, tree.radii[keep])


def total_length(tree: Skeleton) -> float:
    """Sum of the tree's bone lengths (0 for a single joint)."""
    return (
        float(np.linalg.norm(tree.positions[1:] - tree.positions[tree.parents[1:]], axis=1).sum())
        if tree.num_joints > 1
        else 0.0
    )


def simplify(
    tree: Skeleton, max_joints: int, target_joints: int, prune_ratio: float, min_branch: float, merge_distance: float
) -> Skeleton:
    """Prune, then resample with the spacing that gives about ``target_joints`` (<= ``max_joints``).

    Pruning gets stronger when the forks and leaves alone would exceed ``max_joints``.
    """
    pruned = prune(tree, prune_ratio, min_branch)
    strength = 1.0
    while _key_count(pruned) > max_joints:
        strength *= 1.5
        pruned = prune(tree, prune_ratio * strength, min_branch * strength)
    length = max(total_length(pruned), 1e-12)
    lo, hi = length / (8 * max(target_joints, 2)), length
    best = None
    paths = _cut(pruned)
    for _ in range(40):  # bisection on the spacing for the joint count
        mid = np.sqrt(lo * hi)
        out = merge_close(_place(paths, mid), merge_distance)
        if out.num_joints > target_joints:
            lo = mid
        else:
            hi = mid
            best = out
        if hi / lo < 1.01:
            break
    if best is None or best.num_joints > max_joints:
        best = merge_close(_place(paths, hi), merge_distance)
    return best


def _key_count(tree: Skeleton) -> int:
    children = np.bincount(tree.parents[tree.parents >= 0], minlength=tree.num_joints)
    return int(1 + np.sum(children[1:] != 1))
