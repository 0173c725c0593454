"""glTF reader: hand-computed positions on the small Khronos samples, invariants on the large ones."""

from __future__ import annotations

import base64
import json
import math
import struct

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.models.transforms import linear_blend_skinning
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.gltf import animation_names, load_gltf_document, read_accessor, read_gltf


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# --- SimpleSkin: two joints, the second at y=1 rotating about z ------------------------------------

SIMPLE_SKIN_POSITIONS = np.array([[x, y, 0.0] for y in (0.0, 0.5, 1.0, 1.5, 2.0) for x in (-0.5, 0.5)])
SIMPLE_SKIN_W1 = np.repeat([0.0, 0.25, 0.5, 0.75, 1.0], 2)  # weight of joint 1; joint 0 gets the rest


@pytest.mark.parametrize("t, key, fraction", [(1.0, 2, 1.0), (0.25, 1, 0.5), (4.0, 8, 1.0)])
def test_simple_skin_matches_hand_computed_lbs(shared_file, t, key, fraction):
    path = shared_file("gltf/SimpleSkin.gltf")
    doc = load_gltf_document(path)
    quats = read_accessor(doc, doc.json["animations"][0]["samplers"][0]["output"])
    angle = fraction * 2 * math.degrees(math.atan2(quats[key, 2], quats[key, 3]))  # keys rotate about z
    result = read_gltf(path, SampleSpec(fps=4, frames=None))
    frame = round(t * 4)
    pivot = np.array([0.0, 1.0, 0.0])
    moved = (SIMPLE_SKIN_POSITIONS - pivot) @ rot_z(angle).T + pivot
    expected = (1 - SIMPLE_SKIN_W1)[:, None] * SIMPLE_SKIN_POSITIONS + SIMPLE_SKIN_W1[:, None] * moved
    np.testing.assert_allclose(result.sequence.vertices[frame], expected, atol=2e-5)  # keys are not quite unit
    assert result.rig is not None and result.rig.num_joints == 2


def test_rigged_simple_file_rig_reproduces_sequence(shared_file):
    result = read_gltf(shared_file("gltf/RiggedSimple.glb"), SampleSpec(frames=None))
    rig, motion = result.rig, result.motion
    mats = motion.world_transforms() @ np.linalg.inv(rig.bind_matrices)
    rest = np.broadcast_to(rig.rest_vertices, (motion.frames,) + rig.rest_vertices.shape)
    recon = linear_blend_skinning(rest, mats, rig.weight_indices, rig.weights)
    diag = np.linalg.norm(np.ptp(result.sequence.vertices[0], axis=0))
    assert np.abs(recon - result.sequence.vertices).max() < 1e-5 * diag
    np.testing.assert_allclose(rig.weights.sum(axis=1), 1.0, atol=1e-5)


# --- BoxAnimated: node translation + rotation, no skin ---------------------------------------------


def test_box_animated_node_transforms(shared_file):
    path = shared_file("gltf/BoxAnimated.glb")
    doc = load_gltf_document(path)
    base = read_accessor(doc, doc.json["meshes"][0]["primitives"][0]["attributes"]["POSITION"])
    fps = 8  # t = 1.875 s is frame 15
    result = read_gltf(path, SampleSpec(fps=fps, frames=None))
    # Scene roots are [3, 0]: node 3's static mesh (224 vertices) comes first.
    static = 224
    v = result.sequence.vertices
    animated = v[:, static:]
    assert animated.shape[1] == base.shape[0]
    # At 1.875 s the translation holds at (0, 2.52, 0) and the rotation is halfway between the keys
    # (0, 0, 0, -1) and (1, 0, 0, 4.5e-11): their dot product is slightly negative, so the shortest
    # path (as three.js and the glTF appendix take it) is +90 deg about x: (x, y, z) -> (x, -z, y).
    expected = np.stack([base[:, 0], -base[:, 2], base[:, 1]], axis=1) + [0.0, 2.52, 0.0]
    np.testing.assert_allclose(animated[15], expected, atol=1e-4)
    # Before the rotation's first key (1.25 s) the first key value holds; at 0.625 s the translation
    # is halfway up.
    np.testing.assert_allclose(animated[5], base + [0.0, 1.26, 0.0], atol=1e-4)
    # The second mesh is static.
    assert np.ptp(v[:, :static], axis=0).max() < 1e-6


# --- InterpolationTest: STEP, LINEAR and CUBICSPLINE on scale, rotation, translation ---------------


def _node_vertices(doc, result, node_index):
    """Slice of the sequence that belongs to one mesh node (vertex order: scene depth-first)."""
    order = [n for n in doc.json["scenes"][0]["nodes"]]  # all roots, no children in this file
    start = 0
    for n in order:
        node = doc.json["nodes"][n]
        if "mesh" not in node:
            continue
        count = sum(
            doc.json["accessors"][p["attributes"]["POSITION"]]["count"]
            for p in doc.json["meshes"][node["mesh"]]["primitives"]
        )
        if n == node_index:
            local = np.concatenate(
                [
                    read_accessor(doc, p["attributes"]["POSITION"])
                    for p in doc.json["meshes"][node["mesh"]]["primitives"]
                ]
            )
            return result.sequence.vertices[:, start : start + count], local
        start += count
    raise AssertionError(node_index)


@pytest.mark.parametrize(
    "clip, node, t48, expected_scale",
    [
        ("Step Scale", 0, 31, 0.5),  # between keys 10/24 and 21/24: the earlier key holds
        ("Step Scale", 0, 42, 1.0),  # at a key, that key's value
        ("Linear Scale", 3, 31, 0.75),  # halfway between 0.5 and 1.0
        ("CubicSpline Scale", 4, 31, 0.75),  # zero tangents: Hermite halfway is the mean
        ("CubicSpline Scale", 4, 26, None),
    ],
)
def test_interpolation_scale(shared_file, clip, node, t48, expected_scale):
    path = shared_file("gltf/InterpolationTest.glb")
    doc = load_gltf_document(path)
    result = read_gltf(path, SampleSpec(fps=48, frames=None, clip=clip))
    verts, local = _node_vertices(doc, result, node)
    translation = np.array(doc.json["nodes"][node].get("translation", [0, 0, 0]))
    if expected_scale is None:  # Hermite basis with zero tangents, u = (26-20)/22
        u = 6 / 22
        expected_scale = (2 * u**3 - 3 * u**2 + 1) * 0.5 + (-2 * u**3 + 3 * u**2) * 1.0
    np.testing.assert_allclose(verts[t48], local * expected_scale + translation, atol=1e-5)


def test_interpolation_rotation(shared_file):
    path = shared_file("gltf/InterpolationTest.glb")
    doc = load_gltf_document(path)
    # LINEAR: slerp halfway between -45 and -90 deg about z is -67.5 deg.
    result = read_gltf(path, SampleSpec(fps=48, frames=None, clip="Linear Rotation"))
    verts, local = _node_vertices(doc, result, 7)
    t7 = np.array(doc.json["nodes"][7]["translation"])
    np.testing.assert_allclose(verts[31], local @ rot_z(-67.5).T + t7, atol=1e-5)
    # STEP: -45 deg between keys.
    result = read_gltf(path, SampleSpec(fps=48, frames=None, clip="Step Rotation"))
    verts, local = _node_vertices(doc, result, 5)
    np.testing.assert_allclose(verts[31], local @ rot_z(-45).T + doc.json["nodes"][5]["translation"], atol=1e-5)
    # CUBICSPLINE with the file's tangents: Hermite at u = 1/2, then normalised.
    anim = doc.json["animations"][animation_names(doc).index("CubicSpline Rotation")]
    sampler = anim["samplers"][anim["channels"][0]["sampler"]]
    keys = read_accessor(doc, sampler["input"])[:, 0]
    out = read_accessor(doc, sampler["output"])
    span = keys[2] - keys[1]
    q = 0.5 * out[4] + 0.125 * span * out[5] + 0.5 * out[7] - 0.125 * span * out[6]
    q /= np.linalg.norm(q)
    angle = 2 * math.degrees(math.atan2(q[2], q[3]))
    t = (keys[1] + keys[2]) / 2
    result = read_gltf(path, SampleSpec(fps=1 / t, frames=2, clip="CubicSpline Rotation"))
    verts, local = _node_vertices(doc, result, 6)
    np.testing.assert_allclose(verts[1], local @ rot_z(angle).T + doc.json["nodes"][6]["translation"], atol=1e-5)


@pytest.mark.parametrize(
    "clip, node, expected_y",
    [("Step Translation", 8, 10.0), ("Linear Translation", 10, 8.0), ("CubicSpline Translation", 9, 8.0)],
)
def test_interpolation_translation(shared_file, clip, node, expected_y):
    path = shared_file("gltf/InterpolationTest.glb")
    doc = load_gltf_document(path)
    keys = {
        "Step Translation": (0.458333, 0.833333),
        "Linear Translation": (0.416667, 0.833333),
        "CubicSpline Translation": (0.416667, 0.833333),
    }[clip]
    t = sum(keys) / 2  # halfway between keys valued 10 and 6 (zero cubic tangents: the mean)
    result = read_gltf(path, SampleSpec(fps=1 / t, frames=2, clip=clip))
    verts, local = _node_vertices(doc, result, node)
    x = doc.json["nodes"][node]["translation"][0]
    np.testing.assert_allclose(verts[1], local + [x, expected_y, 0.0], atol=1e-3)


# --- AnimatedMorphCube: animated morph weights ------------------------------------------------------


def test_animated_morph_cube(shared_file):
    path = shared_file("gltf/AnimatedMorphCube.glb")
    doc = load_gltf_document(path)
    prim = doc.json["meshes"][0]["primitives"][0]
    base = read_accessor(doc, prim["attributes"]["POSITION"])
    deltas = [read_accessor(doc, t["POSITION"]) for t in prim["targets"]]
    sampler = doc.json["animations"][0]["samplers"][0]
    keys = read_accessor(doc, sampler["input"])[:, 0]
    weights = read_accessor(doc, sampler["output"]).reshape(len(keys), -1)
    k = 45
    result = read_gltf(path, SampleSpec(fps=1 / keys[k], frames=2))
    morphed = base + weights[k, 0] * deltas[0] + weights[k, 1] * deltas[1]
    # Node: rotation (0, .7071, -.7071, 0) (180 deg about (0,1,-1)/sqrt2) and scale 100.
    axis = np.array([0.0, 1.0, -1.0]) / math.sqrt(2)
    rot = 2 * np.outer(axis, axis) - np.eye(3)
    np.testing.assert_allclose(result.sequence.vertices[1], 100 * morphed @ rot.T, atol=1e-3)
    assert weights[k].sum() > 0.1  # the chosen key really morphs


# --- Large files: invariants ---------------------------------------------------------------------


@pytest.mark.parametrize("clip", ["Survey", "Walk", "Run"])
def test_fox_rigid_parts_and_continuity(shared_file, clip):
    result = read_gltf(shared_file("gltf/Fox.glb"), SampleSpec(clip=clip, frames=None))
    v = result.sequence.vertices.astype(np.float64)
    rig = result.rig
    assert v.shape[1] == 1728 and rig.num_joints == 24 and np.isfinite(v).all()
    single = rig.weights.max(axis=1) > 0.999
    joint = rig.weight_indices[np.arange(len(v[0])), rig.weights.argmax(axis=1)]
    diag = np.linalg.norm(np.ptp(v[0], axis=0))
    checked = 0
    for j in np.unique(joint[single]):
        members = np.flatnonzero(single & (joint == j))[:50]
        if len(members) < 3:
            continue
        d = np.linalg.norm(v[:, members, None] - v[:, None, members], axis=-1)  # (T, m, m)
        assert np.abs(d - d[0]).max() < 1e-4 * diag, f"joint {j} not rigid"
        checked += 1
    assert checked >= 3
    step = np.linalg.norm(np.diff(v, axis=0), axis=-1).max()
    assert step < 0.1 * diag


@pytest.mark.parametrize("name", ["RiggedFigure.glb", "RecursiveSkeletons.glb", "MorphStressTest.glb"])
def test_large_files_read_finite_and_continuous(shared_file, name):
    result = read_gltf(shared_file(f"gltf/{name}"), SampleSpec(frames=None))
    v = result.sequence.vertices
    assert np.isfinite(v).all() and v.shape[0] > 1
    diag = np.linalg.norm(np.ptp(v[0], axis=0))
    assert np.linalg.norm(np.diff(v, axis=0), axis=-1).max() < 0.25 * diag


def test_default_sampling_is_24_frames_at_30fps(shared_file):
    result = read_gltf(shared_file("gltf/Fox.glb"))
    assert result.sequence.frames == 24 and result.clip == "Survey"
    np.testing.assert_allclose(np.diff(result.sequence.times), 1 / 30)
    assert read_gltf(shared_file("gltf/Fox.glb"), SampleSpec(clip=2)).clip == "Run"


# --- Synthetic files: sparse, normalised, external buffers, bad input -------------------------------


def tiny_gltf(
    positions: np.ndarray,
    extra_accessors: dict | None = None,
    animate: bool = True,
    external: str | None = None,
    sparse: bool = False,
) -> tuple[dict, bytes]:
    """A one-triangle glTF with a translation animation; returns (json, buffer bytes)."""
    positions = np.asarray(positions, dtype=np.float32)
    keys = np.array([0.0, 1.0], dtype=np.float32)
    values = np.array([[0, 0, 0], [1, 2, 3]], dtype=np.float32)
    blob = positions.tobytes() + keys.tobytes() + values.tobytes()
    views = [
        {"buffer": 0, "byteOffset": 0, "byteLength": positions.nbytes},
        {"buffer": 0, "byteOffset": positions.nbytes, "byteLength": 8},
        {"buffer": 0, "byteOffset": positions.nbytes + 8, "byteLength": 24},
    ]
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": len(positions), "type": "VEC3"},
        {"bufferView": 1, "componentType": 5126, "count": 2, "type": "SCALAR"},
        {"bufferView": 2, "componentType": 5126, "count": 2, "type": "VEC3"},
    ]
    mesh = {"primitives": [{"attributes": {"POSITION": 0}}]}
    if sparse:  # a morph target given only as sparse entries, and normalised ubyte weights
        idx = np.array([1], dtype=np.uint16).tobytes() + b"\0\0"
        val = np.array([0, 0, 5], dtype=np.float32).tobytes()
        start = len(blob)
        blob += idx + val
        views += [
            {"buffer": 0, "byteOffset": start, "byteLength": 2},
            {"buffer": 0, "byteOffset": start + 4, "byteLength": 12},
        ]
        accessors.append(
            {
                "componentType": 5126,
                "count": len(positions),
                "type": "VEC3",
                "sparse": {
                    "count": 1,
                    "indices": {"bufferView": 3, "componentType": 5123},
                    "values": {"bufferView": 4},
                },
            }
        )
        wstart = len(blob)
        blob += np.array([0, 255], dtype=np.uint8).tobytes() + b"\0\0"
        views.append({"buffer": 0, "byteOffset": wstart, "byteLength": 2})
        accessors.append({"bufferView": 5, "componentType": 5121, "normalized": True, "count": 2, "type": "SCALAR"})
        mesh["primitives"][0]["targets"] = [{"POSITION": 3}]
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [mesh],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [
            {"byteLength": len(blob)}
            | (
                {"uri": external}
                if external
                else {"uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}
            )
        ],
    }
    if animate:
        samplers = [{"input": 1, "output": 2}]
        channels = [{"sampler": 0, "target": {"node": 0, "path": "translation"}}]
        if sparse:
            samplers.append({"input": 1, "output": 4})
            channels.append({"sampler": 1, "target": {"node": 0, "path": "weights"}})
        doc["animations"] = [{"samplers": samplers, "channels": channels}]
    if extra_accessors:
        doc["accessors"][0].update(extra_accessors)
    return doc, blob


TRIANGLE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])


def test_external_buffer_and_linear_translation(tmp_path):
    doc, blob = tiny_gltf(TRIANGLE, external="tri.bin")
    (tmp_path / "tri.bin").write_bytes(blob)
    (tmp_path / "tri.gltf").write_text(json.dumps(doc))
    result = read_gltf(tmp_path / "tri.gltf", SampleSpec(fps=2, frames=3))
    np.testing.assert_allclose(result.sequence.vertices[1], TRIANGLE + [0.5, 1.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(result.sequence.vertices[2], TRIANGLE + [1, 2, 3], atol=1e-6)
    assert result.sequence.faces.tolist() == [[0, 1, 2]] and result.rig is None


def test_sparse_morph_target_and_normalized_weights(tmp_path):
    doc, _ = tiny_gltf(TRIANGLE, sparse=True)
    (tmp_path / "m.gltf").write_text(json.dumps(doc))
    v = read_gltf(tmp_path / "m.gltf", SampleSpec(fps=2, frames=3)).sequence.vertices
    np.testing.assert_allclose(v[1, 1], [1 + 0.5, 1.0, 1.5 + 2.5], atol=1e-5)  # weight 0.5 of +5 z
    np.testing.assert_allclose(v[2, 0], [1, 2, 3], atol=1e-5)  # vertex 0 untouched by the target


def _glb(doc: dict, blob: bytes) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _bad_files(tmp_path, shared_file=None):
    doc, blob = tiny_gltf(TRIANGLE)
    nan_doc, nan_blob = tiny_gltf(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]))
    static_doc, static_blob = tiny_gltf(TRIANGLE, animate=False)
    for d in (doc, nan_doc, static_doc):
        d["buffers"][0].pop("uri")
    good = _glb(doc, blob)
    out_of_range, _ = tiny_gltf(TRIANGLE, extra_accessors={"count": 1000})
    return {
        "empty.glb": (b"", "empty file"),
        "garbage.glb": (b"\x00\x01garbage" * 10, "not glTF"),
        "wrong_magic.glb": (b"gLTf" + good[4:], "not glTF"),
        "truncated.glb": (good[: len(good) // 2], "truncated"),
        "out_of_range.gltf": (json.dumps(out_of_range).encode(), "past bufferViews"),
        "nan.glb": (_glb(nan_doc, nan_blob), "non-finite"),
        "static.glb": (_glb(static_doc, static_blob), "no animation"),
        "version1.gltf": (json.dumps({"asset": {"version": "1.0"}}).encode(), "version"),
        "huge.gltf": (json.dumps(tiny_gltf(TRIANGLE, extra_accessors={"count": 10**12})[0]).encode(), "absurd"),
    }


@pytest.mark.parametrize("name", list(_bad_files(None).keys()))
def test_bad_input_gives_clear_error(tmp_path, name):
    data, expected = _bad_files(tmp_path)[name]
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        read_gltf(path)
    message = str(info.value)
    assert str(path) in message and expected in message, message


def test_missing_clip_is_named(shared_file):
    with pytest.raises(InputError, match=r"no clip named 'Fly'.*Survey, Walk, Run"):
        read_gltf(shared_file("gltf/Fox.glb"), SampleSpec(clip="Fly"))


def test_static_mesh_allowed_when_asked(tmp_path):
    doc, _ = tiny_gltf(TRIANGLE, animate=False)
    (tmp_path / "s.gltf").write_text(json.dumps(doc))
    result = read_gltf(tmp_path / "s.gltf", require_animation=False)
    assert result.sequence.frames == 1
