"""Motion editing in skeleton space: compose, rescale, freeze/replace.

Every edit works on local joint rotations and keeps each joint's local translation (bone offset)
from the base motion, so bone lengths stay as they were. Motions are :class:`SkeletonMotion`s on
the same skeleton (same joint names in the same order).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..data_schemas.errors import InputError
from ..data_schemas.motion import SkeletonMotion
from ..models.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from ..models.transforms import nearest_rotation


def subtree_joints(motion: SkeletonMotion, roots: list[str]) -> np.ndarray:
    """(J,) bool mask of the joints named in ``roots`` and all their descendants."""
    index = {n: i for i, n in enumerate(motion.joint_names)}
    missing = [r for r in roots if r not in index]
    if missing:
        raise InputError(
            "edit", f"no joint named {', '.join(missing)} (joints: {', '.join(motion.joint_names[:12])}...)"
        )
    mask = np.zeros(motion.num_joints, dtype=bool)
    mask[[index[r] for r in roots]] = True
    for j, p in enumerate(motion.parents):  # parents precede children
        if p >= 0 and mask[p]:
            mask[j] = True
    return mask


def _check_same_skeleton(a: SkeletonMotion, b: SkeletonMotion) -> None:
    if a.joint_names != b.joint_names or not np.array_equal(a.parents, b.parents):
        raise InputError("edit", "the two motions are on different skeletons (joint names or parents differ)")


def _frames(motion: SkeletonMotion, count: int) -> SkeletonMotion:
    """The first ``count`` frames, looping a shorter motion."""
    index = np.arange(count) % motion.frames
    return replace(
        motion, local_rotations=motion.local_rotations[index], local_translations=motion.local_translations[index]
    )


def compose(base: SkeletonMotion, other: SkeletonMotion, roots: list[str]) -> SkeletonMotion:
    """Joints of the subtrees under ``roots`` move as in ``other``; all others as in ``base``.

    E.g. ``compose(walk, wave, ["spine_2"])``: legs walking, upper body waving. The result has
    ``base``'s length (``other`` loops if shorter) and ``base``'s bone offsets.
    """
    _check_same_skeleton(base, other)
    mask = subtree_joints(base, roots)
    other = _frames(other, base.frames)
    rotations = np.where(mask[None, :, None, None], other.local_rotations, base.local_rotations)
    return replace(base, local_rotations=rotations)


def _log_map(rotations: np.ndarray) -> np.ndarray:
    return matrix_to_axis_angle(torch.from_numpy(np.ascontiguousarray(rotations))).numpy()


def _exp_map(rotvecs: np.ndarray) -> np.ndarray:
    return axis_angle_to_matrix(torch.from_numpy(np.ascontiguousarray(rotvecs))).numpy()


def rescale(motion: SkeletonMotion, factor: float, around: str = "rest") -> SkeletonMotion:
    """Scale the motion's amplitude by ``factor`` around the rest pose or the mean pose.

    Each joint's rotation relative to the reference is scaled on the rotation manifold
    (``R_ref exp(factor log(R_ref^T R))``); the root's translation is scaled about the reference
    translation. ``factor=0`` gives the reference pose, 1 the motion itself.
    """
    if around not in ("rest", "mean"):
        raise InputError("edit", f"--around must be 'rest' or 'mean', not {around!r}")
    if around == "rest":
        ref_rot = np.broadcast_to(np.eye(3), motion.local_rotations.shape[1:])
        ref_trans = motion.offsets
    else:
        # Chordal mean per joint (projected back onto rotations): the usual mean of rotations.
        ref_rot = nearest_rotation(motion.local_rotations.mean(axis=0))
        ref_trans = motion.local_translations.mean(axis=0)
    relative = np.swapaxes(ref_rot, -1, -2)[None] @ motion.local_rotations
    rotations = ref_rot[None] @ _exp_map(factor * _log_map(relative))
    translations = motion.local_translations.copy()
    roots = motion.parents < 0
    translations[:, roots] = ref_trans[roots] + factor * (motion.local_translations[:, roots] - ref_trans[roots])
    return replace(motion, local_rotations=rotations, local_translations=translations)


def freeze(
    motion: SkeletonMotion, roots: list[str], frame: int | None = None, source: SkeletonMotion | None = None
) -> SkeletonMotion:
    """Hold the subtrees under ``roots`` still, or drive them from another motion.

    With ``source``: their rotations come from ``source`` (replace). Otherwise they hold the pose
    of ``frame`` (default: the rest pose, zero rotation).
    """
    mask = subtree_joints(motion, roots)
    if source is not None:
        _check_same_skeleton(motion, source)
        held = _frames(source, motion.frames).local_rotations
    elif frame is None:
        held = np.broadcast_to(np.eye(3), motion.local_rotations.shape)
    else:
        if not 0 <= frame < motion.frames:
            raise InputError("edit", f"frame {frame} out of range ({motion.frames} frames)")
        held = np.broadcast_to(motion.local_rotations[frame], motion.local_rotations.shape)
    rotations = np.where(mask[None, :, None, None], held, motion.local_rotations)
    return replace(motion, local_rotations=rotations)


def load_motion(path: str | os.PathLike[str]) -> SkeletonMotion:
    """A motion from a BVH file or a SkeletonMotion ``.npz``."""
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        from .ingest.bvh import read_bvh

        return read_bvh(path)
    return SkeletonMotion.load(path)
