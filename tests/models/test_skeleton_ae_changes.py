"""The change representation of models/skeleton_ae.py: innovations against a leak toward the anchor,
their inverse and the leaky running sums, the root's steps in its heading frame, against frame-by-frame twins."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from skelgen4d.models.skeleton_ae import (
    assemble_poses,
    frame_changes,
    leaky_cumsum,
    place_root,
    root_displacements,
)


@pytest.mark.parametrize("leak", [1.0, 0.9])
def test_leaky_changes_invert_exactly_against_a_frame_by_frame_twin(leak: float) -> None:
    """Innovations ``P_t - A - leak (P_{t-1} - A)`` (non-root rotations; plain changes elsewhere)
    against a loop over frames; assembling them (from the anchor, or teacher-forced from the true
    previous frames) gives the poses back, and a rollout's leaky sums match the twin's recursion."""
    torch.manual_seed(0)
    P = torch.randn(2, 12, 4, 6, dtype=torch.float64)  # (B, T, J, 6)
    lam = torch.ones(4, 6, dtype=torch.float64)  # (J, 6): the leak on the non-root joints' rotations
    lam[1:, :3] = leak
    twin = torch.zeros_like(P)
    for t in range(1, P.shape[1]):
        twin[:, t] = P[:, t] - (P[:, 0] + lam * (P[:, t - 1] - P[:, 0]))
    twin[:, :, 0, [3, 5]] = 0.0  # the root's horizontal channels travel as steps
    D = frame_changes(P, leak)
    torch.testing.assert_close(D, twin)
    steps = torch.cat([torch.zeros_like(P[:, :1, 0, :2]), P[:, 1:, 0][..., [3, 5]] - P[:, :-1, 0][..., [3, 5]]], 1)
    previous = torch.cat([P[:, :1], P[:, :-1]], dim=1)
    torch.testing.assert_close(assemble_poses(P[:, 0], D, steps, None, leak), P)
    torch.testing.assert_close(assemble_poses(P[:, 0], D, steps, previous, leak), P)

    x, start = torch.randn(2, 9, 4, 6, dtype=torch.float64), torch.randn(2, 4, 6, dtype=torch.float64)
    s, sums = start, []
    for t in range(x.shape[1]):
        s = lam * s + x[:, t]
        sums.append(s)
    torch.testing.assert_close(leaky_cumsum(x, leak, start), torch.stack(sums, 1))


def _twist_twin(rotvec: np.ndarray, anchor: np.ndarray) -> float:
    """The twist about +Y of R R_A^T, from scipy's quaternion (xyzw): 2 atan2(q_y, q_w), wrapped."""
    q = (Rotation.from_rotvec(rotvec) * Rotation.from_rotvec(anchor).inv()).as_quat()
    return float(np.angle(np.exp(2j * np.arctan2(q[1], q[3]))))


@pytest.mark.parametrize("leak", [1.0, 0.9])
def test_heading_frame_steps_match_a_scipy_twin_and_invert_exactly(leak: float) -> None:
    """Steps in the root's heading frame: each world step turned back by the twist about +Y of the
    root's rotation (relative to the anchor) at the frame the step starts from, against scipy; the
    poses assemble back from them exactly, integrated or teacher-forced."""
    torch.manual_seed(1)
    P = torch.randn(2, 12, 4, 6, dtype=torch.float64)
    steps = root_displacements(P, heading=True)
    twin = np.zeros((2, 12, 2))
    p = P.numpy()
    for b in range(2):
        for t in range(1, 12):
            psi = _twist_twin(p[b, t - 1, 0, :3], p[b, 0, 0, :3])
            dx, dz = p[b, t, 0, [3, 5]] - p[b, t - 1, 0, [3, 5]]
            twin[b, t] = [np.cos(psi) * dx - np.sin(psi) * dz, np.sin(psi) * dx + np.cos(psi) * dz]
    torch.testing.assert_close(steps, torch.from_numpy(twin))
    D = frame_changes(P, leak)
    previous = torch.cat([P[:, :1], P[:, :-1]], dim=1)
    torch.testing.assert_close(assemble_poses(P[:, 0], D, steps, None, leak, heading=True), P)
    torch.testing.assert_close(assemble_poses(P[:, 0], D, steps, previous, leak, heading=True), P)


def test_constant_heading_frame_steps_walk_where_the_root_faces() -> None:
    """A root turning about +Y at a constant rate with the same forward step every frame walks a circle:
    every world step points where the root faced when it started (its local +Z), and the steps in the
    heading frame are all the same."""
    T, rate, speed = 40, 0.1, 0.05
    P = torch.zeros(1, T, 2, 6, dtype=torch.float64)
    P[0, :, 0, 1] = rate * torch.arange(T, dtype=torch.float64)  # yaw about +Y
    P[0, :, 1, 4] = 1.0  # a child joint, so the skeleton has a bone
    steps = torch.zeros(1, T, 2, dtype=torch.float64)
    steps[0, 1:, 1] = speed  # forward (+Z) in the heading frame
    walked = place_root(P, steps, P[:, 0], P[:, 0])
    world = walked[0, 1:, 0][:, [3, 5]] - walked[0, :-1, 0][:, [3, 5]]
    yaw = rate * torch.arange(T - 1, dtype=torch.float64)
    torch.testing.assert_close(world, speed * torch.stack([torch.sin(yaw), torch.cos(yaw)], -1))
    torch.testing.assert_close(root_displacements(walked, heading=True), steps)
