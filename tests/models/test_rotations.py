"""Rotation conversions against a reference twin (scipy), near zero angle, and gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from skelgen4d.models import rotations as R
from skelgen4d.models import transforms as T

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
        R.axis_angle_to_matrix(t64(ROTVECS)).numpy(), Rotation.from_rotvec(ROTVECS).as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(T.axis_angle_to_matrix(ROTVECS), Rotation.from_rotvec(ROTVECS).as_matrix(), atol=1e-12)


def test_quaternion_round_trips_and_batch_shapes():
    mats = Rotation.from_rotvec(ROTVECS).as_matrix().reshape(3, 27, 3, 3)
    q = R.matrix_to_quaternion(t64(mats))
    assert q.shape == (3, 27, 4)
    ref = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_quat().reshape(3, 27, 4)
    ref = np.where(ref[..., 3:] < 0, -ref, ref)
    np.testing.assert_allclose(q.numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(T.matrix_to_quaternion(mats), ref, atol=1e-12)
    np.testing.assert_allclose(R.quaternion_to_matrix(q).numpy(), mats, atol=1e-12)
    # Same rotation as scipy's quaternion, up to the sign (angles past pi give w < 0).
    dots = np.abs(
        np.sum(R.axis_angle_to_quaternion(t64(ROTVECS)).numpy() * Rotation.from_rotvec(ROTVECS).as_quat(), axis=-1)
    )
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)


def test_axis_angle_round_trip_including_near_zero():
    back = R.matrix_to_axis_angle(R.axis_angle_to_matrix(t64(ROTVECS))).numpy()
    np.testing.assert_allclose(
        Rotation.from_rotvec(back).as_matrix(), Rotation.from_rotvec(ROTVECS).as_matrix(), atol=1e-10
    )
    small = ROTVECS[64:73]
    np.testing.assert_allclose(back[64:73], small, atol=1e-15)


def test_rotation_6d_round_trip():
    mats = t64(Rotation.from_rotvec(ROTVECS).as_matrix())
    np.testing.assert_allclose(R.rotation_6d_to_matrix(R.matrix_to_rotation_6d(mats)).numpy(), mats.numpy(), atol=1e-12)


@pytest.mark.parametrize(
    "fn, x",
    [
        (R.axis_angle_to_matrix, ROTVECS[:6]),
        (R.axis_angle_to_matrix, ROTVECS[64:67]),  # near zero: the Taylor branch
        (R.axis_angle_to_quaternion, ROTVECS[:6]),
        (R.quaternion_to_axis_angle, Rotation.from_rotvec(ROTVECS[:6]).as_quat()),
        (R.quaternion_to_matrix, RNG.normal(size=(5, 4))),
        (R.rotation_6d_to_matrix, RNG.normal(size=(5, 6))),
        (R.matrix_to_quaternion, Rotation.from_rotvec(ROTVECS[:6]).as_matrix()),
    ],
)
def test_gradcheck(fn, x):
    assert torch.autograd.gradcheck(fn, (t64(x).requires_grad_(),), eps=1e-7, atol=1e-6)
