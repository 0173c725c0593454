"""The ``Rig`` record: a joint tree bound to a rest mesh by sparse linear-blend-skinning weights.

Skinning convention (the same for a file's own skin and for a rig that a rigger builds):
``v_i(t) = sum_k w_ik G_{j_ik}(t) B_{j_ik}^-1 r_i`` where ``r`` are the rest vertices, ``B`` the
joint-to-world bind matrices and ``G(t)`` the joints' world transforms at frame t. A rigger that rigs
frame 0 uses frame 0 as the rest mesh; a file's skin keeps its own bind pose, so its LBS is exact.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .npz import load_npz_record, save_npz_record

RIG_FORMAT_VERSION = 1


@dataclass
class Rig:
    """A skeleton and its skinning.

    Attributes
    ----------
    joint_names : list of J str
    parents : (J,) int32, parent index or -1 for a root
    bind_matrices : (J, 4, 4) float64, joint-to-world transforms in the bind pose
    rest_vertices : (N, 3) float32, the mesh in the bind pose
    weight_indices : (N, K) int32, joint index per influence
    weights : (N, K) float32, influence weights (rows sum to 1; unused slots are 0)
    method : str, which rigger made it (``source``, ``geometric``, ...)
    """

    joint_names: list[str]
    parents: np.ndarray
    bind_matrices: np.ndarray
    rest_vertices: np.ndarray
    weight_indices: np.ndarray
    weights: np.ndarray
    method: str = "source"
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.joint_names = [str(n) for n in self.joint_names]
        self.parents = np.asarray(self.parents, dtype=np.int32).reshape(-1)
        self.bind_matrices = np.asarray(self.bind_matrices, dtype=np.float64).reshape(-1, 4, 4)
        self.rest_vertices = np.asarray(self.rest_vertices, dtype=np.float32).reshape(-1, 3)
        self.weight_indices = np.asarray(self.weight_indices, dtype=np.int32)
        self.weights = np.asarray(self.weights, dtype=np.float32)
        joints = len(self.joint_names)
        if self.parents.shape != (joints,) or self.bind_matrices.shape[0] != joints:
            raise ValueError(f"rig arrays disagree on the joint count {joints}")
        if self.weight_indices.shape != self.weights.shape or self.weights.shape[0] != self.rest_vertices.shape[0]:
            raise ValueError("rig weights must be (N, K) with N rest vertices")

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def rest_joint_positions(self) -> np.ndarray:
        """(J, 3) joint positions in the bind pose."""
        return self.bind_matrices[:, :3, 3]

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the rig to ``path`` (``.npz``, atomically); returns the path."""
        return save_npz_record(
            path,
            {
                "joint_names": np.array(self.joint_names, dtype=np.str_),
                "parents": self.parents,
                "bind_matrices": self.bind_matrices,
                "rest_vertices": self.rest_vertices,
                "weight_indices": self.weight_indices,
                "weights": self.weights,
            },
            {"method": self.method, "extra": self.extra, "format_version": RIG_FORMAT_VERSION},
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Rig:
        """Read a rig written by :meth:`save`; :class:`InputError` naming the file if it is not one."""
        names = ("joint_names", "parents", "bind_matrices", "rest_vertices", "weight_indices", "weights")
        arrays, info = load_npz_record(path, names, "rig file")
        try:
            return cls(
                joint_names=list(arrays["joint_names"]),
                parents=arrays["parents"],
                bind_matrices=arrays["bind_matrices"],
                rest_vertices=arrays["rest_vertices"],
                weight_indices=arrays["weight_indices"],
                weights=arrays["weights"],
                method=str(info.get("method", "source")),
                extra=dict(info.get("extra", {})),
            )
        except (ValueError, TypeError) as exc:
            raise InputError(path, f"not a rig file ({exc})") from exc
