"""AnyTop's skeleton normalisation (``motion_process.py``) on joint positions, and ``npy2data``'s features.

Provenance and the departures from AnyTop: the package docstring (:mod:`skelgen4d.tasks.evaluation`).
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# SMPL's joint offsets from AnyTop's param_utils.py; their mean length is AnyTop's target bone length.
SMPL_OFFSETS = np.array(
    [
        [0.0000, 0.0000, 0.0000],
        [0.1031, 0.0000, 0.0000],
        [-0.1099, 0.0000, 0.0000],
        [0.0000, 0.1316, 0.0000],
        [0.0000, -0.3936, 0.0000],
        [0.0000, -0.3902, 0.0000],
        [0.0000, 0.1432, 0.0000],
        [0.0000, -0.4324, 0.0000],
        [0.0000, -0.4256, 0.0000],
        [0.0000, 0.0574, 0.0000],
        [0.0000, 0.0000, 0.1434],
        [0.0000, 0.0000, 0.1494],
        [0.0000, 0.2194, 0.0000],
        [0.1375, 0.0000, 0.0000],
        [-0.1434, 0.0000, 0.0000],
        [0.0000, 0.0000, 0.1030],
        [0.0000, -0.1316, 0.0000],
        [0.0000, -0.1230, 0.0000],
        [0.0000, -0.2568, 0.0000],
        [0.0000, -0.2631, 0.0000],
        [0.0000, -0.2660, 0.0000],
        [0.0000, -0.2699, 0.0000],
    ]
)
HML_AVG_BONELEN: float = float(statistics.mean(np.linalg.norm(SMPL_OFFSETS[1:], axis=1)))  # 0.2092142857142857


@dataclass(frozen=True)
class NormParams:
    """What :func:`anytop_normalise` applied, in order: yaw, xz shift, scale, ground shift."""

    yaw: float  # radians about +Y, applied first about the world origin
    root_xz: tuple[float, float]  # subtracted from x and z after the rotation
    scale_factor: float  # applied about the origin after centring
    ground_height: float  # subtracted from y last (in scaled units)


def bone_lengths(pose: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Bone lengths of one pose, root excluded (AnyTop's ``offset_lengths``).

    Parameters
    ----------
    pose : (J, 3) joint positions, root first.
    parents : (J,) parent index per joint, ``parents[0] < 0``.

    Returns
    -------
    (J - 1,) float64 lengths ``|x_j - x_parent(j)|`` for j >= 1.
    """
    pose = np.asarray(pose, dtype=np.float64)
    parents = np.asarray(parents)
    return np.linalg.norm(pose[1:] - pose[parents[1:]], axis=-1)


def _yaw_matrix(theta: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about +Y: x' = cos x + sin z, z' = -sin x + cos z."""
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros(np.shape(theta) + (3, 3))
    out[..., 0, 0], out[..., 0, 2] = c, s
    out[..., 1, 1] = 1.0
    out[..., 2, 0], out[..., 2, 2] = -s, c
    return out


def facing_yaw(positions: np.ndarray, face_joints: Sequence[int]) -> np.ndarray:
    """Per-frame yaw that turns each frame's facing onto +Z (AnyTop's ``get_root_quat``).

    Parameters
    ----------
    positions : (F, J, 3) global joint positions.
    face_joints : ``[r_hip, l_hip, r_shoulder, l_shoulder]`` joint indices.

    Returns
    -------
    (F,) radians about +Y; 0 where the facing is undefined (across parallel to +Y).
    """
    r_hip, l_hip, sdr_r, sdr_l = (int(i) for i in face_joints)
    across = (positions[:, r_hip] - positions[:, l_hip]) + (positions[:, sdr_r] - positions[:, sdr_l])
    forward = np.cross(np.array([0.0, 1.0, 0.0]), across)  # horizontal by construction
    # Quaternions.between(forward, +Z) is a rotation about +Y by -atan2(f_x, f_z)
    return np.where(np.hypot(forward[:, 0], forward[:, 2]) > 1e-12, -np.arctan2(forward[:, 0], forward[:, 2]), 0.0)


def kabsch_yaw(positions: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-frame yaw that best aligns root-relative poses with a reference (no face joints).

    Maximises ``sum_j (R(theta) p_j) . q_j`` over rotations about +Y, in closed form.

    Parameters
    ----------
    positions : (F, J, 3) root-relative poses (root at x = z = 0).
    reference : (J, 3) root-relative reference pose.

    Returns
    -------
    (F,) radians about +Y (0 where the horizontal poses are degenerate).
    """
    px, pz = positions[..., 0], positions[..., 2]
    qx, qz = reference[None, :, 0], reference[None, :, 2]
    a = (px * qx + pz * qz).sum(-1)
    b = (pz * qx - px * qz).sum(-1)
    return np.arctan2(b, a)  # atan2(0, 0) = 0: no rotation


def anytop_normalise(
    positions: np.ndarray,
    parents: np.ndarray,
    face_joints: Sequence[int] | None = None,
    scale_factor: float | None = None,
    ground_height: float | None = None,
) -> tuple[np.ndarray, NormParams]:
    """AnyTop's ``process_anim`` on joint positions: face +Z, centre xz, scale, put on the ground.

    Parameters
    ----------
    positions : (F, J, 3) global joint positions, root first, y up.
    parents : (J,) parent indices (for the bone lengths of frame 0).
    face_joints : optional ``[r_hip, l_hip, r_shoulder, l_shoulder]``; without them frame 0 faces
        along the root's horizontal travel when that exceeds one mean bone length, else the yaw is 0.
    scale_factor : shared per-character factor; default ``HML_AVG_BONELEN / mean bone length`` of
        frame 0 (AnyTop uses the character's T-pose).
    ground_height : height (after scaling) moved to y = 0; default the lowest joint over all frames.

    Returns
    -------
    normalised : (F, J, 3) float64.
    params : :class:`NormParams` that were applied.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if face_joints is not None:
        yaw = float(facing_yaw(pos[:1], face_joints)[0])
    else:
        travel = (pos[-1, 0] - pos[0, 0])[[0, 2]]
        mean_bone = float(bone_lengths(pos[0], parents).mean())
        yaw = float(-np.arctan2(travel[0], travel[1])) if np.hypot(*travel) > mean_bone else 0.0
    pos = pos @ _yaw_matrix(np.float64(yaw)).T  # rotate_to_hml_orientation: about the world origin
    root_xz = pos[0, 0, [0, 2]].copy()
    pos[..., 0] -= root_xz[0]
    pos[..., 2] -= root_xz[1]
    if scale_factor is None:
        scale_factor = HML_AVG_BONELEN / float(bone_lengths(pos[0], parents).mean())
    pos = pos * scale_factor
    if ground_height is None:
        ground_height = float(pos[..., 1].min())
    pos[..., 1] -= ground_height
    return pos, NormParams(yaw, (float(root_xz[0]), float(root_xz[1])), float(scale_factor), float(ground_height))


def root_invariant_positions(
    positions: np.ndarray, face_joints: Sequence[int] | None = None, reference: np.ndarray | None = None
) -> np.ndarray:
    """AnyTop's ``get_rifke``: root xz removed per frame, each frame turned to face +Z.

    Parameters
    ----------
    positions : (F, J, 3) normalised global positions.
    face_joints : per-frame facing from these joints (AnyTop); otherwise :func:`kabsch_yaw`.
    reference : (J, 3) pose to align to without face joints (root xz removed inside); default
        this motion's first frame.

    Returns
    -------
    (F, J, 3) float64; the root sits at (0, root height, 0).
    """
    pos = np.array(positions, dtype=np.float64)
    pos[..., 0] -= pos[:, :1, 0]
    pos[..., 2] -= pos[:, :1, 2]
    if face_joints is not None:
        yaw = facing_yaw(np.asarray(positions, dtype=np.float64), face_joints)
    else:
        ref = np.array(pos[0] if reference is None else reference, dtype=np.float64)
        ref[:, [0, 2]] -= ref[:1, [0, 2]]
        yaw = kabsch_yaw(pos, ref)
    return np.einsum("fab,fjb->fja", _yaw_matrix(yaw), pos)


def anytop_features(positions: np.ndarray) -> np.ndarray:
    """``npy2data`` in ``loc`` mode: drop the root, subtract the root height from every y.

    Parameters
    ----------
    positions : (F, J, 3) positions in AnyTop's root-invariant space, root first.

    Returns
    -------
    (F, J - 1, 3) float64 features.
    """
    pos = np.asarray(positions, dtype=np.float64)
    feats = pos[:, 1:, :].copy()
    feats[..., 1] -= pos[:, :1, 1]
    return feats
