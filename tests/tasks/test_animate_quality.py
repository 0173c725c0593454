"""The held-out animation's figures: heading slip, whether a creature walks where it faces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skelgen4d.tasks.animate import animation_quality, heading_slip


def _turning_walk(frames: int, turn_rate: float, path_rate: float, facing0: float = 0.7):
    """A root facing ``facing0`` (radians about +Y, a creature whose rest pose faces that way) that
    turns by ``turn_rate`` a frame while its path turns by ``path_rate``; it sets off along +Z."""
    t = np.arange(frames)
    heading = path_rate * t
    root = np.zeros((frames, 3))
    root[1:, 0] = np.cumsum(0.05 * np.sin(heading[:-1]))
    root[1:, 2] = np.cumsum(0.05 * np.cos(heading[:-1]))
    tilt = Rotation.from_rotvec([0.3, 0.0, 0.1])  # a pitched rest pose: only the turn about +Y counts
    rotation = (Rotation.from_rotvec(np.outer(facing0 + turn_rate * t, [0, 1, 0])) * tilt).as_matrix()
    return root, rotation


def test_a_root_that_walks_where_it_faces_slips_by_nothing_however_it_turns() -> None:
    root, rotation = _turning_walk(120, 0.02, 0.02)
    assert heading_slip(root, rotation, 30.0) == pytest.approx(0.0, abs=1e-6)


def test_a_body_that_turns_off_its_straight_path_slips_by_its_turn() -> None:
    """The body turns 0.75 degrees a frame (90 over 4 s) while the path stays straight. Measured from
    its first second of travel (offsets 0-22 degrees, mean 10.9), the 116 travelling frames stray by
    0-76 degrees, median 32.25: the turn, less the part of it taken as the forward direction."""
    root, rotation = _turning_walk(121, np.pi / 2 / 120, 0.0)
    offsets = 0.75 * np.arange(116)
    expected = np.median(np.abs(offsets - offsets[:30].mean()))
    assert expected == pytest.approx(32.25, abs=0.1)
    assert heading_slip(root, rotation, 30.0) == pytest.approx(expected, abs=0.1)


def test_a_creature_that_stands_still_has_no_heading_slip() -> None:
    root, rotation = _turning_walk(60, 0.02, 0.0)
    root[:] = root[:1]
    assert heading_slip(root, rotation, 30.0) is None
    vertices = np.random.default_rng(0).normal(size=(60, 20, 3)) * 0.01 + 1.0
    assert animation_quality(vertices, root, 30.0, rotation)["heading_slip_degrees"] is None
