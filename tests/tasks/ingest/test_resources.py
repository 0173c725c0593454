"""Confined reading: referenced files stay in the model's folder, are regular files, are read no further
than declared; every refusal is an InputError naming the model. Also the readers' own input files."""

from __future__ import annotations

import base64
import json
import os
import signal
from contextlib import contextmanager

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.bvh import read_bvh
from skelgen4d.tasks.ingest.fbx import read_fbx
from skelgen4d.tasks.ingest.gltf import read_gltf
from skelgen4d.tasks.ingest.gltf_appearance import read_appearance
from skelgen4d.tasks.ingest.meshseq import read_mesh_frame, read_pc2
from skelgen4d.tasks.ingest.resources import read_regular_file, resolve_reference

from .test_gltf import TRIANGLE, tiny_gltf
from .test_meshseq import animated, write_obj, write_pc2


@contextmanager
def no_hang(seconds: int = 5):
    """Fail (instead of blocking the suite) if the body does not return within ``seconds``."""

    def alarm(signum, frame):
        raise TimeoutError(f"blocked for {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def model_with_uri(folder, uri: str, byte_length: int | None = None):
    """A .gltf in ``folder`` whose one buffer is the external file ``uri`` (and a good .bin to copy)."""
    doc, blob = tiny_gltf(TRIANGLE, external="tri.bin")
    (folder / "tri.bin").write_bytes(blob)
    doc["buffers"][0]["uri"] = uri
    if byte_length is not None:
        doc["buffers"][0]["byteLength"] = byte_length
    path = folder / "model.gltf"
    path.write_text(json.dumps(doc))
    return path, blob


@pytest.fixture
def layout(tmp_path):
    """model/ holds the model; secret.bin next to model/ holds floats that must never be read."""
    model = tmp_path / "model"
    model.mkdir()
    (tmp_path / "secret.bin").write_bytes(np.full(64, 7.0, np.float32).tobytes())
    return model


def test_external_buffer_inside_the_folder_is_read(layout):
    path, _ = model_with_uri(layout, "tri.bin")
    assert read_gltf(path, SampleSpec(fps=2, frames=3)).sequence.frames == 3
    (layout / "sub").mkdir()
    os.replace(layout / "tri.bin", layout / "sub" / "my tri.bin")
    path, _ = model_with_uri(layout, "sub/my%20tri.bin")  # percent-encoded, in a subfolder: fine
    (layout / "tri.bin").unlink()
    assert read_gltf(path, SampleSpec(fps=2, frames=3)).sequence.frames == 3


@pytest.mark.parametrize(
    "uri, problem",
    [
        ("../secret.bin", "leads outside the model's folder"),
        ("%2e%2e/secret.bin", "leads outside the model's folder"),
        ("sub/%2E%2E/%2e%2e/secret.bin", "leads outside the model's folder"),
        ("..%2fsecret.bin", "leads outside the model's folder"),
        ("/etc/passwd", "absolute path"),
        ("%2Fetc%2Fpasswd", "absolute path"),
        ("/proc/self/environ", "absolute path"),
        ("/dev/zero", "absolute path"),
        ("file:///etc/passwd", "not a file in the model's folder"),
        ("https://example.com/x.bin", "not a file in the model's folder"),
        ("C:\\\\Windows\\\\x.bin", "absolute path"),
        ("nothere.bin", "does not exist"),
        ("tri.bin%00.png", "NUL"),
    ],
)
def test_references_that_leave_the_folder_are_refused(layout, uri, problem):
    (layout / "sub").mkdir()
    path, _ = model_with_uri(layout, uri)
    with pytest.raises(InputError) as info:
        read_gltf(path)
    assert str(path) in str(info.value) and problem in info.value.problem, info.value.problem


def test_symlinks_are_resolved_before_the_check(layout):
    (layout / "inside.bin").symlink_to(layout.parent / "secret.bin")
    path, _ = model_with_uri(layout, "inside.bin")
    with pytest.raises(InputError, match="leads outside the model's folder"):
        read_gltf(path)
    (layout / "zero.bin").symlink_to("/dev/zero")
    path, _ = model_with_uri(layout, "zero.bin")
    with pytest.raises(InputError, match="leads outside"):
        read_gltf(path)
    (layout / "alias.bin").symlink_to(layout / "tri.bin")  # a link that stays inside is fine
    path, _ = model_with_uri(layout, "alias.bin")
    assert read_gltf(path, SampleSpec(fps=2, frames=2)).sequence.frames == 2


def test_a_fifo_never_blocks(layout):
    os.mkfifo(layout / "pipe.bin")
    path, _ = model_with_uri(layout, "pipe.bin")
    with no_hang(), pytest.raises(InputError, match="is a FIFO, not a regular file"):
        read_gltf(path)
    with no_hang(), pytest.raises(InputError, match="FIFO"):
        read_gltf(layout / "pipe.bin")  # the model itself
    os.mkfifo(layout / "pipe.bvh")
    with no_hang(), pytest.raises(InputError, match="FIFO"):
        read_bvh(layout / "pipe.bvh")
    os.mkfifo(layout / "pipe.fbx")
    with no_hang(), pytest.raises(InputError, match="FIFO"):
        read_fbx(layout / "pipe.fbx")
    os.mkfifo(layout / "pipe.pc2")
    with no_hang(), pytest.raises(InputError, match="FIFO"):
        read_pc2(layout / "pipe.pc2")


def test_devices_and_folders_are_not_read():
    with no_hang(), pytest.raises(InputError, match="is a device or socket, not a regular file"):
        read_regular_file("/dev/zero")
    with pytest.raises(InputError, match="is a folder"):
        read_regular_file("/")


def test_reads_stop_at_byte_length(layout):
    path, blob = model_with_uri(layout, "tri.bin")
    (layout / "tri.bin").write_bytes(blob + b"\0" * (1 << 20))  # a longer file: only byteLength is kept
    result = read_gltf(path, SampleSpec(fps=2, frames=2))
    assert result.sequence.frames == 2
    path, _ = model_with_uri(layout, "tri.bin", byte_length=1 << 30)  # claims 1 GiB, holds 1 MiB
    with pytest.raises(InputError, match="fewer than the 1073741824 declared"):
        read_gltf(path)
    path, _ = model_with_uri(layout, "tri.bin", byte_length=1 << 40)
    with pytest.raises(InputError, match="beyond the"):
        read_gltf(path)


def test_data_uri_is_cut_at_byte_length_and_oversize_claims_refused(tmp_path):
    doc, blob = tiny_gltf(TRIANGLE)
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob + b"x" * 999).decode()
    (tmp_path / "a.gltf").write_text(json.dumps(doc))
    assert read_gltf(tmp_path / "a.gltf", SampleSpec(fps=2, frames=2)).sequence.frames == 2
    doc["buffers"][0]["byteLength"] = 1 << 30
    (tmp_path / "b.gltf").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="byteLength says 1073741824"):
        read_gltf(tmp_path / "b.gltf")


def test_images_are_confined_too(layout):
    path, _ = model_with_uri(layout, "tri.bin")
    doc = json.loads(path.read_text())
    doc["images"] = [{"uri": "../secret.bin"}]
    doc["textures"] = [{"source": 0}]
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    doc["meshes"][0]["primitives"][0]["material"] = 0
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"images\[0\] uri '\.\./secret\.bin' leads outside"):
        read_appearance(path)
    doc["images"] = [{"uri": "missing.png"}]  # an image that is simply not there is dropped, as before
    path.write_text(json.dumps(doc))
    assert read_appearance(path).images == []


def test_pc2_rest_mesh_is_confined(tmp_path):
    (tmp_path / "cache").mkdir()
    write_obj(tmp_path / "elsewhere.obj", TRIANGLE, ["f 1 2 3"])
    pc2 = write_pc2(tmp_path / "cache" / "tri.pc2", animated(3, 3))
    (tmp_path / "cache" / "tri.obj").symlink_to(tmp_path / "elsewhere.obj")
    with pytest.raises(InputError, match=r"rest mesh uri 'tri\.obj' leads outside"):
        read_pc2(pc2)


def test_resolve_reference_gives_the_real_path(tmp_path):
    model = tmp_path / "m.gltf"
    model.write_text("{}")
    (tmp_path / "b.bin").write_bytes(b"1234")
    assert resolve_reference(model, "./b.bin", "buffers[0]") == (tmp_path / "b.bin").resolve()
    assert resolve_reference(model, "gone.bin", "buffers[0]", missing_ok=True) is None
    with pytest.raises(InputError, match="must be a string"):
        resolve_reference(model, 7, "buffers[0]")  # type: ignore[arg-type]


def test_obj_frame_is_read_as_a_regular_file(tmp_path):
    os.mkfifo(tmp_path / "f.obj")
    with no_hang(), pytest.raises(InputError, match="FIFO"):
        read_mesh_frame(tmp_path / "f.obj")


def test_external_references_list_what_a_gltf_reads(layout):
    from skelgen4d.tasks.ingest.gltf_document import external_references

    path, _ = model_with_uri(layout, "tri.bin")
    doc = json.loads(path.read_text())
    (layout / "skin.png").write_bytes(b"\x89PNG")
    doc["images"] = [{"uri": "skin.png"}, {"uri": "gone.png"}, {"uri": "data:image/png;base64,AAAA"}]
    path.write_text(json.dumps(doc))
    assert external_references(path) == [(layout / "tri.bin").resolve(), (layout / "skin.png").resolve()]
    doc["images"] = [{"uri": "../secret.bin"}]
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="leads outside"):
        external_references(path)


def test_referenced_files_of_every_format(shared_file, tmp_path):
    from skelgen4d.tasks.ingest.resources import referenced_files

    box = shared_file("mesh_sequences/ufbx_max_cache_box/max_cache_box_7500_binary.fbx")
    assert referenced_files(box) == [(box.parent / "max_cache_box_7500_binary_fpc" / "max_cache_box.pc2").resolve()]
    assert referenced_files(shared_file("gltf/Fox.glb")) == []  # everything inside the GLB
    pc2 = write_pc2(tmp_path / "tri.pc2", animated(2, 3))
    assert referenced_files(pc2) == []
    write_obj(tmp_path / "tri.obj", TRIANGLE, ["f 1 2 3"])
    assert referenced_files(pc2) == [(tmp_path / "tri.obj").resolve()]
    assert referenced_files(shared_file("bvh/cmu/01_01.bvh")) == []
