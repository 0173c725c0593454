"""BVH (Biovision hierarchy) export of a :class:`SkeletonMotion`.

Conventions, matching ``models.transforms.euler_to_matrix`` (and so the BVH reader):

- ``OFFSET`` is the motion's rest local translation (``motion.offsets``);
- a joint's rotation channels, listed in ``order``, compose as ``R = R_a0 R_a1 R_a2`` (the first
  channel is the outermost rotation), angles in degrees;
- position channels hold the joint's full local translation (they replace the OFFSET, as Blender
  and most exporters read them); every root has them, other joints only when their local
  translation ever differs from their offset. A motion whose root offset is zero reads the same
  under the other (offset + channel) convention.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ...data_schemas.atomic import write_text_atomic
from ...data_schemas.motion import SkeletonMotion
from ...models.transforms import EULER_AXES

# Decimal places: 8 for lengths (sub-micrometre in metre units), 6 for angles in degrees (~2e-8 rad).
_LENGTH_FMT = "%.8f"
_ANGLE_FMT = "%.6f"


def matrix_to_euler(matrix: np.ndarray, order: str) -> np.ndarray:
    """Decompose rotations into Tait-Bryan angles, the inverse of ``euler_to_matrix``.

    Parameters
    ----------
    matrix : (..., 3, 3) rotation matrices
    order : three distinct axes, e.g. "ZXY": ``R = R_a0(angle_0) R_a1(angle_1) R_a2(angle_2)``

    Returns
    -------
    (..., 3) angles in degrees, the middle one in [-90, 90]; at gimbal lock (middle angle +-90)
    the last angle is set to 0 and the first takes the whole remaining rotation.
    """
    axes = [EULER_AXES[a] for a in order.upper()]
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"Euler order must name three distinct axes, got {order!r}")
    i, j, k = axes
    m = np.asarray(matrix, dtype=np.float64)
    # Even permutations of XYZ (XYZ, YZX, ZXY) have sign +1, odd ones -1.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    sin_b = np.clip(sign * m[..., i, k], -1.0, 1.0)
    b = np.arcsin(sin_b)
    cos_b = np.sqrt(np.maximum(0.0, 1.0 - sin_b**2))
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    locked = cos_b < 1e-7
    if np.any(locked):
        # R = R_i(a) R_j(+-90): the free angle is read from the j column.
        a_locked = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(locked, a_locked, a)
        c = np.where(locked, 0.0, c)
    return np.degrees(np.stack([a, b, c], axis=-1))


def _bvh_name(name: str) -> str:
    # BVH tokens are whitespace-separated, so a name cannot hold spaces.
    cleaned = re.sub(r"\s+", "_", name.strip())
    return cleaned or "joint"


def depth_first_order(parents: np.ndarray) -> list[int]:
    """Joint indices in the order the hierarchy lists them (roots and children in index order)."""
    children: dict[int, list[int]] = {}
    for j, p in enumerate(parents):
        children.setdefault(int(p), []).append(j)
    order: list[int] = []
    stack = list(reversed(children.get(-1, [])))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children.get(j, [])))
    return order


def bvh_text(
    motion: SkeletonMotion,
    order: str | None = "ZXY",
    end_sites: Mapping[str, np.ndarray] | None = None,
) -> str:
    """The text of a BVH file; see :func:`write_bvh`."""
    joints = motion.num_joints
    if joints == 0 or motion.frames == 0:
        raise ValueError("a BVH needs at least one joint and one frame")
    if motion.fps <= 0:
        raise ValueError(f"fps must be positive, got {motion.fps}")
    orders = []
    for j in range(joints):
        o = (order or motion.channel_orders[j] or "ZXY").upper()
        if sorted(o) != ["X", "Y", "Z"]:
            raise ValueError(f"joint {motion.joint_names[j]!r}: Euler order must be a permutation of XYZ, got {o!r}")
        orders.append(o)
    names = [_bvh_name(n) for n in motion.joint_names]
    if len(set(names)) != joints:
        raise ValueError("joint names must be unique (after replacing whitespace with '_')")
    if not (np.isfinite(motion.local_rotations).all() and np.isfinite(motion.local_translations).all()):
        raise ValueError("non-finite transforms")

    parents = motion.parents
    scale = max(1.0, float(np.abs(motion.offsets).max()))
    moves = np.abs(motion.local_translations - motion.offsets[None]).max(axis=0).max(axis=1) > 1e-9 * scale
    has_position = (parents < 0) | moves
    children = {j: [int(c) for c in np.flatnonzero(parents == j)] for j in range(joints)}
    end_sites = dict(end_sites or {})

    def fmt3(v: np.ndarray) -> str:
        return " ".join(_LENGTH_FMT % float(x) for x in v)

    lines = ["HIERARCHY"]
    dfs = depth_first_order(parents)
    # Emit with explicit open/close bookkeeping so deep chains (96 joints) need no recursion.
    stack: list[tuple[int, int]] = []  # (joint, depth) whose "}" is pending
    for j in dfs:
        depth = 0 if parents[j] < 0 else next(d for jj, d in reversed(stack) if jj == parents[j]) + 1
        while stack and stack[-1][1] >= depth:
            _, d = stack.pop()
            lines.append("\t" * d + "}")
        pad = "\t" * depth
        lines.append(f"{pad}{'ROOT' if parents[j] < 0 else 'JOINT'} {names[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}\tOFFSET {fmt3(motion.offsets[j])}")
        rotations = " ".join(f"{axis}rotation" for axis in orders[j])
        if has_position[j]:
            lines.append(f"{pad}\tCHANNELS 6 Xposition Yposition Zposition {rotations}")
        else:
            lines.append(f"{pad}\tCHANNELS 3 {rotations}")
        if not children[j]:
            # No tail is known in general: continue the bone into the leaf by its own offset.
            tip = end_sites.get(motion.joint_names[j], motion.offsets[j] if parents[j] >= 0 else np.zeros(3))
            lines += [
                f"{pad}\tEnd Site",
                f"{pad}\t{{",
                f"{pad}\t\tOFFSET {fmt3(np.asarray(tip, dtype=np.float64))}",
                f"{pad}\t}}",
            ]
        stack.append((j, depth))
    while stack:
        _, d = stack.pop()
        lines.append("\t" * d + "}")

    # Frame table: per joint in hierarchy order, positions then rotations, as the header says.
    columns, formats = [], []
    for j in dfs:
        if has_position[j]:
            columns.append(motion.local_translations[:, j, :])
            formats += [_LENGTH_FMT] * 3
        angles = matrix_to_euler(motion.local_rotations[:, j], orders[j])
        # Unwrap over time so a curve crossing +-180 does not jump by 360 (the matrices are unchanged).
        columns.append(np.degrees(np.unwrap(np.radians(angles), axis=0)))
        formats += [_ANGLE_FMT] * 3
    table = np.concatenate(columns, axis=1)
    table[np.abs(table) < 5e-13] = 0.0  # no "-0.000000" noise
    row_format = " ".join(formats)
    lines += ["MOTION", f"Frames: {motion.frames}", f"Frame Time: {1.0 / motion.fps:.10f}"]
    lines += [row_format % tuple(row) for row in table.tolist()]
    return "\n".join(lines) + "\n"


def write_bvh(
    path: str | os.PathLike[str],
    motion: SkeletonMotion,
    order: str | None = "ZXY",
    end_sites: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Write ``motion`` as a BVH file (atomically).

    Parameters
    ----------
    path : target ``.bvh``
    motion : joints (in any parents-first order; the file lists them depth-first), offsets (J, 3),
        local rotations (T, J, 3, 3) and translations (T, J, 3), fps
    order : Euler channel order for every joint (first = outermost rotation); None uses each
        joint's ``motion.channel_orders`` entry, falling back to "ZXY"
    end_sites : optional leaf joint name -> (3,) End Site offset; a leaf without one continues its
        bone by its own offset

    Returns
    -------
    Path of the written file. Joint names keep their spelling except that whitespace becomes "_".
    """
    path = Path(path)
    write_text_atomic(path, bvh_text(motion, order=order, end_sites=end_sites))
    return path
