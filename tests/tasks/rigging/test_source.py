"""The source rig of real files: one valid tree whose LBS at the file's poses is the file's deformation.

Each real file is read over one clip; its raw skin (``ReadResult.rig``), posed by the file's own joint
motion (``ReadResult.motion``), is the reference; the cleaned rig, posed by :func:`carry_poses`, must
give the same vertices to 1e-6 of the bounding-box diagonal, and so must the reader's evaluated
(float32) sequence, to 2e-6, where the file's skinning is linear blend skinning.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.data_schemas.rig import Rig
from skelgen4d.models.fitting import FitConfig, FitProblem, fit
from skelgen4d.models.transforms import compose_trs, linear_blend_skinning, nearest_rotation
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.fbx import read_fbx
from skelgen4d.tasks.ingest.gltf import read_gltf
from skelgen4d.tasks.rigging import rig_mesh, validate_rig
from skelgen4d.tasks.rigging.source import (
    carry_poses,
    clean_source_rig,
    drop_unweighted_subtrees,
    joint_weights,
    source_rig,
    unweighted_subtrees,
)
from skelgen4d.tasks.rigging.validate import rig_diagonal


def rigid_skin(rig: Rig, world: np.ndarray) -> np.ndarray:
    """(T, N, 3) float64 LBS with the bind matrices' rotations orthonormalised (as the fitter does):
    a file whose joints carry one uniform scale (Mixamo's 0.01 armature) deforms the same way."""
    bind = rig.bind_matrices.copy()
    bind[:, :3, :3] = nearest_rotation(bind[:, :3, :3])
    return linear_blend_skinning(
        rig.rest_vertices, world @ np.linalg.inv(bind), rig.weight_indices, rig.weights, dtype=np.float64
    )


def read(path: Path, clip: str | None = None, frames: int = 24):
    spec = SampleSpec(frames=frames, clip=clip)
    return read_fbx(path, spec) if path.suffix.lower() == ".fbx" else read_gltf(path, spec)


# (file, clip, joints of the cleaned rig, the file's skin is LBS so the reader's sequence must match)
REAL = [
    ("real/QCow.glb", "Walk", 38, True),
    ("real/QCow.glb", "Gallop", 38, True),
    ("real/Soldier.glb", "Run", 49, True),
    ("gltf/Fox.glb", "Survey", 22, True),
    ("fbx/assimp/animation_with_skeleton.fbx", None, 14, True),
    ("fbx/assimp/huesitos.fbx", None, 9, True),
    ("fbx/ufbx/max_transformed_skin_7500_binary.fbx", None, 5, True),
    # blend shapes on top of the skin, and dual-quaternion skinning: LBS of the raw skin is the reference
    ("fbx/ufbx/blender_293_barbarian_7400_binary.fbx", None, 18, False),
    ("fbx/ufbx/maya_dq_weights_7500_binary.fbx", None, 6, False),
]


@pytest.mark.parametrize("relative, clip, joints, lbs_file", REAL, ids=[f"{r[0]}:{r[1]}" for r in REAL])
def test_source_rig_reproduces_the_file(shared_file, relative, clip, joints, lbs_file):
    result = read(shared_file(relative), clip)
    seq, raw = result.sequence, result.rig
    rig = rig_mesh(seq.vertices[0], seq.faces, "source", file_rig=raw)
    assert validate_rig(rig) == [], relative
    assert rig.num_joints == joints
    world = result.motion.world_transforms()
    diagonal = rig_diagonal(seq.vertices[0], rig.rest_joint_positions)
    cleaned = rigid_skin(rig, carry_poses(raw, rig, world))
    assert np.abs(cleaned - rigid_skin(raw, world)).max() <= 1e-6 * diagonal
    if lbs_file:  # the reader evaluates in float32
        assert np.abs(cleaned - seq.vertices).max() <= 2e-6 * diagonal
    # Every kept joint keeps its bind matrix and the same weight.
    source = np.array([int(s) for s in rig.extra["source_joints"].split(",")])
    kept = source >= 0
    np.testing.assert_array_equal(rig.bind_matrices[kept], raw.bind_matrices[source[kept]])
    np.testing.assert_allclose(joint_weights(rig)[kept], joint_weights(raw)[source[kept]], rtol=1e-5, atol=1e-4)


def test_qcow_ik_rig(shared_file):
    """Five roots (the body and four IK leg chains that carry weight), four pole targets without
    weight, and a tail joint 4e-8 of the diagonal from its parent (re-hung, not merged)."""
    result = read(shared_file("real/QCow.glb"), "Walk")
    raw = result.rig
    assert validate_rig(raw) == ["multiple_roots", "disconnected", "zero_length_bone"]
    rig = source_rig(result)
    names = rig.joint_names
    assert names[0] == "Body" and np.sum(rig.parents < 0) == 1
    assert rig.extra["dropped_joints"].split(",") == [
        "PoleTargetBack.L",
        "PoleTarget.L",
        "PoleTargetBack.R",
        "PoleTarget.R",
    ]
    assert rig.extra["rehung_joints"] == "Tail1" and rig.extra["joined_roots"] == "5"
    for ik in ("IKBackLeg.L", "IKFrontLeg.L", "IKBackLeg.R", "IKFrontLeg.R"):
        assert names[rig.parents[names.index(ik)]] == "Body"
    assert names[rig.parents[names.index("Tail1")]] == "Body"  # its file parent Back sits on it
    # The fitter reproduces the walk with the cleaned rig.
    track = fit(FitProblem.from_sequence(result.sequence, rig), FitConfig(solver="fast"))
    assert track.mse < 1e-10


def test_robot_expressive(shared_file):
    """Two skins and 17 meshes parented to bones: one rig once the reader merges them."""
    result = read(shared_file("real/RobotExpressive.glb"), "Dance")
    if result.rig is None:
        pytest.skip("the glTF reader returns no merged rig for RobotExpressive yet (helper READERS)")
    seq = result.sequence
    rig = rig_mesh(seq.vertices[0], seq.faces, "source", file_rig=result.rig)
    assert validate_rig(rig) == [] and rig.num_joints == 41
    assert rig.extra["dropped_joints"] == "PoleTarget.L,PoleTarget.R"
    assert fit(FitProblem.from_sequence(seq, rig), FitConfig(solver="fast")).mse < 1e-10
    world = result.motion.world_transforms()
    diagonal = rig_diagonal(seq.vertices[0], rig.rest_joint_positions)
    cleaned = rigid_skin(rig, carry_poses(result.rig, rig, world))
    assert np.abs(cleaned - rigid_skin(result.rig, world)).max() <= 1e-6 * diagonal
    # The reader's own float32 evaluation (rigid parts, two skins, weights normalised as three.js does).
    assert np.abs(cleaned - seq.vertices).max() <= 2e-6 * diagonal


def toy_rig() -> Rig:
    """A chain hip -> spine -> twist (on spine) -> head, an IK target leaf without weight, a second
    weighted root (an IK foot), parents listed after children for two joints."""
    names = ["foot_ik", "hip", "spine", "twist", "head", "pole"]
    positions = np.array(
        [[1.0, 0, 0], [0, 0, 0], [0, 1, 0], [0, 1 + 1e-9, 0], [0, 2, 0], [2.0, 2, 0]], dtype=np.float64
    )
    parents = np.array([-1, -1, 1, 2, 3, 1])
    rng = np.random.default_rng(0)
    bind = compose_trs(positions, nearest_rotation(rng.normal(size=(6, 3, 3))))
    n = 200
    rest = rng.uniform(-1, 3, size=(n, 3))
    idx = np.stack([rng.choice([0, 1, 2, 3, 4], size=n), rng.choice([0, 1, 2, 3, 4], size=n)], axis=1)
    w = rng.uniform(0.2, 1.0, size=(n, 2))
    w[:10] *= 1.5  # rows that do not sum to 1 (a viewer normalises them)
    w[10:] /= w[10:].sum(axis=1, keepdims=True)
    order = [4, 3, 0, 1, 2, 5]  # children first: cleaning must renumber
    inverse = np.argsort(order)
    return Rig(
        [names[i] for i in order],
        np.where(parents[order] >= 0, inverse[np.maximum(parents[order], 0)], -1),
        bind[order],
        rest,
        inverse[idx],
        w,
    )


def test_clean_toy_rig_is_exact():
    raw = toy_rig()
    assert "parent_out_of_order" in validate_rig(raw)
    rig = clean_source_rig(raw)
    assert validate_rig(rig) == []
    assert rig.joint_names[0] == "hip" and "pole" not in rig.joint_names
    assert rig.extra["rehung_joints"] == "twist" and rig.extra["renormalized_vertices"] == "10"
    assert rig.joint_names[rig.parents[rig.joint_names.index("twist")]] == "hip"
    assert rig.joint_names[rig.parents[rig.joint_names.index("foot_ik")]] == "hip"
    rng = np.random.default_rng(1)
    world = compose_trs(rng.normal(size=(5, 6, 3)), nearest_rotation(rng.normal(size=(5, 6, 6, 3, 3))[:, :, 0]))
    normalized = Rig(
        raw.joint_names,
        raw.parents,
        raw.bind_matrices,
        raw.rest_vertices,
        raw.weight_indices,
        raw.weights / raw.weights.sum(axis=1, keepdims=True),
    )
    np.testing.assert_allclose(rigid_skin(rig, carry_poses(raw, rig, world)), rigid_skin(normalized, world), atol=1e-6)


def test_drop_unweighted_subtrees_keeps_chains_and_the_skin():
    # 0 root (no weight) -> 1 (weighted) -> 2 (no weight) -> 3 (weighted); 1 -> 4 (no weight) -> 5 (no weight)
    parents = np.array([-1, 0, 1, 2, 1, 4])
    bind = compose_trs(np.arange(18, dtype=float).reshape(6, 3), np.broadcast_to(np.eye(3), (6, 3, 3)))
    rest = np.random.default_rng(0).normal(size=(4, 3))
    indices = np.array([[1, 3], [3, 1], [1, 0], [3, 0]])
    weights = np.array([[0.5, 0.5], [0.9, 0.1], [1.0, 0.0], [1.0, 0.0]])
    rig = Rig([f"j{i}" for i in range(6)], parents, bind, rest, indices, weights)
    assert unweighted_subtrees(parents, joint_weights(rig) > 0).tolist() == [False, False, False, False, True, True]
    kept = drop_unweighted_subtrees(rig)
    assert kept.joint_names == ["j0", "j1", "j2", "j3"] and kept.parents.tolist() == [-1, 0, 1, 2]
    assert kept.extra["dropped_joints"] == "2"
    np.testing.assert_array_equal(kept.bind_matrices, bind[:4])
    np.testing.assert_array_equal(kept.weight_indices[kept.weights > 0], indices[weights > 0])
    assert drop_unweighted_subtrees(kept) is kept


def test_coincident_roots_get_a_new_root():
    raw = toy_rig()
    moved = raw.bind_matrices.copy()
    moved[raw.joint_names.index("foot_ik"), :3, 3] = moved[raw.joint_names.index("hip"), :3, 3]
    rig = clean_source_rig(Rig(raw.joint_names, raw.parents, moved, raw.rest_vertices, raw.weight_indices, raw.weights))
    assert validate_rig(rig) == [] and rig.joint_names[0] == "root" and rig.extra["source_joints"].startswith("-1,")
    assert rig.num_joints == raw.num_joints  # pole dropped, root added


def test_source_rig_errors():
    raw = toy_rig()
    with pytest.raises(InputError, match="no skin"):
        source_rig(None, name="thing.glb")
    empty = Rig(raw.joint_names, raw.parents, raw.bind_matrices, raw.rest_vertices, raw.weight_indices, 0 * raw.weights)
    with pytest.raises(InputError, match="no vertex any weight"):
        source_rig(empty)
    with pytest.raises(ValueError, match="do not fit"):
        carry_poses(raw, clean_source_rig(raw), np.zeros((2, 3, 4, 4)))


def test_cleaning_mends_nothing_in_silence():
    """A NaN weight, a weight on a joint index out of range and a negative weight survive cleaning
    (renumbered), so validate_rig still names them."""
    raw = toy_rig()
    weights, indices = raw.weights.copy(), raw.weight_indices.copy()
    weights[20, 0] = np.nan
    indices[21, 1] = 99
    weights[22, 1] = -0.5
    broken = Rig(raw.joint_names, raw.parents, raw.bind_matrices, raw.rest_vertices, indices, weights)
    problems = validate_rig(clean_source_rig(broken))
    assert {"nan", "weight_index_out_of_range", "negative_weight"} <= set(problems)
