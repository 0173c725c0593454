"""Mesh-sequence readers: OBJ/PLY frame folders, PC2 caches, npz/npy arrays, and bad input."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import trimesh

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.tasks.ingest import base
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.meshseq import (
    natural_key,
    read_array_file,
    read_mesh_folder,
    read_mesh_frame,
    read_mesh_sequence,
    read_pc2,
)

BOX = "mesh_sequences/ufbx_max_cache_box"
BOX_PC2 = f"{BOX}/max_cache_box_7500_binary_fpc/max_cache_box.pc2"
# Box001's node translation (Lcl Translation in max_cache_box_7500_binary.fbx): the cache is in object
# space, the OBJ exports in world space. No rotation or scale; both Z-up, unit scale 1.
BOX_NODE_TRANSLATION = np.array([0.0, -0.0016941624926403165, 10.0])
ALL = SampleSpec(fps=30.0, frames=None)


# --------------------------------------------------------------------------------------------------
# writers for the synthetic inputs


def write_obj(path: Path, vertices: np.ndarray, face_lines: Sequence[str] = ()) -> Path:
    """An OBJ with ``v`` lines, some noise lines a real exporter writes, and the given ``f`` lines."""
    lines = ["# test frame", "o thing"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    lines += ["vt 0.5 0.5", "vn 0 0 1", "s 1", *face_lines]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_ply_ascii(path: Path, vertices: np.ndarray, polygons: list[list[int]]) -> Path:
    head = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(vertices)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(polygons)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    body = [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices] + [" ".join(map(str, [len(p), *p])) for p in polygons]
    path.write_text("\n".join(head + body) + "\n")
    return path


def write_pc2(
    path: Path,
    samples: np.ndarray,
    start: float = 0.0,
    rate: float = 1.0,
    header_samples: int | None = None,
    header_points: int | None = None,
) -> Path:
    samples = np.asarray(samples, dtype="<f4")
    t, n, _ = samples.shape
    head = struct.pack(
        "<12siiffi",
        b"POINTCACHE2\0",
        1,
        n if header_points is None else header_points,
        start,
        rate,
        t if header_samples is None else header_samples,
    )
    path.write_bytes(head + samples.tobytes())
    return path


def animated(frames: int, n: int, seed: int = 0) -> np.ndarray:
    """(frames, n, 3) float32 positions, every frame distinct so order mistakes show."""
    rng = np.random.default_rng(seed)
    base_shape = rng.normal(size=(n, 3))
    return (base_shape[None] + np.arange(frames)[:, None, None] * np.array([0.1, 0.0, 0.0])).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# real data: the 3ds Max PC2 against its reference OBJ frames


def _obj_positions(path: Path) -> np.ndarray:
    """(N, 3) float64 'v' positions of a reference OBJ, parsed independently of the reader."""
    text = path.read_text()
    lines = [line[2:] for line in text.splitlines() if line.startswith("v ")]
    return np.array(" ".join(lines).split(), dtype=np.float64).reshape(-1, 3)


def _nearest(points: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index in ``points`` of the nearest point to each query, and its distance (brute force)."""
    d2 = ((queries[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    index = d2.argmin(axis=1)
    return index, np.sqrt(d2[np.arange(len(queries)), index])


def test_pc2_real_header_times_and_faces(shared_file):
    path = shared_file(BOX_PC2)
    result = read_pc2(path, spec=ALL)
    seq = result.sequence
    assert (result.reader, result.reader_version, result.fps) == ("pc2", 2, 30.0)
    assert seq.vertices.shape == (11, 770, 3) and seq.vertices.dtype == np.float32
    # start frame 40, one sample per frame
    np.testing.assert_allclose(seq.times, (40 + np.arange(11)) / 30.0)
    # only an FBX sits near the cache, no OBJ/PLY rest mesh: a point set
    assert seq.faces.shape == (0, 3)
    assert read_pc2(path, spec=SampleSpec(fps=24.0, frames=5)).sequence.vertices.shape == (5, 770, 3)


def test_pc2_samples_match_reference_objs(shared_file):
    """Samples 4 and 8 are frames 44 and 48: same positions once reordered and translated.

    The OBJ lists the cache's points in a different order (first use by the triangulated faces),
    and in world space: the node translation separates them, no axis or unit change does.
    """
    seq = read_pc2(shared_file(BOX_PC2), spec=ALL).sequence
    obj44 = _obj_positions(shared_file(f"{BOX}/max_cache_box_44.obj"))
    obj48 = _obj_positions(shared_file(f"{BOX}/max_cache_box_48.obj"))
    assert obj44.shape == obj48.shape == (770, 3)

    cache44 = seq.vertices[4].astype(np.float64)
    # the order differs: by index, points are far apart
    assert np.abs(cache44 - obj44).max() > 1.0
    # the offset is the translation, found from the bounding boxes without knowing the order
    offset = (obj44.min(0) + obj44.max(0) - cache44.min(0) - cache44.max(0)) / 2
    np.testing.assert_allclose(offset, BOX_NODE_TRANSLATION, atol=1e-4)

    # correspondence found on frame 44 ...
    order, _ = _nearest(cache44 + BOX_NODE_TRANSLATION, obj44)
    assert np.unique(order).size == 770  # a permutation, not a many-to-one match
    assert not np.array_equal(order, np.arange(770))
    for obj, cache in ((obj44, cache44), (obj48, seq.vertices[8].astype(np.float64))):
        # ... and checked on frame 48 with the same permutation
        diagonal = np.linalg.norm(obj.max(0) - obj.min(0))
        error = np.linalg.norm(cache[order] + BOX_NODE_TRANSLATION - obj, axis=1).max()
        assert error <= 1e-4 * diagonal, (error, diagonal)  # measured ~8.4e-5, the OBJ's 4 decimals


def test_pc2_rest_mesh_faces_on_real_cache(shared_file, tmp_path):
    """A rest mesh in cache point order supplies faces (here the reference OBJ's, mapped to point order)."""
    seq = read_pc2(shared_file(BOX_PC2), spec=ALL).sequence
    obj44 = shared_file(f"{BOX}/max_cache_box_44.obj")
    obj_vertices, obj_faces = read_mesh_frame(obj44)
    order, _ = _nearest(seq.vertices[4].astype(np.float64) + BOX_NODE_TRANSLATION, obj_vertices)
    rest = write_obj(
        tmp_path / "rest.obj", seq.vertices[0], [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in order[obj_faces]]
    )
    result = read_pc2(shared_file(BOX_PC2), rest_mesh=rest, spec=ALL)
    np.testing.assert_array_equal(result.sequence.faces, order[obj_faces])
    with pytest.raises(InputError, match="does not exist"):
        read_pc2(shared_file(BOX_PC2), rest_mesh=tmp_path / "missing.obj", spec=ALL)


# --------------------------------------------------------------------------------------------------
# frame folders


def test_natural_key_orders_numbers_by_value():
    names = ["frame_10.obj", "frame_2.obj", "Frame_1.obj", "frame_002b.obj"]
    assert sorted(names, key=natural_key) == ["Frame_1.obj", "frame_2.obj", "frame_002b.obj", "frame_10.obj"]


def test_obj_folder_natural_order_and_fan_faces(tmp_path):
    frames = animated(11, 6)
    faces = ["f 1/1/1 2/1/1 3/1/1", "f 1//1 3//1 4//1 5//1", "f -3 -2 -1"]  # tri, quad, relative tri
    for k in range(11):
        write_obj(tmp_path / f"frame_{k}.obj", frames[k], faces)
    (tmp_path / "notes.txt").write_text("not a frame")
    result = read_mesh_folder(tmp_path, ALL)
    seq = result.sequence
    assert (result.reader, result.reader_version) == ("meshseq", 2)
    # frame_2 before frame_10: lexical order would put frame_10 third
    np.testing.assert_allclose(seq.vertices, frames, atol=1e-6)
    np.testing.assert_array_equal(seq.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [3, 4, 5]])
    np.testing.assert_allclose(seq.times, np.arange(11) / 30.0)
    assert read_mesh_folder(tmp_path, SampleSpec(fps=10.0, frames=3)).sequence.times.tolist() == [0.0, 0.1, 0.2]


def test_obj_extra_columns_comments_and_pentagon(tmp_path):
    text = "v 0 0 0 1.0\nv 1 0 0 0.5 0.5 0.5\n  v 1 1 0\r\nv 0 1 0 # corner\nv -1 0.5 0\nf 1 2 3 4 5 # pentagon\n"
    vertices, faces = read_mesh_frame(_write(tmp_path / "p.obj", text))
    np.testing.assert_array_equal(vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [-1, 0.5, 0]])
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])


def test_obj_relative_indices_count_vertices_defined_so_far(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nf -4 -1 -2 2\n\tf 1 2 3\n"
    _, faces = read_mesh_frame(_write(tmp_path / "r.obj", text))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 3, 2], [0, 2, 1], [0, 1, 2]])


def test_ply_folder_keeps_vertex_order(tmp_path):
    frames = animated(3, 5)
    frames[:, 4] = frames[:, 0]  # a duplicate position, which trimesh would merge when processing
    polygons = [[0, 1, 2, 3], [0, 1, 4]]
    write_ply_ascii(tmp_path / "f_1.ply", frames[0], polygons)
    for k in (1, 2):  # binary frames through trimesh's own writer
        trimesh.Trimesh(frames[k], [[0, 1, 2]], process=False).export(tmp_path / f"f_{k + 1}.ply")
    seq = read_mesh_folder(tmp_path, ALL).sequence
    np.testing.assert_allclose(seq.vertices, frames, atol=1e-6)
    # faces from the first frame; trimesh triangulates polygons itself (triangles first, quads split
    # as (0 1 2)(2 3 0)): the fan's triangles up to a cyclic rotation, which keeps the winding
    rotated = np.array([np.roll(f, -int(np.argmin(f))) for f in seq.faces])
    assert sorted(map(tuple, rotated.tolist())) == [(0, 1, 2), (0, 1, 4), (0, 2, 3)]


# --------------------------------------------------------------------------------------------------
# PC2 and arrays, synthetic


def test_pc2_roundtrip_with_rest_mesh_next_to_it(tmp_path):
    samples = animated(7, 4)
    path = write_pc2(tmp_path / "cloth.pc2", samples, start=10.0, rate=2.0)
    write_obj(tmp_path / "cloth.obj", samples[0], ["f 1 2 3 4"])
    result = read_mesh_sequence(path, SampleSpec(fps=25.0, frames=None))
    np.testing.assert_array_equal(result.sequence.vertices, samples)
    np.testing.assert_allclose(result.sequence.times, (10.0 + 2.0 * np.arange(7)) / 25.0)
    np.testing.assert_array_equal(result.sequence.faces, [[0, 1, 2], [0, 2, 3]])
    assert result.fps == 12.5  # one sample every two frames
    assert read_pc2(path, spec=SampleSpec(frames=3)).sequence.frames == 3


def test_npz_and_npy_roundtrip(tmp_path):
    vertices = animated(5, 4)
    times = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    np.savez(tmp_path / "a.npz", vertices=vertices, faces=np.array([[0, 1, 2, 3]]), times=times)
    result = read_mesh_sequence(tmp_path / "a.npz", ALL)
    assert (result.reader, result.reader_version, result.fps) == ("array", 2, 2.0)
    np.testing.assert_array_equal(result.sequence.vertices, vertices)
    np.testing.assert_array_equal(result.sequence.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(result.sequence.times, times)

    np.savez(tmp_path / "b.npz", vertices=vertices.astype(np.float64), fps=np.float64(10.0))
    result = read_array_file(tmp_path / "b.npz", SampleSpec(frames=2))
    assert result.fps == 10.0 and result.sequence.times.tolist() == [0.0, 0.1]
    assert result.sequence.faces.shape == (0, 3)

    np.save(tmp_path / "c.npy", vertices)
    result = read_mesh_sequence(tmp_path / "c.npy", ALL)
    np.testing.assert_array_equal(result.sequence.vertices, vertices)
    np.testing.assert_allclose(result.sequence.times, np.arange(5) / 30.0)
    result.sequence.check(tmp_path / "c.npy")


# --------------------------------------------------------------------------------------------------
# bad input: always an InputError naming the file


def _write(path: Path, content: str | bytes) -> Path:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def _bad_inputs(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (path, regex the message must match)."""
    frames = animated(3, 4)
    full = write_pc2(tmp / "full.pc2", frames).read_bytes()
    nan_frames = frames.copy()
    nan_frames[2, 1, 0] = np.nan
    inf_frames = frames.copy()
    inf_frames[1, 3, 2] = np.inf
    np.save(tmp / "wrong_shape.npy", np.zeros((3, 4)))
    np.save(tmp / "nan.npy", nan_frames)
    np.savez(tmp / "no_vertices.npz", points=frames)
    np.savez(tmp / "bad_faces.npz", vertices=frames, faces=np.array([[0, 1, 9]]))
    np.savez(tmp / "bad_times.npz", vertices=frames, times=np.array([0.0, 0.0, 1.0]))
    np.save(tmp / "objects.npy", np.array([{"a": 1}], dtype=object))
    return {
        "empty obj": (_write(tmp / "empty.obj", ""), "no vertices"),
        "empty pc2": (_write(tmp / "empty.pc2", b""), "too short"),
        "empty npz": (_write(tmp / "empty.npz", b""), "not a readable"),
        "empty npy": (_write(tmp / "empty.npy", b""), "not a readable"),
        "empty ply": (_write(tmp / "empty.ply", b""), "not a readable PLY"),
        "truncated pc2": (_write(tmp / "truncated.pc2", full[:-7]), "truncated"),
        "header-only pc2": (_write(tmp / "header.pc2", full[:32]), "truncated"),
        "trailing pc2": (_write(tmp / "trailing.pc2", full + b"\0" * 12), "12 bytes after"),
        "absurd pc2": (
            write_pc2(tmp / "absurd.pc2", frames, header_points=2**31 - 1, header_samples=2**31 - 1),
            "truncated",
        ),
        "negative pc2": (write_pc2(tmp / "negative.pc2", frames, header_samples=-3), "-3 samples"),
        "zero-rate pc2": (write_pc2(tmp / "rate.pc2", frames, rate=0.0), "sample rate"),
        "garbage pc2": (_write(tmp / "garbage.pc2", b"\x89PNG\r\n" + bytes(range(256)) * 4), "not a PC2"),
        "garbage obj": (_write(tmp / "garbage.obj", bytes(range(256)) * 4), "binary data"),
        "garbage text obj": (_write(tmp / "text.obj", "v 1 2 three\nf 1 1 1\n"), "bad vertex coordinate"),
        "short vertex obj": (_write(tmp / "short.obj", "v 1 2 3\nv 1 2\n"), "vertex 1 has 2 coordinates"),
        "bad face obj": (_write(tmp / "face.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n"), "bad face index"),
        "range face obj": (_write(tmp / "range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n"), "outside"),
        "line face obj": (_write(tmp / "line.obj", "v 0 0 0\nv 1 0 0\nf 1 2\n"), "2 corners"),
        "garbage npz": (_write(tmp / "garbage.npz", b"PK\x03\x04 not really a zip"), "not a readable"),
        "garbage npy": (_write(tmp / "garbage.npy", b"\x93NUMPY garbage"), "not a readable"),
        "object npy": (tmp / "objects.npy", "not a readable"),
        "wrong shape npy": (tmp / "wrong_shape.npy", r"\(T, N, 3\)"),
        "no vertices npz": (tmp / "no_vertices.npz", "no 'vertices'"),
        "bad faces npz": (tmp / "bad_faces.npz", "outside"),
        "bad times npz": (tmp / "bad_times.npz", "strictly increasing"),
        "nan pc2": (write_pc2(tmp / "nan.pc2", nan_frames), r"frame 2, vertex 1"),
        "inf pc2": (write_pc2(tmp / "inf.pc2", inf_frames), r"frame 1, vertex 3"),
        "nan npy": (tmp / "nan.npy", r"frame 2, vertex 1"),
        "unknown suffix": (_write(tmp / "thing.abc", "x"), "unsupported"),
        "missing": (tmp / "missing.pc2", "no such file"),
    }


_BAD_CASES = [
    "empty obj",
    "empty pc2",
    "empty npz",
    "empty npy",
    "empty ply",
    "truncated pc2",
    "header-only pc2",
    "trailing pc2",
    "absurd pc2",
    "negative pc2",
    "zero-rate pc2",
    "garbage pc2",
    "garbage obj",
    "garbage text obj",
    "short vertex obj",
    "bad face obj",
    "range face obj",
    "line face obj",
    "garbage npz",
    "garbage npy",
    "object npy",
    "wrong shape npy",
    "no vertices npz",
    "bad faces npz",
    "bad times npz",
    "nan pc2",
    "inf pc2",
    "nan npy",
    "unknown suffix",
    "missing",
]


@pytest.mark.parametrize("bad_case", _BAD_CASES)
def test_bad_input_raises_input_error_naming_the_file(tmp_path, bad_case):
    cases = _bad_inputs(tmp_path)
    assert sorted(cases) == sorted(_BAD_CASES)
    path, pattern = cases[bad_case]
    with pytest.raises(InputError, match=pattern) as info:
        if path.suffix in (".obj", ".ply"):
            read_mesh_frame(path)
        else:
            read_mesh_sequence(path, ALL)
    assert str(path) in str(info.value)


def test_mismatched_vertex_counts_name_file_and_both_counts(tmp_path):
    write_obj(tmp_path / "f_1.obj", np.zeros((4, 3)))
    write_obj(tmp_path / "f_2.obj", np.zeros((4, 3)))
    bad = write_obj(tmp_path / "f_10.obj", np.zeros((3, 3)))
    with pytest.raises(InputError) as info:
        read_mesh_folder(tmp_path, ALL)
    message = str(info.value)
    assert message.startswith(str(bad)) and "3 vertices" in message and "f_1.obj has 4" in message


def test_nan_in_folder_frame_names_file_frame_and_vertex(tmp_path):
    write_obj(tmp_path / "a_1.obj", np.zeros((3, 3)))
    frame = np.zeros((3, 3))
    frame[2, 1] = np.nan
    bad = write_obj(tmp_path / "a_2.obj", frame)
    with pytest.raises(InputError, match=r"frame 1, vertex 2") as info:
        read_mesh_sequence(tmp_path, ALL)
    assert str(bad) in str(info.value)


def test_bad_folders(tmp_path):
    with pytest.raises(InputError, match=r"no \.obj or \.ply") as info:
        read_mesh_folder(tmp_path, ALL)
    assert str(tmp_path) in str(info.value)
    write_obj(tmp_path / "a.obj", np.zeros((3, 3)))
    write_ply_ascii(tmp_path / "b.ply", np.zeros((3, 3)), [])
    with pytest.raises(InputError, match="mixes"):
        read_mesh_folder(tmp_path, ALL)


def test_guards_allocation_and_rest_mesh_count(tmp_path, monkeypatch):
    path = write_pc2(tmp_path / "c.pc2", animated(4, 5))
    bad_rest = write_obj(tmp_path / "c.obj", np.zeros((4, 3)))
    with pytest.raises(InputError, match="rest mesh has 4 vertices") as info:
        read_pc2(path, spec=ALL)
    assert str(bad_rest) in str(info.value)
    bad_rest.unlink()
    np.savez(tmp_path / "c.npz", vertices=animated(4, 5))
    np.save(tmp_path / "c.npy", animated(4, 5))
    monkeypatch.setattr(base, "MAX_DECODED_BYTES", 100)  # 4 x 5 points x 12 bytes = 240
    for guarded in (path, tmp_path / "c.npz", tmp_path / "c.npy"):
        with pytest.raises(InputError, match="absurd") as info:
            read_mesh_sequence(guarded, ALL)
        assert str(guarded) in str(info.value)


@pytest.mark.parametrize(
    "start, rate, samples, problem",
    [
        (3e38, 1.0, None, "absurd PC2 timing: start frame 3e+38"),
        (0.0, 1e30, None, "absurd PC2 timing"),
        (0.0, 1.0, np.full((2, 3, 3), 1e35), "non-finite or absurd vertex position (frame 0, vertex 0)"),
    ],
)
def test_pc2_absurd_timing_and_values(tmp_path, start, rate, samples, problem):
    path = write_pc2(tmp_path / "c.pc2", animated(2, 3) if samples is None else samples, start=start, rate=rate)
    with pytest.raises(InputError) as info:
        read_pc2(path)
    assert info.value.source == str(path) and problem in info.value.problem, info.value.problem


def test_obj_absurd_coordinates_are_refused(tmp_path):
    folder = tmp_path / "seq"
    folder.mkdir()
    write_obj(folder / "0.obj", np.array([[0, 0, 0], [1e300, 0, 0], [0, 1, 0]]), ["f 1 2 3"])
    with pytest.raises(InputError, match=r"non-finite or absurd vertex position \(frame 0, vertex 1\)"):
        read_mesh_folder(folder)
