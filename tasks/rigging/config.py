"""Rigger settings and the shared helper that turns a joint tree and weights into a :class:`Rig`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...data_schemas.rig import Rig
from ...models.transforms import compose_trs

METHODS = ("geometric", "source", "unirig", "motion")
MAX_JOINTS = 96


@dataclass(frozen=True)
class RigConfig:
    """How to rig a mesh.

    Attributes
    ----------
    method : ``geometric`` (default), ``source``, ``unirig`` or ``motion``
    max_joints : hard cap on the joint count (success criterion: 96)
    influences : joints per vertex (k of the sparse weights)
    decimate_to : face budget of the work mesh the skeleton and weights are computed on
    voxel_resolution : voxels along the longest side for the solid (geometric)
    max_voxels : bulky shapes get a coarser grid so the solid has about this many voxels
    band : level-set band width in voxels (geometric)
    target_joints : joints the geometric skeleton is resampled to (capped by ``max_joints``)
    vertices_per_joint : and by the work mesh's vertices over this (small meshes, fewer joints)
    prune_ratio : side branches shorter than this x the local radius are pruned (geometric)
    min_branch : plus this fraction of the bounding-box diagonal (geometric)
    merge_distance : joints closer than this fraction of the diagonal are merged
    motion_clusters : rigid clusters (= joints) of the motion rigger (capped by ``max_joints``)
    motion_iterations : cluster-update iterations of the motion rigger
    motion_frames : at most this many frames (evenly spaced) drive the motion clustering
    motion_refits : SSDR rounds of (fit transforms with the stage-1 fitter, re-solve weights)
    motion_relative_error : the motion rigger doubles its clusters while its blend misses by more
        than this fraction of the motion's largest displacement (the dataset's success ratio)
    seed : k-means seed (motion)
    unirig_path : UniRig checkout (default: env ``SKELGEN4D_UNIRIG``)
    unirig_commands : shell commands run in the checkout; ``{input}`` (the exported GLB),
        ``{work}`` (a scratch folder) and ``{unirig}`` are filled in
    unirig_timeout : seconds for all UniRig commands together
    """

    method: str = "geometric"
    max_joints: int = MAX_JOINTS
    influences: int = 4
    decimate_to: int = 20000
    voxel_resolution: int = 128
    max_voxels: int = 150000
    band: float = 2.0
    target_joints: int = 64
    vertices_per_joint: int = 6
    prune_ratio: float = 1.5
    min_branch: float = 0.02
    merge_distance: float = 0.005
    motion_clusters: int = 64
    motion_iterations: int = 12
    motion_frames: int = 48
    motion_refits: int = 0
    motion_relative_error: float = 0.1
    seed: int = 0
    unirig_path: str | None = None
    unirig_commands: tuple[str, ...] = (
        "bash launch/inference/generate_skeleton.sh --input {input} --output {work}/skeleton.fbx",
        "bash launch/inference/generate_skin.sh --input {work}/skeleton.fbx --output {work}/skin.fbx",
    )
    unirig_timeout: float = 1800.0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown rig method {self.method!r} (available: {', '.join(METHODS)})")
        if not self.max_joints >= 1:
            raise ValueError("max_joints must be positive")
        if not 1 <= self.influences <= 16:
            raise ValueError("influences must be in 1..16")


def joint_names(count: int) -> list[str]:
    """``joint_00``, ``joint_01``, ... (two digits up to 100 joints)."""
    width = max(2, len(str(max(count - 1, 0))))
    return [f"joint_{i:0{width}d}" for i in range(count)]


def assemble_rig(
    positions: np.ndarray,
    parents: np.ndarray,
    rest_vertices: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    method: str,
    extra: dict[str, str] | None = None,
    names: list[str] | None = None,
) -> Rig:
    """A :class:`Rig` with rigid, world-aligned bind matrices at the joint positions.

    Parameters
    ----------
    positions : (J, 3) joint positions in the rest pose; parents : (J,), parents first
    rest_vertices : (N, 3); indices, weights : (N, K)
    """
    positions = np.asarray(positions, dtype=np.float64)
    bind = compose_trs(positions, np.broadcast_to(np.eye(3), (len(positions), 3, 3)))
    return Rig(
        joint_names=names if names is not None else joint_names(len(positions)),
        parents=np.asarray(parents),
        bind_matrices=bind,
        rest_vertices=rest_vertices,
        weight_indices=indices,
        weights=weights,
        method=method,
        extra=dict(extra or {}),
    )
