"""Differentiable rotation conversions in torch (roma-style names: ``<src>_to_<dst>``).

Every function takes any leading batch shape ``...`` and is stable near zero angle (Taylor
expansions where a ratio would divide by ~0). Quaternions are ``(x, y, z, w)``, like glTF and
``models.transforms``. Tests compare each against a simple reference twin (scipy) and run
``torch.autograd.gradcheck`` in float64.
"""

from __future__ import annotations

import numpy as np
import torch

_SMALL_ANGLE = 1e-4


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. (..., 3) rotation vectors -> (..., 3, 3)."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True).unsqueeze(-1)  # (..., 1, 1)
    small = theta2 < _SMALL_ANGLE**2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    safe = safe2.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(safe)) / safe2)
    k = _skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + a * k + b * (k @ k)


def matrix_to_yaw(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (...) their twist about +Y (swing-twist), radians; 0 where undefined."""
    q = matrix
    y, x = q[..., 0, 2] - q[..., 2, 0], q[..., 0, 0] + q[..., 2, 2]  # 4 w q_y, 2 (w^2 - q_y^2): twist = 2 atan2(q_y, w)
    undefined = x * x + y * y < 1e-12
    return torch.atan2(torch.where(undefined, torch.zeros_like(y), y), torch.where(undefined, torch.ones_like(x), x))


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 4) xyzw unit quaternions with w >= 0 (Shepperd's method)."""
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = torch.stack(
        [
            torch.stack(
                [
                    1 + m00 - m11 - m22,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 2, 1] - m[..., 1, 2],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m00 + m11 - m22,
                    m[..., 1, 2] + m[..., 2, 1],
                    m[..., 0, 2] - m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m00 - m11 + m22,
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            torch.stack(
                [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1
            ),
        ],
        dim=-2,
    )  # (..., 4, 4): row i is 4 q_i q scaled, best conditioned where q_i is largest
    best = torch.stack([m00, m11, m22, trace], -1).argmax(-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(quaternion: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw quaternions (normalised here) -> (..., 3, 3)."""
    q = quaternion / quaternion.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def axis_angle_to_quaternion(axis_angle: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 4) xyzw."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)
    small = theta2 < _SMALL_ANGLE**2
    safe = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    half_sinc = torch.where(small, 0.5 - theta2 / 48, torch.sin(safe / 2) / safe)
    cos = torch.where(small, 1 - theta2 / 8, torch.cos(safe / 2))
    return torch.cat([axis_angle * half_sinc, cos], dim=-1)


def quaternion_to_axis_angle(quaternion: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw -> (..., 3) rotation vectors with angle in [0, pi]."""
    q = quaternion / quaternion.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., 3:4] < 0, -q, q)
    xyz, w = q[..., :3], q[..., 3:]
    sin2 = (xyz * xyz).sum(-1, keepdim=True)
    small = sin2 < _SMALL_ANGLE**2
    sin = torch.where(small, torch.ones_like(sin2), sin2).sqrt()
    # angle / sin(angle / 2), with angle = 2 atan2(sin, w); Taylor form 2/w (1 - sin^2/(3 w^2)) near 0.
    scale = torch.where(small, 2 / w * (1 - sin2 / (3 * w * w)), 2 * torch.atan2(sin, w) / sin)
    return xyz * scale


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3)."""
    return quaternion_to_axis_angle(matrix_to_quaternion(matrix))


def rotation_6d_to_matrix(rotation_6d: torch.Tensor) -> torch.Tensor:
    """Zhou et al. 2019: (..., 6) two columns -> (..., 3, 3) by Gram-Schmidt."""
    a1, a2 = rotation_6d[..., :3], rotation_6d[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns."""
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


def unwrap_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """(T, ..., 3) axis-angle rotations over time -> the same rotations, continuous in time.

    ``r`` and ``r - 2 pi r / |r|`` are the same rotation; a joint turning through 180 degrees jumps
    from one to the other between frames, which reads as a huge change in pose space. Frame by frame
    (vectorised over joints) the representative among ``r + 2 pi k r / |r|``, ``k in {-1, 0, 1}``,
    nearest to the previous frame's is kept, so frame-to-frame changes are the true small ones.
    """
    out = np.array(rotvec, dtype=np.float64, copy=True)
    for t in range(1, out.shape[0]):
        r = out[t]
        angle = np.linalg.norm(r, axis=-1, keepdims=True)
        axis = np.where(angle > 1e-8, r / np.maximum(angle, 1e-12), 0.0)
        candidates = np.stack([r - 2 * np.pi * axis, r, r + 2 * np.pi * axis])  # (3, ..., 3)
        best = np.linalg.norm(candidates - out[t - 1], axis=-1).argmin(0)  # (...)
        out[t] = np.take_along_axis(candidates, best[None, ..., None], axis=0)[0]
    return out
