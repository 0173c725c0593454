"""``SkeletonMotion``: joint-tree animation without a mesh (BVH files, ground-truth trajectories)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .kinematics import chain_world_transforms, compose_trs
from .npz import load_npz_record, save_npz_record

MOTION_FORMAT_VERSION = 1


@dataclass
class SkeletonMotion:
    """Local joint transforms over time.

    Attributes
    ----------
    joint_names : list of J str
    parents : (J,) int32, parent index (always smaller than the joint's own) or -1 for the root
    offsets : (J, 3) float64, rest local translations (BVH OFFSET)
    local_rotations : (T, J, 3, 3) float64
    local_translations : (T, J, 3) float64, usually the offsets, animated where the file says so
    fps : float
    channel_orders : list of J str, the Euler order each joint's file channels used ("" if none)
    """

    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    local_rotations: np.ndarray
    local_translations: np.ndarray
    fps: float
    channel_orders: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int32).reshape(-1)
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        self.local_rotations = np.asarray(self.local_rotations, dtype=np.float64)
        self.local_translations = np.asarray(self.local_translations, dtype=np.float64)
        joints = len(self.joint_names)
        if not self.channel_orders:
            self.channel_orders = [""] * joints
        if (
            self.parents.shape != (joints,)
            or self.local_rotations.shape[1:] != (joints, 3, 3)
            or self.local_translations.shape != self.local_rotations.shape[:2] + (3,)
        ):
            raise ValueError(f"motion arrays disagree on (T, J) with J={joints}")
        if np.any(self.parents >= np.arange(joints)):
            raise ValueError("motion parents must precede their children")

    @property
    def frames(self) -> int:
        return int(self.local_rotations.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def world_transforms(self) -> np.ndarray:
        """(T, J, 4, 4) joint-to-world transforms."""
        return chain_world_transforms(compose_trs(self.local_translations, self.local_rotations), self.parents)

    def global_positions(self) -> np.ndarray:
        """(T, J, 3) joint positions."""
        return self.world_transforms()[..., :3, 3]

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the motion (and its global joint positions, for readers without our code) atomically."""
        return save_npz_record(
            path,
            {
                "joint_names": np.array(self.joint_names, dtype=np.str_),
                "parents": self.parents,
                "offsets": self.offsets,
                "local_rotations": self.local_rotations,
                "local_translations": self.local_translations,
                "global_positions": self.global_positions(),
            },
            {"fps": self.fps, "channel_orders": self.channel_orders, "format_version": MOTION_FORMAT_VERSION},
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SkeletonMotion:
        """Read a motion written by :meth:`save`; :class:`InputError` naming the file if it is not one."""
        names = ("joint_names", "parents", "offsets", "local_rotations", "local_translations")
        arrays, info = load_npz_record(path, names, "skeleton motion file")
        try:
            return cls(
                joint_names=list(arrays["joint_names"]),
                parents=arrays["parents"],
                offsets=arrays["offsets"],
                local_rotations=arrays["local_rotations"],
                local_translations=arrays["local_translations"],
                fps=float(info["fps"]),
                channel_orders=list(info["channel_orders"]),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise InputError(path, f"not a skeleton motion file ({exc})") from exc
