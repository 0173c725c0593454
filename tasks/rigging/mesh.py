"""Mesh helpers for the riggers: welding, decimation, graphs, voxelisation and the cotangent Laplacian.

Everything here is geometry only (no skeleton): the riggers build on a cleaned *work mesh*
(welded, optionally decimated) and carry their results back to the caller's vertices.
"""

from __future__ import annotations

import io
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from scipy.spatial import cKDTree


def bbox_diagonal(points: np.ndarray) -> float:
    """Length of the axis-aligned bounding box diagonal of (N, 3) points (1 when degenerate)."""
    if len(points) == 0:
        return 1.0
    d = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    return d if d > 0 else 1.0


@dataclass
class WorkMesh:
    """A cleaned copy of the input mesh that the riggers compute on.

    Attributes
    ----------
    vertices : (M, 3) float64
    faces : (F, 3) int64, no degenerate or repeated triangles
    source_to_work : (N,) int64, a work vertex for every input vertex when the work mesh is only
        welded (exact correspondence); None after decimation (use :func:`transfer_weights`)
    decimation : how the faces were reduced (:func:`decimate`; ``none``: only welded)
    """

    vertices: np.ndarray
    faces: np.ndarray
    source_to_work: np.ndarray | None
    decimation: str = "none"


def weld(vertices: np.ndarray, faces: np.ndarray, tolerance: float = 1e-7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge coincident vertices (non-indexed meshes store one copy per triangle corner).

    Parameters
    ----------
    vertices : (N, 3); faces : (F, 3)
    tolerance : merge distance relative to the bounding-box diagonal

    Returns
    -------
    welded : (M, 3) float64
    faces : (F', 3) int64 without degenerate or duplicate triangles
    index : (N,) int64, welded vertex of each input vertex
    """
    v = np.asarray(vertices, dtype=np.float64)
    step = tolerance * bbox_diagonal(v)
    keys = np.round((v - v.min(axis=0)) / step).astype(np.int64)
    _, first, index = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    index = index.reshape(-1)
    welded = v[first]
    f = index[np.asarray(faces, dtype=np.int64).reshape(-1, 3)] if len(faces) else np.zeros((0, 3), np.int64)
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    f = f[good]
    if len(f):
        # Same triangle twice (either winding) adds nothing but double weight.
        _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        f = f[np.sort(keep)]
    return welded, f, index


MESHLAB_WORKER = Path(__file__).with_name("meshlab_worker.py")


def decimate(
    vertices: np.ndarray, faces: np.ndarray, target_faces: int, timeout: float = 600.0
) -> tuple[np.ndarray, np.ndarray, str]:
    """Quadric edge-collapse decimation with pymeshlab (falls back to vertex clustering), in a child process.

    pymeshlab runs in ``python -I meshlab_worker.py`` (numpy arrays in and out as ``.npz`` on its
    pipes), never in this process: it is not thread-safe, and after use from worker threads its
    static destructors abort the interpreter at exit (:mod:`.meshlab_worker`).

    Parameters
    ----------
    vertices : (N, 3); faces : (F, 3); target_faces : the face budget
    timeout : seconds the child may take

    Returns
    -------
    vertices (M, 3) float64, faces (G, 3) int64 and how: ``quadric``, ``clustering``, ``none`` (the
    mesh already fits the budget or both filters failed: input unchanged) or ``failed: <why>`` (the
    child died or timed out: input unchanged)
    """
    if len(faces) <= target_faces:
        return vertices, faces, "none"
    request = io.BytesIO()
    np.savez(
        request,
        vertices=np.asarray(vertices, dtype=np.float64),
        faces=np.asarray(faces, dtype=np.int32),
        target_faces=np.int64(target_faces),
    )
    try:
        done = subprocess.run(
            [sys.executable, "-I", str(MESHLAB_WORKER)],
            input=request.getvalue(),
            capture_output=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return vertices, faces, f"failed: pymeshlab took over {timeout:g} s"
    if done.returncode != 0:
        why = done.stderr.decode(errors="replace").strip().splitlines()[-1:] or [f"exit {done.returncode}"]
        return vertices, faces, f"failed: {why[0][:200]}"
    with np.load(io.BytesIO(done.stdout), allow_pickle=False) as reply:
        method = str(reply["method"])
        if method == "none":
            return vertices, faces, method
        return reply["vertices"].astype(np.float64), reply["faces"].astype(np.int64), method


def make_work_mesh(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> WorkMesh:
    """Weld, then decimate to at most ``target_faces`` faces when the mesh is bigger.

    Parameters
    ----------
    vertices : (N, 3); faces : (F, 3); target_faces : the face budget

    Returns
    -------
    WorkMesh (``decimation`` says how the faces were reduced, :func:`decimate`)
    """
    welded, f, index = weld(vertices, faces)
    if len(f) <= target_faces:
        return WorkMesh(welded, f, index)
    v2, f2, how = decimate(welded, f, target_faces)
    if v2 is welded:
        return WorkMesh(welded, f, index, how)
    v2, f2, _ = weld(v2, f2)
    return WorkMesh(v2, f2, None, how)


def edge_graph(vertices: np.ndarray, faces: np.ndarray, bridge: float | None = None) -> scipy.sparse.csr_matrix:
    """Symmetric (M, M) graph of mesh edges weighted by length, optionally bridged across parts.

    Parameters
    ----------
    bridge : when given, vertices of different connected parts closer than this distance are
        joined too (interpenetrating or touching parts of one model then form one graph)
    """
    m = len(vertices)
    if len(faces):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    else:
        e = np.zeros((0, 2), np.int64)
    if bridge is not None and bridge > 0 and m > 1:
        n_parts, part = connected_parts(m, faces)
        if n_parts > 1:
            pairs = cKDTree(vertices).query_pairs(bridge, output_type="ndarray")
            if len(pairs):
                e = np.concatenate([e, pairs[part[pairs[:, 0]] != part[pairs[:, 1]]]])
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1) + 1e-12
    g = scipy.sparse.coo_matrix(
        (np.concatenate([length, length]), (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))),
        shape=(m, m),
    ).tocsr()
    # Duplicate edges were summed; keep their length instead.
    g.data = np.linalg.norm(vertices[np.repeat(np.arange(m), np.diff(g.indptr))] - vertices[g.indices], axis=1) + 1e-12
    return g


def connected_parts(n_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the face graph: count and (M,) label per vertex."""
    if len(faces) == 0:
        return n_vertices, np.arange(n_vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    a = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    n, label = scipy.sparse.csgraph.connected_components(a, directed=False)
    return int(n), label.astype(np.int64)


def face_normals_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) unit normals (zero for degenerate faces) and (F,) areas."""
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    norm = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(norm, 1e-300)[:, None], 0.5 * norm


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[scipy.sparse.csr_matrix, np.ndarray]:
    """Positive semi-definite cotangent stiffness matrix and lumped vertex areas.

    Negative cotangents (obtuse angles) are clamped to zero and every edge keeps a small uniform
    weight, so the matrix is an M-matrix (the heat solution stays within [0, 1]) on any mesh,
    non-manifold ones included.

    Returns
    -------
    L : (M, M) csr, L = D - A with A_ij = (cot a_ij + cot b_ij) / 2
    mass : (M,) one third of the area of the faces around each vertex (floored above zero)
    """
    m = len(vertices)
    if len(faces) == 0:
        return scipy.sparse.csr_matrix((m, m)), np.ones(m)
    v = vertices
    cots, rows, cols = [], [], []
    for i in range(3):
        a, b, c = faces[:, i], faces[:, (i + 1) % 3], faces[:, (i + 2) % 3]
        u, w = v[b] - v[a], v[c] - v[a]
        cross = np.linalg.norm(np.cross(u, w), axis=1)
        cot = np.einsum("ij,ij->i", u, w) / np.maximum(cross, 1e-12 * (np.einsum("ij,ij->i", u, u) + 1e-300))
        cots.append(np.clip(cot, 0.0, 1e3) * 0.5)
        rows.append(b)
        cols.append(c)
    w = np.concatenate(cots)
    r, c = np.concatenate(rows), np.concatenate(cols)
    w = w + 1e-3 * (np.mean(w) + 1e-12)  # uniform floor: keeps every edge connected
    a = scipy.sparse.coo_matrix(
        (np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(m, m)
    ).tocsr()
    lap = scipy.sparse.diags(np.asarray(a.sum(axis=1)).ravel()) - a
    _, area = face_normals_areas(v, faces)
    mass = np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=m)
    floor = 1e-6 * (mass.mean() + 1e-300)
    return lap.tocsr(), np.maximum(mass, floor)


# ----------------------------------------------------------------------------------------------
# Voxelisation


@dataclass
class VoxelGrid:
    """A solid voxelisation of a mesh.

    Attributes
    ----------
    origin : (3,) world position of the corner of voxel (0, 0, 0)
    size : voxel edge length
    solid : (X, Y, Z) bool, voxels inside the mesh or touching its surface
    """

    origin: np.ndarray
    size: float
    solid: np.ndarray

    def centres(self, index: np.ndarray) -> np.ndarray:
        """(K, 3) int voxel indices -> (K, 3) world centres."""
        return self.origin + (index + 0.5) * self.size

    def index_of(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) int voxel indices (unclipped)."""
        return np.floor((points - self.origin) / self.size).astype(np.int64)

    def contains(self, points: np.ndarray, solid: np.ndarray | None = None) -> np.ndarray:
        """(...,) bool: the point lies in a solid voxel (of ``solid`` when given)."""
        grid = self.solid if solid is None else solid
        idx = self.index_of(points)
        shape = np.array(grid.shape)
        ok = np.all((idx >= 0) & (idx < shape), axis=-1)
        out = np.zeros(idx.shape[:-1], dtype=bool)
        i = idx[ok]
        out[ok] = grid[i[..., 0], i[..., 1], i[..., 2]]
        return out


def voxelize(vertices: np.ndarray, faces: np.ndarray, resolution: int, pad: int = 2) -> VoxelGrid:
    """Solid voxelisation robust to holes, overlapping parts and open sheets.

    Inside is decided per voxel by six votes: the signed crossing count (winding number) of the
    ray from the voxel centre towards -inf and towards +inf along each axis. Overlapping closed
    parts add up (winding 2 stays inside, unlike even-odd parity); a small hole spoils only the
    rays that pass through it, so a voxel is inside with at least three non-zero votes. Voxels
    that the surface passes through are always solid, so thin sheets and fins are kept.

    Parameters
    ----------
    vertices : (M, 3); faces : (F, 3)
    resolution : voxels along the longest bounding-box side
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = max(float((hi - lo).max()) / max(int(resolution), 1), 1e-12)
    origin = lo - pad * size
    shape = tuple(int(s) for s in np.ceil((hi - lo) / size).astype(np.int64) + 2 * pad + 1)
    g = (v - origin) / size  # grid units: voxel k spans [k, k+1), centre k + 0.5
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    from . import voxel_kernels  # numba: loaded where the geometric rigger runs

    votes = np.zeros(shape, dtype=np.int8)
    tri = g[faces]  # (F, 3, 3)
    for axis in range(3):
        u_ax, v_ax = [a for a in range(3) if a != axis]
        # Column centres sit at k + 0.5; a tiny irrational shift keeps rays off edges and vertices,
        # where a crossing would count twice or not at all.
        voxel_kernels.winding_votes(
            np.ascontiguousarray(tri[:, :, u_ax]),
            np.ascontiguousarray(tri[:, :, v_ax]),
            np.ascontiguousarray(tri[:, :, axis]),
            1.234567e-5,
            2.345678e-5,
            np.moveaxis(votes, (u_ax, v_ax, axis), (0, 1, 2)),
        )
    solid = votes >= 3
    voxel_kernels.surface_voxels(g, faces, solid)  # surface voxels: triangles at half-voxel spacing
    return VoxelGrid(origin=origin, size=size, solid=solid)


def voxel_graph(grid: VoxelGrid) -> tuple[np.ndarray, scipy.sparse.csr_matrix]:
    """26-neighbour graph of the solid voxels.

    Returns
    -------
    index : (K, 3) int voxel indices of the solid voxels (graph node order)
    graph : (K, K) csr holding each edge once (use it with ``directed=False``), weight = centre
        distance
    """
    solid = grid.solid
    index = np.argwhere(solid)
    lookup = np.full(solid.shape, -1, dtype=np.int64)
    lookup[index[:, 0], index[:, 1], index[:, 2]] = np.arange(len(index))
    offsets = [np.array(o) for o in np.ndindex(3, 3, 3)]
    offsets = [o - 1 for o in offsets if tuple(o - 1) > (0, 0, 0)]  # 13 forward offsets
    lengths = np.array([np.linalg.norm(o) * grid.size for o in offsets])
    from . import voxel_kernels  # numba: loaded where the geometric rigger runs

    indptr, cols, w = voxel_kernels.neighbour_rows(lookup, index, np.array(offsets), lengths)
    k = len(index)
    return index, scipy.sparse.csr_matrix((w, cols, indptr), shape=(k, k))


def transfer_weights(
    source_points: np.ndarray,
    target_points: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    joints: int,
    neighbours: int = 4,
) -> np.ndarray:
    """Carry sparse per-vertex weights from ``source_points`` to ``target_points``.

    Inverse-distance blend of the ``neighbours`` nearest source points (the nearest one alone
    when it coincides), as a dense (N_target, J) matrix.

    Parameters
    ----------
    source_points : (S, 3); target_points : (N, 3)
    indices, weights : (S, K) sparse weights on the source points
    """
    k = min(neighbours, len(source_points))
    dist, nn = cKDTree(source_points).query(target_points, k=k)
    dist, nn = dist.reshape(len(target_points), k), nn.reshape(len(target_points), k)
    inv = 1.0 / np.maximum(dist, 1e-12) ** 2
    inv /= inv.sum(axis=1, keepdims=True)
    dense = np.zeros((len(target_points), joints))
    rows = np.arange(len(target_points))
    for a in range(k):
        for s in range(indices.shape[1]):
            np.add.at(dense, (rows, indices[nn[:, a], s]), inv[:, a] * weights[nn[:, a], s])
    return dense
