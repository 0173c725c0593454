"""GLB and BVH writers: structure parsed by hand, skinning re-evaluated from the written bytes."""

from __future__ import annotations

import itertools
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from skelgen4d.data_schemas.motion import SkeletonMotion
from skelgen4d.data_schemas.rig import Rig
from skelgen4d.models.transforms import (
    axis_angle_to_matrix,
    chain_world_transforms,
    compose_trs,
    euler_to_matrix,
    quaternion_to_matrix,
)
from skelgen4d.tasks.export.bvh_writer import bvh_text, matrix_to_euler, write_bvh
from skelgen4d.tasks.export.gltf_writer import build_skinned_glb, top_influences, write_skinned_glb
from skelgen4d.tasks.ingest.gltf_appearance import Appearance

COMPONENT_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# ------------------------------------------------------------------------------------------
# A tiny GLB parser (struct + json + numpy), independent of the project's reader
# ------------------------------------------------------------------------------------------


def parse_glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    json_len, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A and json_len % 4 == 0
    doc = json.loads(data[20 : 20 + json_len])
    bin_at = 20 + json_len
    bin_len, bin_type = struct.unpack_from("<II", data, bin_at)
    assert bin_type == 0x004E4942 and bin_len % 4 == 0 and bin_at + 8 + bin_len == len(data)
    return doc, data[bin_at + 8 : bin_at + 8 + bin_len]


def accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(COMPONENT_DTYPES[acc["componentType"]])
    width = WIDTHS[acc["type"]]
    start = view["byteOffset"] + acc.get("byteOffset", 0)
    count = acc["count"] * width
    assert "byteStride" not in view
    assert start + count * dtype.itemsize <= view["byteOffset"] + view["byteLength"]
    return np.frombuffer(binary, dtype=dtype, count=count, offset=start).reshape(acc["count"], width)


def sample_node_trs(doc: dict, binary: bytes, animation: int | None, frame: int) -> np.ndarray:
    """(nodes, 4, 4) local transforms at key ``frame`` of ``animation`` (rest TRS when None)."""
    nodes = doc["nodes"]
    t = np.array([n.get("translation", [0, 0, 0]) for n in nodes], dtype=np.float64)
    r = np.array([n.get("rotation", [0, 0, 0, 1]) for n in nodes], dtype=np.float64)
    if animation is not None:
        anim = doc["animations"][animation]
        for channel in anim["channels"]:
            sampler = anim["samplers"][channel["sampler"]]
            values = accessor(doc, binary, sampler["output"])
            node, path = channel["target"]["node"], channel["target"]["path"]
            if path == "translation":
                t[node] = values[frame]
            elif path == "rotation":
                r[node] = values[frame]
    return compose_trs(t, quaternion_to_matrix(r))


def node_world(doc: dict, local: np.ndarray) -> np.ndarray:
    parent = {c: i for i, n in enumerate(doc["nodes"]) for c in n.get("children", [])}
    world = np.empty_like(local)
    done: dict[int, np.ndarray] = {}

    def get(i: int) -> np.ndarray:
        if i not in done:
            done[i] = local[i] if i not in parent else get(parent[i]) @ local[i]
        return done[i]

    for i in range(len(local)):
        world[i] = get(i)
    return world


def skinned_from_file(doc: dict, binary: bytes, animation: int | None, frame: int) -> np.ndarray:
    prim = doc["meshes"][0]["primitives"][0]
    skin = doc["skins"][0]
    positions = accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    joints = accessor(doc, binary, prim["attributes"]["JOINTS_0"]).astype(np.int64)
    weights = accessor(doc, binary, prim["attributes"]["WEIGHTS_0"]).astype(np.float64)
    ibm = accessor(doc, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)
    world = node_world(doc, sample_node_trs(doc, binary, animation, frame))
    joint_mats = world[skin["joints"]] @ ibm
    homo = np.concatenate([positions, np.ones((len(positions), 1))], axis=1)
    out = np.zeros_like(positions)
    for k in range(4):
        out += weights[:, k : k + 1] * np.einsum("nab,nb->na", joint_mats[joints[:, k]], homo)[:, :3]
    return out


def rig_lbs(rig: Rig, world: np.ndarray) -> np.ndarray:
    """The Rig convention: v_i = sum_k w_ik G_j B_j^-1 r_i, for (J, 4, 4) world transforms."""
    skin = world @ np.linalg.inv(rig.bind_matrices)
    homo = np.concatenate([rig.rest_vertices.astype(np.float64), np.ones((len(rig.rest_vertices), 1))], axis=1)
    out = np.zeros((len(homo), 3))
    for k in range(rig.weights.shape[1]):
        out += rig.weights[:, k : k + 1] * np.einsum("nab,nb->na", skin[rig.weight_indices[:, k]], homo)[:, :3]
    return out


# ------------------------------------------------------------------------------------------
# Fixtures: a 3-joint rig whose bind pose has rotations, and a motion that moves every joint
# ------------------------------------------------------------------------------------------


def tiny_rig_and_motion(frames: int = 6, seed: int = 0) -> tuple[Rig, np.ndarray, SkeletonMotion]:
    rng = np.random.default_rng(seed)
    parents = np.array([-1, 0, 1])
    offsets = np.array([[0.1, 0.5, -0.2], [0.0, 1.0, 0.0], [0.0, 0.8, 0.1]])
    bind_rot = axis_angle_to_matrix(rng.normal(scale=0.4, size=(3, 3)))
    bind = chain_world_transforms(compose_trs(offsets, bind_rot), parents)
    # A triangle strip around the chain: each vertex near one bone, weighted over 1..3 joints.
    along = np.linspace(0.0, 1.0, 12)
    centres = np.concatenate(
        [
            bind[j, :3, 3] + along[:, None] * (bind[min(j + 1, 2), :3, 3] - bind[j, :3, 3] + [0, 0.3 * (j == 2), 0])
            for j in range(3)
        ]
    )
    ring = np.array([[0.1, 0, 0], [-0.1, 0, 0.05]])
    vertices = (centres[:, None, :] + ring[None]).reshape(-1, 3)
    n = len(vertices)
    faces = np.array([[i, i + 1, i + 2] for i in range(n - 2)])
    weight_indices = np.stack([rng.permutation(3) for _ in range(n)])
    weights = rng.uniform(0.0, 1.0, size=(n, 3)) * (rng.uniform(size=(n, 3)) > 0.3)
    weights[:, 0] += 0.05
    weights /= weights.sum(axis=1, keepdims=True)
    rig = Rig(["root", "mid", "tip"], parents, bind, vertices, weight_indices, weights, method="test")
    rotations = axis_angle_to_matrix(rng.normal(scale=0.6, size=(frames, 3, 3)))
    translations = np.repeat(offsets[None], frames, axis=0)
    translations[:, 0] += rng.normal(scale=0.3, size=(frames, 3))  # root moves
    translations[:, 2] += np.linspace(0.0, 0.2, frames)[:, None]  # and one child slides
    motion = SkeletonMotion(["root", "mid", "tip"], parents, offsets, rotations, translations, fps=24.0)
    return rig, faces, motion


@pytest.fixture
def tiny() -> tuple[Rig, np.ndarray, SkeletonMotion]:
    return tiny_rig_and_motion()


# ------------------------------------------------------------------------------------------
# GLB
# ------------------------------------------------------------------------------------------


def test_glb_structure(tmp_path: Path, tiny) -> None:
    rig, faces, motion = tiny
    path = write_skinned_glb(tmp_path / "tiny.glb", rig, faces, motion, name="tiny", clip_name="wiggle")
    doc, binary = parse_glb(path.read_bytes())
    assert doc["asset"]["version"] == "2.0"
    assert list(tmp_path.iterdir()) == [path]  # atomic: no temp file left behind

    # Every bufferView 4-byte aligned; vertex attributes and indices carry their targets.
    prim = doc["meshes"][0]["primitives"][0]
    views = doc["bufferViews"]
    assert all(v["byteOffset"] % 4 == 0 for v in views)
    for name in ("POSITION", "NORMAL", "JOINTS_0", "WEIGHTS_0"):
        assert views[doc["accessors"][prim["attributes"][name]]["bufferView"]]["target"] == 34962
    assert views[doc["accessors"][prim["indices"]]["bufferView"]]["target"] == 34963
    joints_acc = doc["accessors"][prim["attributes"]["JOINTS_0"]]
    weights_acc = doc["accessors"][prim["attributes"]["WEIGHTS_0"]]
    assert (joints_acc["componentType"], joints_acc["type"]) == (5123, "VEC4")
    assert (weights_acc["componentType"], weights_acc["type"]) == (5126, "VEC4")

    # POSITION min/max present and exact.
    pos_acc = doc["accessors"][prim["attributes"]["POSITION"]]
    positions = accessor(doc, binary, prim["attributes"]["POSITION"])
    assert pos_acc["min"] == positions.min(axis=0).tolist() and pos_acc["max"] == positions.max(axis=0).tolist()
    np.testing.assert_array_equal(accessor(doc, binary, prim["indices"]).reshape(-1, 3), faces)
    normals = accessor(doc, binary, prim["attributes"]["NORMAL"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)

    # Skin: inverse bind matrices = inverse(bind), one per joint, joints in rig order.
    skin = doc["skins"][0]
    ibm_acc = doc["accessors"][skin["inverseBindMatrices"]]
    assert ibm_acc["count"] == rig.num_joints and ibm_acc["type"] == "MAT4"
    assert "target" not in views[ibm_acc["bufferView"]]
    ibm = accessor(doc, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    np.testing.assert_allclose(ibm @ rig.bind_matrices, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-5)
    joint_nodes = skin["joints"]
    assert [doc["nodes"][n]["name"] for n in joint_nodes] == rig.joint_names

    # Hierarchy: joints parented as the rig; the mesh node is a scene root without a transform.
    for j, node in enumerate(joint_nodes):
        children = doc["nodes"][node].get("children", [])
        assert sorted(children) == sorted(joint_nodes[c] for c in np.flatnonzero(rig.parents == j))
    mesh_node = next(i for i, n in enumerate(doc["nodes"]) if "mesh" in n)
    assert doc["nodes"][mesh_node]["skin"] == 0
    assert not {"translation", "rotation", "scale", "matrix"} & set(doc["nodes"][mesh_node])
    assert all(mesh_node not in n.get("children", []) for n in doc["nodes"])
    scene_nodes = doc["scenes"][doc["scene"]]["nodes"]
    assert mesh_node in scene_nodes and joint_nodes[0] in scene_nodes

    # Joint rest TRS: the offsets and the bind pose's local rotations.
    rest_world = node_world(doc, sample_node_trs(doc, binary, None, 0))[joint_nodes]
    np.testing.assert_allclose(rest_world[:, :3, :3], rig.bind_matrices[:, :3, :3], atol=1e-6)
    np.testing.assert_allclose([doc["nodes"][n]["translation"] for n in joint_nodes], motion.offsets, atol=1e-12)

    # Animation: one clip, LINEAR rotation + translation per joint, times k / fps with min/max.
    (anim,) = doc["animations"]
    assert anim["name"] == "wiggle"
    assert len(anim["channels"]) == 2 * rig.num_joints
    assert {(c["target"]["node"], c["target"]["path"]) for c in anim["channels"]} == {
        (n, p) for n in joint_nodes for p in ("rotation", "translation")
    }
    for sampler in anim["samplers"]:
        assert sampler["interpolation"] == "LINEAR"
        inp = doc["accessors"][sampler["input"]]
        times = accessor(doc, binary, sampler["input"])[:, 0]
        assert inp["min"] == [float(times.min())] and inp["max"] == [float(times.max())]
        np.testing.assert_allclose(times, np.arange(motion.frames) / motion.fps, atol=1e-6)
        assert "target" not in views[inp["bufferView"]]
    for channel in anim["channels"]:
        if channel["target"]["path"] == "rotation":
            q = accessor(doc, binary, anim["samplers"][channel["sampler"]]["output"])
            np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
            assert np.all(np.sum(q[1:] * q[:-1], axis=1) >= 0)  # no hemisphere flips between keys


def test_glb_skinning_matches_rig_lbs(tmp_path: Path, tiny) -> None:
    rig, faces, motion = tiny
    doc, binary = parse_glb(write_skinned_glb(tmp_path / "tiny.glb", rig, faces, motion).read_bytes())
    world = motion.world_transforms()
    scale = float(np.linalg.norm(np.ptp(rig.rest_vertices, axis=0)))
    for t in range(motion.frames):
        np.testing.assert_allclose(skinned_from_file(doc, binary, 0, t), rig_lbs(rig, world[t]), atol=1e-5 * scale)
    # The unanimated rest TRS is the bind pose: the rest mesh comes back unchanged.
    np.testing.assert_allclose(skinned_from_file(doc, binary, None, 0), rig.rest_vertices, atol=1e-5 * scale)


def test_glb_one_primitive_per_material(tiny) -> None:
    rig, faces, motion = tiny
    split = np.arange(len(faces)) % 3 - 1  # -1 (no material), 0, 1
    look = Appearance(
        texcoords=None,
        face_materials=split,
        materials=[{"name": "a"}, {"name": "b"}],
        textures=[],
        samplers=[],
        images=[],
    )
    doc, binary = parse_glb(build_skinned_glb(rig, faces, motion, appearance=look))
    prims = doc["meshes"][0]["primitives"]
    assert [doc["materials"][p["material"]]["name"] for p in prims] == ["a", "b", "skelgen4d_material"]
    back = [accessor(doc, binary, p["indices"]).reshape(-1, 3) for p in prims]
    np.testing.assert_array_equal(
        np.concatenate(back), np.concatenate([faces[split == 0], faces[split == 1], faces[split == -1]])
    )


def test_glb_named_clips_and_rest_only(tmp_path: Path, tiny) -> None:
    rig, faces, motion = tiny
    _, _, other = tiny_rig_and_motion(frames=9, seed=1)
    uvs = np.random.default_rng(0).uniform(size=(len(rig.rest_vertices), 2))
    look = Appearance(
        texcoords=uvs, face_materials=np.full(len(faces), -1), materials=[], textures=[], samplers=[], images=[]
    )
    doc, binary = parse_glb(build_skinned_glb(rig, faces, {"a": motion, "b": other}, appearance=look))
    assert [a["name"] for a in doc["animations"]] == ["a", "b"]
    np.testing.assert_allclose(
        accessor(doc, binary, doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]), uvs, atol=1e-7
    )
    world_b = other.world_transforms()
    np.testing.assert_allclose(skinned_from_file(doc, binary, 1, 8), rig_lbs(rig, world_b[8]), atol=1e-5)

    rest_doc, rest_bin = parse_glb(build_skinned_glb(rig, faces, None))
    assert "animations" not in rest_doc
    np.testing.assert_allclose(skinned_from_file(rest_doc, rest_bin, None, 0), rig.rest_vertices, atol=1e-5)

    with pytest.raises(ValueError, match="joints"):
        bad = SkeletonMotion(
            ["x", "mid", "tip"],
            motion.parents,
            motion.offsets,
            motion.local_rotations,
            motion.local_translations,
            fps=24.0,
        )
        build_skinned_glb(rig, faces, bad)


def test_glb_deterministic_and_multi_root(tiny) -> None:
    rig, faces, motion = tiny
    assert build_skinned_glb(rig, faces, motion) == build_skinned_glb(rig, faces, motion)
    # Two roots: an identity "armature" node becomes their common parent (skins need one root).
    parents = np.array([-1, -1, 1])
    two = Rig(
        rig.joint_names,
        parents,
        chain_world_transforms(compose_trs(motion.offsets, np.eye(3)), parents),
        rig.rest_vertices,
        rig.weight_indices,
        rig.weights,
    )
    m2 = SkeletonMotion(
        rig.joint_names, parents, motion.offsets, motion.local_rotations, motion.local_translations, fps=24.0
    )
    doc, binary = parse_glb(build_skinned_glb(two, faces, m2))
    armature = next(i for i, n in enumerate(doc["nodes"]) if n["name"] == "armature")
    assert armature in doc["scenes"][0]["nodes"] and doc["skins"][0]["skeleton"] == armature
    np.testing.assert_allclose(skinned_from_file(doc, binary, 0, 3), rig_lbs(two, m2.world_transforms()[3]), atol=1e-5)


def test_top_influences_truncates_and_renormalises() -> None:
    idx = np.array([[0, 1, 2, 3, 4, 5], [2, 2, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]])
    w = np.array([[0.05, 0.3, 0.1, 0.2, 0.25, 0.1], [0.5, 0.5, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]])
    joints, kept = top_influences(idx, w)
    assert joints.dtype == np.uint16 and kept.dtype == np.float32
    np.testing.assert_array_equal(joints[0], [1, 4, 3, 2])
    np.testing.assert_allclose(kept[0], np.array([0.3, 0.25, 0.2, 0.1]) / 0.85, rtol=1e-6)
    np.testing.assert_array_equal(joints[1], [2, 0, 0, 0])  # a repeated joint is merged
    np.testing.assert_allclose(kept[1], [1, 0, 0, 0])
    np.testing.assert_allclose(kept.sum(axis=1), 1.0, atol=1e-7)  # even a weightless vertex


def test_gltf_reader_round_trip(tmp_path: Path, tiny) -> None:
    gltf = pytest.importorskip("skelgen4d.tasks.ingest.gltf")
    from skelgen4d.tasks.ingest.base import SampleSpec

    rig, faces, motion = tiny
    path = write_skinned_glb(tmp_path / "tiny.glb", rig, faces, motion)
    result = gltf.read_gltf(path, SampleSpec(fps=motion.fps, frames=None))
    expected = np.stack([rig_lbs(rig, w) for w in motion.world_transforms()])
    diagonal = float(np.linalg.norm(np.ptp(expected[0], axis=0)))
    assert result.sequence.frames == motion.frames
    np.testing.assert_allclose(result.sequence.vertices, expected, atol=1e-5 * diagonal)
    np.testing.assert_array_equal(result.sequence.faces, faces)


# ------------------------------------------------------------------------------------------
# BVH
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", ["".join(p) for p in itertools.permutations("XYZ")])
def test_matrix_to_euler_inverts_euler_to_matrix(order: str) -> None:
    rng = np.random.default_rng(3)
    rotations = axis_angle_to_matrix(rng.normal(scale=1.5, size=(200, 3)))
    np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(rotations, order), order), rotations, atol=1e-12)
    # Gimbal lock: middle angle +-90 degrees.
    angles = rng.uniform(-180, 180, size=(20, 3))
    angles[:, 1] = rng.choice([-90.0, 90.0], size=20)
    locked = euler_to_matrix(angles, order)
    np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(locked, order), order), locked, atol=1e-9)


def test_bvh_text_layout(tiny) -> None:
    _, _, motion = tiny
    text = bvh_text(motion, order="ZXY")
    lines = [line.strip() for line in text.splitlines()]
    assert lines[0] == "HIERARCHY" and lines[1] == "ROOT root"
    channels = [line for line in lines if line.startswith("CHANNELS")]
    assert channels[0] == "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
    assert channels[1] == "CHANNELS 3 Zrotation Xrotation Yrotation"  # "mid" keeps its offset
    assert channels[2].startswith("CHANNELS 6")  # "tip" slides, so it gets positions too
    assert lines.count("End Site") == 1
    assert f"Frames: {motion.frames}" in lines
    frame_time = next(line for line in lines if line.startswith("Frame Time:"))
    assert float(frame_time.split(":")[1]) == pytest.approx(1 / 24.0, abs=1e-8)
    motion_rows = lines[lines.index("MOTION") + 3 :]
    assert len(motion_rows) == motion.frames and all(len(r.split()) == 15 for r in motion_rows)


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX"])
def test_bvh_round_trip(tmp_path: Path, tiny, order: str) -> None:
    bvh = pytest.importorskip("skelgen4d.tasks.ingest.bvh")
    _, _, motion = tiny
    path = write_bvh(tmp_path / "tiny.bvh", motion, order=order)
    back = bvh.read_bvh(path)
    assert back.joint_names == motion.joint_names and back.frames == motion.frames
    np.testing.assert_array_equal(back.parents, motion.parents)
    assert back.fps == pytest.approx(motion.fps, rel=1e-7)
    np.testing.assert_allclose(back.offsets, motion.offsets, atol=1e-8)
    size = float(np.abs(motion.global_positions()).max())
    np.testing.assert_allclose(back.global_positions(), motion.global_positions(), atol=1e-6 * size)
    np.testing.assert_allclose(back.local_rotations, motion.local_rotations, atol=1e-6)


def test_bvh_depth_first_order_and_names(tmp_path: Path) -> None:
    bvh = pytest.importorskip("skelgen4d.tasks.ingest.bvh")
    # Breadth-first joint order (parents first, but not depth-first) and a name with a space.
    names = ["Hips", "Left Leg", "RightLeg", "LeftFoot", "RightFoot"]
    parents = np.array([-1, 0, 0, 1, 2])
    offsets = np.array([[0, 0, 0], [0.1, -0.1, 0], [-0.1, -0.1, 0], [0, -0.4, 0], [0, -0.4, 0]], dtype=float)
    rotations = axis_angle_to_matrix(np.random.default_rng(5).normal(scale=0.5, size=(4, 5, 3)))
    motion = SkeletonMotion(names, parents, offsets, rotations, np.repeat(offsets[None], 4, axis=0), fps=30.0)
    back = bvh.read_bvh(write_bvh(tmp_path / "bf.bvh", motion, end_sites={"LeftFoot": np.array([0, 0, 0.1])}))
    assert back.joint_names == ["Hips", "Left_Leg", "LeftFoot", "RightLeg", "RightFoot"]
    perm = [0, 1, 3, 2, 4]
    np.testing.assert_allclose(back.global_positions(), motion.global_positions()[:, perm], atol=1e-7)
    assert "OFFSET 0.00000000 0.00000000 0.10000000" in (tmp_path / "bf.bvh").read_text()
