"""FBX geometry: polygons, control points, blend shapes and skin deformers (linear and dual-quaternion)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...data_schemas.errors import InputError
from ...models.transforms import (
    compose_trs,
    matrix_to_quaternion,
    quaternion_to_matrix,
)
from .base import check_magnitude, guard_allocation
from .fbx_scene import AnimEvaluator, FbxObject, FbxScene

BACKSLASH = chr(92)  # Windows separators in FBX file references

# --------------------------------------------------------------------------------------------
# Geometry, blend shapes and skin
# --------------------------------------------------------------------------------------------


def triangulate_polygons(polygon_vertex_index: np.ndarray, num_points: int, source: str) -> np.ndarray:
    """Fan-triangulate FBX ``PolygonVertexIndex`` (negative = last corner, stored as ``~index``).

    Parameters
    ----------
    polygon_vertex_index : (I,) int, corners of all polygons
    num_points : control point count, for the range check

    Returns
    -------
    (F, 3) int64 triangles in polygon order; polygons with fewer than three corners are dropped
    """
    pvi = np.asarray(polygon_vertex_index, dtype=np.int64)
    if pvi.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    corners = np.where(pvi < 0, ~pvi, pvi)
    if corners.max() >= num_points:
        raise InputError(
            source, f"polygon vertex index {int(corners.max())} out of range (mesh has {num_points} points)"
        )
    ends = np.flatnonzero(pvi < 0)
    if ends.size == 0 or ends[-1] != pvi.size - 1:
        # A trailing polygon without its end marker still counts as closed.
        ends = np.append(ends, pvi.size - 1)
    starts = np.concatenate([[0], ends[:-1] + 1])
    sizes = ends - starts + 1
    tris: list[np.ndarray] = []
    poly_of_tri: list[np.ndarray] = []
    for size in np.unique(sizes):
        if size < 3:
            continue
        group = np.flatnonzero(sizes == size)
        first = starts[group][:, None]
        k = np.arange(1, size - 1)[None, :]
        tri = np.stack([np.broadcast_to(first, (group.size, size - 2)), first + k, first + k + 1], axis=-1)
        tris.append(corners[tri.reshape(-1, 3)])
        poly_of_tri.append(np.repeat(group, size - 2))
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    faces = np.concatenate(tris)
    # Restore polygon order (the loop went by polygon size).
    return faces[np.argsort(np.concatenate(poly_of_tri), kind="stable")]


def mesh_points(scene: FbxScene, geom: FbxObject) -> np.ndarray:
    """(N, 3) float64 control points of a Geometry."""
    verts = geom.node.value("Vertices")
    if verts is None:
        return np.zeros((0, 3))
    verts = np.asarray(verts, dtype=np.float64)
    check_magnitude(scene.source, verts, f"geometry {geom.name!r} Vertices")
    if verts.size % 3:
        raise InputError(scene.source, f"geometry {geom.name!r}: Vertices length {verts.size} is not a multiple of 3")
    return verts.reshape(-1, 3)


def _number_of(obj: FbxObject, name: str, default: float) -> float:
    """A number stored either as a ``Properties70`` entry or as a direct child record."""
    value = obj.prop(name)
    if value and isinstance(value[0], (int, float)):
        return float(value[0])
    direct = obj.node.value(name)
    return float(direct) if isinstance(direct, (int, float)) else float(default)


def blend_shape_offsets(scene: FbxScene, geom: FbxObject, anim: AnimEvaluator, n_points: int) -> np.ndarray | None:
    """(T, N, 3) blend shape displacement of a geometry over time, or None without blend shapes.

    Each ``BlendShapeChannel`` has one or more target ``Shape`` geometries (in-betweens) at
    ``FullWeights`` percentages; ``DeformPercent`` (animatable) interpolates linearly between
    consecutive targets, starting from the undeformed mesh at 0 %.
    """
    total = None
    for blend in scene.children(geom.id, "Deformer", "BlendShape"):
        for channel in scene.children(blend.id, "Deformer", "BlendShapeChannel"):
            shapes = [s for s in scene.children(channel.id, "Geometry") if s.subclass == "Shape"]
            if not shapes:
                continue
            # 7.x stores DeformPercent as a child record, so pass it in as the static default.
            static = _number_of(channel, "DeformPercent", 0.0)
            percent = anim.values(channel, "DeformPercent", (static,))[:, 0]
            full = channel.node.value("FullWeights")
            full = np.asarray(full, dtype=np.float64) if full is not None and len(full) == len(shapes) else None
            if full is None:
                full = 100.0 * np.arange(1, len(shapes) + 1) / len(shapes)
            order = np.argsort(full, kind="stable")
            targets = np.concatenate([[0.0], full[order]])
            offsets = np.zeros((len(shapes) + 1, n_points, 3))
            for slot, si in enumerate(order, start=1):
                idx = shapes[si].node.value("Indexes")
                delta = mesh_points(scene, shapes[si])
                if idx is None or len(idx) != len(delta):
                    raise InputError(scene.source, f"blend shape {shapes[si].name!r}: Indexes and Vertices disagree")
                idx = np.asarray(idx, dtype=np.int64)
                if idx.size and (idx.min() < 0 or idx.max() >= n_points):
                    raise InputError(scene.source, f"blend shape {shapes[si].name!r}: vertex index out of range")
                offsets[slot, idx] = delta
            # Segment of the piecewise-linear in-between curve, extrapolating past the last target.
            seg = np.clip(np.searchsorted(targets, percent, side="right") - 1, 0, len(targets) - 2)
            span = targets[seg + 1] - targets[seg]
            frac = (percent - targets[seg]) / np.where(span > 0, span, 1.0)
            contrib = offsets[seg] + frac[:, None, None] * (offsets[seg + 1] - offsets[seg])
            total = contrib if total is None else total + contrib
    return total


@dataclass
class SkinData:
    """One Skin deformer flattened into per-vertex influences.

    Attributes
    ----------
    bones : list of C bone model ids (one per cluster that has a bone)
    geometry_to_bone : (C, 4, 4) ``Transform_c @ G``: mesh geometry to bone space at bind
    bind_to_world : (C, 4, 4) ``TransformLink_c``: bone-to-world at bind
    influence : (N, K) int, cluster index per influence (0 in unused slots)
    weight : (N, K) float64, raw file weights (0 in unused slots)
    method : ``linear``, ``dual_quaternion`` or ``blend``
    dq_weight : (N,) float64, per-vertex DQ share (``blend``; 1 for ``dual_quaternion``)
    """

    bones: list[int]
    geometry_to_bone: np.ndarray
    bind_to_world: np.ndarray
    influence: np.ndarray
    weight: np.ndarray
    method: str
    dq_weight: np.ndarray


def _fbx_matrix(values: Any, what: str, source: str) -> np.ndarray:
    """16 column-major doubles -> (4, 4)."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != 16:
        raise InputError(source, f"{what}: expected 16 matrix values, got {arr.size}")
    check_magnitude(source, arr, what)
    return arr.reshape(4, 4).T.copy()


def read_skin(scene: FbxScene, skin: FbxObject, n_points: int, geometry_matrix: np.ndarray) -> SkinData:
    """Flatten a Skin deformer and its Cluster subdeformers (see :class:`SkinData`)."""
    src = scene.source
    bones, g2b, b2w = [], [], []
    rows, cols, vals = [], [], []
    for cluster in scene.children(skin.id, "Deformer", "Cluster"):
        bone = next(iter(scene.children(cluster.id, "Model")), None)
        if bone is None:
            continue
        node = cluster.node
        # ufbx / Blender: the stored Transform is already mesh-to-bone (TransformLink^-1 @ mesh
        # world at bind), although the SDK API reports it in world space.
        transform = _fbx_matrix(node.value("Transform", np.eye(4).ravel()), f"cluster {cluster.name!r} Transform", src)
        link = _fbx_matrix(
            node.value("TransformLink", np.eye(4).ravel()), f"cluster {cluster.name!r} TransformLink", src
        )
        c = len(bones)
        bones.append(bone.id)
        g2b.append(transform @ geometry_matrix)
        b2w.append(link)
        idx = node.value("Indexes")
        w = node.value("Weights")
        if idx is None or w is None:
            continue
        idx = np.asarray(idx, dtype=np.int64)
        w = np.asarray(w, dtype=np.float64)
        check_magnitude(src, w, f"cluster {cluster.name!r} Weights")
        if len(idx) != len(w):
            raise InputError(src, f"cluster {cluster.name!r}: {len(idx)} indexes but {len(w)} weights")
        if idx.size and (idx.min() < 0 or idx.max() >= n_points):
            raise InputError(src, f"cluster {cluster.name!r}: vertex index out of range [0, {n_points})")
        keep = w != 0
        rows.append(idx[keep])
        cols.append(np.full(int(keep.sum()), c))
        vals.append(w[keep])
    row = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    col = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    val = np.concatenate(vals) if vals else np.zeros(0)
    # Pack (vertex, cluster, weight) triples into padded (N, K) rows, strongest first.
    order = np.lexsort((-val, row))
    row, col, val = row[order], col[order], val[order]
    counts = np.bincount(row, minlength=n_points)
    k = max(int(counts.max()) if counts.size else 0, 1)
    guard_allocation(src, n_points * k, 16, "skin influence")
    slot = np.arange(row.size) - np.repeat(np.cumsum(counts) - counts, counts)
    influence = np.zeros((n_points, k), dtype=np.int64)
    weight = np.zeros((n_points, k))
    influence[row, slot] = col
    weight[row, slot] = val

    kind = str(skin.node.value("SkinningType", "Linear")).lower()
    method = {"dualquaternion": "dual_quaternion", "blend": "blend"}.get(kind, "linear")
    dq_weight = np.full(n_points, 1.0 if method == "dual_quaternion" else 0.0)
    if method == "blend":
        bw = skin.node.value("BlendWeights")
        bidx = skin.node.value("Indexes")
        if bw is not None and bidx is not None and len(bw) == len(bidx):
            bidx = np.asarray(bidx, dtype=np.int64)
            ok = (bidx >= 0) & (bidx < n_points)
            dq_weight[bidx[ok]] = np.clip(np.asarray(bw, dtype=np.float64)[ok], 0.0, 1.0)
        if not dq_weight.any():
            method = "linear"
    eye = np.eye(4)[None]
    return SkinData(
        bones,
        np.stack(g2b) if g2b else eye[:0],
        np.stack(b2w) if b2w else eye[:0],
        influence,
        weight,
        method,
        dq_weight,
    )


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) xyzw quaternions."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _decompose_trs(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 4, 4) affine -> translation (..., 3), xyzw rotation (..., 4), scale (..., 3).

    Scale is the column lengths (one axis negated for mirrored matrices); any shear is dropped.
    """
    lin = m[..., :3, :3]
    scale = np.linalg.norm(lin, axis=-2)
    scale = np.where(scale > 0, scale, 1.0)
    flip = np.linalg.det(lin) < 0
    scale[..., 0] = np.where(flip, -scale[..., 0], scale[..., 0])
    rot = lin / scale[..., None, :]
    return m[..., :3, 3], matrix_to_quaternion(rot), scale


def skin_points(points: np.ndarray, skin: SkinData, cluster_world: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Deform geometry-space points by a skin.

    Parameters
    ----------
    points : (N, 3) or (T, N, 3) geometry-space positions (blend shapes already applied)
    skin : the flattened skin
    cluster_world : (T, C, 4, 4) bone world transforms of the skin's clusters
    fallback : (T, 4, 4) geometry-to-world of the mesh, for vertices without any weight

    Returns
    -------
    (T, N, 3) float64 world positions
    """
    n_t = cluster_world.shape[0]
    n, k = skin.influence.shape
    points = np.broadcast_to(points, (n_t, n, 3))
    # Per-cluster geometry-to-world: BoneWorld(t) @ Transform @ G.
    mats = cluster_world @ skin.geometry_to_bone[None]
    total = skin.weight.sum(axis=1)
    has = total > 0
    w = skin.weight / np.where(has, total, 1.0)[:, None]
    out = np.empty((n_t, n, 3))
    # Chunk over time so the (t, N, K, 4, 4) gather stays bounded.
    step = max(1, int(2_000_000 // max(n * k, 1)))
    for a in range(0, n_t, step):
        b = min(n_t, a + step)
        gathered = mats[a:b][:, skin.influence]  # (t, N, K, 4, 4)
        linear = np.einsum("nk,tnkij->tnij", w, gathered)
        if skin.method != "linear":
            linear = _blend_dual_quaternion(gathered, w, skin.dq_weight, linear)
        # Vertices with no weights follow the mesh node (ufbx's fallback).
        linear[:, ~has] = fallback[a:b, None]
        out[a:b] = np.einsum("tnij,tnj->tni", linear[..., :3, :3], points[a:b]) + linear[..., :3, 3]
    return out


def _blend_dual_quaternion(
    gathered: np.ndarray, w: np.ndarray, dq_weight: np.ndarray, linear: np.ndarray
) -> np.ndarray:
    """Mix dual-quaternion skinning matrices into ``linear`` by the per-vertex ``dq_weight``.

    Parameters
    ----------
    gathered : (t, N, K, 4, 4) influence matrices per vertex
    w : (N, K) normalised weights
    dq_weight : (N,) DQ share (0 = linear, 1 = dual quaternion)
    linear : (t, N, 4, 4) linear blend matrices

    Returns
    -------
    (t, N, 4, 4) ``(1 - b) * linear + b * DQ``, with DQ's scale blended linearly
    """
    trans, quat, scale = _decompose_trs(gathered)
    # Antipodality fix against each vertex's strongest influence.
    sign = np.where(np.sum(quat * quat[:, :, :1], axis=-1) < 0, -1.0, 1.0)
    wq = w[None] * sign  # (t, N, K)
    real = np.einsum("tnk,tnkc->tnc", wq, quat)
    tq = np.concatenate([trans, np.zeros(trans.shape[:-1] + (1,))], axis=-1)
    dual = np.einsum("tnk,tnkc->tnc", wq, 0.5 * _quat_mul(tq, quat))
    blended_scale = np.einsum("nk,tnkc->tnc", w, scale)
    norm = np.linalg.norm(real, axis=-1, keepdims=True)
    norm = np.where(norm > 0, norm, 1.0)
    real, dual = real / norm, dual / norm
    conj = real * np.array([-1.0, -1.0, -1.0, 1.0])
    translation = 2.0 * _quat_mul(dual, conj)[..., :3]
    dq = compose_trs(translation, quaternion_to_matrix(real), blended_scale)
    b = dq_weight[None, :, None, None]
    return (1.0 - b) * linear + b * dq


def _pc2_cache(scene: FbxScene, cache: FbxObject) -> Path:
    """The confined path of a ``Cache`` object's PC2 file (``CacheFileName``, relative to the FBX)."""
    from .resources import resolve_reference

    kind = (cache.prop("CacheFileType") or [None])[0]
    name = (cache.prop("CacheFileName") or [None])[0]
    if kind != 1 or not isinstance(name, str) or not name:
        raise InputError(
            scene.source, f"vertex cache {cache.name!r} is not a PC2 file this reader can follow (type {kind})"
        )
    return resolve_reference(scene.source, name.replace(BACKSLASH, "/"), f"vertex cache {cache.name!r}")


def cache_files(scene: FbxScene) -> list[Path]:
    """The PC2 files of every vertex cache in the scene (confined; see :func:`vertex_cache_points`)."""
    caches = [c for c in scene.of_kind("Cache") if scene.parents(c.id, "Deformer")]
    return list(dict.fromkeys(_pc2_cache(scene, c) for c in caches))


def vertex_cache_points(scene: FbxScene, geom: FbxObject, times: np.ndarray, n_points: int) -> np.ndarray | None:
    """(T, N, 3) geometry-space points from the PC2 cache a ``VertexCacheDeformer`` names, or None.

    The cache file (``CacheFileName``, relative to the FBX) is read confined to the FBX's folder;
    ``CacheAbsoluteFileName`` is never followed. Cache frame ``f`` is at ``f / frame_rate`` seconds
    (the file's ``TimeMode``); between samples the points are interpolated linearly, outside the
    cache the first or last sample holds. Other cache types (Maya MC) are refused by name.
    """
    from .fbx_scene import frame_rate
    from .meshseq import read_pc2_header, read_pc2_samples

    for deformer in scene.children(geom.id, "Deformer", "VertexCacheDeformer"):
        for cache in scene.children(deformer.id, "Cache"):
            path = _pc2_cache(scene, cache)
            num_points, num_samples, start, rate = read_pc2_header(path)
            if num_points != n_points:
                raise InputError(path, f"cache has {num_points} points, geometry {geom.name!r} has {n_points}")
            samples = read_pc2_samples(path, 0, num_samples, num_points).astype(np.float64)
            position = np.clip((times * frame_rate(scene) - start) / rate, 0.0, num_samples - 1)
            below = np.minimum(np.floor(position).astype(np.int64), num_samples - 1)
            above = np.minimum(below + 1, num_samples - 1)
            u = (position - below)[:, None, None]
            return (1.0 - u) * samples[below] + u * samples[above]
    return None
