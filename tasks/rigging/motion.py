"""The motion rigger: a rig from the whole training sequence (beyond the paper).

Vertices are clustered by how they move (SSDR, Le & Deng 2014): k-means on vertex trajectories,
then alternating per-cluster rigid fits (Kabsch, every frame at once) and reassignment of every
vertex to the cluster whose motion explains it best, keeping each cluster one connected region.
Clusters become joints: a tree over cluster adjacency (maximum spanning tree by shared boundary,
rooted at the cluster nearest the centre of mass), each joint at the point that moves least
between its cluster and its parent's (the rotation centre). Weights are the exact non-negative,
sum-to-one least-squares blend of each vertex's best few cluster motions; optionally the stage-1
fitter then re-solves the bone motions for these weights and the weights are solved again.

All the clustering works in the sequence's frame-0 unit-cube frame (the frame errors are
measured in); the rig is returned in the sequence's own units.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from scipy.cluster.vq import kmeans2
from scipy.spatial import cKDTree

from ...data_schemas.errors import InputError
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence
from ...models.fitting import (
    FitConfig,
    FitProblem,
    fit,
    nearest_rotation,
    poses_to_world,
)
from .config import RigConfig, assemble_rig
from .mesh import edge_graph, weld

MAX_CLUSTER_POINTS = 8000  # clustering runs on at most this many (welded) vertices
EXACT_BLEND = 5  # weights are solved exactly over at most this many candidate clusters
MIN_CLUSTER_VERTICES = 4  # more clusters than a quarter of the (welded) vertices are never tried


def rig_motion(sequence: MeshSequence, config: RigConfig = RigConfig(), source: str = "sequence") -> Rig:
    """Rig a mesh sequence from its motion.

    Parameters
    ----------
    sequence : (T, N, 3) vertices with fixed topology; frame 0 is the rest mesh
    config : ``motion_clusters`` (joints; doubled, up to ``max_joints`` and a quarter of the
        vertices, while the blend misses by more than ``motion_relative_error`` of the motion's
        largest displacement), ``motion_iterations``, ``motion_frames``, ``motion_refits``,
        ``influences``, ``max_joints``, ``seed``

    Returns
    -------
    Rig with ``method="motion"`` and ``rest_vertices = sequence.vertices[0]``; ``extra`` holds the
    blend's ``relative_error`` and the ``cluster_rounds`` it took.
    """
    sequence.check(source)
    if sequence.frames < 2:
        raise InputError(source, "the motion rigger needs at least 2 frames")
    offset, scale = sequence.normalization()
    frames = _frame_subset(sequence.frames, config.motion_frames)
    traj = (sequence.vertices[frames].astype(np.float64) + offset) * scale  # (T, N, 3)
    # Weld by whole trajectories: coincident rest vertices that move apart stay apart.
    flat = traj.transpose(1, 0, 2).reshape(sequence.num_vertices, -1)
    _, faces, index = weld(flat, sequence.faces, tolerance=1e-6)
    first = np.zeros(index.max() + 1, dtype=np.int64)
    first[index] = np.arange(len(index))
    x = traj[:, first]  # (T, M, 3) welded trajectories
    rest = x[0]
    m = rest.shape[0]
    clusters = int(max(1, min(config.motion_clusters, config.max_joints, m // 12 if m >= 24 else 1)))
    # A rig that leaves much of the motion unexplained gets more clusters (doubling), down to a
    # few vertices per cluster (issue 12: a flat bird's 3 joints missed by 0.157 of a 0.335 motion).
    most = int(max(clusters, min(config.max_joints, m // MIN_CLUSTER_VERTICES)))
    displacement = float(np.linalg.norm(x - x[:1], axis=-1).max())
    graph = _bridged_graph(rest, faces)
    rng = np.random.default_rng(config.seed)
    sample = np.sort(rng.choice(m, MAX_CLUSTER_POINTS, replace=False)) if m > MAX_CLUSTER_POINTS else np.arange(m)
    sub_graph = graph[sample][:, sample] if len(sample) == m else _knn_graph(rest[sample], 8)
    rounds = 0
    while True:
        rounds += 1
        labels, parents, joints, mats, errors = _cluster_rig(x, graph, sample, sub_graph, clusters, config)
        idx, w = blend_weights(
            x, mats, errors, _label_adjacency(graph, labels, len(parents)), labels, config.influences
        )
        relative = blend_error(x, mats, idx, w) / displacement if displacement > 0 else 0.0
        if relative <= config.motion_relative_error or clusters >= most:
            break
        clusters = min(most, 2 * clusters)
    rig = _to_rig(joints, parents, idx, w, index, sequence, offset, scale, frames)
    rig.extra.update(relative_error=f"{relative:.4g}", cluster_rounds=str(rounds))
    for _ in range(config.motion_refits):
        # SSDR's other half: the fitter re-solves every bone's motion for these weights.
        sub = MeshSequence(sequence.vertices[frames], sequence.faces, sequence.times[frames])
        problem = FitProblem.from_sequence(sub, rig, source)
        track = fit(problem, FitConfig(solver="fast"))
        world = poses_to_world(track.poses.astype(np.float64), problem.parents)
        skin = world @ np.linalg.inv(problem.bind)  # (T, J, 4, 4) in the unit-cube frame
        mats = skin.transpose(1, 0, 2, 3)
        errors = cluster_errors(x, mats[:, :, :3, :3], mats[:, :, :3, 3])
        idx, w = blend_weights(
            x, mats, errors, _label_adjacency(graph, labels, len(parents)), labels, config.influences
        )
        rig = _to_rig(joints, parents, idx, w, index, sequence, offset, scale, frames)
    return rig


def _cluster_rig(
    x: np.ndarray,
    graph: scipy.sparse.csr_matrix,
    sample: np.ndarray,
    sub_graph: scipy.sparse.csr_matrix,
    clusters: int,
    config: RigConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cluster the (T, M, 3) welded trajectories into at most ``clusters`` rigid parts and make them a
    joint tree: (M,) labels, (C,) parents, (C, 3) joints, (C, T, 4, 4) motions, (M, C) errors."""
    rest = x[0]
    labels = _cluster(x[:, sample], sub_graph, clusters, config.motion_iterations, config.seed)
    rot, trans = kabsch_clusters(x[:, sample], labels, clusters)
    # Every welded vertex: its best cluster, then one connectivity clean-up on the full graph.
    errors = cluster_errors(x, rot, trans)
    labels = _connected_cleanup(graph, np.argmin(errors, axis=1), errors)
    labels, rot, trans, errors = _compact(labels, rot, trans, errors)
    parents, order = cluster_tree(graph, labels, rest)
    labels = np.argsort(order)[labels]
    rot, trans, errors = rot[order], trans[order], errors[:, order]
    joints = rotation_centres(rest, labels, parents, rot, trans, graph)
    return labels, parents, joints, _as_matrices(rot, trans), errors


def blend_error(x: np.ndarray, mats: np.ndarray, idx: np.ndarray, w: np.ndarray, chunk: int = 2048) -> float:
    """The largest distance between a trajectory and its blend of cluster motions.

    Parameters
    ----------
    x : (T, M, 3) trajectories (frame 0 the rest); mats : (C, T, 4, 4) rest-to-frame motions
    idx, w : (M, K) the blend (:func:`blend_weights`)

    Returns
    -------
    max over frames and vertices of ``|sum_k w_k M_{idx_k,t} x_0 - x_t|``
    """
    worst = 0.0
    for lo in range(0, x.shape[1], chunk):
        part = slice(lo, lo + chunk)
        blended = np.einsum("mk,mktij->mtij", w[part], mats[idx[part]][..., :3, :])  # (m, T, 3, 4)
        pred = np.einsum("mtij,mj->tmi", blended[..., :3], x[0, part]) + blended[..., 3].transpose(1, 0, 2)
        worst = max(worst, float(np.linalg.norm(pred - x[:, part], axis=-1).max()))
    return worst


def _frame_subset(frames: int, limit: int) -> np.ndarray:
    """Evenly spaced frame indices, frame 0 first, at most ``limit`` (>= 2) of them."""
    if frames <= limit:
        return np.arange(frames)
    return np.unique(np.round(np.linspace(0, frames - 1, max(limit, 2))).astype(np.int64))


def _bridged_graph(rest: np.ndarray, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    """Mesh edges plus bridges between nearly touching parts (see :func:`edge_graph`)."""
    if len(faces):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        median = float(np.median(np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)))
        return edge_graph(rest, faces, bridge=max(2.0 * median, 5e-3))
    return _knn_graph(rest, 8)


def _knn_graph(points: np.ndarray, k: int) -> scipy.sparse.csr_matrix:
    """Symmetric k-nearest-neighbour graph of (M, 3) points, weighted by distance."""
    k = min(k + 1, len(points))
    d, nn = cKDTree(points).query(points, k=k)
    rows = np.repeat(np.arange(len(points)), k - 1)
    g = scipy.sparse.coo_matrix((d[:, 1:].ravel() + 1e-12, (rows, nn[:, 1:].ravel())), shape=(len(points),) * 2).tocsr()
    return g.maximum(g.T).tocsr()


# ----------------------------------------------------------------------------------------------
# Rigid clusters


def kabsch_clusters(x: np.ndarray, labels: np.ndarray, clusters: int) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid motion of every cluster from frame 0 to every frame (Kabsch, vectorised).

    Parameters
    ----------
    x : (T, M, 3) trajectories (x[0] is the rest); labels : (M,) cluster of each vertex

    Returns
    -------
    rot : (C, T, 3, 3); trans : (C, T, 3), with ``x_t ~ rot_t @ x_0 + trans_t`` per cluster
    (identity for empty clusters)
    """
    t, m, _ = x.shape
    s = scipy.sparse.csr_matrix((np.ones(m), (labels, np.arange(m))), shape=(clusters, m))
    count = np.maximum(np.asarray(s.sum(axis=1)).ravel(), 1.0)
    rest = x[0]
    r_bar = (s @ rest) / count[:, None]  # (C, 3)
    x_bar = (s @ x.transpose(1, 0, 2).reshape(m, -1)).reshape(clusters, t, 3) / count[:, None, None]
    outer = (x.transpose(1, 0, 2)[:, :, :, None] * rest[:, None, None, :]).reshape(m, -1)  # (M, T*9)
    cov = (s @ outer).reshape(clusters, t, 3, 3) - count[:, None, None, None] * x_bar[..., :, None] * r_bar[
        :, None, None, :
    ]
    # A tiny identity pull keeps degenerate (collinear or single-point) clusters well defined.
    cov = cov + 1e-12 * np.eye(3)
    rot = nearest_rotation(cov)
    trans = x_bar - np.einsum("ctij,cj->cti", rot, r_bar)
    return rot, trans


def cluster_errors(x: np.ndarray, rot: np.ndarray, trans: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Squared error, summed over frames, of moving each vertex with each cluster's motion.

    Expanded as ``|x|^2 + |r|^2 + |t|^2 + 2 r.R^T t - 2 x.R r - 2 x.t`` so that the work is two
    matrix products instead of an (M, C, T, 3) array.

    Parameters
    ----------
    x : (T, M, 3); rot : (C, T, 3, 3); trans : (C, T, 3)

    Returns
    -------
    (M, C) sum_t |rot_ct x_0 + trans_ct - x_t|^2 (clamped at 0 against round-off)
    """
    t, m, _ = x.shape
    c = rot.shape[0]
    rest = x[0]
    rot_flat = rot.reshape(c, -1).T  # (T*9, C)
    trans_flat = trans.reshape(c, -1).T  # (T*3, C)
    per_cluster = np.sum(trans**2, axis=(1, 2))  # (C,)
    rt = np.einsum("ctji,ctj->ci", rot, trans)  # (C, 3) sum_t R^T t
    out = np.empty((m, c))
    for lo in range(0, m, chunk):
        xs = x[:, lo : lo + chunk].transpose(1, 0, 2)  # (n, T, 3)
        r = rest[lo : lo + chunk]
        outer = (xs[:, :, :, None] * r[:, None, None, :]).reshape(len(r), -1)  # (n, T*9)
        e = np.sum(xs**2, axis=(1, 2))[:, None] + t * np.sum(r**2, axis=1)[:, None] + per_cluster[None]
        e += 2.0 * r @ rt.T - 2.0 * outer @ rot_flat - 2.0 * xs.reshape(len(r), -1) @ trans_flat
        out[lo : lo + chunk] = np.maximum(e, 0.0)
    return out


def _cluster(x: np.ndarray, graph: scipy.sparse.csr_matrix, clusters: int, iterations: int, seed: int) -> np.ndarray:
    """SSDR-style rigid clustering of (T, M, 3) trajectories; returns (M,) labels in [0, C)."""
    m = x.shape[1]
    if clusters <= 1:
        return np.zeros(m, dtype=np.int64)
    features = x.transpose(1, 0, 2).reshape(m, -1)
    _, labels = kmeans2(features, clusters, minit="++", seed=seed)
    labels = labels.astype(np.int64)
    min_size = 4
    for _ in range(iterations):
        rot, trans = kabsch_clusters(x, labels, clusters)
        errors = cluster_errors(x, rot, trans)
        new = _connected_cleanup(graph, np.argmin(errors, axis=1), errors)
        new = _reseed(new, errors, x[0], clusters, min_size)
        if np.array_equal(new, labels):
            break
        labels = new
    return labels


def _connected_cleanup(graph: scipy.sparse.csr_matrix, labels: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Keep each cluster's largest connected piece; other pieces join their best neighbour.

    Pieces are grown into from their border inwards: each pass, a vertex of a stray piece that
    touches a kept vertex takes the kept neighbour label that fits its motion best.
    """
    labels = labels.copy()
    coo = graph.tocoo()
    same = labels[coo.row] == labels[coo.col]
    sub = scipy.sparse.coo_matrix((np.ones(int(same.sum())), (coo.row[same], coo.col[same])), shape=graph.shape)
    n, piece = scipy.sparse.csgraph.connected_components(sub, directed=False)
    size = np.bincount(piece, minlength=n)
    piece_label = np.zeros(n, dtype=np.int64)
    piece_label[piece] = labels
    best = np.full(labels.max() + 1, -1)
    order = np.lexsort((-size, piece_label))  # per label, the biggest piece first
    firsts = order[np.r_[0, np.flatnonzero(np.diff(piece_label[order])) + 1]]
    best[piece_label[firsts]] = firsts
    kept = best[labels] == piece
    for _ in range(len(labels)):
        stray = ~kept
        if not stray.any():
            break
        edge = stray[coo.row] & kept[coo.col]
        if not edge.any():
            break  # stray pieces on parts that touch nothing else keep their label
        i, j = coo.row[edge], coo.col[edge]
        cost = errors[i, labels[j]]
        pick = np.lexsort((cost, i))
        first = pick[np.r_[0, np.flatnonzero(np.diff(i[pick])) + 1]]
        labels[i[first]] = labels[j[first]]
        kept[i[first]] = True
    return labels


def _reseed(labels: np.ndarray, errors: np.ndarray, rest: np.ndarray, clusters: int, min_size: int) -> np.ndarray:
    """Give empty or tiny clusters the worst-fitted vertex and its nearest neighbours."""
    labels = labels.copy()
    size = np.bincount(labels, minlength=clusters)
    residual = errors[np.arange(len(labels)), labels]
    for dead in np.flatnonzero(size < min_size):
        worst = int(np.argmax(residual))
        same = np.flatnonzero(labels == labels[worst])
        if len(same) < 2 * min_size:
            continue
        near = same[np.argsort(np.linalg.norm(rest[same] - rest[worst], axis=1))[: max(min_size, len(same) // 4)]]
        labels[near] = dead
        residual[near] = 0.0
    return labels


def _compact(labels: np.ndarray, rot: np.ndarray, trans: np.ndarray, errors: np.ndarray):
    """Drop clusters that lost all their vertices and renumber the rest."""
    used = np.unique(labels)
    remap = np.full(rot.shape[0], -1)
    remap[used] = np.arange(len(used))
    return remap[labels], rot[used], trans[used], errors[:, used]


# ----------------------------------------------------------------------------------------------
# Tree and joints


def _label_adjacency(graph: scipy.sparse.csr_matrix, labels: np.ndarray, clusters: int) -> np.ndarray:
    """(C, C) number of graph edges between every two clusters (0 on the diagonal)."""
    coo = graph.tocoo()
    a, b = labels[coo.row], labels[coo.col]
    diff = a != b
    adj = np.zeros((clusters, clusters))
    np.add.at(adj, (a[diff], b[diff]), 1.0)
    return adj


def cluster_tree(graph: scipy.sparse.csr_matrix, labels: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximum spanning tree of cluster adjacency, rooted at the cluster nearest the centroid.

    Clusters that share no boundary with the rest (separate parts) attach by centroid distance.

    Returns
    -------
    parents : (C,) parent of each cluster in the new (breadth-first) order, -1 for the root
    order : (C,) old cluster index of each new index
    """
    c = labels.max() + 1
    if c == 1:
        return np.array([-1]), np.array([0])
    adj = _label_adjacency(graph, labels, c)
    centroid = (
        np.stack([np.bincount(labels, weights=rest[:, a], minlength=c) for a in range(3)], -1)
        / np.bincount(labels, minlength=c)[:, None]
    )
    gap = np.linalg.norm(centroid[:, None] - centroid[None], axis=-1)
    # Shared-boundary edges always win over centroid links (those cost more than any boundary).
    cost = np.where(adj > 0, 1.0 / (1.0 + adj), 2.0 + gap / (gap.max() + 1e-12))
    np.fill_diagonal(cost, 0.0)
    tree = scipy.sparse.csgraph.minimum_spanning_tree(scipy.sparse.csr_matrix(np.triu(cost)))
    tree = tree + tree.T
    root = int(labels[np.argmin(np.linalg.norm(rest - rest.mean(axis=0), axis=1))])
    order, pred = scipy.sparse.csgraph.breadth_first_order(tree, root, directed=False)
    new = np.empty(c, dtype=np.int64)
    new[order] = np.arange(c)
    parents = np.where(pred[order] >= 0, new[np.maximum(pred[order], 0)], -1)
    return parents, order


def rotation_centres(
    rest: np.ndarray,
    labels: np.ndarray,
    parents: np.ndarray,
    rot: np.ndarray,
    trans: np.ndarray,
    graph: scipy.sparse.csr_matrix,
) -> np.ndarray:
    """Joint positions: the point that moves least between a cluster and its parent cluster.

    Solves ``min_q sum_t |(R_pt - R_ct) q + t_pt - t_ct|^2 + lam |q - b|^2`` where ``b`` is the
    centre of the two clusters' shared boundary; the small ``lam`` picks the point on a hinge's
    axis nearest the boundary and keeps the joint there when the two clusters hardly move
    relative to each other. The root joint sits at its cluster's centroid.

    Returns
    -------
    (C, 3) joint positions in the rest frame
    """
    c = len(parents)
    count = np.bincount(labels, minlength=c)
    centroid = (
        np.stack([np.bincount(labels, weights=rest[:, a], minlength=c) for a in range(3)], -1)
        / np.maximum(count, 1)[:, None]
    )
    coo = graph.tocoo()
    cross = labels[coo.row] != labels[coo.col]
    la, lb = labels[coo.row[cross]], labels[coo.col[cross]]
    mid = 0.5 * (rest[coo.row[cross]] + rest[coo.col[cross]])
    joints = centroid.copy()
    frames = rot.shape[1]
    for j in range(1, c):
        p = parents[j]
        on = ((la == j) & (lb == p)) | ((la == p) & (lb == j))
        b = mid[on].mean(axis=0) if on.any() else 0.5 * (centroid[j] + centroid[p])
        radius = (
            np.linalg.norm(mid[on] - b, axis=1).max()
            if on.sum() > 1
            else 0.5 * np.linalg.norm(centroid[j] - centroid[p])
        )
        d_rot = rot[p] - rot[j]  # (T, 3, 3)
        d_tr = trans[p] - trans[j]
        lam = 1e-3 * frames
        a = np.einsum("tki,tkj->ij", d_rot, d_rot) + lam * np.eye(3)
        rhs = -np.einsum("tki,tk->i", d_rot, d_tr) + lam * b
        q = np.linalg.solve(a, rhs)
        # A centre far outside the boundary region is an artefact of near-parallel motions.
        joints[j] = q if np.linalg.norm(q - b) <= 2.0 * radius + 1e-9 else b
    # Bones need a length: nudge a joint that landed on its parent towards its own cluster.
    eps = 1e-4 * (np.linalg.norm(np.ptp(rest, axis=0)) + 1e-12)
    for j in range(1, c):
        gap = joints[j] - joints[parents[j]]
        if np.linalg.norm(gap) < eps:
            towards = centroid[j] - joints[parents[j]]
            towards = (
                towards / (np.linalg.norm(towards) + 1e-300)
                if np.linalg.norm(towards) > 0
                else np.array([1.0, 0.0, 0.0])
            )
            joints[j] = joints[parents[j]] + eps * towards
    return joints


def _as_matrices(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = rot, trans, 1.0
    return out


# ----------------------------------------------------------------------------------------------
# Weights


def blend_weights(
    x: np.ndarray,
    mats: np.ndarray,
    errors: np.ndarray,
    adjacency: np.ndarray,
    labels: np.ndarray,
    influences: int,
    chunk: int = 1024,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex convex blend of cluster motions that best reproduces the trajectory.

    Candidates are the vertex's own cluster and the clusters bordering it, the best-fitting few
    first; the non-negative, sum-to-one least-squares problem over them is solved exactly by
    trying every support (at most 2^5 - 1 small KKT systems, batched over vertices).

    Parameters
    ----------
    x : (T, M, 3) trajectories; mats : (C, T, 4, 4) rest-to-frame motions per cluster
    errors : (M, C) single-cluster errors (ranks the candidates); adjacency : (C, C)
    labels : (M,) own cluster

    Returns
    -------
    indices, weights : (M, k) with k = min(influences, C)
    """
    m = x.shape[1]
    c = mats.shape[0]
    k = max(1, min(influences, c, EXACT_BLEND))
    allowed = (adjacency > 0) | np.eye(c, dtype=bool)
    ranked = np.where(allowed[labels], errors, np.inf)
    ranked[np.arange(m), labels] = -1.0  # own cluster always first
    cand = np.argsort(ranked, axis=1)[:, :k]  # (M, k)
    valid = np.isfinite(np.take_along_axis(ranked, cand, axis=1))
    out_w = np.zeros((m, k))
    rest = x[0]
    subsets = [s for r in range(1, k + 1) for s in itertools.combinations(range(k), r)]
    for lo in range(0, m, chunk):
        sl = slice(lo, lo + chunk)
        cc, ok = cand[sl], valid[sl]
        r = rest[sl]
        # y[n, a, t, :] = motion of candidate a applied to the rest vertex
        mt = mats[cc]  # (n, k, T, 4, 4)
        y = np.einsum("natij,nj->nati", mt[..., :3, :3], r) + mt[..., :3, 3]
        target = x[:, sl].transpose(1, 0, 2)  # (n, T, 3)
        gram = np.einsum("nati,nbti->nab", y, y)
        lin = np.einsum("nati,nti->na", y, target)
        const = np.einsum("nti,nti->n", target, target)
        best_err = np.full(len(r), np.inf)
        best_w = np.zeros((len(r), k))
        scale = np.einsum("naa->n", gram)[:, None, None] / k + 1e-300
        for s in subsets:
            s = list(s)
            if not ok[:, s].all(axis=1).any():
                continue
            g = gram[:, s][:, :, s]
            n_s = len(s)
            kkt = np.zeros((len(r), n_s + 1, n_s + 1))
            kkt[:, :n_s, :n_s] = g + 1e-10 * scale * np.eye(n_s)
            kkt[:, :n_s, n_s] = 1.0
            kkt[:, n_s, :n_s] = 1.0
            rhs = np.concatenate([lin[:, s], np.ones((len(r), 1))], axis=1)
            sol = np.linalg.solve(kkt, rhs[..., None])[..., 0]
            w = sol[:, :n_s]
            err = np.einsum("na,nab,nb->n", w, g, w) - 2 * np.einsum("na,na->n", w, lin[:, s]) + const
            feasible = (w >= -1e-12).all(axis=1) & ok[:, s].all(axis=1)
            better = feasible & (err < best_err - 1e-15 * np.abs(const))
            best_err = np.where(better, err, best_err)
            full = np.zeros((len(r), k))
            full[:, s] = np.clip(w, 0.0, None)
            best_w = np.where(better[:, None], full, best_w)
        out_w[sl] = best_w
    out_w = out_w / np.maximum(out_w.sum(axis=1, keepdims=True), 1e-300)
    # Order slots by weight and point unused slots at the strongest joint.
    order = np.argsort(-out_w, axis=1)
    w = np.take_along_axis(out_w, order, axis=1)
    idx = np.take_along_axis(cand, order, axis=1)
    idx = np.where(w > 0, idx, idx[:, :1])
    return idx.astype(np.int32), w.astype(np.float32)


def _to_rig(
    joints: np.ndarray,
    parents: np.ndarray,
    idx: np.ndarray,
    w: np.ndarray,
    index: np.ndarray,
    sequence: MeshSequence,
    offset: np.ndarray,
    scale: float,
    frames: np.ndarray,
) -> Rig:
    """Back to the sequence's units and to every (unwelded) vertex."""
    positions = joints / scale - offset
    extra = {"frames_used": str(len(frames)), "clusters": str(len(parents))}
    return assemble_rig(positions, parents, sequence.vertices[0], idx[index], w[index], "motion", extra)
