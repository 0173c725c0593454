"""BVH reader: hand-computed joint positions, channel orders, CMU 01_01, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.tasks.ingest.bvh import read_bvh


def two_joint_bvh(root_channels: str, values: str, child_channels: str = "3 Zrotation Xrotation Yrotation") -> str:
    return f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0.0 0.0 0.0
  CHANNELS {root_channels}
  JOINT Spine
  {{
    OFFSET 0.0 1.0 0.0
    CHANNELS {child_channels}
    End Site
    {{
      OFFSET 0.0 0.5 0.0
    }}
  }}
}}
MOTION
Frames: 2
Frame Time: 0.0333333
{values}
"""


@pytest.mark.parametrize(
    "channels, expected_child",
    [
        # R = Rz(90) Rx(90): Rx takes the offset (0,1,0) to (0,0,1), Rz leaves it there.
        ("6 Xposition Yposition Zposition Zrotation Xrotation Yrotation", [1.0, 2.0, 4.0]),
        # R = Rx(90) Rz(90): Rz takes (0,1,0) to (-1,0,0), Rx leaves it there.
        ("6 Xposition Yposition Zposition Xrotation Zrotation Yrotation", [0.0, 2.0, 3.0]),
    ],
)
def test_channel_order_sets_rotation_order(tmp_path, channels, expected_child):
    # Frame 1 values follow the listed channel order: positions, then the first two rotations 90.
    path = tmp_path / "two.bvh"
    path.write_text(two_joint_bvh(channels, "0 0 0 0 0 0 0 0 0\n1 2 3 90 90 0 0 0 0"))
    motion = read_bvh(path)
    assert motion.joint_names == ["Hips", "Spine"] and motion.parents.tolist() == [-1, 0]
    assert motion.channel_orders[0] == "".join(c[0] for c in channels.split()[4:])
    positions = motion.global_positions()
    np.testing.assert_allclose(positions[0], [[0, 0, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(positions[1, 0], [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(positions[1, 1], expected_child, atol=1e-12)
    assert motion.fps == pytest.approx(30.0, rel=1e-5)


def test_six_channel_child_translation(tmp_path):
    path = tmp_path / "t.bvh"
    body = two_joint_bvh(
        "3 Zrotation Xrotation Yrotation",
        "0 0 0 0 0 0 0 0 0\n0 0 0 5 6 7 0 0 0",
        child_channels="6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
    )
    path.write_text(body)
    positions = read_bvh(path).global_positions()
    np.testing.assert_allclose(positions[1, 1], [5, 6, 7])  # position channels replace the OFFSET


def test_cmu_01_01(shared_file):
    motion = read_bvh(shared_file("bvh/cmu/01_01.bvh"))
    assert motion.num_joints == 31 and motion.frames == 2752
    assert motion.fps == pytest.approx(120.0, rel=1e-4)
    assert motion.joint_names[0] == "Hips"
    positions = motion.global_positions()
    assert np.isfinite(positions).all()
    # Bone lengths stay constant over the clip (rotations only below the root).
    child = np.arange(1, 31)
    lengths = np.linalg.norm(positions[:, child] - positions[:, motion.parents[child]], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(lengths[0], lengths.shape), atol=1e-9)


@pytest.mark.parametrize(
    "text, problem",
    [
        ("", "empty file"),
        ("garbage \x00 bytes", "not a BVH"),
        ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n", "no MOTION"),
        (two_joint_bvh("3 Zrotation Xrotation Yrotation", "0 0 0 0 0 0"), "truncated"),
        (two_joint_bvh("3 Zrotation Xrotation Yrotation", "0 0 0 0 0 0\n0 0 nan 0 0 0"), "non-finite"),
        (two_joint_bvh("3 Zrotation Xrotation Wrotation", "0 0 0 0 0 0\n0 0 0 0 0 0"), "bad CHANNELS"),
        (
            two_joint_bvh("3 Zrotation Xrotation Yrotation", "0 0 0 0 0 0\n0 0 0 0 0 0").replace(
                "Frames: 2", "Frames: 99999999999"
            ),
            "absurd",
        ),
    ],
)
def test_bad_bvh(tmp_path, text, problem):
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_bvh(path)
    assert str(path) in str(info.value) and problem in str(info.value)


GOOD = two_joint_bvh("3 Zrotation Xrotation Yrotation", "0 0 0 0 0 0\n0 0 0 0 0 0")


@pytest.mark.parametrize(
    "text, problem",
    [
        (
            GOOD.replace("OFFSET 0.0 1.0 0.0", "OFFSET 0.0 nan 0.0"),
            "a joint OFFSET holds an absurd value (not a number",
        ),
        (GOOD.replace("OFFSET 0.0 1.0 0.0", "OFFSET 0.0 1e300 0.0"), "a joint OFFSET holds an absurd value (1e+300"),
        (GOOD.replace("OFFSET 0.0 1.0 0.0", "OFFSET 0.0 one 0.0"), "OFFSET after token"),
        (GOOD.replace("0 0 0 0 0 0\n0 0 0 0 0 0", "0 0 0 0 0 0\n0 0 1e300 0 0 0"), "channel 2 of frame 1"),
        (GOOD.replace("Frame Time: 0.0333333", "Frame Time: nan"), "Frame Time must be a positive number"),
        (GOOD.replace("Frame Time: 0.0333333", "Frame Time: 0"), "Frame Time must be a positive number"),
        (GOOD.replace("Frame Time: 0.0333333", "Frame Time: 1e5"), "beyond the 3600 s limit"),
        (
            GOOD.replace("      OFFSET 0.0 0.5 0.0", "      OFFSET 0.0 0.5 0.0\n CHANNELS 1 Xrotation"),
            "CHANNELS outside",
        ),
        (GOOD.replace("      OFFSET 0.0 0.5 0.0", "      OFFSET 0.0 0.5 0.0\n JOINT X"), "JOINT inside an End Site"),
        (GOOD.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS three Zrotation", 1), "needs a count"),
        (GOOD.replace("0 0 0 0 0 0\n0 0 0 0 0 0", "0 0 0 0 0 0\n0 0 x 0 0 0"), "not a number"),
        (GOOD.split("MOTION")[0].rsplit("}", 3)[0] + "MOTION\nFrames: 1\nFrame Time: 0.1\n0", "ends inside a joint"),
    ],
)
def test_absurd_values_and_damage_are_named_in_words(tmp_path, text, problem):
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_bvh(path)
    assert info.value.source == str(path) and problem in info.value.problem, info.value.problem
    assert "ValueError" not in info.value.problem and "could not convert" not in info.value.problem


def test_motion_of_only_whitespace_is_truncated_not_minus_one(tmp_path):
    """numpy's text parser turns whitespace alone into [-1.0]; the reader must not."""
    path = tmp_path / "empty_motion.bvh"
    path.write_text(GOOD.replace("0 0 0 0 0 0\n0 0 0 0 0 0", " \n "))
    with pytest.raises(InputError, match="MOTION data holds 0 values"):
        read_bvh(path)


def test_cmu_parses_the_same_values_as_a_token_split(shared_file):
    path = shared_file("bvh/cmu/01_01.bvh")
    motion = read_bvh(path)
    body = path.read_text().split("MOTION", 1)[1]
    values = np.array(body.split("Frame Time:", 1)[1].split()[1:], dtype=np.float64).reshape(motion.frames, -1)
    np.testing.assert_allclose(motion.local_translations[:, 0], values[:, :3])  # the root's position channels
