"""Rigid-transform helpers in numpy, used by the readers, the zoo and the exporters.

Quaternions are ``(x, y, z, w)`` (glTF's order). Every function takes any leading batch shape.
"""

from __future__ import annotations

import numpy as np

# Forward kinematics that the records themselves need lives with the schemas; re-exported here
# with the rest of the transform maths.
from ..data_schemas.kinematics import chain_world_transforms, compose_trs  # noqa: F401 (re-exported)

EULER_AXES = {"X": 0, "Y": 1, "Z": 2}
# Below this angle (radians) rotation-vector conversions use their Taylor forms.
SMALL_ANGLE = 1e-4


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw quaternions (normalised here) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-300)
    x, y, z, w = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quaternion(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) xyzw unit quaternions with w >= 0."""
    m = np.asarray(matrix, dtype=np.float64)
    # Shepperd's method, choosing per element the largest of the four diagonal combinations.
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = np.stack(
        [
            np.stack(
                [
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 2, 1] - m[..., 1, 2],
                ],
                -1,
            ),
            np.stack(
                [
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                    m[..., 0, 2] - m[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            np.stack(
                [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1
            ),
        ],
        axis=-2,
    )
    diag = np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], trace], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_axis_angle(quaternion: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw quaternions (normalised here) -> (..., 3) rotation vectors, angle in [0, pi].

    The numpy twin of :func:`skelgen4d.models.rotations.quaternion_to_axis_angle` (same branches), so
    the fast solver turns its matrices into poses without importing torch.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., 3:4] < 0, -q, q)
    xyz, w = q[..., :3], q[..., 3:]
    sin2 = (xyz * xyz).sum(-1, keepdims=True)
    small = sin2 < SMALL_ANGLE**2
    sin = np.sqrt(np.where(small, 1.0, sin2))
    # angle / sin(angle / 2) with angle = 2 atan2(sin, w); its Taylor form 2/w (1 - sin^2/(3 w^2)) near 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(small, 2 / w * (1 - sin2 / (3 * w * w)), 2 * np.arctan2(sin, w) / sin)
    return xyz * scale


def matrix_to_axis_angle(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors (angle in [0, pi])."""
    return quaternion_to_axis_angle(matrix_to_quaternion(matrix))


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> the nearest rotations (polar decomposition, det +1).

    Matrices that already are rotations to 1e-13 (products of rotations, the common case) are
    returned as they are: the batched SVD costs ~3 us a matrix. NaN goes to the SVD, which raises.
    """
    m = np.asarray(m)
    gram_error = np.abs(m @ np.swapaxes(m, -1, -2) - np.eye(3)).max(axis=(-2, -1))
    det = np.einsum("...i,...i->...", m[..., 0, :], np.cross(m[..., 1, :], m[..., 2, :]))
    todo = ~(gram_error <= 1e-13) | ~(det > 0)
    out = m.copy()
    if todo.any():
        u, _, vt = np.linalg.svd(m[todo])
        d = np.sign(np.linalg.det(u @ vt))
        u[..., :, -1] *= d[..., None]
        out[todo] = u @ vt
    return out


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3), stable near zero angle (Rodrigues)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)[..., None, None]
    k = np.zeros(v.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2] = -v[..., 2], v[..., 1]
    k[..., 1, 0], k[..., 1, 2] = v[..., 2], -v[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -v[..., 1], v[..., 0]
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1 - angle**2 / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - angle**2 / 24, (1 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * k + b * (k @ k)


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) angles in degrees, applied in ``order`` (e.g. ``"ZXY"``) -> (..., 3, 3).

    BVH convention: the channel listed first is the outermost rotation, ``R = R_a0 R_a1 R_a2``.
    """
    angles = np.radians(np.asarray(angles_deg, dtype=np.float64))
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for i, axis in enumerate(order.upper()):
        out = out @ axis_rotation(angles[..., i], EULER_AXES[axis])
    return out


def axis_rotation(angle_rad: np.ndarray, axis: int) -> np.ndarray:
    """(...,) angles about one coordinate axis -> (..., 3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.zeros(np.shape(angle_rad) + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1
    out[..., i, i], out[..., i, j] = c, -s
    out[..., j, i], out[..., j, j] = s, c
    return out


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (..., 4, 4) affine transforms to (..., N, 3) points."""
    return points @ np.swapaxes(matrix[..., :3, :3], -1, -2) + matrix[..., None, :3, 3]


def linear_blend_skinning(
    positions: np.ndarray, joint_matrices: np.ndarray, joints: np.ndarray, weights: np.ndarray, dtype: type = np.float32
) -> np.ndarray:
    """Linear blend skinning, vectorised over frames and vertices.

    The per-vertex blended matrices ``sum_k w_k M_k`` of every frame come from one sparse
    (N x J) weight matrix product, which was 8-11x faster here than gathering matrices per influence.

    Parameters
    ----------
    positions : (T, N, 3) or (N, 3) bind-space positions
    joint_matrices : (T, J, 4, 4) per-joint skinning matrices
    joints : (N, K) joint indices; weights : (N, K)
    dtype : float32 for speed (readers), float64 where errors are measured

    Returns
    -------
    (T, N, 3) skinned positions
    """
    import scipy.sparse  # here, not at the top: a cached ingest never loads scipy (about 0.2 s)

    frames, num_joints = joint_matrices.shape[:2]
    n, k = joints.shape
    used = np.asarray(weights).ravel() != 0  # zero-weight slots may hold padding indices
    rows = np.repeat(np.arange(n), k)[used]
    weight_matrix = scipy.sparse.csr_matrix(
        (np.asarray(weights, dtype=dtype).ravel()[used], (rows, np.asarray(joints).ravel()[used])),
        shape=(n, num_joints),
    )
    mats = joint_matrices[..., :3, :].astype(dtype).transpose(1, 0, 2, 3).reshape(num_joints, frames * 12)  # (J, T*12)
    blended = np.asarray(weight_matrix @ mats).reshape(n, frames, 3, 4)  # (N, T, 3, 4)
    p = positions.astype(dtype)
    rotated = (
        np.einsum("ntij,nj->tni", blended[..., :3], p)
        if p.ndim == 2
        else np.einsum("ntij,tnj->tni", blended[..., :3], p)
    )
    return rotated + blended[..., 3].transpose(1, 0, 2)


def skin_rig(rig, world: np.ndarray) -> np.ndarray:
    """The Rig convention ``v = sum_k w_k G_k B_k^-1 r`` in float64.

    Parameters
    ----------
    rig : a :class:`~skelgen4d.data_schemas.rig.Rig`
    world : (T, J, 4, 4) joint world transforms (e.g. ``SkeletonMotion.world_transforms()``)

    Returns
    -------
    (T, N, 3) float64 skinned vertices
    """
    skin = world @ np.linalg.inv(rig.bind_matrices)
    return linear_blend_skinning(rig.rest_vertices, skin, rig.weight_indices, rig.weights, dtype=np.float64)
