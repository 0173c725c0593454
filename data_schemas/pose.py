"""``PoseTrack``: what stage-1 fitting produces for one sequence.

All quantities live in the frame-0 unit-cube frame of the sequence (``(v + offset) * scale``), the
frame every reported error uses.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .npz import load_npz_record, save_npz_record

POSE_FORMAT_VERSION = 1


@dataclass
class PoseTrack:
    """Per-frame skeleton poses.

    Attributes
    ----------
    poses : (T, J, 6) float32, per joint a local rotation (axis-angle) and a local translation
    global_positions : (T, J, 3) float32, joint positions
    frame_mse : (T,) float64, mean squared vertex distance per frame
    frame_max_error : (T,) float64, largest vertex distance per frame
    solver, iterations, seconds : how it was obtained
    """

    poses: np.ndarray
    global_positions: np.ndarray
    frame_mse: np.ndarray
    frame_max_error: np.ndarray
    solver: str
    iterations: int
    seconds: float
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def mse(self) -> float:
        return float(np.mean(self.frame_mse))

    @property
    def max_vertex_error(self) -> float:
        return float(np.max(self.frame_max_error))

    @property
    def frames(self) -> int:
        return int(self.poses.shape[0])

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the track to ``path`` (``.npz``, atomically); returns the path."""
        return save_npz_record(
            path,
            {
                "poses": self.poses.astype(np.float32),
                "global_positions": self.global_positions.astype(np.float32),
                "frame_mse": self.frame_mse,
                "frame_max_error": self.frame_max_error,
            },
            {
                "solver": self.solver,
                "iterations": self.iterations,
                "seconds": self.seconds,
                "extra": self.extra,
                "format_version": POSE_FORMAT_VERSION,
            },
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PoseTrack:
        """Read a track written by :meth:`save`; :class:`InputError` naming the file if it is not one."""
        arrays, info = load_npz_record(
            path, ("poses", "global_positions", "frame_mse", "frame_max_error"), "pose track file"
        )
        try:
            return cls(
                arrays["poses"],
                arrays["global_positions"],
                arrays["frame_mse"],
                arrays["frame_max_error"],
                str(info["solver"]),
                int(info["iterations"]),
                float(info["seconds"]),
                dict(info.get("extra", {})),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise InputError(path, f"not a pose track file ({exc})") from exc
