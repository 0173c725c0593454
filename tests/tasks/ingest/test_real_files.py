"""Every glTF file in shared/data (real/ and gltf/), every clip: ingest equals an independent evaluation.

The reference (tests/tasks/ingest/gltf_reference.py) is written from the glTF specification with json
and numpy and shares no code with the reader. Skin weights are normalised as three.js and Blender do.
Errors are relative to frame 0's bounding-box diagonal; the bound is 1e-4 (measured: <= 3e-7).
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from skelgen4d.models.transforms import skin_rig
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.clips import list_clips
from skelgen4d.tasks.ingest.gltf import read_gltf

from .gltf_reference import Reference

REAL = ["Parrot.glb", "Flamingo.glb", "RobotExpressive.glb", "Soldier.glb", "QCow.glb"]
EARLIER = [
    "Fox.glb",
    "RiggedFigure.glb",
    "RiggedSimple.glb",
    "SimpleSkin.gltf",
    "RecursiveSkeletons.glb",
    "AnimatedMorphCube.glb",
    "MorphStressTest.glb",
    "BoxAnimated.glb",
    "InterpolationTest.glb",
]
FILES = [f"real/{name}" for name in REAL] + [f"gltf/{name}" for name in EARLIER]
TOLERANCE = 1e-4
FPS = 10.0  # every clip's whole length at 10 fps keeps the reference (per-frame Python) quick


def test_every_shared_gltf_file_is_listed_here(shared_data):
    """A file added to shared/data must join this test, not be skipped in silence."""
    on_disk = {f"{p.parent.name}/{p.name}" for d in ("real", "gltf") for p in (shared_data / d).glob("*.gl*")}
    assert on_disk == set(FILES)


@pytest.mark.parametrize("relative", FILES)
def test_ingest_equals_independent_evaluation(shared_file, relative):
    path = shared_file(relative)
    reference = Reference(path)
    clips = list_clips(path)
    assert len(clips) == len(reference.gltf.get("animations", []))
    worst = 0.0
    for clip in clips:
        result = read_gltf(path, SampleSpec(fps=FPS, frames=None, clip=clip.index))
        vertices = result.sequence.vertices
        assert result.frames_available == clip.frame_count(FPS) == len(vertices)
        # no padding past the end (a last frame within 1e-3 frames of it counts: file times carry rounding)
        assert result.sequence.times[-1] <= reference.clip_end(clip.index) + 1e-3 / FPS
        diagonal = np.linalg.norm(np.ptp(vertices[0], axis=0))
        expected = np.stack([reference.vertices_at(t, clip.index) for t in result.sequence.times])
        worst = max(worst, float(np.abs(expected - vertices).max() / diagonal))
    assert worst <= TOLERANCE, worst


@pytest.mark.parametrize(
    "name, count, first, last",
    [
        ("real/QCow.glb", 13, "Attack_Headbutt", "Walk"),
        ("real/RobotExpressive.glb", 14, "Dance", "Yes"),
        ("real/Soldier.glb", 4, "Idle", "Walk"),
        ("gltf/Fox.glb", 3, "Survey", "Run"),
        ("real/Parrot.glb", 1, "parrot_A_", "parrot_A_"),
    ],
)
def test_list_clips_names_every_clip(shared_file, name, count, first, last):
    clips = list_clips(shared_file(name))
    assert len(clips) == count and clips[0].name == first and clips[-1].name == last
    assert [c.index for c in clips] == list(range(count))
    assert all(c.start == 0.0 and c.end >= 0 for c in clips)
    assert sum(c.end > 0 for c in clips) >= count - 1  # Soldier's TPose is one pose


def _raw_weight_sums(path) -> np.ndarray:
    """WEIGHTS_0 row sums of RobotExpressive's skinned primitives, decoded here (float accessors)."""
    data = path.read_bytes()
    length = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20 : 20 + length])
    binary = data[20 + length + 8 :]
    sums = []
    for node in gltf["nodes"]:
        if "skin" not in node:
            continue
        for prim in gltf["meshes"][node["mesh"]]["primitives"]:
            acc = gltf["accessors"][prim["attributes"]["WEIGHTS_0"]]
            view = gltf["bufferViews"][acc["bufferView"]]
            assert acc["componentType"] == 5126 and "byteStride" not in view
            start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
            sums.append(np.frombuffer(binary, "<f4", acc["count"] * 4, start).reshape(-1, 4).sum(axis=1))
    return np.concatenate(sums)


def test_robot_weights_are_normalised_as_viewers_do(shared_file):
    path = shared_file("real/RobotExpressive.glb")
    assert _raw_weight_sums(path).max() > 1.7  # the file's hands: up to 1.755
    result = read_gltf(path, SampleSpec(frames=None, clip="Wave"))
    np.testing.assert_allclose(result.rig.weights.sum(axis=1), 1.0, atol=1e-6)
    reference = Reference(path)
    wave = [c.name for c in list_clips(path)].index("Wave")
    t = float(result.sequence.times[len(result.sequence.times) // 2])
    frame = int(len(result.sequence.times) // 2)
    diagonal = np.linalg.norm(np.ptp(result.sequence.vertices[0], axis=0))
    assert np.abs(reference.vertices_at(t, wave) - result.sequence.vertices[frame]).max() < TOLERANCE * diagonal


@pytest.mark.parametrize(
    "relative, joints",
    [
        ("real/RobotExpressive.glb", 43),  # two skins merged, 12 meshes parented to bones (17 primitives)
        ("real/QCow.glb", 42),
        ("real/Soldier.glb", 49),
        ("gltf/Fox.glb", 24),
        ("gltf/RecursiveSkeletons.glb", None),
    ],
)
def test_file_rig_reproduces_every_vertex(shared_file, relative, joints):
    """The rig (merged skins + rigid parts) with its motion gives back the sequence: nothing is left out."""
    result = read_gltf(shared_file(relative), SampleSpec(fps=FPS, frames=None))
    rig, motion = result.rig, result.motion
    assert rig is not None and motion is not None
    if joints is not None:
        assert rig.num_joints == joints
    assert rig.rest_vertices.shape[0] == result.sequence.num_vertices
    np.testing.assert_allclose(rig.weights.sum(axis=1), 1.0, atol=1e-6)
    if joints is not None:  # rigid binds (the fitter orthonormalises them): a 0.01/100 scale pair folded away
        np.testing.assert_allclose(np.linalg.norm(rig.bind_matrices[:, :3, :3], axis=1), 1.0, atol=1e-4)
    vertices = result.sequence.vertices
    diagonal = np.linalg.norm(np.ptp(vertices[0], axis=0))
    error = np.abs(skin_rig(rig, motion.world_transforms()) - vertices).max() / diagonal
    assert error <= TOLERANCE, error


def test_robot_rigid_parts_weigh_one_on_their_bone(shared_file):
    path = shared_file("real/RobotExpressive.glb")
    result = read_gltf(path, SampleSpec(frames=2))
    rig = result.rig
    single = rig.weights.max(axis=1) == 1.0
    # the 12 bone-parented meshes (every primitive of theirs) hang on one joint each, with weight 1
    assert single.sum() >= 0.5 * rig.rest_vertices.shape[0]
    names = {rig.joint_names[j] for j in np.unique(rig.weight_indices[single, 0])}
    assert {"Head", "Foot.L", "Foot.R", "LowerLeg.L", "UpperArm.R"} <= names


@pytest.mark.parametrize("relative", ["real/Parrot.glb", "real/Flamingo.glb"])
def test_morph_birds_have_no_rig_and_move(shared_file, relative):
    result = read_gltf(shared_file(relative), SampleSpec(frames=None))
    assert result.rig is None and result.motion is None
    assert np.ptp(result.sequence.vertices, axis=0).max() > 0.05 * np.ptp(result.sequence.vertices[0])
