"""Tessellation of swept parts into one triangle mesh and its smooth skinning weights."""

from __future__ import annotations

import math

import numpy as np

from .presets import TAU
from .skeleton import _catmull_rom, _Part


def _sweep(part: _Part, body_rings: int, around: int, cap_rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Tessellate a part: rings of ``around`` vertices, rounded caps, one pole vertex per end.

    Returns
    -------
    vertices : (R * around + 2, 3) float64
    faces : (F, 3) int64, outward-facing (counter-clockwise seen from outside)
    """
    pts = part.points
    seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    # Stations uniform in arc length along the control polygon, mapped to the spline parameter.
    arc = np.linspace(0.0, cum[-1], body_rings)
    s = np.interp(arc, cum, np.arange(len(pts), dtype=np.float64))
    centres = _catmull_rom(pts, s)
    radii = np.maximum(_catmull_rom(part.radii, s), 0.15 * part.radii.min(axis=0))
    tangents = np.gradient(centres, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)

    # Cap stations: quarter-ellipse profile beyond each end, then a pole.
    phi = np.linspace(0.0, math.pi / 2, cap_rings + 1)[1:-1]
    start_len = part.cap[0] * radii[0].mean()
    end_len = part.cap[1] * radii[-1].mean()
    start_c = centres[0] - np.sin(phi[::-1])[:, None] * start_len * tangents[0]
    end_c = centres[-1] + np.sin(phi)[:, None] * end_len * tangents[-1]
    all_c = np.concatenate([start_c, centres, end_c])
    all_r = np.concatenate([radii[0] * np.cos(phi[::-1])[:, None], radii, radii[-1] * np.cos(phi)[:, None]])
    all_t = np.concatenate([np.repeat(tangents[:1], len(phi), 0), tangents, np.repeat(tangents[-1:], len(phi), 0)])

    # Section frames from the hint projected off the tangent (falls back when they are parallel).
    normal = part.hint[None, :] - np.sum(part.hint[None, :] * all_t, axis=1, keepdims=True) * all_t
    weak = np.linalg.norm(normal, axis=1) < 1e-6
    if np.any(weak):
        other = np.where(np.abs(all_t[weak, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        normal[weak] = other - np.sum(other * all_t[weak], axis=1, keepdims=True) * all_t[weak]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(all_t, normal)

    theta = TAU * np.arange(around) / around
    ring = (
        all_c[:, None, :]
        + (all_r[:, 0, None, None] * np.cos(theta)[None, :, None]) * normal[:, None, :]
        + (all_r[:, 1, None, None] * np.sin(theta)[None, :, None]) * binormal[:, None, :]
    )
    n_rings = ring.shape[0]
    start_pole = centres[0] - start_len * tangents[0]
    end_pole = centres[-1] + end_len * tangents[-1]
    vertices = np.concatenate([ring.reshape(-1, 3), start_pole[None], end_pole[None]])

    i, k = np.meshgrid(np.arange(n_rings - 1), np.arange(around), indexing="ij")
    a = i * around + k
    b = i * around + (k + 1) % around
    c = (i + 1) * around + k
    d = (i + 1) * around + (k + 1) % around
    quads = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    ks = np.arange(around)
    sp, ep = n_rings * around, n_rings * around + 1
    start_fan = np.stack([np.full(around, sp), (ks + 1) % around, ks], -1)
    last = (n_rings - 1) * around
    end_fan = np.stack([last + ks, last + (ks + 1) % around, np.full(around, ep)], -1)
    return vertices, np.concatenate([quads, start_fan, end_fan]).astype(np.int64)


def _tessellation(part: _Part, budget: float) -> tuple[int, int, int]:
    """(body rings, vertices around, cap rings) giving about ``budget`` vertices of square-ish quads."""
    mean_r = float(part.radii.mean())
    circumference = TAU * mean_r
    cap_arc = (math.pi / 2) * mean_r * (part.cap[0] + part.cap[1]) / 2
    length = part.length() + 2 * cap_arc
    around = int(np.clip(round(math.sqrt(max(budget, 1.0) * circumference / max(length, 1e-9))), 6, 256))
    rings = max(4.0, budget / around)
    cap_rings = int(np.clip(round(rings * cap_arc / length), 2, 64))
    body_rings = int(max(2, round(rings - 2 * (cap_rings - 1))))
    return body_rings, around, cap_rings


def _segment_distances(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(N, S) distances from points (N, 3) to segments (S, 3)-(S, 3), without an (N, S, 3) array."""
    d = ends - starts
    dd = np.maximum(np.sum(d * d, axis=1), 1e-18)
    pd = points @ d.T  # (N, S)
    sd = np.sum(starts * d, axis=1)
    t = np.clip((pd - sd) / dd, 0.0, 1.0)
    pa = points @ starts.T
    # |p - a - t d|^2 = |p|^2 - 2 p.a + |a|^2 - 2 t (p.d - a.d) + t^2 |d|^2
    sq = (
        np.sum(points * points, axis=1)[:, None]
        - 2 * pa
        + np.sum(starts * starts, axis=1)[None]
        - 2 * t * (pd - sd)
        + t * t * dd
    )
    return np.sqrt(np.maximum(sq, 0.0))


def skin_weights(
    vertices: np.ndarray,
    segments: list[tuple[int, np.ndarray, np.ndarray]],
    scale: float,
    k: int = 4,
    power: float = 6.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth LBS weights from the distance to bone segments.

    Parameters
    ----------
    vertices : (N, 3)
    segments : candidate bones, (driving joint, start (3,), end (3,)); a joint may drive several
    scale : creature size, for the distance floor
    k : influences kept
    power : falloff exponent of ``w = d^-power``: scale-free, so the blend zone around a joint is
        about one tube radius long whatever the size

    Returns
    -------
    indices : (N, k) int32 joint indices (0 with weight 0 in unused slots)
    weights : (N, k) float32, rows summing to 1
    """
    drivers = np.array([s[0] for s in segments], dtype=np.int64)
    starts = np.array([s[1] for s in segments], dtype=np.float64)
    ends = np.array([s[2] for s in segments], dtype=np.float64)
    dist = _segment_distances(np.asarray(vertices, dtype=np.float64), starts, ends)
    raw = (dist + 1e-4 * scale) ** -power
    # A joint driving several segments (hips -> spine, tail, legs) counts its nearest one only.
    joints = np.unique(drivers)
    per_joint = np.stack([raw[:, drivers == j].max(axis=1) for j in joints], axis=1)
    order = np.argsort(-per_joint, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(per_joint, order, axis=1)
    idx = joints[order]
    if w.shape[1] < k:
        pad = k - w.shape[1]
        w = np.concatenate([w, np.zeros((len(w), pad))], axis=1)
        idx = np.concatenate([idx, np.zeros((len(idx), pad), np.int64)], axis=1)
    w = w / w.sum(axis=1, keepdims=True)
    # Drop negligible tails so each vertex lists only the bones that move it.
    w = np.where(w < 1e-4, 0.0, w)
    w = w / w.sum(axis=1, keepdims=True)
    idx = np.where(w > 0, idx, 0)
    return idx.astype(np.int32), w.astype(np.float32)


def _build_mesh(
    parts: list[_Part], vertices: int, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tessellate and skin all parts into one mesh of about ``vertices`` vertices."""
    areas = np.array([p.area() for p in parts])

    def tessellate(total: float) -> list[tuple[int, int, int]]:
        return [_tessellation(p, total * a / areas.sum()) for p, a in zip(parts, areas)]

    def count(plan: list[tuple[int, int, int]]) -> int:
        return sum((b + 2 * (c - 1)) * r + 2 for b, r, c in plan)

    # Rounding and per-part minimum resolutions miss the target; rescaling the budget a few times
    # lands within ~1% (small budgets stay above it: every part keeps its minimum resolution).
    budget = float(vertices)
    plan = tessellate(budget)
    for _ in range(3):
        budget *= vertices / count(plan)
        plan = tessellate(budget)
    verts, faces, w_idx, w = [], [], [], []
    offset = 0
    for part, (body, around, caps) in zip(parts, plan):
        v, f = _sweep(part, body, around, caps)
        i, wt = skin_weights(v, part.segments, scale)
        verts.append(v)
        faces.append(f + offset)
        w_idx.append(i)
        w.append(wt)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(w_idx), np.concatenate(w)
