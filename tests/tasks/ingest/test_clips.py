"""Clips and windows: list_clips on every format, SampleSpec.window, no padding, frames_available."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.bvh import read_bvh_timing
from skelgen4d.tasks.ingest.clips import ClipInfo, list_clips
from skelgen4d.tasks.ingest.fbx import read_fbx
from skelgen4d.tasks.ingest.gltf import read_gltf
from skelgen4d.tasks.ingest.meshseq import read_array_file, read_mesh_folder, read_pc2

from .test_gltf import TRIANGLE, tiny_gltf
from .test_meshseq import animated, write_obj


def test_windows_tile_the_whole_clip_without_padding(shared_file):
    path = shared_file("gltf/Fox.glb")
    whole = read_gltf(path, SampleSpec(clip="Survey", frames=None))
    available = whole.sequence.frames
    assert available == whole.frames_available == list_clips(path)[0].frame_count(30.0) == 103
    windows = [read_gltf(path, SampleSpec(clip="Survey", frames=24, window=k)) for k in range(5)]
    assert [w.sequence.frames for w in windows] == [24, 24, 24, 24, 7]  # the last keeps its true length
    assert all(w.frames_available == available for w in windows)
    np.testing.assert_array_equal(np.concatenate([w.sequence.times for w in windows]), whole.sequence.times)
    np.testing.assert_allclose(
        np.concatenate([w.sequence.vertices for w in windows]), whole.sequence.vertices, atol=1e-6
    )
    with pytest.raises(InputError, match="window 5 starts at frame 120, past the clip's 103 frames"):
        read_gltf(path, SampleSpec(clip="Survey", frames=24, window=5))
    with pytest.raises(InputError, match="needs a frame count"):
        read_gltf(path, SampleSpec(clip="Survey", frames=None, window=1))


def test_short_clip_keeps_its_true_length(shared_file):
    path = shared_file("gltf/Fox.glb")
    walk = read_gltf(path, SampleSpec(clip="Walk", frames=24))  # 0.71 s: 22 frames at 30 fps
    assert walk.sequence.frames == walk.frames_available == 22
    assert walk.sequence.times[-1] <= 0.71 + 1e-6


def test_default_spec_keeps_the_first_24_frames(shared_file):
    result = read_gltf(shared_file("gltf/Fox.glb"))
    assert result.sequence.frames == 24 and result.clip == "Survey" and result.frames_available == 103


def test_fbx_windows_and_clips(shared_file):
    path = shared_file("fbx/ufbx/max_transformed_skin_7500_binary.fbx")
    (clip,) = list_clips(path)
    assert clip.name == "Take 001" and clip.start == 0.0 and abs(clip.end - 10 / 3) < 1e-6
    whole = read_fbx(path, SampleSpec(fps=30.0, frames=None))
    assert whole.sequence.frames == whole.frames_available == clip.frame_count(30.0) == 101
    last = read_fbx(path, SampleSpec(fps=30.0, frames=40, window=2))
    assert last.sequence.frames == 21 and last.frames_available == 101
    np.testing.assert_allclose(last.sequence.vertices, whole.sequence.vertices[80:], atol=1e-5)
    assert [c.name for c in list_clips(shared_file("fbx/assimp/huesitos.fbx"))] == ["Armature|Action"]


def test_bvh_is_one_unnamed_clip(shared_file):
    path = shared_file("bvh/cmu/01_01.bvh")
    frames, frame_time = read_bvh_timing(path)
    assert frames == 2752 and abs(frame_time - 1 / 120) < 1e-6
    (clip,) = list_clips(path)
    assert clip == ClipInfo("", 0, 0.0, (frames - 1) * frame_time)
    assert clip.frame_count(1 / frame_time) == frames and clip.window_count(24, 30.0) == -(
        -clip.frame_count(30.0) // 24
    )


def test_pc2_windows(shared_file):
    path = shared_file("mesh_sequences/ufbx_max_cache_box/max_cache_box_7500_binary_fpc/max_cache_box.pc2")
    (clip,) = list_clips(path)
    assert clip.frames == 11 and clip.frame_count(24.0) == 11  # frame formats: one frame per sample
    whole = read_pc2(path, spec=SampleSpec(frames=None))
    part = read_pc2(path, spec=SampleSpec(frames=4, window=2))
    assert part.sequence.frames == 3 and part.frames_available == 11
    np.testing.assert_array_equal(part.sequence.vertices, whole.sequence.vertices[8:])
    np.testing.assert_array_equal(part.sequence.times, whole.sequence.times[8:])


def test_frame_folder_and_array_windows(tmp_path):
    frames = animated(5, 4)
    folder = tmp_path / "seq"
    folder.mkdir()
    for k, v in enumerate(frames):
        write_obj(folder / f"f{k}.obj", v, ["f 1 2 3"])
    assert list_clips(folder) == [ClipInfo("", 0, 0.0, 4 / 30.0, frames=5)]
    result = read_mesh_folder(folder, SampleSpec(fps=10.0, frames=2, window=2))
    assert result.sequence.frames == 1 and result.frames_available == 5
    np.testing.assert_allclose(result.sequence.vertices[0], frames[4], atol=1e-6)
    assert result.sequence.times.tolist() == [0.4]
    np.savez(tmp_path / "a.npz", vertices=frames)
    np.save(tmp_path / "a.npy", frames)
    for name in ("a.npz", "a.npy"):
        assert list_clips(tmp_path / name)[0].frames == 5
        part = read_array_file(tmp_path / name, SampleSpec(fps=10.0, frames=3, window=1))
        assert part.sequence.frames == 2 and part.frames_available == 5
        np.testing.assert_allclose(part.sequence.vertices, frames[3:], atol=1e-6)


def test_static_and_unknown_files(tmp_path):
    doc, _ = tiny_gltf(TRIANGLE, animate=False)
    (tmp_path / "s.gltf").write_text(json.dumps(doc))
    assert list_clips(tmp_path / "s.gltf") == []
    write_obj(tmp_path / "m.obj", TRIANGLE, ["f 1 2 3"])
    assert list_clips(tmp_path / "m.obj") == []
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(InputError, match="not an animation format"):
        list_clips(tmp_path / "notes.txt")
    (tmp_path / "broken.glb").write_bytes(b"glTF" + b"\0" * 4)
    with pytest.raises(InputError, match=r"broken\.glb"):
        list_clips(tmp_path / "broken.glb")


def test_list_clips_is_cheap_and_agrees_with_the_reader(shared_file):
    path = shared_file("real/QCow.glb")
    for clip in list_clips(path)[:3]:
        result = read_gltf(path, SampleSpec(fps=12.0, frames=None, clip=clip.name))
        assert result.frames_available == clip.frame_count(12.0) == result.sequence.frames
