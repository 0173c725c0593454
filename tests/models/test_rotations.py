"""Rotation conversions against a reference twin (scipy), near zero angle, and gradcheck; padded FK."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from skelgen4d.models import rotations, transforms

RNG = np.random.default_rng(0)
ROTVECS = np.concatenate(
    [
        RNG.normal(size=(64, 3)),
        RNG.normal(size=(8, 3)) * 1e-7,
        np.zeros((1, 3)),
        RNG.normal(size=(8, 3)) / np.sqrt(3) * 3.1,
    ]
)


def t64(x):
    return torch.tensor(x, dtype=torch.float64)


def test_axis_angle_to_matrix_matches_reference():
    np.testing.assert_allclose(
        rotations.axis_angle_to_matrix(t64(ROTVECS)).numpy(), Rotation.from_rotvec(ROTVECS).as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        transforms.axis_angle_to_matrix(ROTVECS), Rotation.from_rotvec(ROTVECS).as_matrix(), atol=1e-12
    )


def test_quaternion_round_trips_and_batch_shapes():
    mats = Rotation.from_rotvec(ROTVECS).as_matrix().reshape(3, 27, 3, 3)
    q = rotations.matrix_to_quaternion(t64(mats))
    assert q.shape == (3, 27, 4)
    ref = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_quat().reshape(3, 27, 4)
    ref = np.where(ref[..., 3:] < 0, -ref, ref)
    np.testing.assert_allclose(q.numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(transforms.matrix_to_quaternion(mats), ref, atol=1e-12)
    np.testing.assert_allclose(rotations.quaternion_to_matrix(q).numpy(), mats, atol=1e-12)
    # Same rotation as scipy's quaternion, up to the sign (angles past pi give w < 0).
    dots = np.abs(
        np.sum(
            rotations.axis_angle_to_quaternion(t64(ROTVECS)).numpy() * Rotation.from_rotvec(ROTVECS).as_quat(), axis=-1
        )
    )
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)


def test_axis_angle_round_trip_including_near_zero():
    back = rotations.matrix_to_axis_angle(rotations.axis_angle_to_matrix(t64(ROTVECS))).numpy()
    np.testing.assert_allclose(
        Rotation.from_rotvec(back).as_matrix(), Rotation.from_rotvec(ROTVECS).as_matrix(), atol=1e-10
    )
    small = ROTVECS[64:73]
    np.testing.assert_allclose(back[64:73], small, atol=1e-15)


def test_rotation_6d_round_trip():
    mats = t64(Rotation.from_rotvec(ROTVECS).as_matrix())
    np.testing.assert_allclose(
        rotations.rotation_6d_to_matrix(rotations.matrix_to_rotation_6d(mats)).numpy(), mats.numpy(), atol=1e-12
    )


@pytest.mark.parametrize(
    "fn, x",
    [
        (rotations.axis_angle_to_matrix, ROTVECS[:6]),
        (rotations.axis_angle_to_matrix, ROTVECS[64:67]),  # near zero: the Taylor branch
        (rotations.axis_angle_to_quaternion, ROTVECS[:6]),
        (rotations.quaternion_to_axis_angle, Rotation.from_rotvec(ROTVECS[:6]).as_quat()),
        (rotations.quaternion_to_matrix, RNG.normal(size=(5, 4))),
        (rotations.rotation_6d_to_matrix, RNG.normal(size=(5, 6))),
        (rotations.matrix_to_quaternion, Rotation.from_rotvec(ROTVECS[:6]).as_matrix()),
    ],
)
def test_gradcheck(fn, x):
    assert torch.autograd.gradcheck(fn, (t64(x).requires_grad_(),), eps=1e-7, atol=1e-6)


def test_numpy_matrix_to_axis_angle_equals_the_torch_conversion():
    """The fast solver's torch-free conversion is the torch one, branch for branch (small angles too)."""
    mats = Rotation.from_rotvec(ROTVECS).as_matrix()
    numpy_rotvec = transforms.matrix_to_axis_angle(mats)
    np.testing.assert_allclose(numpy_rotvec, rotations.matrix_to_axis_angle(t64(mats)).numpy(), rtol=0, atol=1e-13)
    np.testing.assert_allclose(numpy_rotvec, Rotation.from_matrix(mats).as_rotvec(), rtol=0, atol=1e-9)
    assert transforms.matrix_to_axis_angle(mats.reshape(3, 27, 3, 3)).shape == (3, 27, 3)


def test_the_fast_solver_never_imports_torch():
    """Commands that only fit with ``fast`` start without torch (about 2.5 s of start-up)."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from skelgen4d.models.fitting import FitConfig, FitProblem, fit\n"
        "n = 8\n"
        "problem = FitProblem(np.zeros((2, n, 3)), np.random.rand(n, 3), np.array([-1]), np.eye(4)[None],"
        " np.zeros((n, 1), int), np.ones((n, 1)))\n"
        "track = fit(problem, FitConfig())\n"
        "assert np.isfinite(track.poses).all()\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr


def test_padded_forward_kinematics_equals_the_per_skeleton_one() -> None:
    """A batch of different skeletons padded to one joint count (the AE's position loss) gives each
    skeleton's own forward kinematics; padded joints keep their local transform."""
    from skelgen4d.models.kinematics import forward_kinematics, forward_kinematics_padded, pose_to_local
    from skelgen4d.models.skeleton_ae import joint_depths

    skeletons = [np.array([-1, 0, 1, 2, 1, 0, 5, 6, 7]), np.array([-1, 0, 0, 2]), np.array([-1])]
    joints = max(len(p) for p in skeletons)
    parents = torch.full((len(skeletons), joints), -1, dtype=torch.long)
    depth = torch.zeros((len(skeletons), joints), dtype=torch.long)
    for b, p in enumerate(skeletons):
        parents[b, : len(p)], depth[b, : len(p)] = torch.as_tensor(p), torch.as_tensor(joint_depths(p))
    local = pose_to_local(torch.as_tensor(RNG.normal(size=(len(skeletons), joints, 6))))
    world = forward_kinematics_padded(local, parents, depth)
    for b, p in enumerate(skeletons):
        torch.testing.assert_close(world[b, : len(p)], forward_kinematics(local[b, : len(p)], p))
        torch.testing.assert_close(world[b, len(p) :], local[b, len(p) :])


def test_matrix_to_yaw_is_scipy_twist_about_y():
    """The twist about +Y of a swing-twist split, against scipy's quaternion: 2 atan2(q_y, q_w), wrapped."""
    rots = Rotation.random(200, random_state=3)
    q = rots.as_quat()  # (N, 4) xyzw
    expected = np.angle(np.exp(2j * np.arctan2(q[:, 1], q[:, 3])))
    got = rotations.matrix_to_yaw(torch.from_numpy(rots.as_matrix())).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-9)
