"""What every reader returns, and the time sampling and size limits they share."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence

# Refuse inputs whose decoded arrays would exceed this many bytes, before allocating them.
MAX_DECODED_BYTES = 4 << 30
MAX_FRAMES = 10_000_000  # frame counts beyond this are absurd whatever a frame costs
# Refuse animations whose keys or clip range lie beyond this many seconds from zero: no real clip is
# longer than an hour, and a bogus key time of 1e5 s would otherwise ask for millions of frames.
MAX_CLIP_SECONDS = 3600.0
# Largest magnitude a position, offset or matrix entry may have: what float32 holds, with headroom for
# the products of evaluation (a value near float32's 3.4e38 overflows as soon as it is transformed).
MAX_ABS_VALUE = 1e30


@dataclass(frozen=True)
class SampleSpec:
    """Which part of an animation to sample.

    Attributes
    ----------
    fps : sampling rate in frames per second
    frames : frames per window; ``None`` means every frame of the clip (then ``window`` must be 0)
    clip : clip name or index (``None``: the file's first clip)
    window : which window of ``frames`` frames: frames ``window * frames .. (window + 1) * frames - 1``
        of the clip. A clip (or last window) shorter than ``frames`` keeps its true length.
    """

    fps: float = 30.0
    frames: int | None = 24
    clip: str | int | None = None
    window: int = 0


@dataclass
class ReadResult:
    """A reader's output.

    Attributes
    ----------
    sequence : the evaluated mesh over time, in the file's own coordinates and units
    rig : the file's own skin as a :class:`Rig` (rest = bind pose), when it has one
    motion : the skin joints' animation as a :class:`SkeletonMotion`, same joints as ``rig``
    clip : name of the sampled clip
    fps : sampling rate of ``sequence``
    reader : short reader name (``gltf``, ``fbx``, ...); ``reader_version`` bumps when output changes
    frames_available : frames of the whole clip at ``fps`` (all windows together); ``None`` on
        construction means the sequence is the whole clip
    """

    sequence: MeshSequence
    reader: str
    reader_version: int
    fps: float
    rig: Rig | None = None
    motion: SkeletonMotion | None = None
    clip: str | None = None
    frames_available: int | None = None

    def __post_init__(self) -> None:
        if self.frames_available is None:
            self.frames_available = self.sequence.frames


def clip_frame_count(start: float, end: float, fps: float) -> int:
    """Frames sampled at ``fps`` within ``[start, end]`` seconds (file times carry rounding)."""
    return math.floor((end - start) * fps + 1e-3) + 1


def window_range(available: int, spec: SampleSpec) -> tuple[int, int]:
    """First frame and frame count of ``spec``'s window in a clip of ``available`` frames.

    Raises ``ValueError`` for a non-positive frame count or a window past the clip's end (callers
    name the file in an :class:`InputError`).
    """
    if spec.frames is None:
        if spec.window != 0:
            raise ValueError(f"window {spec.window} needs a frame count (frames=None takes the whole clip)")
        return 0, available
    if int(spec.frames) <= 0:
        raise ValueError(f"frames must be positive, got {spec.frames}")
    if spec.window < 0:
        raise ValueError(f"window must be >= 0, got {spec.window}")
    first = spec.window * int(spec.frames)
    if first >= available:
        windows = -(-available // int(spec.frames))
        raise ValueError(
            f"window {spec.window} starts at frame {first}, past the clip's {available} frames ({windows} windows)"
        )
    return first, min(int(spec.frames), available - first)


def check_fps(fps: float) -> None:
    """Raise ``ValueError`` unless ``fps`` is a positive finite number."""
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")


def sample_window(
    source: str, start: float, end: float, spec: SampleSpec, bytes_per_frame: int
) -> tuple[np.ndarray, int]:
    """Sample times of ``spec``'s window of the clip ``[start, end]``, after the size guard.

    Parameters
    ----------
    source : the file, named in errors
    start, end : clip range in seconds; both within ``MAX_CLIP_SECONDS`` of zero
    spec : fps, frames per window and window index
    bytes_per_frame : what the caller allocates per sampled frame (checked before anything is)

    Returns
    -------
    times : (T,) float64 ``start + k / fps`` for the window's frames k (no padding past ``end``)
    available : frames of the whole clip at ``spec.fps``
    """
    check_fps(spec.fps)
    for what, value in (("start", start), ("end", end)):
        if not math.isfinite(value) or abs(value) > MAX_CLIP_SECONDS:
            raise InputError(source, f"animation {what} time {value:g} s is beyond the {MAX_CLIP_SECONDS:g} s limit")
    if end < start:
        raise InputError(source, f"animation ends ({end:g} s) before it starts ({start:g} s)")
    available = clip_frame_count(start, end, spec.fps)
    guard_allocation(source, available, 0, "frame")  # absurd fps x duration
    try:
        first, count = window_range(available, spec)
    except ValueError as exc:
        raise InputError(source, str(exc)) from exc
    guard_allocation(source, count, bytes_per_frame, "frame")
    return start + (first + np.arange(count, dtype=np.float64)) / spec.fps, available


def sample_times(start: float, end: float, spec: SampleSpec) -> np.ndarray:
    """(T,) sample times of ``spec``'s window of ``[start, end]`` (see :func:`sample_window`).

    Raises ``ValueError`` for bad sampling parameters or a window past the end.
    """
    check_fps(spec.fps)
    first, count = window_range(clip_frame_count(start, end, spec.fps), spec)
    return start + (first + np.arange(count, dtype=np.float64)) / spec.fps


def guard_allocation(source: str, count: int, bytes_per_item: int, what: str) -> None:
    """Raise :class:`InputError` before allocating ``count * bytes_per_item`` bytes beyond the guard.

    A zero ``bytes_per_item`` checks ``count`` against ``MAX_FRAMES`` only.
    """
    if count < 0 or count * bytes_per_item > MAX_DECODED_BYTES or (bytes_per_item == 0 and count > MAX_FRAMES):
        raise InputError(source, f"absurd {what} count {count} (would need {count * bytes_per_item / 2**30:.1f} GiB)")


def check_magnitude(source: str, values: np.ndarray, what: str) -> None:
    """Raise :class:`InputError` if ``values`` holds NaN, infinity or a magnitude over ``MAX_ABS_VALUE``."""
    values = np.asarray(values)
    if values.size == 0 or values.dtype.kind not in "fc":
        return
    bad = ~(np.abs(values) <= MAX_ABS_VALUE)  # NaN compares false
    if bad.any():
        first = values.reshape(-1)[int(np.argmax(bad.reshape(-1)))]
        kind = "not a number" if np.isnan(first) else ("infinite" if np.isinf(first) else f"{float(first):.3g}")
        raise InputError(source, f"{what} holds an absurd value ({kind}; limit {MAX_ABS_VALUE:g})")
