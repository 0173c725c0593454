"""Joint trees and swept-tube parts under construction, and the curve helpers the builders use."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..export.bvh_writer import depth_first_order
from .presets import TAU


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


_X, _Y, _Z = np.eye(3)


def _mirror(p: Sequence[float], side: float) -> np.ndarray:
    return np.array([p[0] * side, p[1], p[2]], dtype=np.float64)
