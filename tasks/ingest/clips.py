"""The clips a file holds, read cheaply (headers and JSON, no vertex decoding).

A dataset run takes every clip of a file as its own sequence and a long clip as windows of
``frames`` frames (``SampleSpec.clip`` / ``SampleSpec.window``); :func:`list_clips` is how it learns
what there is without evaluating anything.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ...data_schemas.errors import InputError
from .base import MAX_CLIP_SECONDS, check_fps, clip_frame_count

# Seconds per frame assumed for ``start``/``end`` of formats that count frames, not seconds.
FRAME_FORMAT_FPS = 30.0


@dataclass(frozen=True)
class ClipInfo:
    """One clip of a file.

    Attributes
    ----------
    name : clip name as stored in the file (``"Walk"``); ``""`` for an unnamed animation
    index : position in the file: ``SampleSpec(clip=index)`` (or ``clip=name``) selects it
    start, end : seconds (``end == start`` for a single frame); for formats that count frames
        (PC2, frame folders, arrays) these assume ``FRAME_FORMAT_FPS``
    frames : the fixed frame count of such formats (their readers take one frame per stored
        sample whatever the fps); ``None`` for clips sampled in time
    """

    name: str
    index: int
    start: float
    end: float
    frames: int | None = None

    def frame_count(self, fps: float) -> int:
        """Frames sampled at ``fps`` within ``[start, end]`` (the fixed count of frame formats)."""
        if self.frames is not None:
            return self.frames
        check_fps(fps)
        return clip_frame_count(self.start, self.end, fps)

    def window_count(self, frames: int | None, fps: float) -> int:
        """Windows of ``frames`` frames the clip holds at ``fps`` (the last may be shorter); 1 for ``None``."""
        return 1 if frames is None else -(-self.frame_count(fps) // int(frames))


def list_clips(path: str | os.PathLike[str]) -> list[ClipInfo]:
    """Every clip of an animation file or frame folder, in file order.

    Parameters
    ----------
    path : ``.glb``/``.gltf``, ``.fbx``, ``.bvh``, ``.pc2``, ``.npz``/``.npy`` or a folder of
        ``.obj``/``.ply`` frames

    Returns
    -------
    list of ClipInfo: one per named clip (glTF animations, FBX animation stacks); one entry for
    formats without named clips; empty for a file without animation (a static glTF or FBX, a lone
    OBJ/PLY)

    Raises
    ------
    InputError
        For unreadable or damaged files and clips beyond ``MAX_CLIP_SECONDS``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if path.is_dir():
        return _frame_folder_clips(path)
    if suffix in (".glb", ".gltf"):
        clips = _gltf_clips(path)
    elif suffix == ".fbx":
        clips = _fbx_clips(path)
    elif suffix == ".bvh":
        clips = _bvh_clips(path)
    elif suffix == ".pc2":
        clips = _pc2_clips(path)
    elif suffix in (".npz", ".npy"):
        clips = _array_clips(path)
    elif suffix in (".obj", ".ply"):
        clips = []
    else:
        raise InputError(path, f"not an animation format ({suffix or 'no extension'})")
    for clip in clips:
        if not (abs(clip.start) <= MAX_CLIP_SECONDS and abs(clip.end) <= MAX_CLIP_SECONDS):
            raise InputError(path, f"clip {clip.name or clip.index!r} lies beyond the {MAX_CLIP_SECONDS:g} s limit")
    return clips


def _gltf_clips(path: Path) -> list[ClipInfo]:
    from .gltf import clip_ranges, load_gltf_document
    from .gltf_document import get_str

    doc = load_gltf_document(path)
    return [
        ClipInfo(get_str(doc, doc.item("animations", i), "name", f"animations[{i}]", ""), i, 0.0, end)
        for i, (_, end) in enumerate(clip_ranges(doc))
    ]


def _fbx_clips(path: Path) -> list[ClipInfo]:
    from .fbx import FbxScene, parse_fbx_nodes, stack_range

    scene = FbxScene(parse_fbx_nodes(path)[1], str(path))
    out = []
    for i, stack in enumerate(scene.of_kind("AnimationStack")):
        start, end = stack_range(stack)
        out.append(ClipInfo(stack.name, i, start, end))
    return out


def _bvh_clips(path: Path) -> list[ClipInfo]:
    from .bvh import read_bvh_timing

    frames, frame_time = read_bvh_timing(path)
    return [ClipInfo("", 0, 0.0, (frames - 1) * frame_time)]


def _frames_clip(count: int) -> list[ClipInfo]:
    return [ClipInfo("", 0, 0.0, (count - 1) / FRAME_FORMAT_FPS, frames=count)]


def _pc2_clips(path: Path) -> list[ClipInfo]:
    from .meshseq import read_pc2_header

    _, samples, _, _ = read_pc2_header(path)
    return _frames_clip(samples)


def _array_clips(path: Path) -> list[ClipInfo]:
    from .meshseq import array_frame_count

    return _frames_clip(array_frame_count(path))


def _frame_folder_clips(path: Path) -> list[ClipInfo]:
    from .meshseq import frame_files

    return _frames_clip(len(frame_files(path)))
