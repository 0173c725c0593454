"""Compiled (numba) kernels of the geometric rigger's voxel work: winding votes, surface voxels, the
Euclidean distance transform, the voxel graph's rows and the level-set tree's band pieces.

The rigger's grid has 128 voxels along the longest side whatever the vertex count, so on a
500-vertex bird numpy's whole-array passes over the candidate columns, the surface samples and
the grid (each a temporary of the grid's size) cost several times the rest of the rig. Here each
is one loop without temporaries, doing the same float64 arithmetic in the same order as the
numpy formulation it replaced (:func:`.mesh.voxelize`, ``scipy.ndimage.distance_transform_edt``),
so the voxels and depths are the same. Imported where the geometric rigger runs (the other
riggers never load numba).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True)


@numba.njit(**_JIT)
def winding_votes(pu, pv, pz, eps_u: float, eps_v: float, votes) -> None:
    """Add the two ray votes along one axis to ``votes`` (U, V, A) int8, in place.

    Parameters
    ----------
    pu, pv, pz : (F, 3) triangle corners in grid units along the two column axes and the ray axis
    eps_u, eps_v : the column-centre shift that keeps rays off edges and vertices
    votes : (U, V, A) view of the vote grid with the ray axis last

    For every column (u, v) whose centre the projected triangle covers, its signed crossing goes
    to the first voxel whose centre lies above it; a voxel's vote from the ray towards -inf is
    whether the crossings below it sum to non-zero, from the ray towards +inf likewise above.
    """
    size_u, size_v, size_a = votes.shape
    acc = np.zeros((size_u, size_v, size_a + 1), dtype=np.int32)
    for f in range(pu.shape[0]):
        au, bu, cu_ = pu[f, 0], pu[f, 1], pu[f, 2]
        av, bv, cv_ = pv[f, 0], pv[f, 1], pv[f, 2]
        area = (bu - au) * (cv_ - av) - (bv - av) * (cu_ - au)
        if area == 0:
            continue
        sign = 1 if area > 0 else -1
        u0 = math.ceil(min(au, bu, cu_) - 0.5 - eps_u)
        u1 = math.floor(max(au, bu, cu_) - 0.5 - eps_u)
        v0 = math.ceil(min(av, bv, cv_) - 0.5 - eps_v)
        v1 = math.floor(max(av, bv, cv_) - 0.5 - eps_v)
        for iu in range(max(u0, 0), min(u1, size_u - 1) + 1):
            cu = iu + 0.5 + eps_u
            for iv in range(max(v0, 0), min(v1, size_v - 1) + 1):
                cv = iv + 0.5 + eps_v
                w0 = (cu_ - bu) * (cv - bv) - (cv_ - bv) * (cu - bu)
                w1 = (au - cu_) * (cv - cv_) - (av - cv_) * (cu - cu_)
                w2 = (bu - au) * (cv - av) - (bv - av) * (cu - au)
                if w0 * sign >= 0 and w1 * sign >= 0 and w2 * sign >= 0:
                    z = w0 / area * pz[f, 0] + w1 / area * pz[f, 1] + w2 / area * pz[f, 2]
                    iz = min(max(math.ceil(z - 0.5), 0), size_a)
                    acc[iu, iv, iz] += sign
    for iu in range(size_u):
        for iv in range(size_v):
            total = 0
            for k in range(size_a + 1):
                total += acc[iu, iv, k]
            below = 0
            for k in range(size_a):
                below += acc[iu, iv, k]
                votes[iu, iv, k] += (below != 0) + (total - below != 0)


@numba.njit(**_JIT)
def _mark(out, x: float, y: float, z: float) -> None:
    i = min(max(math.floor(x), 0), out.shape[0] - 1)
    j = min(max(math.floor(y), 0), out.shape[1] - 1)
    k = min(max(math.floor(z), 0), out.shape[2] - 1)
    out[i, j, k] = True


@numba.njit(**_JIT)
def surface_voxels(g, faces, out) -> None:
    """Mark in ``out`` (X, Y, Z) bool the voxels holding a vertex of ``g`` (M, 3, grid units) or a
    sample of a triangle of ``faces`` (F, 3): a triangle whose longest edge spans L voxels is
    sampled on the barycentric lattice of step 1 / ceil(2 L) (half-voxel spacing)."""
    for v in range(g.shape[0]):
        _mark(out, g[v, 0], g[v, 1], g[v, 2])
    for f in range(faces.shape[0]):
        p0, p1, p2 = g[faces[f, 0]], g[faces[f, 1]], g[faces[f, 2]]
        longest = 0.0
        for a, b in ((p0, p2), (p1, p0), (p2, p1)):
            longest = max(longest, math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2))
        n = math.ceil(longest / 0.5)
        if n <= 1:
            continue
        for i in range(n + 1):
            for j in range(n + 1 - i):
                b1, b2 = i / n, j / n
                b0 = 1 - (b1 + b2)
                _mark(
                    out,
                    b0 * p0[0] + b1 * p1[0] + b2 * p2[0],
                    b0 * p0[1] + b1 * p1[1] + b2 * p2[1],
                    b0 * p0[2] + b1 * p1[2] + b2 * p2[2],
                )


@numba.njit(**_JIT)
def _lower_envelope(f, n: int, d, sites, bounds) -> None:
    """Felzenszwalb & Huttenlocher's 1-D squared distance transform of ``f`` (n,) into ``d``,
    over the finite entries (an infinite entry is no site); ``d`` is infinite where ``f`` has
    no finite entry."""
    k = -1
    for q in range(n):
        if not math.isfinite(f[q]):
            continue
        while k >= 0:
            v = sites[k]
            s = ((f[q] + q * q) - (f[v] + v * v)) / (2 * q - 2 * v)
            if s <= bounds[k]:
                k -= 1
            else:
                break
        k += 1
        sites[k] = q
        if k == 0:
            bounds[k] = -np.inf
        else:
            v = sites[k - 1]
            bounds[k] = ((f[q] + q * q) - (f[v] + v * v)) / (2 * q - 2 * v)
    if k < 0:
        for q in range(n):
            d[q] = np.inf
        return
    last = k
    k = 0
    for q in range(n):
        while k < last and bounds[k + 1] < q:
            k += 1
        v = sites[k]
        d[q] = (q - v) * (q - v) + f[v]


@numba.njit(**_JIT)
def distance_transform(solid):
    """(X, Y, Z) float64 Euclidean distance (in voxels) from each voxel centre to the nearest
    centre of a voxel outside ``solid`` (0 outside): ``scipy.ndimage.distance_transform_edt``."""
    nx, ny, nz = solid.shape
    sq = np.empty((nx, ny, nz))
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                sq[i, j, k] = np.inf if solid[i, j, k] else 0.0
    longest = max(nx, ny, nz)
    f = np.empty(longest)
    d = np.empty(longest)
    sites = np.empty(longest, dtype=np.int64)
    bounds = np.empty(longest + 1)
    # Separable: squared distances along z, then the lower envelope of those along y, then x.
    # A line that is all zero (outside the solid: most of the grid of a thin shape) stays zero.
    for i in range(nx):
        for j in range(ny):
            empty = True
            for k in range(nz):
                f[k] = sq[i, j, k]
                empty = empty and f[k] == 0.0
            if empty:
                continue
            _lower_envelope(f, nz, d, sites, bounds)
            for k in range(nz):
                sq[i, j, k] = d[k]
    for i in range(nx):
        for k in range(nz):
            empty = True
            for j in range(ny):
                f[j] = sq[i, j, k]
                empty = empty and f[j] == 0.0
            if empty:
                continue
            _lower_envelope(f, ny, d, sites, bounds)
            for j in range(ny):
                sq[i, j, k] = d[j]
    for j in range(ny):
        for k in range(nz):
            empty = True
            for i in range(nx):
                f[i] = sq[i, j, k]
                empty = empty and f[i] == 0.0
            if empty:
                continue
            _lower_envelope(f, nx, d, sites, bounds)
            for i in range(nx):
                sq[i, j, k] = math.sqrt(d[i])
    return sq


@numba.njit(**_JIT)
def neighbour_rows(lookup, index, offsets, lengths):
    """CSR rows of the forward-neighbour graph of the solid voxels.

    Parameters
    ----------
    lookup : (X, Y, Z) int64 node of each solid voxel, -1 elsewhere
    index : (K, 3) int64 voxel of each node, in C order (``np.argwhere``)
    offsets : (O, 3) int64 forward offsets in lexicographic order; lengths : (O,) their edge weights

    Returns
    -------
    indptr (K + 1,), indices, data: each node's edges to its neighbours at the offsets, in order,
    so each row's columns are ascending (C order and sorted offsets), as scipy's canonical form.
    """
    nx, ny, nz = lookup.shape
    k = index.shape[0]
    indptr = np.zeros(k + 1, dtype=np.int64)
    indices = np.empty(k * offsets.shape[0], dtype=np.int64)
    data = np.empty(k * offsets.shape[0])
    n = 0
    for i in range(k):
        for o in range(offsets.shape[0]):
            a, b, c = index[i, 0] + offsets[o, 0], index[i, 1] + offsets[o, 1], index[i, 2] + offsets[o, 2]
            if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz:
                j = lookup[a, b, c]
                if j >= 0:
                    indices[n] = j
                    data[n] = lengths[o]
                    n += 1
        indptr[i + 1] = n
    return indptr, indices[:n].copy(), data[:n].copy()


@numba.njit(**_JIT)
def _root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@numba.njit(**_JIT)
def same_label_components(indptr, indices, label):
    """Connected components of the edges that join two nodes of the same ``label``.

    Parameters
    ----------
    indptr (K + 1,), indices : a CSR graph (each edge once or twice; weights ignored)
    label : (K,) int64 label of each node (the level-set tree's band)

    Returns
    -------
    (count, component (K,)): components numbered in the order of their lowest node, as
    ``scipy.sparse.csgraph.connected_components`` numbers them, by one union-find pass over the
    edges instead of a filtered copy of the graph.
    """
    k = label.shape[0]
    parent = np.arange(k)
    for i in range(k):
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if label[i] == label[j]:
                a, b = _root(parent, i), _root(parent, j)
                if a != b:
                    parent[max(a, b)] = min(a, b)  # the root stays each set's lowest node
    component = np.empty(k, dtype=np.int64)
    count = 0
    for i in range(k):
        r = _root(parent, i)
        if r == i:
            component[i] = count
            count += 1
        else:
            component[i] = component[r]
    return count, component
