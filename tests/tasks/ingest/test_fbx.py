"""Binary FBX reader: reference frames from ufbx, real files, synthetic files and bad input."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.models.transforms import axis_rotation
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.fbx import (
    KTIME_PER_SECOND,
    fbx_euler_to_matrix,
    parse_fbx_nodes,
    read_fbx,
    triangulate_polygons,
)

TOLERANCE = 1e-4  # of the reference frame's bounding-box diagonal


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _read_obj(path: Path) -> tuple[np.ndarray, list[list[int]]]:
    """(V, 3) positions and 0-based polygon corner lists of an OBJ file."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(c.split("/")[0]) - 1 for c in line.split()[1:]])
    return np.asarray(verts), faces


def _diag(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def _fbx_polygons(path: Path) -> list[frozenset[int]]:
    """Corner sets of the first geometry's polygons, straight from the file's records."""
    _, nodes = parse_fbx_nodes(path)
    objects = next(n for n in nodes if n.name == "Objects")
    pvi = next(g for g in objects.find_all("Geometry") if g.find("PolygonVertexIndex") is not None).value(
        "PolygonVertexIndex"
    )
    ends = np.flatnonzero(pvi < 0)
    corners = np.where(pvi < 0, ~pvi, pvi)
    return [frozenset(c.tolist()) for c in np.split(corners, ends[:-1] + 1)]


def _rig_lbs(result) -> np.ndarray:
    """(T, N, 3) the Rig's LBS driven by the SkeletonMotion's world transforms."""
    rig = result.rig
    mats = result.motion.world_transforms() @ np.linalg.inv(rig.bind_matrices)[None]
    per_vertex = np.einsum("nk,tnkij->tnij", rig.weights.astype(np.float64), mats[:, rig.weight_indices])
    return (
        np.einsum("tnij,nj->tni", per_vertex[..., :3, :3], rig.rest_vertices.astype(np.float64))
        + per_vertex[..., :3, 3]
    )


# --------------------------------------------------------------------------------------------
# ground truth: ufbx reference frames
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("frame", [10, 18])
def test_maya_dual_quaternion_blend_matches_reference(shared_file, frame):
    path = shared_file("fbx/ufbx/maya_dq_weights_7500_binary.fbx")
    ref, _ = _read_obj(shared_file(f"fbx/ufbx/maya_dq_weights_{frame}.obj"))
    # The stack starts at 1/24 s, so sample k is at (1 + k) / 24 s.
    result = read_fbx(path, SampleSpec(fps=24.0, frames=18))
    assert result.reader == "fbx" and result.clip == "Take 001"
    k = frame - 1
    assert result.sequence.times[k] == pytest.approx(frame / 24.0)
    got = result.sequence.vertices[k].astype(np.float64)
    assert got.shape == ref.shape == (674, 3)  # one output vertex per control point, same order
    err = np.linalg.norm(got - ref, axis=1).max() / _diag(ref)
    assert err < TOLERANCE, f"max error {err:.2e} of the diagonal"
    assert result.rig is not None and result.rig.extra["skinning"] == "blend"


def test_max_transformed_skin_matches_reference(shared_file):
    path = shared_file("fbx/ufbx/max_transformed_skin_7500_binary.fbx")
    result = read_fbx(path, SampleSpec(fps=30.0, frames=16))
    polygons = _fbx_polygons(path)
    mapping = None
    for frame in (5, 15):
        ref, ref_faces = _read_obj(shared_file(f"fbx/ufbx/max_transformed_skin_{frame}.obj"))
        assert result.sequence.times[frame] == pytest.approx(frame / 30.0)
        got = result.sequence.vertices[frame].astype(np.float64)
        assert got.shape == ref.shape == (90, 3)
        if mapping is None:
            # 3ds Max wrote the OBJ in its own vertex order ("ufbx:bad_order"): map each OBJ vertex
            # to its nearest control point, then check the map is a bijection that carries the
            # OBJ faces onto the file's polygons, so it is the true correspondence.
            dist = np.linalg.norm(ref[:, None] - got[None], axis=2)
            mapping = dist.argmin(axis=1)
            assert len(set(mapping.tolist())) == len(ref)
            assert {frozenset(mapping[f].tolist()) for f in ref_faces} == set(polygons)
        err = np.linalg.norm(got[mapping] - ref, axis=1).max() / _diag(ref)
        assert err < TOLERANCE, f"frame {frame}: max error {err:.2e} of the diagonal"


def test_max_transformed_skin_rig_reproduces_sequence(shared_file):
    result = read_fbx(shared_file("fbx/ufbx/max_transformed_skin_7500_binary.fbx"), SampleSpec(fps=30.0, frames=None))
    seq = result.sequence
    assert seq.frames == 101  # 0 .. 3.33 s at 30 fps
    rig = result.rig
    assert rig.num_joints == 5 and rig.joint_names[0] == "Bone001"
    np.testing.assert_allclose(rig.weights.sum(axis=1), 1.0, atol=1e-5)
    lbs = _rig_lbs(result)
    assert np.linalg.norm(lbs - seq.vertices, axis=2).max() / _diag(seq.vertices[0]) < 1e-5


# --------------------------------------------------------------------------------------------
# other real files: read, sane counts
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "relative, points, joints, clip, frames",
    [
        ("fbx/assimp/animation_with_skeleton.fbx", 1058, 14, "Armature|ArmatureAction", 21),
        ("fbx/assimp/huesitos.fbx", 62, 9, "Armature|Action", 38),
        # 1,760 control points in 34 geometries, two of them instanced three times (+68).
        ("fbx/ufbx/blender_293_barbarian_7400_binary.fbx", 1828, None, "Armature|idle", 63),
    ],
)
def test_skinned_files(shared_file, relative, points, joints, clip, frames):
    result = read_fbx(shared_file(relative), SampleSpec(fps=24.0, frames=None))
    seq = result.sequence
    assert result.clip == clip
    assert seq.vertices.shape == (frames, points, 3)
    assert np.isfinite(seq.vertices).all()
    assert seq.faces.shape[0] > 0 and seq.faces.max() < points
    rig = result.rig
    assert rig is not None and rig.rest_vertices.shape == (points, 3)
    if joints is not None:
        assert rig.num_joints == joints
    np.testing.assert_allclose(rig.weights.sum(axis=1), 1.0, atol=1e-5)
    assert result.motion.joint_names == rig.joint_names and result.motion.frames == frames
    # Linear skins without animated blend shapes: the Rig and the motion reproduce the sequence.
    if "animated_blend_shapes" not in rig.extra:
        lbs = _rig_lbs(result)
        assert np.linalg.norm(lbs - seq.vertices, axis=2).max() / _diag(seq.vertices[0]) < 1e-5
    else:
        lbs = _rig_lbs(result)[:1]  # exact at the first sample, where the rest mesh was taken
        assert np.linalg.norm(lbs - seq.vertices[:1], axis=2).max() / _diag(seq.vertices[0]) < 1e-5


def test_barbarian_blend_shapes_move_vertices(shared_file):
    result = read_fbx(shared_file("fbx/ufbx/blender_293_barbarian_7400_binary.fbx"), SampleSpec(fps=24.0, frames=None))
    assert result.rig.extra["rigid_joints"] == "__static__"  # the unskinned scenery
    assert set(result.rig.extra["animated_blend_shapes"].split(",")) == {"hair", "body"}


def test_point_cache_file_follows_its_pc2(shared_file):
    """The FBX names its PC2 cache (object space, frames 40-50 at the file's 30 fps): the reader follows
    it, so frames 44 and 48 equal 3ds Max's world-space reference OBJs (matched as point sets)."""
    path = shared_file("mesh_sequences/ufbx_max_cache_box/max_cache_box_7500_binary.fbx")
    result = read_fbx(path, SampleSpec(fps=30.0, frames=None))
    seq = result.sequence
    assert seq.faces.shape == (1536, 3) and seq.vertices.shape[1] == 770
    assert result.rig is None and result.motion is None
    for frame in (44, 48):
        reference = _read_obj(shared_file(f"mesh_sequences/ufbx_max_cache_box/max_cache_box_{frame}.obj"))[0]
        ours = seq.vertices[frame].astype(np.float64)
        gap = np.sqrt(((reference[:, None] - ours[None]) ** 2).sum(-1)).min(axis=1).max()
        assert gap <= TOLERANCE * np.linalg.norm(np.ptp(reference, axis=0)), (frame, gap)
    assert np.abs(seq.vertices[44] - seq.vertices[48]).max() > 0.1  # it moves
    np.testing.assert_array_equal(seq.vertices[0], seq.vertices[40])  # before the cache: its first sample


def test_point_cache_reference_is_confined(shared_file, tmp_path):
    data = shared_file("mesh_sequences/ufbx_max_cache_box/max_cache_box_7500_binary.fbx").read_bytes()
    alone = tmp_path / "box.fbx"
    alone.write_bytes(data)  # the cache is not next to this copy
    with pytest.raises(InputError, match=r"vertex cache 'VertexCache_max_cache_box.pc2.pc2' file .* does not exist"):
        read_fbx(alone)
    (tmp_path / "max_cache_box_7500_binary_fpc").symlink_to(
        shared_file("mesh_sequences/ufbx_max_cache_box/max_cache_box_7500_binary_fpc")
    )
    with pytest.raises(InputError, match="leads outside the model's folder"):
        read_fbx(alone)


def test_clip_selection(shared_file):
    path = shared_file("fbx/assimp/huesitos.fbx")
    assert read_fbx(path, SampleSpec(frames=2, clip=0)).clip == "Armature|Action"
    assert read_fbx(path, SampleSpec(frames=2, clip="Armature|Action")).clip == "Armature|Action"
    with pytest.raises(InputError, match="no animation stack named"):
        read_fbx(path, SampleSpec(frames=2, clip="nope"))
    with pytest.raises(InputError, match="out of range"):
        read_fbx(path, SampleSpec(frames=2, clip=3))


def test_truncated_real_file(shared_file, tmp_path):
    data = shared_file("fbx/assimp/huesitos.fbx").read_bytes()
    for cut in (27, 1000, len(data) // 2, len(data) - 300):
        bad = tmp_path / f"cut{cut}.fbx"
        bad.write_bytes(data[:cut])
        with pytest.raises(InputError) as info:
            read_fbx(bad)
        assert str(bad) in str(info.value)


# --------------------------------------------------------------------------------------------
# synthetic files (no shared data needed)
# --------------------------------------------------------------------------------------------


def _prop(value) -> bytes:
    """Encode one property: (code, value) tuples, or str -> S."""
    if isinstance(value, str):
        raw = value.encode()
        return b"S" + struct.pack("<I", len(raw)) + raw
    code, v = value
    if code in "YCIFDL":
        return code.encode() + struct.pack({"Y": "<h", "C": "<?", "I": "<i", "F": "<f", "D": "<d", "L": "<q"}[code], v)
    dtype = {"f": "<f4", "d": "<f8", "l": "<i8", "i": "<i4"}[code]
    raw = np.asarray(v, dtype=dtype).tobytes()
    return code.encode() + struct.pack("<III", len(v), 0, len(raw)) + raw


def _node(name: str, props: list, children: list, offset: int, wide: bool) -> bytes:
    """One record at absolute ``offset`` (children given as (name, props, children) tuples)."""
    head = struct.Struct("<QQQB" if wide else "<IIIB")
    prop_bytes = b"".join(_prop(p) for p in props)
    body_start = offset + head.size + len(name) + len(prop_bytes)
    body = b""
    for child in children:
        body += _node(*child, offset=body_start + len(body), wide=wide)
    if children:
        body += b"\x00" * head.size
    end = body_start + len(body)
    return head.pack(end, len(props), len(prop_bytes), len(name)) + name.encode() + prop_bytes + body


def _fbx_file(records: list, version: int = 7400) -> bytes:
    wide = version >= 7500
    out = b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", version)
    for rec in records:
        out += _node(*rec, offset=len(out), wide=wide)
    return out + b"\x00" * (25 if wide else 13)


def _p(name: str, kind: str, *values) -> tuple:
    return ("P", [name, kind, "", "A", *values], [])


def _curve(oid: int, seconds: list[float], values: list[float], flag: int) -> tuple:
    ticks = [round(s * KTIME_PER_SECOND) for s in seconds]
    return (
        "AnimationCurve",
        [("L", oid), "\x00\x01AnimCurve", ""],
        [
            ("KeyTime", [("l", ticks)], []),
            ("KeyValueFloat", [("f", values)], []),
            ("KeyAttrFlags", [("i", [flag])], []),
            ("KeyAttrDataFloat", [("f", [0.0, 0.0, 0.0, 0.0])], []),
            ("KeyAttrRefCount", [("i", [len(values)])], []),
        ],
    )


def _synthetic_scene() -> list:
    """A quad + triangle under an animated model; scale comes only from the template."""
    vec = lambda name, x, y, z: _p(name, "Vector3D", ("D", x), ("D", y), ("D", z))  # noqa: E731
    definitions = (
        "Definitions",
        [],
        [
            (
                "ObjectType",
                ["Model"],
                [("PropertyTemplate", ["FbxNode"], [("Properties70", [], [vec("Lcl Scaling", 2.0, 2.0, 2.0)])])],
            )
        ],
    )
    points = [0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0, 2, 0, 0]
    objects = (
        "Objects",
        [],
        [
            (
                "Geometry",
                [("L", 10), "\x00\x01Geometry", "Mesh"],
                [("Vertices", [("d", points)], []), ("PolygonVertexIndex", [("i", [0, 1, 2, ~3, 1, 4, ~2])], [])],
            ),
            (
                "Model",
                [("L", 20), "box\x00\x01Model", "Mesh"],
                [("Properties70", [], [vec("Lcl Rotation", 0.0, 0.0, 90.0), _p("RotationActive", "bool", ("I", 1))])],
            ),
            (
                "AnimationStack",
                [("L", 30), "Take\x00\x01AnimStack", ""],
                [("Properties70", [], [_p("LocalStop", "KTime", ("L", KTIME_PER_SECOND))])],
            ),
            ("AnimationLayer", [("L", 31), "Base\x00\x01AnimLayer", ""], []),
            (
                "AnimationCurveNode",
                [("L", 32), "T\x00\x01AnimCurveNode", ""],
                [
                    (
                        "Properties70",
                        [],
                        [
                            _p("d|X", "Number", ("D", 0.0)),
                            _p("d|Y", "Number", ("D", 0.0)),
                            _p("d|Z", "Number", ("D", 3.0)),
                        ],
                    )
                ],
            ),
            _curve(33, [0.0, 1.0], [0.0, 10.0], 0x4),  # linear
            _curve(34, [0.0, 0.5], [0.0, 5.0], 0x2),  # constant (step)
        ],
    )
    conns = [("OO", 20, 0), ("OO", 10, 20), ("OO", 31, 30), ("OO", 32, 31)]
    conns_op = [("OP", 32, 20, "Lcl Translation"), ("OP", 33, 32, "d|X"), ("OP", 34, 32, "d|Y")]
    connections = (
        "Connections",
        [],
        [("C", [kind, ("L", a), ("L", b)], []) for kind, a, b in conns]
        + [("C", [k, ("L", a), ("L", b), p], []) for k, a, b, p in conns_op],
    )
    return [definitions, objects, connections]


@pytest.mark.parametrize("version", [7400, 7500])
def test_synthetic_animation_transform_and_triangulation(tmp_path, version):
    path = tmp_path / "synthetic.fbx"
    path.write_bytes(_fbx_file(_synthetic_scene(), version))
    result = read_fbx(path, SampleSpec(fps=4.0, frames=None))
    seq = result.sequence
    np.testing.assert_allclose(seq.times, [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(seq.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])
    assert result.rig is None and result.clip == "Take"
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], dtype=np.float64)
    rz = axis_rotation(np.radians(90.0), 2)
    for k, t in enumerate(seq.times):
        translation = np.array([10.0 * t, 5.0 if t >= 0.5 else 0.0, 3.0])  # linear X, step Y, static Z
        expected = translation + (2.0 * pts) @ rz.T  # template default scale 2
        np.testing.assert_allclose(seq.vertices[k], expected, atol=1e-5)


def test_fbx_euler_xyz_is_z_y_x_product():
    angles = np.array([10.0, 20.0, 30.0])
    rx, ry, rz = (axis_rotation(np.radians(a), i) for i, a in enumerate(angles))
    np.testing.assert_allclose(fbx_euler_to_matrix(angles, 0), rz @ ry @ rx, atol=1e-12)
    np.testing.assert_allclose(fbx_euler_to_matrix(angles, "ZXY"), ry @ rx @ rz, atol=1e-12)


def test_triangulate_fan_and_range_check():
    faces = triangulate_polygons(np.array([0, 1, 2, 3, ~4, 5, 6, ~7, 0, ~1]), 8, "x.fbx")
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [5, 6, 7]])
    with pytest.raises(InputError, match="out of range"):
        triangulate_polygons(np.array([0, 1, ~9]), 8, "x.fbx")


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def _expect_input_error(path: Path, data: bytes, match: str) -> None:
    path.write_bytes(data)
    with pytest.raises(InputError, match=match) as info:
        read_fbx(path)
    assert str(path) in str(info.value)


def test_empty_file(tmp_path):
    _expect_input_error(tmp_path / "empty.fbx", b"", "empty file")


def test_garbage_and_wrong_magic(tmp_path):
    rng = np.random.default_rng(1)
    _expect_input_error(tmp_path / "garbage.fbx", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(), "bad magic")
    good = _fbx_file(_synthetic_scene())
    _expect_input_error(tmp_path / "magic.fbx", b"Kaydara FBX Binarx" + good[18:], "bad magic")


def test_ascii_fbx_is_refused(tmp_path):
    text = b"; FBX 7.4.0 project file\n; ----\n\nFBXHeaderExtension:  {\n\tFBXHeaderVersion: 1003\n}\n"
    _expect_input_error(tmp_path / "ascii.fbx", text, "ASCII FBX is not supported")


def test_truncated_synthetic_file(tmp_path):
    data = _fbx_file(_synthetic_scene(), 7500)
    for cut in (30, 100, len(data) // 2, len(data) - 1):
        _expect_input_error(tmp_path / f"cut{cut}.fbx", data[:cut], "truncated|runs past|out-of-range|end offset")


def test_out_of_range_offset(tmp_path):
    header = b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", 7400)
    record = struct.pack("<IIIB", 10**9, 0, 0, 3) + b"Foo"
    _expect_input_error(tmp_path / "offset.fbx", header + record + b"\x00" * 13, "out-of-range end offset")


def test_absurd_array_size_is_refused_before_allocating(tmp_path):
    header = b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", 7400)
    prop = b"d" + struct.pack("<III", 2**31, 1, 4) + b"\x78\x9c\x03\x00"
    end = len(header) + 13 + 8 + len(prop)
    record = struct.pack("<IIIB", end, 1, len(prop), 8) + b"Vertices" + prop
    _expect_input_error(tmp_path / "huge.fbx", header + record + b"\x00" * 13, "absurd")


def test_no_mesh_is_an_input_error(tmp_path):
    scene = _synthetic_scene()
    scene[1] = ("Objects", [], [c for c in scene[1][2] if c[0] != "Geometry"])
    _expect_input_error(tmp_path / "nomesh.fbx", _fbx_file(scene), "no mesh geometry")


# --------------------------------------------------------------------------------------------
# skin weights and absurd values
# --------------------------------------------------------------------------------------------

EYE16 = [float(v) for v in np.eye(4).ravel()]


def _skinned_scene(weights_a: list[float], weights_b: list[float], points: list[float] | None = None) -> list:
    """Three points skinned to two bones: bone 40 at the origin, bone 41 moved by +1 in z after bind."""
    vec = lambda name, x, y, z: _p(name, "Vector3D", ("D", x), ("D", y), ("D", z))  # noqa: E731

    def cluster(oid: int, weights: list[float]) -> tuple:
        return (
            "Deformer",
            [("L", oid), "\x00\x01SubDeformer", "Cluster"],
            [
                ("Indexes", [("i", [0, 1, 2])], []),
                ("Weights", [("d", weights)], []),
                ("Transform", [("d", EYE16)], []),
                ("TransformLink", [("d", EYE16)], []),
            ],
        )

    points = points if points is not None else [0, 0, 0, 1, 0, 0, 0, 1, 0]
    objects = (
        "Objects",
        [],
        [
            (
                "Geometry",
                [("L", 10), "\x00\x01Geometry", "Mesh"],
                [("Vertices", [("d", points)], []), ("PolygonVertexIndex", [("i", [0, 1, ~2])], [])],
            ),
            ("Model", [("L", 20), "skin\x00\x01Model", "Mesh"], []),
            ("Model", [("L", 40), "root\x00\x01Model", "LimbNode"], []),
            (
                "Model",
                [("L", 41), "tip\x00\x01Model", "LimbNode"],
                [("Properties70", [], [vec("Lcl Translation", 0, 0, 1)])],
            ),
            ("Deformer", [("L", 50), "\x00\x01Deformer", "Skin"], []),
            cluster(51, weights_a),
            cluster(52, weights_b),
            (
                "AnimationStack",
                [("L", 30), "Take\x00\x01AnimStack", ""],
                [("Properties70", [], [_p("LocalStop", "KTime", ("L", KTIME_PER_SECOND))])],
            ),
        ],
    )
    conns = [(20, 0), (10, 20), (40, 0), (41, 40), (50, 10), (51, 50), (52, 50), (40, 51), (41, 52)]
    connections = ("Connections", [], [("C", ["OO", ("L", a), ("L", b)], []) for a, b in conns])
    return [objects, connections]


def test_skin_weights_are_normalised(tmp_path):
    path = tmp_path / "skin.fbx"
    path.write_bytes(_fbx_file(_skinned_scene([1.755, 0.5, 1.0], [0.5, 0.5, 0.0])))  # sums 2.255, 1.0, 1.0
    result = read_fbx(path, SampleSpec(fps=1.0, frames=None))
    share_b = np.array([0.5 / 2.255, 0.5, 0.0])  # the moved bone's normalised share per point
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float64)
    np.testing.assert_allclose(result.sequence.vertices[0], pts + share_b[:, None] * [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(result.rig.weights.sum(axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize(
    "weights_a, points, problem",
    [
        ([float("nan"), 0.5, 1.0], None, "cluster '' Weights holds an absurd value (not a number"),
        ([1.0, 1.0, float("inf")], None, "infinite"),
        ([1.0, 1.0, 1.0], [0, 0, 0, 1e300, 0, 0, 0, 1, 0], "geometry '' Vertices holds an absurd value (1e+300"),
        ([1.0, 1.0, 1.0], [0, 0, 0, float("nan"), 0, 0, 0, 1, 0], "Vertices holds an absurd value (not a number"),
    ],
)
def test_non_finite_and_absurd_values_are_refused(tmp_path, weights_a, points, problem):
    path = tmp_path / "bad.fbx"
    path.write_bytes(_fbx_file(_skinned_scene(weights_a, [0.0, 0.0, 0.0], points)))
    with pytest.raises(InputError) as info:
        read_fbx(path)
    assert info.value.source == str(path) and problem in info.value.problem, info.value.problem


def test_stack_beyond_an_hour_and_wrong_types_are_named(tmp_path):
    scene = _skinned_scene([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    stack = scene[0][2][-1]
    stack[2][0][2][0] = _p("LocalStop", "KTime", ("L", KTIME_PER_SECOND * 100_000))
    path = tmp_path / "long.fbx"
    path.write_bytes(_fbx_file(scene))
    with pytest.raises(InputError, match="animation end time 100000 s is beyond the 3600 s limit"):
        read_fbx(path, SampleSpec(frames=None))
    scene = _skinned_scene([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    scene[0][2][0][2][1] = ("PolygonVertexIndex", ["not numbers"], [])
    path.write_bytes(_fbx_file(scene))
    with pytest.raises(InputError) as info:
        read_fbx(path)
    assert "wrong type or size" in info.value.problem and "object" not in info.value.problem
