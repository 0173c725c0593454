"""The procedural zoo: articulated creatures with rest meshes, skins and looping motions.

Built-in demo and test data, deterministic by seed. Every creature has

- a joint tree with named joints (``root`` at the ground origin carries the locomotion, ``hips``
  the body; then ``spine_1..``, ``neck_1..``, ``head``, ``tail_1..``, ``leg_front_left_1..4`` and so
  on), listed depth-first so a BVH file lists the joints in the same order as the rig;
- a bind pose whose joint frames are world-aligned (identity rotations, like a BVH rest pose), so
  the rest local transforms are pure offsets;
- one rest mesh made of swept tubes with rounded caps (torso, limbs, neck, head, tail, fins, wings)
  concatenated into one triangle mesh; its vertex count follows a budget (a few hundred to 50k+);
- smooth skinning weights from the distance to the bone segments of the tube's own chain (inverse
  sixth power, top 4, normalised), so vertices near a joint blend the two bones that meet there;
- named motions made of sinusoids of joint angles (gait phases per leg, travelling body waves,
  wing beats) with root translation, looping over ``frames`` at 30 fps.

Axes: +Y up, the creature faces +Z, its left side is +X (glTF's conventions). Units: metres.
A chain's motion is defined per chain (an angle spread over its joints), so a creature built with
more joints (a finer subdivision of its spine, neck or tail) moves the same way.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from ..data_schemas.atomic import write_bytes_atomic
from ..data_schemas.motion import SkeletonMotion
from ..data_schemas.rig import Rig
from ..models.transforms import axis_rotation, compose_trs
from .export.bvh_writer import bvh_text, depth_first_order
from .export.gltf_writer import build_skinned_glb
from .ingest.sources import truebones_prompt

KINDS = ("quadruped", "biped", "bird", "fish", "snake")
FPS = 30.0
MIN_JOINTS, MAX_JOINTS = 10, 96
DEFAULT_VERTICES = 4000
ZOO_FORMAT_VERSION = 1
# Truebones Zoo prompt template (DESIGN.md section 1).

TAU = 2.0 * math.pi


# --------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------


@dataclass
class Creature:
    """One zoo creature.

    Attributes
    ----------
    kind : one of :data:`KINDS`
    name : display name, unique within a zoo (``Dog``, ``Crow_2``); file names use it
    category : object class for prompts (``dog``, ``crow``)
    rig : skeleton, bind pose, rest mesh ``(N, 3)`` and weights ``(N, 4)`` (``method="zoo"``)
    faces : (F, 3) int32 triangles of the rest mesh
    motions : action name -> looping :class:`SkeletonMotion` on the rig's joints, 30 fps
    end_sites : leaf joint name -> (3,) local offset of the bone's tip (BVH End Site)
    """

    kind: str
    name: str
    category: str
    rig: Rig
    faces: np.ndarray
    motions: dict[str, SkeletonMotion]
    end_sites: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_joints(self) -> int:
        """J, the rig's joint count."""
        return self.rig.num_joints

    @property
    def num_vertices(self) -> int:
        """N, the rest mesh's vertex count."""
        return int(self.rig.rest_vertices.shape[0])

    def prompt(self, action: str) -> str:
        """The Truebones-style prompt of this creature performing ``action``."""
        return truebones_prompt(self.category, action)


@dataclass(frozen=True)
class Preset:
    """A species: proportions and defaults of one creature kind.

    Attributes
    ----------
    name : display name
    kind : builder used
    scale : overall size in metres (the kind's reference size is 1)
    joints : default joint count
    shape : proportion multipliers read by the kind's builder (missing keys mean 1)
    """

    name: str
    kind: str
    scale: float
    joints: int
    shape: dict[str, float] = field(default_factory=dict)

    def get(self, key: str) -> float:
        """The proportion multiplier ``key`` (1 when the preset leaves it out)."""
        return float(self.shape.get(key, 1.0))


PRESETS: dict[str, tuple[Preset, ...]] = {
    "quadruped": (
        Preset("Dog", "quadruped", 1.0, 34),
        Preset(
            "Horse",
            "quadruped",
            2.1,
            44,
            {"legs": 1.35, "neck": 1.7, "head": 1.15, "tail": 0.9, "girth": 0.95, "ears": 0.8},
        ),
        Preset(
            "Cat",
            "quadruped",
            0.55,
            40,
            {"legs": 0.85, "neck": 0.7, "head": 0.8, "tail": 1.5, "girth": 0.85, "ears": 1.3},
        ),
        Preset(
            "Bear",
            "quadruped",
            1.9,
            30,
            {"legs": 0.8, "neck": 0.7, "head": 1.05, "tail": 0.2, "girth": 1.5, "ears": 0.7},
        ),
    ),
    "biped": (
        Preset("Human", "biped", 1.0, 28),
        Preset("Ogre", "biped", 1.35, 26, {"legs": 0.8, "arms": 1.15, "girth": 1.6, "head": 0.9}),
        Preset("Goblin", "biped", 0.6, 54, {"legs": 0.85, "arms": 1.2, "girth": 0.9, "head": 1.5}),
    ),
    "bird": (
        Preset("Crow", "bird", 1.0, 28),
        Preset("Eagle", "bird", 1.9, 32, {"wings": 1.35, "neck": 0.8, "tail": 1.1, "legs": 0.9}),
        Preset("Flamingo", "bird", 2.4, 40, {"wings": 0.9, "neck": 3.0, "legs": 2.6, "tail": 0.6, "girth": 0.9}),
    ),
    "fish": (
        Preset("Trout", "fish", 1.0, 20),
        Preset("Shark", "fish", 4.0, 30, {"height": 0.9, "width": 1.2, "fins": 1.5, "tail": 1.1}),
        Preset("Goldfish", "fish", 0.25, 16, {"height": 1.6, "width": 1.3, "fins": 1.6, "tail": 0.8}),
    ),
    "snake": (
        Preset("Python", "snake", 1.0, 40),
        Preset("Cobra", "snake", 0.8, 60, {"girth": 0.7, "head": 1.2}),
        Preset("Viper", "snake", 0.5, 24, {"girth": 1.2, "head": 1.3}),
    ),
}

# Joint-count ranges per kind (fixed joints plus the minimum chain lengths, up to the global cap).
JOINT_RANGE = {"quadruped": (23, 96), "biped": (22, 96), "bird": (22, 96), "fish": (10, 96), "snake": (10, 96)}


# --------------------------------------------------------------------------------------------
# Skeleton and mesh parts
# --------------------------------------------------------------------------------------------


class _Skeleton:
    """A joint tree under construction: names, parents and world rest positions."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.parents: list[int] = []
        self.positions: list[np.ndarray] = []
        self.tips: dict[int, np.ndarray] = {}
        self.chains: dict[str, list[int]] = {}

    def add(self, name: str, parent: str | int | None, position: Sequence[float]) -> int:
        parent_index = -1 if parent is None else (parent if isinstance(parent, int) else self.index(parent))
        self.names.append(name)
        self.parents.append(parent_index)
        self.positions.append(np.asarray(position, dtype=np.float64))
        return len(self.names) - 1

    def chain(self, prefix: str, parent: str | int, points: np.ndarray, group: str | None = None) -> list[int]:
        """Add ``prefix_1 .. prefix_n`` at ``points`` (n, 3), each the child of the previous."""
        joints: list[int] = []
        for i, point in enumerate(np.asarray(points, dtype=np.float64)):
            joints.append(self.add(f"{prefix}_{i + 1}", parent if i == 0 else joints[-1], point))
        self.chains[group or prefix] = joints
        return joints

    def reorder_depth_first(self, parts: list[_Part]) -> None:
        """Renumber the joints depth-first (children in creation order), as a BVH lists them.

        Builders add joints in whatever order is convenient; after this the rig, the GLB skin and
        the BVH hierarchy all list the joints in the same order.
        """
        order = depth_first_order(np.array(self.parents))
        new = {old: i for i, old in enumerate(order)}
        self.names = [self.names[o] for o in order]
        self.parents = [-1 if self.parents[o] < 0 else new[self.parents[o]] for o in order]
        self.positions = [self.positions[o] for o in order]
        self.tips = {new[j]: tip for j, tip in self.tips.items()}
        self.chains = {key: [new[j] for j in joints] for key, joints in self.chains.items()}
        for part in parts:
            part.segments = [(new[j], a, b) for j, a, b in part.segments]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def pos(self, name_or_index: str | int) -> np.ndarray:
        j = name_or_index if isinstance(name_or_index, int) else self.index(name_or_index)
        return self.positions[j]

    def tip(self, joint: str | int, position: Sequence[float]) -> np.ndarray:
        j = joint if isinstance(joint, int) else self.index(joint)
        self.tips[j] = np.asarray(position, dtype=np.float64)
        return self.tips[j]

    def segments(self, joints: Sequence[int], with_parent: bool = True) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Skinning segments of a chain: (driving joint, start, end) per bone.

        A bone from joint j to its child (or to j's tip for the last joint) is driven by j; with
        ``with_parent`` the bone from the chain's parent into its first joint is included too, so
        the skin blends across the attachment.
        """
        out = []
        first = joints[0]
        parent = self.parents[first]
        if with_parent and parent >= 0 and self.names[parent] != "root":
            out.append((parent, self.positions[parent], self.positions[first]))
        for a, b in itertools.pairwise(joints):
            out.append((a, self.positions[a], self.positions[b]))
        last = joints[-1]
        if last in self.tips:
            out.append((last, self.positions[last], self.tips[last]))
        return out


@dataclass
class _Part:
    """A swept tube: a smooth curve through ``points`` with elliptic sections and rounded ends.

    Attributes
    ----------
    points : (P, 3) curve control points (P >= 2)
    radii : (P, 2) section half-axes: along the hint's normal, and along tangent x normal
    hint : (3,) direction the first half-axis follows ("up" of the section)
    segments : skinning candidates, (driving joint, start (3,), end (3,))
    cap : lengths of the rounded (quarter-ellipse) ends at the start and the end, in units of
        the mean end radius
    """

    points: np.ndarray
    radii: np.ndarray
    hint: np.ndarray
    segments: list[tuple[int, np.ndarray, np.ndarray]]
    cap: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(self.radii, dtype=np.float64)
        if radii.ndim == 0:
            radii = np.full(len(self.points), float(radii))
        if radii.ndim == 1:
            radii = np.stack([radii, radii], axis=1)
        if radii.ndim == 2 and radii.shape[0] == 1:
            radii = np.repeat(radii, len(self.points), axis=0)
        self.radii = radii.reshape(-1, 2)
        self.hint = np.asarray(self.hint, dtype=np.float64)
        if len(self.points) < 2 or self.radii.shape[0] != len(self.points):
            raise ValueError("a part needs >= 2 points and one radius pair per point")

    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def area(self) -> float:
        """Rough surface area (perimeter x length, caps included) for the vertex budget."""
        mean_r = float(self.radii.mean())
        return TAU * mean_r * (self.length() + mean_r * (self.cap[0] + self.cap[1]))


def _catmull_rom(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom curve through ``points`` (P, D) at parameters ``s`` in [0, P-1]."""
    p = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
    i = np.clip(np.floor(s).astype(np.int64), 0, len(points) - 2)
    u = (s - i)[:, None]
    p0, p1, p2, p3 = p[i], p[i + 1], p[i + 2], p[i + 3]
    return 0.5 * (
        (2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3
    )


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


def _allocate(total: int, minimums: Sequence[int], weights: Sequence[float]) -> list[int]:
    """Split ``total`` joints over chains: each its minimum, the rest by weight (largest remainder)."""
    extra = total - sum(minimums)
    if extra < 0:
        raise ValueError(f"{total} joints is below the minimum {sum(minimums)}")
    share = extra * np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
    base = np.floor(share).astype(int)
    left = extra - int(base.sum())
    for i in np.argsort(-(share - base), kind="stable")[:left]:
        base[i] += 1
    return [int(m + b) for m, b in zip(minimums, base)]


def _line(a: Sequence[float], b: Sequence[float], n: int, include_end: bool = False) -> np.ndarray:
    """(n, 3) points from a towards b: a + (b - a) i / n (i < n), or up to b with ``include_end``."""
    u = np.linspace(0.0, 1.0, n) if include_end else np.arange(n) / n
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a + (b - a) * u[:, None]


def _curve(points: Sequence[Sequence[float]], n: int, include_end: bool = True) -> np.ndarray:
    """(n, 3) points evenly spaced in arc length along a smooth curve through ``points``."""
    pts = np.asarray(points, dtype=np.float64)
    dense = _catmull_rom(pts, np.linspace(0, len(pts) - 1, 256))
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    targets = np.linspace(0.0, cum[-1], n) if include_end else np.arange(n) * cum[-1] / n
    return np.stack([np.interp(targets, cum, dense[:, a]) for a in range(3)], axis=1)


# --------------------------------------------------------------------------------------------
# Builders: skeleton + parts per kind
# --------------------------------------------------------------------------------------------

_X, _Y, _Z = np.eye(3)


def _mirror(p: Sequence[float], side: float) -> np.ndarray:
    return np.array([p[0] * side, p[1], p[2]], dtype=np.float64)


def _build_quadruped(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale
    jit = lambda: float(rng.uniform(0.93, 1.07))  # noqa: E731 - per-proportion jitter
    legs, neck_l, head_l, tail_l = (
        0.52 * preset.get("legs") * jit(),
        0.26 * preset.get("neck") * jit(),
        0.24 * preset.get("head") * jit(),
        0.45 * preset.get("tail") * jit(),
    )
    girth, body_l, ears_l = 0.13 * preset.get("girth") * jit(), 0.62 * jit(), 0.08 * preset.get("ears")
    ears = joints >= 26
    jaw = joints >= 27
    n_spine, n_neck, n_tail = _allocate(joints - 19 - 2 * ears - jaw, (2, 1, 1), (0.35, 0.2, 0.45))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    hip_h = (legs + 0.05) * s
    hips = np.array([0, hip_h, -body_l / 2 * s])
    sk.add("hips", "root", hips)
    chest = np.array([0, hip_h + 0.02 * s, body_l / 2 * s])
    spine_pts = _curve([hips, (hips + chest) / 2 + [0, 0.03 * s, 0], chest], n_spine + 1)[1:]
    spine = sk.chain("spine", "hips", spine_pts)
    chest_j = spine[-1]
    neck_base = chest + np.array([0, 0.05, 0.07]) * s
    head = neck_base + np.array([0, 0.75, 0.55]) * neck_l * s
    neck = sk.chain("neck", chest_j, _line(neck_base, head, n_neck))
    head_j = sk.add("head", neck[-1], head)
    snout = head + np.array([0, -0.28, 0.85]) * head_l * s
    sk.tip(head_j, snout)
    parts: list[_Part] = []
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + np.array([0, -0.25, 0.2]) * head_l * s)
        sk.tip(jaw_j, head + np.array([0, -0.42, 0.85]) * head_l * s)
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]],
                [[0.1 * head_l * s, 0.14 * head_l * s], [0.05 * head_l * s, 0.08 * head_l * s]],
                _Y,
                sk.segments([jaw_j]),
            )
        )
    if ears:
        for side, label in ((1.0, "left"), (-1.0, "right")):
            base = head + _mirror((0.13 * head_l, 0.22 * head_l, 0.05 * head_l), side) * s
            ear = sk.add(f"ear_{label}", head_j, base)
            tip = sk.tip(ear, base + _mirror((0.25 * ears_l, 1.0 * ears_l, -0.2 * ears_l), side) * s)
            parts.append(
                _Part(
                    [base, tip],
                    [[0.02 * s, 0.3 * ears_l * s], [0.01 * s, 0.12 * ears_l * s]],
                    _Z,
                    sk.segments([ear]),
                    cap=(0.8, 1.0),
                )
            )
    # Front legs hang from the chest, hind legs from the hips (zig-zag: elbow back, stifle forward).
    for side, label in ((1.0, "left"), (-1.0, "right")):
        for end, anchor, top in (("front", chest_j, chest), ("back", "hips", hips)):
            width = 0.7 * girth * s
            top_p = top + np.array([side * width, -0.35 * girth * s, 0.0])
            h = top_p[1] - 0.03 * s
            if end == "front":
                rel = [(0, 0, 0), (0, -0.40 * h, -0.05 * s), (0, -0.82 * h, 0.0), (0, -h, 0.03 * s)]
            else:
                rel = [(0, 0, 0), (0, -0.36 * h, 0.08 * s), (0, -0.74 * h, -0.07 * s), (0, -h, -0.03 * s)]
            leg = sk.chain(f"leg_{end}_{label}", anchor, top_p + np.array(rel), group=f"leg_{end}_{label}")
            toe = sk.tip(leg[-1], sk.pos(leg[-1]) + np.array([0, -0.01, 0.08]) * s)
            r_top = (0.55 if end == "back" else 0.45) * girth * s
            pts = [top_p + [0, 0.4 * girth * s, 0]] + [sk.pos(j) for j in leg] + [toe]
            radii = [r_top * 1.1, r_top, 0.6 * r_top, 0.38 * r_top, 0.34 * r_top, 0.32 * r_top]
            parts.append(_Part(pts, radii, _Z, sk.segments(leg)))
    tail_root = hips + np.array([0, 0.04, -0.08]) * s
    tail_pts = _curve(
        [
            tail_root,
            tail_root + np.array([0, 0.12, -0.5]) * tail_l * s,
            tail_root + np.array([0, -0.05, -1.0]) * tail_l * s,
        ],
        n_tail + 1,
    )
    tail = sk.chain("tail", "hips", tail_pts[:-1])
    sk.tip(tail[-1], tail_pts[-1])

    # Torso from the rump to the shoulders, deeper than wide, belly tucked at the hips.
    rump = hips - np.array([0, 0, 0.14]) * s
    front = chest + np.array([0, 0.0, 0.12]) * s
    torso_pts = [rump, hips, *[sk.pos(j) for j in spine], front]
    prof = np.interp(np.linspace(0, 1, len(torso_pts)), [0, 0.3, 0.8, 1], [0.8, 0.9, 1.05, 0.9])
    torso_r = np.stack([girth * s * 1.15 * prof, girth * s * 0.85 * prof], 1)
    parts.append(_Part(torso_pts, torso_r, _Y, sk.segments([sk.index("hips"), *spine], with_parent=False)))
    neck_pts = [chest + np.array([0, 0.0, 0.02]) * s, *[sk.pos(j) for j in neck], head]
    neck_r = np.linspace(0.75 * girth * s, 0.45 * girth * s, len(neck_pts))
    parts.append(_Part(neck_pts, neck_r, _Y, sk.segments(neck) + [(neck[-1], sk.pos(neck[-1]), head)]))
    skull = head - np.array([0, -0.05, 0.15]) * head_l * s
    head_r = np.array([[0.34, 0.34], [0.27, 0.28], [0.12, 0.14]]) * head_l * s
    parts.append(_Part([skull, head + np.array([0, 0.0, 0.32]) * head_l * s, snout], head_r, _Y, sk.segments([head_j])))
    tail_pts_g = [sk.pos(j) for j in tail] + [sk.tips[tail[-1]]]
    parts.append(
        _Part(
            tail_pts_g,
            np.linspace(0.28 * girth * s, 0.08 * girth * s, len(tail_pts_g)),
            _Y,
            sk.segments(tail),
            cap=(1.5, 1.5),
        )
    )
    return sk, parts


def _build_biped(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale
    jit = lambda: float(rng.uniform(0.95, 1.05))  # noqa: E731
    legs, arms, girth, head_l = (
        preset.get("legs") * jit(),
        preset.get("arms") * jit(),
        preset.get("girth") * jit(),
        preset.get("head") * jit(),
    )
    extra = joints - 22
    jaw = extra >= 1
    fingers = 5 if extra - jaw >= 30 else (2 if extra - jaw >= 12 else 0)
    n_spine, n_neck = _allocate(joints - 19 - jaw - 6 * fingers, (2, 1), (0.7, 0.3))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    leg_len = 0.88 * legs * s
    hips = np.array([0, leg_len + 0.07 * s, 0])
    sk.add("hips", "root", hips)
    torso_h = 0.5 * s
    chest = hips + [0, torso_h, -0.01 * s]
    spine = sk.chain("spine", "hips", _curve([hips, hips + [0, torso_h / 2, 0.02 * s], chest], n_spine + 1)[1:])
    chest_j = spine[-1]
    neck_base = chest + [0, 0.06 * s, 0.0]
    head = neck_base + [0, 0.1 * s, 0.02 * s]
    neck = sk.chain("neck", chest_j, _line(neck_base, head, n_neck))
    head_j = sk.add("head", neck[-1], head)
    hr = 0.105 * head_l * s
    crown = sk.tip(head_j, head + [0, 2.1 * hr, 0.1 * hr])
    parts: list[_Part] = []
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + [0, 0.4 * hr, 0.15 * hr])
        sk.tip(jaw_j, head + [0, 0.2 * hr, 0.7 * hr])
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]], [[0.4 * hr, 0.6 * hr], [0.3 * hr, 0.4 * hr]], _Z, sk.segments([jaw_j])
            )
        )
    # Arms hang 12 degrees out from vertical: elbows then bend in the sagittal plane about the
    # parent's X axis, and the hands clear the thighs (each tube is skinned only to its own bones).
    down = math.radians(78)
    for side, label in ((1.0, "left"), (-1.0, "right")):
        clav = chest + _mirror((0.03 * girth * s, -0.02 * s, 0.0), side)
        shoulder = chest + _mirror((0.17 * girth * s, -0.04 * s, -0.01 * s), side)
        d = _mirror((math.cos(down), -math.sin(down), 0.0), side)
        elbow = shoulder + d * 0.29 * arms * s
        wrist = elbow + d * 0.26 * arms * s + [0, 0, 0.01 * s]
        arm = sk.chain(f"arm_{label}", chest_j, np.array([clav, shoulder, elbow, wrist]))
        hand_len = 0.19 * arms * s
        ra = 0.048 * girth * s
        parts.append(
            _Part(
                [shoulder - d * 0.03 * s, shoulder, elbow, wrist],
                [1.2 * ra, ra, 0.75 * ra, 0.55 * ra],
                _Y,
                sk.segments(arm),
            )
        )
        if fingers:
            knuckles = wrist + d * 0.45 * hand_len
            sk.tip(arm[-1], knuckles)
            parts.append(
                _Part([wrist, knuckles], [[0.3 * ra, 0.9 * ra], [0.3 * ra, 0.85 * ra]], _Y, sk.segments([arm[-1]]))
            )
            spread = np.linspace(-0.035, 0.035, 4) * s if fingers == 5 else np.array([0.0])
            for f in range(fingers):
                if f == 0:  # thumb: from the wrist, forward and along the hand
                    base = wrist + d * 0.1 * hand_len + [0, -0.01 * s, 0.035 * s]
                    direction = (d + np.array([0.0, 0.0, 0.9])) / np.linalg.norm(d + np.array([0.0, 0.0, 0.9]))
                    length = 0.5 * hand_len
                else:
                    base = knuckles + [0, 0, spread[f - 1] if fingers == 5 else 0.0]
                    direction, length = d, 0.55 * hand_len * (1.0 if fingers == 2 else (1.0, 1.08, 1.0, 0.85)[f - 1])
                pts = base + direction * np.array([0.0, 0.4, 0.72])[:, None] * length
                finger = sk.chain(f"finger_{label}_{f + 1}", arm[-1], pts, group=f"finger_{label}_{f + 1}")
                sk.tip(finger[-1], base + direction * length)
                fr = (0.2 if fingers == 5 else 0.45) * ra
                parts.append(
                    _Part(
                        [*pts, base + direction * length], [fr, 0.9 * fr, 0.8 * fr, 0.7 * fr], _Y, sk.segments(finger)
                    )
                )
        else:
            sk.tip(arm[-1], wrist + d * hand_len)
            parts.append(
                _Part(
                    [wrist, wrist + d * hand_len],
                    [[0.3 * ra, 0.9 * ra], [0.25 * ra, 0.6 * ra]],
                    _Y,
                    sk.segments([arm[-1]]),
                )
            )
    for side, label in ((1.0, "left"), (-1.0, "right")):
        top = hips + _mirror((0.1 * girth * s, -0.04 * s, 0.0), side)
        knee = np.array([top[0], 0.5 * leg_len + 0.05 * s, 0.015 * s])
        ankle = np.array([top[0], 0.08 * s, -0.01 * s])
        ball = np.array([top[0], 0.025 * s, 0.13 * s])
        leg = sk.chain(f"leg_{label}", "hips", np.array([top, knee, ankle, ball]))
        toe = sk.tip(leg[-1], ball + [0, 0, 0.07 * s])
        rl = 0.075 * girth * s
        parts.append(
            _Part(
                [top + [0, 0.05 * s, 0], top, knee, ankle],
                [1.05 * rl, rl, 0.65 * rl, 0.45 * rl],
                _Z,
                sk.segments(leg[:3]) + [(leg[2], ankle, ball)],
            )
        )
        parts.append(
            _Part(
                [ankle + [0, -0.02 * s, -0.05 * s], ball, toe],
                [[0.4 * rl, 0.6 * rl], [0.3 * rl, 0.6 * rl], [0.22 * rl, 0.5 * rl]],
                _Y,
                [(leg[2], ankle, ball), (leg[3], ball, toe)],
            )
        )
    pelvis = hips - [0, 0.1 * s, 0]
    torso_pts = [pelvis, hips, *[sk.pos(j) for j in spine], chest + [0, 0.05 * s, 0]]
    prof = np.interp(np.linspace(0, 1, len(torso_pts)), [0, 0.2, 0.5, 0.85, 1], [0.95, 1.0, 0.85, 1.05, 0.8])
    torso_r = np.stack([0.1 * girth * s * prof, 0.16 * girth * s * prof], 1)
    parts.append(
        _Part(torso_pts, torso_r, _Z, sk.segments([sk.index("hips"), *spine], with_parent=False), cap=(0.7, 0.6))
    )
    parts.append(
        _Part([neck_base - [0, 0.03 * s, 0], *[sk.pos(j) for j in neck], head], 0.05 * girth * s, _Z, sk.segments(neck))
    )
    parts.append(
        _Part(
            [head + [0, 0.1 * hr, -0.1 * hr], head + [0, 1.0 * hr, 0.1 * hr], crown],
            [[0.85 * hr, 0.8 * hr], [1.0 * hr, 0.9 * hr], [0.6 * hr, 0.55 * hr]],
            _Z,
            sk.segments([head_j]),
        )
    )
    return sk, parts


def _build_bird(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale * 0.35  # the reference crow is ~35 cm long
    jit = lambda: float(rng.uniform(0.93, 1.07))  # noqa: E731
    wings, neck_l, legs, tail_l, girth = (
        preset.get("wings") * jit(),
        preset.get("neck") * jit(),
        preset.get("legs") * jit(),
        preset.get("tail") * jit(),
        preset.get("girth") * jit(),
    )
    n_spine, n_neck, n_tail = _allocate(joints - 19, (1, 1, 1), (0.2, 0.5, 0.3))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    leg_h = 0.32 * legs * s
    hips = np.array([0, leg_h + 0.12 * s, -0.1 * s])
    sk.add("hips", "root", hips)
    chest = hips + [0, 0.08 * s, 0.32 * s]
    spine = sk.chain("spine", "hips", _line(hips, chest, n_spine + 1, include_end=True)[1:])
    chest_j = spine[-1]
    neck_base = chest + [0, 0.04 * s, 0.05 * s]
    head = neck_base + np.array([0, 0.75, 0.45]) * 0.2 * neck_l * s
    neck = sk.chain(
        "neck",
        chest_j,
        _curve([neck_base, neck_base + np.array([0, 0.8, 0.2]) * 0.1 * neck_l * s, head], n_neck + 1)[:-1],
    )
    head_j = sk.add("head", neck[-1], head)
    beak = sk.tip(head_j, head + [0, -0.02 * s, 0.2 * s])
    parts: list[_Part] = []
    hr = 0.06 * s * max(1.0, 0.8 + 0.2 * neck_l)
    parts.append(
        _Part(
            [head - [0, 0, 0.05 * s], head + [0, 0.005 * s, 0.03 * s]],
            [[hr, 0.9 * hr], [0.95 * hr, 0.85 * hr]],
            _Y,
            sk.segments([head_j]),
        )
    )
    parts.append(
        _Part(
            [head + [0, -0.01 * s, 0.05 * s], beak],
            [[0.35 * hr, 0.3 * hr], [0.05 * hr, 0.05 * hr]],
            _Y,
            sk.segments([head_j]),
            cap=(0.5, 0.5),
        )
    )
    # Wings spread sideways, slightly swept back; flat sections (thin in Y, long chord in Z).
    span = 0.55 * wings * s
    for side, label in ((1.0, "left"), (-1.0, "right")):
        shoulder = chest + _mirror((0.07 * girth * s, 0.03 * s, -0.02 * s), side)
        pts = shoulder + np.array(
            [_mirror((x, 0.02 * x / span * s, -0.25 * x), side) for x in (0.0, 0.3 * span, 0.6 * span, 0.85 * span)]
        )
        wing = sk.chain(f"wing_{label}", chest_j, pts)
        tip = sk.tip(wing[-1], shoulder + _mirror((1.15 * span, 0.0, -0.45 * span), side))
        chord = 0.22 * wings * s
        radii = [
            [0.03 * s, 0.5 * chord],
            [0.025 * s, 0.55 * chord],
            [0.02 * s, 0.5 * chord],
            [0.012 * s, 0.38 * chord],
            [0.006 * s, 0.15 * chord],
        ]
        parts.append(_Part([*pts, tip], radii, _Y, sk.segments(wing), cap=(0.3, 1.0)))
        # Legs: thigh forward-down, shin back-down, tarsus down, toes forward.
        top = hips + _mirror((0.06 * girth * s, -0.05 * s, 0.08 * s), side)
        knee = top + np.array([0.0, -0.35 * leg_h, 0.06 * s])
        ankle = top + np.array([0.0, -0.65 * leg_h, -0.04 * s])
        foot = np.array([top[0], 0.015 * s, top[2] + 0.0])
        leg = sk.chain(f"leg_{label}", "hips", np.array([top, knee, ankle, foot]))
        toe = sk.tip(leg[-1], foot + [0, -0.01 * s, 0.12 * s])
        rl = 0.035 * s
        parts.append(
            _Part([top + [0, 0.03 * s, 0], top, knee], [1.6 * rl, 1.4 * rl, 0.8 * rl], _Z, sk.segments(leg[:2]))
        )
        parts.append(
            _Part([knee, ankle, foot, toe], [0.45 * rl, 0.35 * rl, 0.3 * rl, 0.2 * rl], _Z, sk.segments(leg[1:]))
        )
    tail_root = hips + [0, 0.02 * s, -0.08 * s]
    tail_end = tail_root + np.array([0, -0.04, -0.42]) * tail_l * s
    tail_pts = _line(tail_root, tail_end, n_tail + 1, include_end=True)
    tail = sk.chain("tail", "hips", tail_pts[:-1])
    sk.tip(tail[-1], tail_end)
    tw = 0.09 * s * max(1.0, tail_l)
    parts.append(
        _Part(
            tail_pts,
            np.stack([np.full(n_tail + 1, 0.015 * s), np.linspace(0.5 * tw, tw, n_tail + 1)], 1),
            _Y,
            sk.segments(tail),
            cap=(0.6, 0.6),
        )
    )
    body_pts = [hips - [0, 0.01 * s, 0.12 * s], hips, *[sk.pos(j) for j in spine], chest + [0, 0.0, 0.08 * s]]
    prof = np.interp(np.linspace(0, 1, len(body_pts)), [0, 0.3, 0.75, 1], [0.55, 0.85, 1.0, 0.7])
    body_r = np.stack([0.13 * girth * s * prof, 0.12 * girth * s * prof], 1)
    parts.append(_Part(body_pts, body_r, _Y, sk.segments([sk.index("hips"), *spine], with_parent=False)))
    neck_r = np.linspace(0.07 * girth * s, 0.6 * hr, len(neck) + 2) * (
        1.0 if neck_l < 1.5 else np.linspace(1.0, 0.6, len(neck) + 2)
    )
    parts.append(
        _Part(
            [chest, *[sk.pos(j) for j in neck], head],
            neck_r,
            _Y,
            sk.segments(neck) + [(neck[-1], sk.pos(neck[-1]), head)],
        )
    )
    return sk, parts


def _build_fish(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale * 0.5  # the reference trout is ~50 cm long
    jit = lambda: float(rng.uniform(0.93, 1.07))  # noqa: E731
    height, width, fins, tail_f = (
        0.2 * preset.get("height") * jit(),
        0.12 * preset.get("width") * jit(),
        preset.get("fins") * jit(),
        preset.get("tail") * jit(),
    )
    lobes = joints >= 12
    jaw = joints >= 13
    pelvic = joints >= 15
    n_spine, n_tail = _allocate(joints - 7 - 2 * lobes - jaw - 2 * pelvic, (1, 2), (0.3, 0.7))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    depth = 0.6 * s + 0.5 * height * s
    hips = np.array([0, depth, 0.0])
    sk.add("hips", "root", hips)
    head = hips + [0, 0, 0.28 * s]
    spine = sk.chain("spine", "hips", _line(hips, head, n_spine + 2, include_end=True)[1:-1])
    head_j = sk.add("head", spine[-1], head)
    snout = sk.tip(head_j, head + [0, -0.01 * s, 0.2 * s])
    tail_base = hips - [0, 0, 0.48 * s]
    tail = sk.chain("tail", "hips", _line(hips, tail_base, n_tail + 1, include_end=True)[1:])
    fin_j = sk.add("tail_fin", tail[-1], tail_base - [0, 0, 0.04 * s])
    fin_len = 0.16 * tail_f * s
    parts: list[_Part] = []
    if lobes:
        for label, up in (("top", 1.0), ("bottom", -1.0)):
            lobe = sk.add(f"tail_fin_{label}", fin_j, sk.pos(fin_j) + [0, 0.02 * up * s, -0.02 * s])
            tip = sk.tip(lobe, sk.pos(fin_j) + [0, 0.75 * up * fin_len, -fin_len])
            parts.append(
                _Part(
                    [sk.pos(fin_j), sk.pos(lobe), tip],
                    [[0.02 * s, 0.008 * s], [0.035 * s, 0.007 * s], [0.01 * s, 0.003 * s]],
                    _Z,
                    sk.segments([lobe]),
                    cap=(0.5, 1.0),
                )
            )
    else:
        tip = sk.tip(fin_j, sk.pos(fin_j) - [0, 0, fin_len])
        parts.append(
            _Part([sk.pos(fin_j), tip], [[0.04 * s, 0.008 * s], [0.1 * s, 0.004 * s]], _X, sk.segments([fin_j]))
        )
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + [0, -0.04 * s, 0.03 * s])
        sk.tip(jaw_j, head + [0, -0.045 * s, 0.17 * s])
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]],
                [[0.025 * s, 0.045 * s], [0.01 * s, 0.02 * s]],
                _Y,
                sk.segments([jaw_j]),
            )
        )
    fin_specs = [("pectoral_fin", head + [0, -0.06 * s, -0.06 * s], (0.5, -0.35, -0.8), 0.11)]
    if pelvic:
        fin_specs.append(("pelvic_fin", hips + [0, -0.08 * s, -0.1 * s], (0.35, -0.5, -0.8), 0.07))
    for prefix, base0, direction, length in fin_specs:
        for side, label in ((1.0, "left"), (-1.0, "right")):
            base = _mirror(base0, side) + [side * 0.3 * width * s, 0, 0]
            fin = sk.add(f"{prefix}_{label}", head_j if prefix == "pectoral_fin" else "hips", base)
            d = _mirror(direction, side)
            tip = sk.tip(fin, base + d / np.linalg.norm(d) * length * fins * s)
            parts.append(
                _Part(
                    [base, tip],
                    [[0.005 * s, 0.035 * fins * s], [0.002 * s, 0.012 * fins * s]],
                    _Y,
                    sk.segments([fin]),
                    cap=(0.8, 1.0),
                )
            )
    dorsal_base = hips + [0, 0.75 * height * s, 0.02 * s]
    dorsal = sk.add("dorsal_fin", "hips", dorsal_base)
    dtip = sk.tip(dorsal, dorsal_base + np.array([0, 0.1, -0.12]) * fins * s)
    parts.append(
        _Part(
            [dorsal_base - [0, 0.04 * s, 0], dorsal_base + [0, 0.0, -0.02 * s], dtip],
            [[0.004 * s, 0.06 * fins * s], [0.004 * s, 0.05 * fins * s], [0.002 * s, 0.01 * s]],
            _X,
            sk.segments([dorsal]),
        )
    )
    # Body: one tube from the snout to the caudal peduncle, tall and thin (fish are laterally flat).
    body_pts = [snout, head, *[sk.pos(j) for j in reversed(spine)], hips, *[sk.pos(j) for j in tail], sk.pos(fin_j)]
    u = np.linspace(0.0, 1.0, len(body_pts))
    prof = np.interp(u, [0.0, 0.12, 0.35, 0.7, 1.0], [0.25, 0.8, 1.0, 0.45, 0.12])
    body_r = np.stack([height * s * prof, width * s * prof], 1) * 0.5 * [1.0, 1.0]
    body_r[:, 0] *= 0.9 + 0.1 * u  # a touch taller towards the tail
    segs = sk.segments([*spine, head_j]) + sk.segments([*tail, fin_j])
    parts.append(_Part(body_pts, body_r, _Y, segs, cap=(0.6, 0.8)))
    return sk, parts


def _build_snake(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale * 2.0  # the reference python is ~2 m long
    jit = lambda: float(rng.uniform(0.93, 1.07))  # noqa: E731
    girth, head_f = 0.03 * preset.get("girth") * jit(), preset.get("head") * jit()
    jaw = joints >= 14
    n_spine, n_tail = _allocate(joints - 3 - jaw, (3, 4), (0.45, 0.55))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    r = girth * s
    hips = np.array([0, r, 0.0])
    sk.add("hips", "root", hips)
    head = hips + [0, 0, 0.42 * s]
    spine = sk.chain("spine", "hips", _line(hips, head, n_spine + 2, include_end=True)[1:-1])
    neck_j = spine[-1]
    head_j = sk.add("head", neck_j, head)
    hr = 1.1 * r * head_f
    snout = sk.tip(head_j, head + [0, -0.1 * r, 2.6 * hr])
    parts: list[_Part] = []
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + [0, -0.4 * hr, 0.2 * hr])
        sk.tip(jaw_j, head + [0, -0.55 * hr, 2.2 * hr])
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]], [[0.3 * hr, 0.8 * hr], [0.15 * hr, 0.4 * hr]], _Y, sk.segments([jaw_j])
            )
        )
    tail_end = hips - [0, 0.5 * r, 0.55 * s]
    tail = sk.chain("tail", "hips", _line(hips, tail_end, n_tail + 2, include_end=True)[1:-1])
    sk.tip(tail[-1], tail_end)
    body_pts = [tail_end, *[sk.pos(j) for j in reversed(tail)], hips, *[sk.pos(j) for j in spine], head]
    u = np.linspace(0.0, 1.0, len(body_pts))
    prof = np.interp(u, [0.0, 0.25, 0.55, 0.9, 1.0], [0.12, 0.7, 1.0, 0.7, 0.75])
    body_r = np.stack([0.85 * r * prof, r * prof], 1)
    segs = sk.segments(tail) + sk.segments(spine) + [(neck_j, sk.pos(neck_j), head)]
    parts.append(_Part(body_pts, body_r, _Y, segs, cap=(1.0, 0.3)))
    parts.append(
        _Part(
            [head - [0, 0, 0.3 * hr], head + [0, 0.05 * hr, 1.0 * hr], snout],
            [[0.65 * hr, 0.9 * hr], [0.6 * hr, 1.0 * hr], [0.3 * hr, 0.5 * hr]],
            _Y,
            sk.segments([head_j]),
        )
    )
    return sk, parts


_BUILDERS: dict[str, Callable[[Preset, int, np.random.Generator], tuple[_Skeleton, list[_Part]]]] = {
    "quadruped": _build_quadruped,
    "biped": _build_biped,
    "bird": _build_bird,
    "fish": _build_fish,
    "snake": _build_snake,
}


# --------------------------------------------------------------------------------------------
# Motions
# --------------------------------------------------------------------------------------------


class _Pose:
    """Angle curves of a looping motion: per joint pitch (X), yaw (Y), roll (Z), plus root motion.

    The local rotation is ``R_y(yaw) R_x(pitch) R_z(roll)``; with world-aligned rest frames, a
    positive pitch swings a downward bone backwards and a forward bone down, a positive yaw turns a
    forward bone to the creature's left (+X), a positive roll lifts a left-pointing bone.
    """

    def __init__(self, sk: _Skeleton, frames: int, amplitude: float = 1.0) -> None:
        self.sk = sk
        self.frames = frames
        self.phase = np.arange(frames) / frames  # loop phase in [0, 1)
        self.angles = np.zeros((frames, len(sk.names), 3))
        self.root = np.zeros((frames, 3))
        self.amplitude = amplitude

    def wave(self, cycles: float, shift: float = 0.0) -> np.ndarray:
        """(T,) sin(2 pi (cycles * phase + shift)): loops when ``cycles`` is an integer."""
        return np.sin(TAU * (cycles * self.phase + shift))

    def add(self, joint: str | int, axis: int, values: np.ndarray | float) -> None:
        if isinstance(joint, str):
            if joint not in self.sk.names:
                return  # optional feature (ears, jaw, ...) absent in this creature
            joint = self.sk.index(joint)
        self.angles[:, joint, axis] += self.amplitude * np.asarray(values, dtype=np.float64)

    def spread(
        self,
        chain: str,
        axis: int,
        total: np.ndarray | float,
        lag: float = 0.0,
        cycles: float = 1.0,
        taper: float = 0.0,
    ) -> None:
        """Bend a chain by ``total`` (or a wave of that amplitude with a phase lag along it).

        The angle is divided among the chain's joints so the chain's overall bend does not depend
        on how many joints subdivide it; ``lag`` (in cycles over the chain) makes a travelling wave,
        ``taper`` > 0 puts more of the bend towards the chain's end.
        """
        joints = self.sk.chains.get(chain, [])
        n = len(joints)
        for i, j in enumerate(joints):
            u = (i + 0.5) / max(n, 1)
            share = (1.0 + taper * (2 * u - 1)) / n
            if lag:
                self.add(j, axis, share * np.asarray(total) * self.wave(cycles, -lag * u))
            else:
                self.add(j, axis, share * np.asarray(total))

    def motion(self) -> SkeletonMotion:
        names = self.sk.names
        parents = np.array(self.sk.parents)
        positions = np.array(self.sk.positions)
        offsets = positions - np.where(parents[:, None] >= 0, positions[np.maximum(parents, 0)], 0.0)
        pitch, yaw, roll = (self.angles[..., a] for a in range(3))
        rotations = axis_rotation(yaw, 1) @ axis_rotation(pitch, 0) @ axis_rotation(roll, 2)
        translations = np.repeat(offsets[None], self.frames, axis=0)
        translations[:, 0] += self.root
        return SkeletonMotion(
            joint_names=list(names),
            parents=parents,
            offsets=offsets,
            local_rotations=rotations,
            local_translations=translations,
            fps=FPS,
        )


def _bump(phase: np.ndarray, centre: float, width: float) -> np.ndarray:
    """Periodic Gaussian bump over the loop phase (T,): 1 at ``centre``, ~0 beyond 2 widths."""
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return np.exp(-((d / width) ** 2))


def _leg_cycle(p: _Pose, chain: str, shift: float, swing: float, lift: float, style: str, cycles: float = 1.0) -> None:
    """One animal leg's gait: hip swing, and joint flexion while the foot travels forward.

    ``style`` picks the flexion pattern of the 4-joint leg: ``hind`` (stifle back, hock forward),
    ``fore`` (elbow forward, wrist folds back), ``bird`` (knee forward, ankle back).
    """
    joints = p.sk.chains.get(chain, [])
    if len(joints) < 3:
        return
    angle = TAU * (cycles * p.phase + shift)
    # Swing phase: the foot moves forward while sin rises (cos > 0); flex the leg then.
    up = np.maximum(0.0, np.cos(angle)) ** 1.5
    p.add(joints[0], 0, -swing * np.sin(angle))
    pattern = {"hind": (1.0, -1.1, 0.5), "fore": (-0.5, 1.6, -0.3), "bird": (-0.6, 1.2, 0.7)}[style]
    for j, k in zip(joints[1:], pattern):
        p.add(j, 0, k * lift * up)


def _human_leg(p: _Pose, side: str, shift: float, run: bool) -> np.ndarray:
    """Sagittal joint angles of a human gait cycle (heel strike at phase 0), after gait-lab curves.

    Hip: flexed at heel strike, extended at toe-off; knee: a small loading bump, then the large
    swing flexion (~60 degrees walking, ~100 running); ankle: dorsiflexion in stance, push-off
    plantarflexion, toes up in swing. Returns the hip flexion curve (T,) for the arm swing.
    """
    q = (p.phase + shift) % 1.0
    if run:
        hip = 0.12 + 0.55 * np.cos(TAU * (q - 0.03))
        knee = 0.45 * _bump(q, 0.18, 0.09) + 1.75 * _bump(q, 0.68, 0.14)
        ankle = 0.25 * _bump(q, 0.25, 0.1) - 0.45 * _bump(q, 0.48, 0.07) + 0.1 * _bump(q, 0.8, 0.1)
    else:
        hip = 0.05 + 0.38 * np.cos(TAU * (q - 0.02))
        knee = 0.22 * _bump(q, 0.14, 0.07) + 1.05 * _bump(q, 0.72, 0.11)
        ankle = 0.15 * _bump(q, 0.42, 0.1) - 0.35 * _bump(q, 0.62, 0.05) + 0.12 * _bump(q, 0.82, 0.08)
    p.add(f"leg_{side}_1", 0, -hip)  # flexion swings the thigh forward
    p.add(f"leg_{side}_2", 0, knee)  # the shin folds back
    p.add(f"leg_{side}_3", 0, -ankle)  # dorsiflexion lifts the toes (a forward bone pitches up)
    p.add(f"leg_{side}_4", 0, -0.5 * _bump(q, 0.56, 0.06))  # toes bend at push-off
    return hip


def _quadruped_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    leg_len = sk.pos("hips")[1]
    out: dict[str, SkeletonMotion] = {}

    # Walk: lateral-sequence gait (LH, LF, RH, RF a quarter cycle apart), 1.07 s per stride.
    p = _Pose(sk, 32, amp)
    for chain, shift, style in (
        ("leg_back_left", 0.0, "hind"),
        ("leg_front_left", 0.25, "fore"),
        ("leg_back_right", 0.5, "hind"),
        ("leg_front_right", 0.75, "fore"),
    ):
        _leg_cycle(p, chain, shift, 0.32, 0.55, style)
    p.spread("spine", 1, 0.08 * p.wave(1, 0.1))
    p.add("hips", 2, 0.04 * p.wave(1))
    p.add("hips", 0, 0.02 * p.wave(2))
    p.spread("neck", 0, 0.06 * p.wave(2, 0.3))
    p.add("head", 0, -0.05 * p.wave(2, 0.3))
    p.spread("tail", 1, 0.35, lag=0.4)
    p.spread("tail", 0, -0.25)
    p.root[:, 2] = 0.58 * amp * leg_len * p.phase  # stride ~ twice the hip swing times leg length
    p.root[:, 1] = 0.012 * leg_len * p.wave(2, 0.25)
    out["walk"] = p.motion()

    # Run: rotary gallop (hind pair, then fore pair half a cycle later), spine flexes each stride.
    p = _Pose(sk, 24, amp)
    for chain, shift, style in (
        ("leg_back_left", 0.0, "hind"),
        ("leg_back_right", 0.1, "hind"),
        ("leg_front_left", 0.5, "fore"),
        ("leg_front_right", 0.6, "fore"),
    ):
        _leg_cycle(p, chain, shift, 0.6, 0.9, style)
    p.spread("spine", 0, 0.35 * p.wave(1, 0.3))
    p.add("hips", 0, -0.12 * p.wave(1, 0.3))
    p.spread("neck", 0, -0.15 * p.wave(1, 0.55) + 0.15)
    p.add("head", 0, 0.1 * p.wave(1, 0.55))
    p.spread("tail", 0, -0.3 * p.wave(1, 0.4) + 0.2)
    p.spread("tail", 1, 0.15, lag=0.3)
    p.root[:, 2] = 4.2 * leg_len * p.phase
    p.root[:, 1] = 0.05 * leg_len * p.wave(1, 0.1)
    out["run"] = p.motion()

    # Idle: breathing, looking around, slow tail sway, weight shifts; 2 s.
    p = _Pose(sk, 60, amp)
    p.spread("spine", 0, 0.02 * p.wave(2))
    p.spread("neck", 1, 0.5 * p.wave(1))
    p.spread("neck", 0, 0.12 * p.wave(1, 0.25) - 0.05)
    p.add("head", 2, 0.15 * p.wave(1, 0.1))
    p.add("head", 0, 0.08 * p.wave(2, 0.2))
    p.spread("tail", 1, 0.3, lag=0.3)
    p.add("hips", 2, 0.02 * p.wave(1))
    p.add("ear_left", 2, 0.25 * np.maximum(0, p.wave(1, 0.1)) ** 4)
    p.add("ear_right", 2, -0.25 * np.maximum(0, p.wave(1, 0.6)) ** 4)
    p.add("jaw", 0, -0.12 * np.maximum(0, p.wave(2, 0.4)) ** 2)
    p.root[:, 1] = 0.004 * leg_len * p.wave(2)
    out["idle"] = p.motion()

    # Wag: happy tail wagging (3 wags a second), hips counter-sway, head tilt; 1 s.
    p = _Pose(sk, 30, amp)
    p.spread("tail", 1, 1.1, lag=0.35, cycles=3)
    p.spread("tail", 0, -0.6)
    p.add("hips", 1, -0.06 * p.wave(3))
    p.spread("spine", 1, 0.05 * p.wave(3, 0.5))
    p.add("head", 2, 0.2 * p.wave(1))
    p.spread("neck", 0, -0.15)
    p.add("ear_left", 2, 0.15 * p.wave(3))
    p.add("ear_right", 2, -0.15 * p.wave(3))
    p.add("jaw", 0, -0.25)
    out["wag"] = p.motion()
    return out


def _biped_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    leg_len = sk.pos("hips")[1]
    out: dict[str, SkeletonMotion] = {}
    for action, frames, stride, lean in (("walk", 36, 1.5, 0.03), ("run", 24, 2.6, 0.2)):
        run = action == "run"
        p = _Pose(sk, frames, amp)
        for side, shift in (("left", 0.0), ("right", 0.5)):
            hip = _human_leg(p, side, shift, run)
            # Arms swing against the same-side leg; elbows bend more when running.
            p.add(f"arm_{side}_2", 0, (0.6 if run else 0.8) * (hip - hip.mean()))
            p.add(
                f"arm_{side}_3",
                0,
                -(1.3 if run else 0.25) - (0.3 if run else 0.15) * (1 + np.cos(TAU * (p.phase + shift + 0.5))),
            )
        # The pelvis turns with the forward leg, the chest against it; the body is lowest at
        # double support (twice a cycle).
        p.add("hips", 1, -0.09 * np.cos(TAU * p.phase))
        p.spread("spine", 1, 0.14 * np.cos(TAU * p.phase))
        p.add("hips", 2, 0.04 * np.sin(TAU * p.phase))  # the swing side's hip drops
        p.spread("spine", 0, lean)
        p.spread("neck", 0, -0.6 * lean)
        p.root[:, 2] = stride * leg_len * p.phase
        p.root[:, 1] = (0.03 if run else -0.02) * leg_len * np.cos(
            2 * TAU * (p.phase - (0.35 if run else 0.0))
        ) - 0.12 * lean * leg_len
        out[action] = p.motion()

    p = _Pose(sk, 60, amp)
    p.spread("spine", 0, 0.03 * p.wave(2))
    p.add("hips", 2, 0.03 * p.wave(1))
    p.add("hips", 0, -0.01)
    p.add("leg_left_1", 2, -0.03 * p.wave(1))
    p.add("leg_right_1", 2, -0.03 * p.wave(1))
    p.spread("neck", 1, 0.35 * p.wave(1, 0.2))
    p.add("head", 0, 0.08 * p.wave(2))
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p.add(f"arm_{side}_2", 2, sign * 0.04 * p.wave(2, 0.1))
        p.add(f"arm_{side}_3", 0, -0.2)
    p.root[:, 0] = 0.01 * leg_len * p.wave(1)
    out["idle"] = p.motion()

    # Wave: the right arm raised, the forearm waving (2 waves a second).
    p = _Pose(sk, 45, amp)
    p.add("arm_right_2", 2, -2.1)
    p.add("arm_right_3", 2, -0.5 - 0.4 * p.wave(3))
    p.add("arm_right_2", 0, -0.2)
    p.spread("spine", 2, 0.05 + 0.02 * p.wave(3, 0.2))
    p.add("head", 2, 0.1)
    p.spread("neck", 1, -0.2)
    p.add("jaw", 0, -0.15 * np.maximum(0, p.wave(3)) ** 2)
    out["wave"] = p.motion()
    return out


def _bird_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    hip_h = sk.pos("hips")[1]
    span = abs(sk.tips[sk.chains["wing_left"][-1]][0])
    out: dict[str, SkeletonMotion] = {}

    def fold_wings(p: _Pose) -> None:
        for side, sign in (("left", 1.0), ("right", -1.0)):
            # Twist the chord upright (pitch about the wing's own axis), sweep it back along the
            # flank, then fold forearm and hand in the wing's plane (yaw about its normal).
            p.add(f"wing_{side}_1", 0, -1.3 / p.amplitude)
            p.add(f"wing_{side}_1", 1, sign * 1.45 / p.amplitude)
            p.add(f"wing_{side}_1", 2, -sign * 0.15 / p.amplitude)
            p.add(f"wing_{side}_2", 1, -sign * 2.8 / p.amplitude)
            p.add(f"wing_{side}_3", 1, sign * 2.7 / p.amplitude)

    def tuck_legs(p: _Pose) -> None:
        for side in ("left", "right"):
            p.add(f"leg_{side}_1", 0, 1.35)
            p.add(f"leg_{side}_2", 0, 0.2)
            p.add(f"leg_{side}_3", 0, -0.3)
            p.add(f"leg_{side}_4", 0, 0.8)

    # Fly: 3 wing beats a second; the hand folds on the upstroke, the body rises on the downstroke.
    p = _Pose(sk, 30, amp)
    beats = 3
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p.add(f"wing_{side}_1", 2, sign * (0.1 + 0.6 * p.wave(beats, 0.25)))
        p.add(f"wing_{side}_2", 2, sign * 0.2 * p.wave(beats, 0.15))
        p.add(f"wing_{side}_3", 1, sign * 0.35 * (1 + p.wave(beats, 0.0)))
        p.add(f"wing_{side}_3", 2, sign * 0.2 * p.wave(beats, 0.1))
    tuck_legs(p)
    p.spread("neck", 0, 0.5)
    p.add("head", 0, -0.4)
    p.spread("tail", 0, 0.1 * p.wave(beats, 0.5))
    p.add("hips", 0, 0.05 * p.wave(beats, 0.5))
    p.root[:, 1] = 1.5 * hip_h + 0.04 * span * p.wave(beats, -0.25)
    p.root[:, 2] = 4.0 * span * p.phase
    out["fly"] = p.motion()

    # Glide: wings held out, slow bank and pitch, gentle height changes; 2 s.
    p = _Pose(sk, 60, amp)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p.add(f"wing_{side}_1", 2, sign * (0.1 + 0.05 * p.wave(1, 0.25)))
        p.add(f"wing_{side}_3", 1, sign * 0.1 * (1 + p.wave(1)))
    tuck_legs(p)
    p.spread("neck", 0, 0.5)
    p.add("head", 0, -0.4)
    p.add("hips", 2, 0.2 * p.wave(1))
    p.add("hips", 1, 0.1 * p.wave(1, 0.25))
    p.spread("tail", 2, -0.3 * p.wave(1))
    p.root[:, 1] = 1.5 * hip_h + 0.08 * span * p.wave(1, 0.25)
    p.root[:, 2] = 5.0 * span * p.phase
    out["glide"] = p.motion()

    # Walk: alternating steps with the head bobbing (held still, then thrust forward).
    p = _Pose(sk, 30, amp)
    fold_wings(p)
    for side, shift in (("left", 0.0), ("right", 0.5)):
        _leg_cycle(p, f"leg_{side}", shift, 0.35, 0.35, "bird")
    p.spread("neck", 0, 0.25 * p.wave(2, 0.1))
    p.add("head", 0, -0.25 * p.wave(2, 0.1))
    p.add("hips", 2, 0.06 * p.wave(1))
    p.spread("tail", 0, -0.08 * p.wave(2))
    p.root[:, 2] = 2.2 * hip_h * p.phase
    p.root[:, 1] = 0.02 * hip_h * p.wave(2, 0.25)
    out["walk"] = p.motion()

    # Idle: wings folded, quick head turns, tail flicks, breathing; 2 s.
    p = _Pose(sk, 60, amp)
    fold_wings(p)
    p.spread("neck", 1, 0.8 * np.tanh(3 * p.wave(1)))
    p.add("head", 2, 0.2 * p.wave(2, 0.1))
    p.spread("tail", 0, -0.2 * np.maximum(0, p.wave(2, 0.3)) ** 6)
    p.spread("spine", 0, 0.02 * p.wave(3))
    out["idle"] = p.motion()
    return out


def _body_wave(
    p: _Pose,
    sk: _Skeleton,
    heading: Callable[[np.ndarray], np.ndarray],
    joints: Sequence[int],
    arclength: dict[int, float],
) -> None:
    """Set yaw so each bone follows ``heading(u)`` (T, len(u)) at its arclength ``u`` from the head.

    World yaw of a bone = heading at its middle; local yaw = own world yaw minus the parent's.
    """
    u = np.array([arclength[j] for j in joints])
    world = heading(u)  # (T, n)
    column = {j: i for i, j in enumerate(joints)}
    for i, j in enumerate(joints):
        parent = sk.parents[j]
        p.add(j, 1, (world[:, i] - (world[:, column[parent]] if parent in column else 0.0)) / p.amplitude)


def _chain_arclength(sk: _Skeleton, head_first: Sequence[int]) -> dict[int, float]:
    """Arclength from the head of each bone's middle, for joints listed head to tail."""
    pts = np.array([sk.pos(j) for j in head_first])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return {j: float(c) for j, c in zip(head_first, cum)}


def _fish_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    spine = sk.chains.get("spine", [])
    head, hips = sk.index("head"), sk.index("hips")
    order = [head, *reversed(spine), hips, *sk.chains["tail"], sk.index("tail_fin")]
    arclen = _chain_arclength(sk, order)
    length = max(arclen.values())
    body = [hips, *spine, head, *sk.chains["tail"], sk.index("tail_fin")]
    out: dict[str, SkeletonMotion] = {}

    for action, frames, beats, a_tail, speed in (
        ("swim", 30, 2, 0.5, 1.3),
        ("dart", 24, 4, 0.8, 4.0),
        ("idle", 60, 1, 0.12, 0.05),
    ):
        p = _Pose(sk, frames, amp)

        def heading(u: np.ndarray, p: _Pose = p, beats: int = beats, a_tail: float = a_tail) -> np.ndarray:
            # Carangiform wave: amplitude grows towards the tail, one wavelength over the body.
            x = u / length
            envelope = a_tail * (0.05 + x**2)
            return envelope[None, :] * np.sin(TAU * (beats * p.phase[:, None] - 0.9 * x[None, :]))

        _body_wave(p, sk, heading, body, arclen)
        for side, sign in (("left", 1.0), ("right", -1.0)):
            p.add(f"pectoral_fin_{side}", 1, sign * (0.3 + 0.35 * p.wave(beats if action != "idle" else 2, 0.2)))
            p.add(f"pectoral_fin_{side}", 2, sign * 0.2 * p.wave(beats if action != "idle" else 2, 0.45))
            p.add(f"pelvic_fin_{side}", 1, sign * 0.2 * p.wave(beats, 0.3))
        p.add("tail_fin_top", 1, 0.1 * p.wave(beats, -0.9))
        p.add("tail_fin_bottom", 1, 0.1 * p.wave(beats, -0.95))
        p.add("dorsal_fin", 1, 0.15 * p.wave(beats, -0.4))
        p.add("jaw", 0, -0.15 * (1 + p.wave(2 if action == "idle" else beats)))
        p.root[:, 2] = speed * length * p.phase * frames / FPS
        p.root[:, 1] = 0.03 * length * p.wave(1)
        out[action] = p.motion()
    return out


def _snake_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    spine, tail = sk.chains["spine"], sk.chains["tail"]
    head, hips = sk.index("head"), sk.index("hips")
    order = [head, *reversed(spine), hips, *tail]
    arclen = _chain_arclength(sk, order)
    length = max(arclen.values()) + float(np.linalg.norm(sk.tips[tail[-1]] - sk.pos(tail[-1])))
    body = [hips, *spine, head, *tail]
    out: dict[str, SkeletonMotion] = {}

    # Slither: the body follows a sine path fixed on the ground and slides along it, so in the body
    # frame the wave travels to the tail at the forward speed (one wavelength per loop).
    wavelength = 0.55 * length
    lateral = 0.09 * length
    p = _Pose(sk, 48, amp)

    def path_heading(u: np.ndarray, p: _Pose = p) -> np.ndarray:
        ground = wavelength * p.phase[:, None] - u[None, :]  # ground coordinate of the body point
        slope = lateral * TAU / wavelength * np.cos(TAU * ground / wavelength)
        calm = np.clip(u / (0.12 * length), 0.35, 1.0)[None, :]  # snakes steady their heads
        return np.arctan(slope) * calm

    _body_wave(p, sk, path_heading, body, arclen)
    u_hips = arclen[hips]
    p.root[:, 0] = lateral * np.sin(TAU * (wavelength * p.phase - u_hips) / wavelength) * 0.6
    p.root[:, 2] = wavelength * p.phase
    out["slither"] = p.motion()

    # Idle: head raised (the front third of the spine bends up), slow sway, a resting S curve.
    p = _Pose(sk, 60, amp)
    front = spine[len(spine) * 2 // 3 :]
    for j in front:
        p.add(j, 0, -0.9 / len(front))
    p.add(head, 0, 0.75)
    for j in spine[len(spine) // 3 : len(spine) * 2 // 3]:
        p.add(j, 0, 0.15 / max(1, len(spine) // 3))

    def rest_heading(u: np.ndarray, p: _Pose = p) -> np.ndarray:
        still = 0.5 * np.sin(TAU * u / (0.6 * length))[None, :] * np.ones((p.frames, 1))
        sway = 0.25 * np.sin(TAU * p.phase)[:, None] * np.clip(1 - u / (0.3 * length), 0, 1)[None, :]
        return still + sway

    _body_wave(p, sk, rest_heading, body, arclen)
    p.add("jaw", 0, -0.3 * np.maximum(0, p.wave(2)) ** 8)
    out["idle"] = p.motion()

    # Strike: coil the neck back (an S in the vertical plane), lunge forward, recover; 1.5 s.
    p = _Pose(sk, 45, amp)
    t = p.phase
    lunge = np.exp(-(((t - 0.55) / 0.06) ** 2))  # the fast strike
    coil = np.clip(np.sin(math.pi * np.clip(t / 0.5, 0, 1)), 0, 1) ** 2 * (t < 0.5) + np.clip(
        1 - (t - 0.5) / 0.1, 0, 1
    ) * (t >= 0.5) * (1 - lunge)
    coil = np.convolve(np.pad(coil, 2, mode="wrap"), np.ones(5) / 5, mode="valid")
    n_front = max(2, len(spine) // 2)
    for i, j in enumerate(spine[-n_front:]):
        sign = -1.0 if i < n_front / 2 else 1.0
        p.add(j, 0, (sign * 1.6 * coil - 0.9 * lunge / 2 + (-0.5 if i >= n_front / 2 else 0.0)) / n_front)
    p.add(head, 0, 0.4 * coil + 0.2)
    p.add("jaw", 0, -0.7 * lunge)
    p.root[:, 2] = 0.08 * length * lunge
    _body_wave(
        p,
        sk,
        lambda u, p=p: 0.35 * np.sin(TAU * u / (0.5 * length))[None, :] * np.ones((p.frames, 1)),
        [hips, *tail],
        arclen,
    )
    out["strike"] = p.motion()
    return out


_MOTIONS: dict[str, Callable[[_Skeleton, np.random.Generator], dict[str, SkeletonMotion]]] = {
    "quadruped": _quadruped_motions,
    "biped": _biped_motions,
    "bird": _bird_motions,
    "fish": _fish_motions,
    "snake": _snake_motions,
}


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


LOCOMOTION = {"walk", "run", "fly", "glide", "swim", "dart", "slither"}  # actions whose root travels


def travelling_clip(
    motion: SkeletonMotion, frames: int, turn: float = 0.0, speed_change: float = 0.0
) -> SkeletonMotion:
    """A looping motion continued to ``frames`` frames, with the root travelling on.

    Loop ``k`` repeats the joint angles and adds ``k`` strides (the loop's horizontal root
    displacement) to the root, so a walk keeps walking instead of jumping back. ``turn`` (radians
    over the clip) curves the path: the root's heading turns at a constant rate and its steps turn
    with it. ``speed_change`` (a fraction) ramps the step length linearly from ``1 - x`` to
    ``1 + x`` times the loop's, so one clip holds a speed change. Root height keeps the loop's.

    Returns a new :class:`SkeletonMotion` at the same fps.
    """
    T = motion.frames
    index = np.arange(frames) % T
    rotations = motion.local_rotations[index].copy()
    translations = motion.local_translations[index].copy()
    root = motion.local_translations[:, 0]
    steps = np.diff(root, axis=0)  # (T-1, 3)
    wrap = steps.mean(0) if len(steps) else np.zeros(3)  # the step from the last frame back to the first
    steps = np.concatenate([steps, wrap[None]])[index[:-1]]  # the loop's steps, repeated
    steps[:, 1] = 0.0  # height is the loop's own, not accumulated
    ramp = 1.0 + speed_change * np.linspace(-1.0, 1.0, max(frames - 1, 1))
    heading = turn * np.arange(frames) / max(frames - 1, 1)
    yaw = axis_rotation(heading, 1)  # (frames, 3, 3)
    steps = np.einsum("tij,tj->ti", yaw[1:], steps * ramp[:, None])
    path = root[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    translations[:, 0, [0, 2]] = path[:, [0, 2]]
    rotations[:, 0] = yaw @ rotations[:, 0]
    return SkeletonMotion(
        joint_names=list(motion.joint_names),
        parents=motion.parents,
        offsets=motion.offsets,
        local_rotations=rotations,
        local_translations=translations,
        fps=motion.fps,
    )


def lengthen(motions: dict[str, SkeletonMotion], seconds: float, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    """Every clip continued to a seeded length around ``seconds`` (0.6 to 1.4 times, so clip lengths
    vary); locomotion also gets a seeded turn (up to 90 degrees either way) and speed change (up to
    +-30%), and an in-place action simply loops."""
    out = {}
    for action, motion in motions.items():
        frames = max(motion.frames, round(seconds * motion.fps * rng.uniform(0.6, 1.4)))
        moving = action in LOCOMOTION
        turn = float(rng.uniform(-0.5, 0.5) * math.pi) if moving else 0.0
        speed = float(rng.uniform(0.0, 0.3)) if moving else 0.0
        out[action] = travelling_clip(motion, frames, turn, speed)
    return out


def _preset(kind: str, variant: int | str) -> Preset:
    if kind not in PRESETS:
        raise ValueError(f"unknown creature kind {kind!r}; expected one of {KINDS}")
    presets = PRESETS[kind]
    if isinstance(variant, str):
        for preset in presets:
            if preset.name.lower() == variant.lower():
                return preset
        raise ValueError(f"unknown {kind} variant {variant!r}; expected one of {[p.name for p in presets]}")
    return presets[variant % len(presets)]


def make_creature(
    kind: str,
    seed: int = 0,
    vertices: int | None = None,
    joints: int | None = None,
    variant: int | str = 0,
    name: str | None = None,
    seconds: float | None = None,
) -> Creature:
    """Build one creature.

    Parameters
    ----------
    kind : "quadruped", "biped", "bird", "fish" or "snake"
    seed : jitters proportions and motion amplitudes (same seed, same creature, same bytes)
    vertices : mesh vertex budget (default 4000); the result is within a few percent above a few
        hundred (small budgets hit each part's minimum resolution)
    joints : joint count, clamped to the kind's range (:data:`JOINT_RANGE`, within 10..96); the
        extra joints subdivide spine, neck and tail and add ears, jaw, fingers, fins
    variant : preset index or name (``Dog``, ``Horse``, ...) giving proportions and defaults
    name : display name (default: the preset's)
    seconds : continue every clip to about this long (:func:`lengthen`: the root travels on, with
        turns and speed changes); None keeps the single loops

    Returns
    -------
    :class:`Creature` with ``rig.method == "zoo"``.
    """
    preset = _preset(kind, variant)
    lo, hi = JOINT_RANGE[kind]
    n_joints = int(np.clip(preset.joints if joints is None else joints, lo, hi))
    n_vertices = int(DEFAULT_VERTICES if vertices is None else vertices)
    if n_vertices < 1:
        raise ValueError(f"vertices must be positive, got {vertices}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind), sum(map(ord, preset.name))])
    sk, parts = _BUILDERS[kind](preset, n_joints, rng)
    sk.reorder_depth_first(parts)
    if len(sk.names) != n_joints:  # pragma: no cover - builder bookkeeping error
        raise AssertionError(f"{preset.name}: built {len(sk.names)} joints, expected {n_joints}")
    size = preset.scale
    rest, faces, w_idx, w = _build_mesh(parts, n_vertices, size)
    positions = np.array(sk.positions)
    bind = compose_trs(positions, np.broadcast_to(np.eye(3), (len(positions), 3, 3)))
    rig = Rig(
        joint_names=list(sk.names),
        parents=np.array(sk.parents),
        bind_matrices=bind,
        rest_vertices=rest.astype(np.float32),
        weight_indices=w_idx,
        weights=w,
        method="zoo",
        extra={"kind": kind, "variant": preset.name, "seed": str(int(seed))},
    )
    motions = _MOTIONS[kind](sk, np.random.default_rng([int(seed), KINDS.index(kind), 7]))
    if seconds is not None:
        motions = lengthen(motions, seconds, np.random.default_rng([int(seed), KINDS.index(kind), 11]))
    end_sites = {
        sk.names[j]: tip - sk.positions[j]
        for j, tip in sorted(sk.tips.items())
        if not np.any(np.array(sk.parents) == j)
    }
    return Creature(
        kind=kind,
        name=name or preset.name,
        category=preset.name.lower(),
        rig=rig,
        faces=faces.astype(np.int32),
        motions=motions,
        end_sites=end_sites,
    )


def make_zoo(
    seed: int = 0, count: int = 5, vertices: int | None = None, seconds: float | None = None
) -> list[Creature]:
    """``count`` creatures cycling through :data:`KINDS` and their presets, with jittered sizes
    (``seconds``: clips continued to about that long, see :func:`make_creature`).

    The i-th creature is kind ``KINDS[i % 5]``, preset ``i // 5`` of that kind, joint count the
    preset's default plus a seeded offset; names repeat with a suffix after every preset was used.
    """
    rng = np.random.default_rng([int(seed), 1234])
    creatures: list[Creature] = []
    seen: dict[str, int] = {}
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        preset = _preset(kind, i // len(KINDS))
        lo, hi = JOINT_RANGE[kind]
        joints = int(np.clip(preset.joints + rng.integers(-3, 4), lo, hi))
        seen[preset.name] = seen.get(preset.name, 0) + 1
        name = preset.name if seen[preset.name] == 1 else f"{preset.name}_{seen[preset.name]}"
        creatures.append(
            make_creature(
                kind,
                seed=int(seed) * 1000 + i,
                vertices=vertices,
                joints=joints,
                variant=preset.name,
                name=name,
                seconds=seconds,
            )
        )
    return creatures


class ZooAction(BaseModel):
    """One action of a zoo creature and the files that hold it (paths relative to the zoo folder)."""

    name: str
    frames: int
    fps: float
    prompt: str
    gltf: str
    bvh: str


class ZooCreature(BaseModel):
    """A creature's manifest entry. Joint positions are not copied here: the BVH (offsets and
    channels) and the GLB (joint nodes, animation) hold them exactly."""

    name: str
    kind: str
    category: str
    joints: int
    joint_names: list[str]
    vertices: int
    faces: int
    rest_glb: str
    actions: list[ZooAction]


class ZooManifest(BaseModel):
    """What :func:`write_zoo` wrote; ``files`` maps each relative path to its sha256."""

    format_version: int = ZOO_FORMAT_VERSION
    seed: int
    count: int
    vertices: int | None = None
    creatures: list[ZooCreature]
    files: dict[str, str]
    # Filled per run, not saved: which files this run (re)wrote and which it left as they were.
    written: list[str] = Field(default_factory=list, exclude=True)
    skipped: list[str] = Field(default_factory=list, exclude=True)


MANIFEST_NAME = "zoo_manifest.json"


def _write_if_changed(path: Path, data: bytes) -> bool:
    """Write ``data`` atomically unless ``path`` already holds exactly these bytes."""
    if (
        path.is_file()
        and path.stat().st_size == len(data)
        and hashlib.sha256(path.read_bytes()).digest() == hashlib.sha256(data).digest()
    ):
        return False
    write_bytes_atomic(path, data)
    return True


def write_zoo(
    out_dir: str | os.PathLike[str],
    seed: int = 0,
    count: int = 5,
    vertices: int | None = None,
    seconds: float | None = None,
) -> ZooManifest:
    """Write the zoo's files under ``out_dir``; files already holding the same bytes are kept
    (``seconds``: clips continued to about that long, with travel, turns and speed changes).

    Layout::

        gltf/<Creature>_<action>.glb          skinned mesh + one animation clip
        truebones/<Creature>/<Creature>.glb   rigged rest mesh and skin, no animation
        truebones/<Creature>/<action>.bvh     one BVH per action, the GLB skin's joint names
        zoo_manifest.json                     :class:`ZooManifest`

    Returns
    -------
    :class:`ZooManifest` (with ``written`` / ``skipped`` listing this run's file actions).
    """
    out = Path(out_dir)
    files: dict[str, str] = {}
    written: list[str] = []
    skipped: list[str] = []

    def emit(relative: str, data: bytes) -> str:
        files[relative] = hashlib.sha256(data).hexdigest()
        (written if _write_if_changed(out / relative, data) else skipped).append(relative)
        return relative

    entries = []
    for creature in make_zoo(seed=seed, count=count, vertices=vertices, seconds=seconds):
        rig, name = creature.rig, creature.name
        rest = emit(f"truebones/{name}/{name}.glb", build_skinned_glb(rig, creature.faces, None, name=name))
        actions = []
        for action, motion in creature.motions.items():
            glb = emit(
                f"gltf/{name}_{action}.glb", build_skinned_glb(rig, creature.faces, motion, name=name, clip_name=action)
            )
            bvh = emit(
                f"truebones/{name}/{action}.bvh",
                bvh_text(motion, order="ZXY", end_sites=creature.end_sites).encode("utf-8"),
            )
            actions.append(
                ZooAction(
                    name=action, frames=motion.frames, fps=motion.fps, prompt=creature.prompt(action), gltf=glb, bvh=bvh
                )
            )
        entries.append(
            ZooCreature(
                name=name,
                kind=creature.kind,
                category=creature.category,
                joints=rig.num_joints,
                joint_names=rig.joint_names,
                vertices=creature.num_vertices,
                faces=int(creature.faces.shape[0]),
                rest_glb=rest,
                actions=actions,
            )
        )
    manifest = ZooManifest(seed=int(seed), count=int(count), vertices=vertices, creatures=entries, files=files)
    text = json.dumps(manifest.model_dump(mode="json"), indent=2, sort_keys=False) + "\n"
    (written if _write_if_changed(out / MANIFEST_NAME, text.encode("utf-8")) else skipped).append(MANIFEST_NAME)
    manifest.written, manifest.skipped = written, skipped
    return manifest


__all__ = [
    "JOINT_RANGE",
    "KINDS",
    "PRESETS",
    "Creature",
    "Preset",
    "ZooAction",
    "ZooCreature",
    "ZooManifest",
    "lengthen",
    "make_creature",
    "make_zoo",
    "skin_weights",
    "travelling_clip",
    "write_zoo",
]
