"""What every reader returns, and the time sampling they share."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence

# Refuse inputs whose decoded arrays would exceed this many bytes, before allocating them.
MAX_DECODED_BYTES = 4 << 30


@dataclass(frozen=True)
class SampleSpec:
    """Which part of an animation to sample: ``frames=None`` means every frame of the clip."""

    fps: float = 30.0
    frames: int | None = 24
    clip: str | int | None = None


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
    """

    sequence: MeshSequence
    reader: str
    reader_version: int
    fps: float
    rig: Rig | None = None
    motion: SkeletonMotion | None = None
    clip: str | None = None


def sample_times(start: float, end: float, spec: SampleSpec) -> np.ndarray:
    """(T,) sample times ``start + k / fps``: the first ``spec.frames``, or all within [start, end]."""
    if spec.fps <= 0:
        raise ValueError(f"fps must be positive, got {spec.fps}")
    if spec.frames is None:
        count = int(math.floor((end - start) * spec.fps + 1e-3)) + 1  # file times carry rounding
    else:
        count = int(spec.frames)
    if count <= 0:
        raise ValueError(f"frames must be positive, got {count}")
    return start + np.arange(count, dtype=np.float64) / spec.fps


def guard_allocation(source: str, count: int, bytes_per_item: int, what: str) -> None:
    """Raise before allocating ``count * bytes_per_item`` bytes when it exceeds the memory guard."""
    from ...data_schemas.errors import InputError

    if count < 0 or count * bytes_per_item > MAX_DECODED_BYTES:
        raise InputError(source, f"absurd {what} count {count} (would need {count * bytes_per_item / 2**30:.1f} GiB)")
