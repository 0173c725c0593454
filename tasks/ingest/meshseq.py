"""Readers for animated meshes stored as plain vertex sequences (no rig, no clips).

Supported inputs:

- a folder of per-frame ``.obj`` or ``.ply`` files (reader ``meshseq``),
- a PC2 point cache, with faces from a rest mesh (reader ``pc2``),
- ``.npz`` / ``.npy`` arrays (reader ``array``).

Positions are returned in the file's own coordinates and units; nothing is re-axed or rescaled.
All parsing is vectorised: OBJ text is tokenised once and converted by numpy, PC2 and ``.npy``
payloads are read as flat arrays.

Notes on PC2 (found on the ufbx ``max_cache_box`` asset): 3ds Max writes the cache in the mesh's
own vertex order and in *object* space, i.e. before the node transform. The OBJ frames exported
from the same scene are in world space (the node's translation ``(0, -0.0017, 10)`` applied) and
list vertices in first-use order of the face corners, so a rest mesh only supplies valid faces
when its vertices are in cache point order; only the vertex count can be checked here.
"""

from __future__ import annotations

import math
import os
import re
import struct
import warnings
import zipfile
from pathlib import Path

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.sequence import MeshSequence
from .base import MAX_ABS_VALUE, MAX_CLIP_SECONDS, ReadResult, SampleSpec, check_fps, guard_allocation, window_range
from .resources import read_regular_file, regular_file_size, resolve_reference

READER_VERSION = 2  # 2: windows, absurd values and PC2 timings refused, confined rest meshes
MESH_SUFFIXES = (".obj", ".ply")

PC2_MAGIC = b"POINTCACHE2\0"
# magic, version, numPoints, startFrame, sampleRate, numSamples; little-endian like every PC2 writer.
PC2_HEADER = struct.Struct("<12siiffi")

# OBJ ``v`` and ``f`` lines, values up to an inline comment: the only lines with positions and faces.
# Separate patterns keep vertex-only frames to one scan; _KEYWORD matches the same lines, in order.
_V_LINE = re.compile(rb"^[ \t]*v[ \t]+([^\r\n#]*)", re.MULTILINE)
_F_LINE = re.compile(rb"^[ \t]*f[ \t]+([^\r\n#]*)", re.MULTILINE)
_KEYWORD = re.compile(rb"^[ \t]*([vf])[ \t]", re.MULTILINE)
# what follows a face corner's position index: '/vt/vn', '//vn', '/vt'
_CORNER_TAIL = re.compile(rb"/[^ \t\r\n]*")


# --------------------------------------------------------------------------------------------------
# shared helpers


def _window(source: str | os.PathLike[str], available: int, spec: SampleSpec) -> tuple[int, int]:
    """(first frame, frame count) of ``spec``'s window of ``available`` stored frames."""
    try:
        check_fps(spec.fps)
        return window_range(available, spec)
    except ValueError as exc:
        raise InputError(source, str(exc)) from exc


def _check_faces(source: str | os.PathLike[str], faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Return ``faces`` as (F, 3) int64 after checking the range in int64.

    The check happens before :class:`MeshSequence` casts to int32, where an index past 2**31 would
    wrap silently into range.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        bad = int(np.argmax((faces < 0).any(axis=1) | (faces >= num_vertices).any(axis=1)))
        raise InputError(source, f"face {bad} indexes {faces[bad].tolist()}, outside [0, {num_vertices})")
    return faces


def _check_finite(source: str | os.PathLike[str], vertices: np.ndarray, frame: int) -> None:
    """Raise naming ``frame`` and the first vertex with a NaN or infinite coordinate.

    Parameters
    ----------
    vertices : (N, 3) array of one frame
    """
    finite = (np.abs(vertices) <= MAX_ABS_VALUE).all(axis=1)
    if not finite.all():
        raise InputError(
            source, f"non-finite or absurd vertex position (frame {frame}, vertex {int(np.argmin(finite))})"
        )


def _finish(
    source: str | os.PathLike[str],
    vertices: np.ndarray,
    faces: np.ndarray,
    times: np.ndarray,
    reader: str,
    fps: float,
    available: int,
) -> ReadResult:
    """Build the :class:`MeshSequence`, validate it against ``source`` and wrap it in a result."""
    sequence = MeshSequence(vertices, faces, times)
    sequence.check(source)
    return ReadResult(
        sequence=sequence, reader=reader, reader_version=READER_VERSION, fps=float(fps), frames_available=available
    )


def _fan_triangulate(corners: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons stored back to back.

    Parameters
    ----------
    corners : (C,) int64, the vertex indices of every polygon, concatenated
    sizes : (P,) int64, corner count of each polygon (all >= 3)

    Returns
    -------
    (sum(sizes - 2), 3) int64 triangles ``(p0, p[j], p[j+1])`` for ``j = 1 .. size-2``, in polygon order
    """
    starts = np.cumsum(sizes) - sizes
    per_poly = sizes - 2
    poly = np.repeat(np.arange(sizes.shape[0]), per_poly)
    # j runs 1 .. size-2 within each polygon
    j = np.arange(poly.shape[0]) - np.repeat(np.cumsum(per_poly) - per_poly, per_poly) + 1
    first = starts[poly]
    return np.stack([corners[first], corners[first + j], corners[first + j + 1]], axis=1)


def natural_key(name: str) -> list[str | int]:
    """Sort key that orders embedded numbers by value (``frame_2`` before ``frame_10``)."""
    # re.split with a capture group alternates text (even positions) and digits (odd positions),
    # so every position compares like with like.
    return [int(part) if i % 2 else part.lower() for i, part in enumerate(re.split(r"(\d+)", name))]


# --------------------------------------------------------------------------------------------------
# single-frame meshes


def _tokens_per_line(text: bytes, lines: int) -> np.ndarray:
    """(lines,) int64 count of whitespace-separated tokens on each ``\\n``-separated line of ``text``."""
    b = np.frombuffer(text, dtype=np.uint8)
    space = (b == 32) | (b == 9) | (b == 10) | (b == 13) | (b == 11) | (b == 12)
    begins = ~space
    begins[1:] &= space[:-1]  # a token begins at a non-space after a space (or at the start)
    line = np.cumsum(b == 10)
    return np.bincount(line[begins], minlength=lines).astype(np.int64)


def _numbers(path: Path, text: bytes, dtype: type, expected: int, what: str) -> np.ndarray:
    """Parse ``expected`` whitespace-separated numbers from ``text`` in C (``np.fromstring``)."""
    try:
        with warnings.catch_warnings():
            # older numpy warns and returns a prefix on a bad token; the length check catches that
            warnings.simplefilter("ignore", DeprecationWarning)
            values = np.fromstring(text, dtype=dtype, sep=" ") if expected else np.zeros(0, dtype)
    except ValueError as exc:
        raise InputError(path, f"bad {what}: a value does not parse as a number") from exc
    if values.shape[0] != expected:
        raise InputError(path, f"bad {what}: {values.shape[0]} of {expected} values parse as numbers")
    return values


def _parse_obj(path: Path, want_faces: bool) -> tuple[np.ndarray, np.ndarray]:
    """Positions and fan-triangulated faces of a Wavefront OBJ, in file order.

    Only ``v`` and ``f`` lines are read (``vt``/``vn``/groups/materials do not affect positions or
    topology); extra ``v`` columns (``w``, vertex colours) are ignored. Negative (relative) face
    indices count back from the vertices defined before that face line, as the format says.
    The selected lines are joined and parsed by numpy in C; nothing loops per vertex or face.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64, empty when ``want_faces`` is false or the file has none
    """
    data = read_regular_file(path)
    if b"\0" in data:
        raise InputError(path, "binary data, not OBJ text")
    rows = _V_LINE.findall(data)
    if not rows:
        raise InputError(path, "no vertices ('v' lines) in OBJ")
    text = b"\n".join(rows)
    columns = _tokens_per_line(text, len(rows))
    if (columns < 3).any():
        line = int(np.argmax(columns < 3))
        raise InputError(path, f"vertex {line} has {int(columns[line])} coordinates, need 3")
    values = _numbers(path, text, np.float64, int(columns.sum()), "vertex coordinate")
    if (columns == 3).all():
        vertices = values.reshape(-1, 3)
    else:  # w or colour columns on some lines: take each line's first three
        vertices = values[(np.cumsum(columns) - columns)[:, None] + np.arange(3)]

    rows = _F_LINE.findall(data) if want_faces else []
    if not rows:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    text = b"\n".join(rows)
    sizes = _tokens_per_line(text, len(rows))
    if (sizes < 3).any():
        face = int(np.argmax(sizes < 3))
        raise InputError(path, f"face {face} has {int(sizes[face])} corners, need 3")
    if b"/" in text:
        # 'v/vt/vn', 'v//vn', 'v/vt' corners: the position index is the part before the first slash
        text = _CORNER_TAIL.sub(b"", text)
    corners = _numbers(path, text, np.int64, int(sizes.sum()), "face index")
    if (corners == 0).any():
        raise InputError(path, "face index 0 (OBJ indices start at 1)")
    if (corners < 0).any():
        # relative indices count back from the vertices defined before their face line
        is_v = np.frombuffer(b"".join(_KEYWORD.findall(data)), dtype=np.uint8) == ord("v")
        defined = np.repeat(np.cumsum(is_v)[~is_v], sizes)
        corners = np.where(corners > 0, corners - 1, defined + corners)
    else:
        corners -= 1
    return vertices, _fan_triangulate(corners, sizes)


def _parse_ply(path: Path, want_faces: bool) -> tuple[np.ndarray, np.ndarray]:
    """Positions and triangles of a PLY (ASCII or binary) through trimesh, in file vertex order.

    trimesh fan-triangulates polygons itself (triangles first, then larger polygons).
    ``process=False, maintain_order=True`` keeps the vertex order: the default merges duplicates.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64
    """
    import io

    import trimesh

    data = read_regular_file(path)
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type="ply", process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises anything from its parsers; the file is what is wrong
        raise InputError(path, "not a readable PLY (damaged header or data)") from exc
    vertices = getattr(loaded, "vertices", None)
    if vertices is None:
        raise InputError(path, f"PLY did not load as one mesh (got {type(loaded).__name__})")
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if vertices.shape[0] == 0:
        raise InputError(path, "no vertices in PLY")
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    return vertices, (faces if want_faces else np.zeros((0, 3), dtype=np.int64))


def read_mesh_frame(
    path: str | os.PathLike[str], want_faces: bool = True, frame_index: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Read one ``.obj`` or ``.ply`` mesh with its vertices in file order.

    Parameters
    ----------
    path : the mesh file
    want_faces : parse faces too (skipped for all but the first frame of a sequence)
    frame_index : the frame's position in its sequence, for error messages

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64 triangles (polygons fan-triangulated), range-checked; (0, 3) when absent
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".obj":
        vertices, faces = _parse_obj(path, want_faces)
    elif suffix == ".ply":
        vertices, faces = _parse_ply(path, want_faces)
    else:
        raise InputError(path, f"unsupported mesh format '{path.suffix}' (expected .obj or .ply)")
    _check_finite(path, vertices, frame_index)
    return vertices, _check_faces(path, faces, vertices.shape[0])


# --------------------------------------------------------------------------------------------------
# readers


def read_mesh_folder(folder: str | os.PathLike[str], spec: SampleSpec = SampleSpec()) -> ReadResult:
    """Read a folder of per-frame ``.obj`` or ``.ply`` files, frames in natural name order.

    Faces come from the first frame; every frame must have its vertex count. Frame ``k`` is at
    ``k / spec.fps`` seconds and ``spec.frames`` caps how many frames are read.

    Returns
    -------
    ReadResult, reader ``meshseq``: vertices (T, N, 3), faces (F, 3), times (T,)
    """
    folder = Path(folder)
    all_files = frame_files(folder)
    first_frame, count = _window(folder, len(all_files), spec)
    files = all_files[first_frame : first_frame + count]

    first, faces = read_mesh_frame(files[0], want_faces=True, frame_index=first_frame)
    count = first.shape[0]
    guard_allocation(str(folder), len(files) * count, 12, "frame vertex")
    vertices = np.empty((len(files), count, 3), dtype=np.float32)
    for k, file in enumerate(files):  # one iteration per frame file; parsing inside is vectorised
        frame = first if k == 0 else read_mesh_frame(file, want_faces=False, frame_index=first_frame + k)[0]
        if frame.shape[0] != count:
            raise InputError(file, f"{frame.shape[0]} vertices, but the first frame {files[0].name} has {count}")
        vertices[k] = frame  # finite and within MAX_ABS_VALUE: read_mesh_frame checked
    times = (first_frame + np.arange(len(files), dtype=np.float64)) / spec.fps
    return _finish(folder, vertices, faces, times, "meshseq", spec.fps, len(all_files))


def frame_files(folder: str | os.PathLike[str]) -> list[Path]:
    """The ``.obj``/``.ply`` frames of a frame folder in natural name order (hidden files skipped).

    Raises :class:`InputError` for a missing folder, one without frames, or one mixing both formats.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder")
    files = [
        p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file() and not p.name.startswith(".")
    ]
    if not files:
        raise InputError(folder, "no .obj or .ply frames in folder")
    kinds = {p.suffix.lower() for p in files}
    if len(kinds) > 1:
        # a stray rest mesh or export in the other format would silently become a frame
        raise InputError(folder, f"folder mixes {' and '.join(sorted(kinds))} files; keep one format per sequence")
    files.sort(key=lambda p: (natural_key(p.name), p.name))
    return files


def read_pc2_header(path: str | os.PathLike[str]) -> tuple[int, int, float, float]:
    """Read and validate a PC2 header against the file size.

    Returns
    -------
    num_points, num_samples, start_frame, sample_rate (frames between samples)
    """
    path = Path(path)
    size = regular_file_size(path)
    try:
        with path.open("rb") as fh:
            head = fh.read(PC2_HEADER.size)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc.__class__.__name__})") from exc
    if len(head) < PC2_HEADER.size:
        raise InputError(path, f"{size} bytes, too short for the {PC2_HEADER.size}-byte PC2 header")
    magic, version, num_points, start, rate, num_samples = PC2_HEADER.unpack(head)
    if magic != PC2_MAGIC:
        raise InputError(path, f"not a PC2 file (magic {magic!r})")
    if version != 1:
        raise InputError(path, f"unsupported PC2 version {version} (expected 1)")
    if num_points <= 0 or num_samples <= 0:
        raise InputError(path, f"PC2 header declares {num_points} points x {num_samples} samples")
    if not (math.isfinite(start) and math.isfinite(rate) and rate > 0):
        raise InputError(path, f"bad PC2 timing (start frame {start}, sample rate {rate})")
    expected = PC2_HEADER.size + num_points * num_samples * 12  # python ints: no int32 overflow
    if size < expected:
        raise InputError(
            path,
            f"truncated: header declares {num_points} points x {num_samples} samples "
            f"({expected} bytes), file has {size}",
        )
    if size > expected:
        # extra bytes mean the header does not describe the payload; guessing would misread it
        raise InputError(
            path, f"{size - expected} bytes after the {num_points} x {num_samples} samples the header declares"
        )
    # PC2 counts frames: at any plausible rate (up to 1000 fps) the clip must lie within the bound
    last = start + (num_samples - 1) * rate
    if abs(start) > MAX_CLIP_SECONDS * 1000 or abs(last) > MAX_CLIP_SECONDS * 1000:
        raise InputError(path, f"absurd PC2 timing: start frame {start:g}, sample rate {rate:g}, {num_samples} samples")
    return num_points, num_samples, float(start), float(rate)


def read_pc2_samples(path: str | os.PathLike[str], first: int, count: int, num_points: int) -> np.ndarray:
    """Samples ``first .. first + count - 1`` of a PC2 cache whose header was checked.

    Returns
    -------
    (count, num_points, 3) float32, every value finite and within ``MAX_ABS_VALUE``
    """
    path = Path(path)
    guard_allocation(str(path), count * num_points, 12, "point sample")
    try:
        raw = np.fromfile(
            path, dtype="<f4", count=count * num_points * 3, offset=PC2_HEADER.size + first * num_points * 12
        )
    except OSError as exc:
        raise InputError(path, f"cannot read samples ({exc.strerror or exc.__class__.__name__})") from exc
    if raw.size != count * num_points * 3:
        raise InputError(path, "the samples end early (the file changed while it was read)")
    vertices = raw.reshape(count, num_points, 3).astype(np.float32)
    for k in np.flatnonzero(~(np.abs(vertices) <= MAX_ABS_VALUE).all(axis=(1, 2)))[:1]:
        _check_finite(path, vertices[k], first + int(k))
    return vertices


def find_rest_mesh(path: Path) -> Path | None:
    """A mesh named like the cache next to it (``box.pc2`` -> ``box.obj`` / ``box.ply``), confined to its folder."""
    for suffix in (".obj", ".ply", ".OBJ", ".PLY"):
        candidate = path.with_suffix(suffix)
        if candidate.exists() or candidate.is_symlink():
            return resolve_reference(path, candidate.name, "rest mesh")
    return None


def read_pc2(
    path: str | os.PathLike[str], rest_mesh: str | os.PathLike[str] | None = None, spec: SampleSpec = SampleSpec()
) -> ReadResult:
    """Read a PC2 point cache.

    Sample ``k`` is at frame ``start + k * rate``, i.e. ``(start + k * rate) / spec.fps`` seconds
    (PC2 stores no frame rate). Faces come from ``rest_mesh`` or from an ``.obj``/``.ply`` with the
    cache's name next to it, whose vertices must be in cache point order (only the count is
    checked); without one, faces are empty (a point set).

    Returns
    -------
    ReadResult, reader ``pc2``: vertices (T, N, 3) in the cache's (object) space, faces (F, 3) or
    (0, 3), times (T,); ``fps`` is ``spec.fps / rate``, the rate of the samples
    """
    path = Path(path)
    num_points, num_samples, start, rate = read_pc2_header(path)
    first, count = _window(path, num_samples, spec)
    vertices = read_pc2_samples(path, first, count, num_points)

    rest = Path(rest_mesh) if rest_mesh is not None else find_rest_mesh(path)
    faces = np.zeros((0, 3), dtype=np.int64)
    if rest is not None:
        rest_vertices, faces = read_mesh_frame(rest, want_faces=True)
        if rest_vertices.shape[0] != num_points:
            raise InputError(
                rest, f"rest mesh has {rest_vertices.shape[0]} vertices, cache {path.name} has {num_points} points"
            )
    times = (start + (first + np.arange(count, dtype=np.float64)) * rate) / spec.fps
    return _finish(path, vertices, faces, times, "pc2", spec.fps / rate, num_samples)


def _npz_member_shape(archive: np.lib.npyio.NpzFile, key: str) -> tuple[int, ...] | None:
    """Shape from an ``.npz`` member's header without loading its data (None if unreadable)."""
    try:
        with archive.zip.open(f"{key}.npy") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                return np.lib.format.read_array_header_1_0(fh)[0]
            if version == (2, 0):
                return np.lib.format.read_array_header_2_0(fh)[0]
    except (KeyError, ValueError, OSError, zipfile.BadZipFile):
        pass
    return None  # leave the verdict to np.load


def _vertex_array(path: Path, vertices: np.ndarray) -> None:
    """Check a (T, N, 3) numeric vertex array's shape and type before it is sliced and cast."""
    if vertices.ndim != 3 or vertices.shape[2] != 3:
        raise InputError(path, f"vertices must be (T, N, 3), got {vertices.shape}")
    if vertices.dtype.kind not in "fiu":
        raise InputError(path, f"vertices must be numeric, got dtype {vertices.dtype}")


def read_array_file(path: str | os.PathLike[str], spec: SampleSpec = SampleSpec()) -> ReadResult:
    """Read a ``.npz`` (``vertices (T, N, 3)``, optional ``faces``, ``times``, ``fps``) or ``.npy`` (T, N, 3).

    Faces may be (F, k >= 3) polygons, fan-triangulated. Without ``times``, frame ``k`` is at
    ``k / fps`` with the file's ``fps`` or else ``spec.fps``; ``spec.frames`` caps the frame count.

    Returns
    -------
    ReadResult, reader ``array``: vertices (T, N, 3), faces (F, 3), times (T,)
    """
    path = Path(path)
    suffix = path.suffix.lower()
    load_errors = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile)
    if suffix == ".npy":
        array = _npy_map(path)
        first, count = _window(path, array.shape[0], spec)
        guard_allocation(str(path), count * array.shape[1], 12, "frame vertex")
        vertices = np.array(array[first : first + count], dtype=np.float32)
        times = (first + np.arange(count, dtype=np.float64)) / spec.fps
        return _finish(path, vertices, np.zeros((0, 3)), times, "array", spec.fps, array.shape[0])
    if suffix != ".npz":
        raise InputError(path, f"unsupported array format '{path.suffix}' (expected .npz or .npy)")

    regular_file_size(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            if "vertices" not in archive.files:
                raise InputError(path, f"no 'vertices' array (has {sorted(archive.files)})")
            shape = _npz_member_shape(archive, "vertices")
            if shape is not None and len(shape) == 3:
                guard_allocation(str(path), math.prod(shape[:2]), 12, "frame vertex")
            vertices = archive["vertices"]
            faces = archive["faces"] if "faces" in archive.files else np.zeros((0, 3), dtype=np.int64)
            times = archive["times"] if "times" in archive.files else None
            fps = archive["fps"] if "fps" in archive.files else None
    except load_errors as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, "not a readable .npz archive (damaged, truncated or holding pickled objects)") from exc

    _vertex_array(path, vertices)
    available = vertices.shape[0]
    first, count = _window(path, available, spec)
    with np.errstate(over="ignore", invalid="ignore"):
        vertices = np.asarray(vertices[first : first + count], dtype=np.float32)

    if fps is not None:
        if fps.size != 1 or fps.dtype.kind not in "fiu" or not (np.isfinite(fps).all() and float(fps) > 0):
            raise InputError(path, f"fps must be one positive number, got {fps!r}")
        fps = float(fps.reshape(-1)[0])
    if times is None:
        if fps is None:
            fps = spec.fps
        times = (first + np.arange(count, dtype=np.float64)) / fps
    else:
        if times.ndim != 1 or times.shape[0] < available or times.dtype.kind not in "fiu":
            raise InputError(path, f"times must be ({available},) numbers, got {times.shape} {times.dtype}")
        times = times[first : first + count].astype(np.float64)
        if not (np.abs(times) <= MAX_CLIP_SECONDS).all() or (np.diff(times) <= 0).any():
            raise InputError(path, f"times must be strictly increasing and within {MAX_CLIP_SECONDS:g} s")
    if fps is None:
        # the file gives times but no rate: report the rate its samples were taken at
        fps = 1.0 / float(np.median(np.diff(times))) if count > 1 else spec.fps

    faces = np.asarray(faces)
    if faces.size == 0:
        faces = np.zeros((0, 3), dtype=np.int64)
    elif faces.ndim != 2 or faces.shape[1] < 3 or faces.dtype.kind not in "iu":
        raise InputError(path, f"faces must be (F, k>=3) integers, got {faces.shape} {faces.dtype}")
    elif faces.shape[1] > 3:
        polygons = faces.shape[0]
        faces = _fan_triangulate(faces.astype(np.int64).ravel(), np.full(polygons, faces.shape[1], dtype=np.int64))
    faces = _check_faces(path, faces, vertices.shape[1])
    return _finish(path, vertices, faces, times, "array", fps, available)


def _npy_map(path: Path) -> np.ndarray:
    """A ``.npy`` (T, N, 3) array memory-mapped: its shape is known, and checked, before data is read."""
    regular_file_size(path)
    try:
        array = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(path, "not a readable .npy array (damaged header, truncated or pickled)") from exc
    if not isinstance(array, np.ndarray):
        raise InputError(path, "not a single .npy array")
    _vertex_array(path, array)
    return array


def array_frame_count(path: str | os.PathLike[str]) -> int:
    """Frames (T) of a ``.npy`` or ``.npz`` vertex array, from its header (no data read)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return int(_npy_map(path).shape[0])
    regular_file_size(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            if "vertices" not in archive.files:
                raise InputError(path, f"no 'vertices' array (has {sorted(archive.files)})")
            shape = _npz_member_shape(archive, "vertices")
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, "not a readable .npz archive (damaged or truncated)") from exc
    if shape is None or len(shape) != 3 or shape[2] != 3:
        raise InputError(path, f"vertices must be (T, N, 3), got {shape}")
    return int(shape[0])


def read_mesh_sequence(path: str | os.PathLike[str], spec: SampleSpec = SampleSpec()) -> ReadResult:
    """Read any mesh sequence this module knows: a frame folder, ``.pc2``, ``.npz`` or ``.npy``."""
    path = Path(path)
    if path.is_dir():
        return read_mesh_folder(path, spec)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    suffix = path.suffix.lower()
    if suffix == ".pc2":
        return read_pc2(path, spec=spec)
    if suffix in (".npz", ".npy"):
        return read_array_file(path, spec)
    raise InputError(path, f"unsupported mesh sequence format '{path.suffix}' (expected a folder, .pc2, .npz, .npy)")
