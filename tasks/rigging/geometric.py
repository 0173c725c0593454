"""The geometric rigger: a skeleton from the first-frame mesh's shape, weights by bone heat.

Pipeline: weld and decimate the mesh into a work mesh; voxelise it solid; extract the geodesic
level-set tree of the solid (:mod:`.skeleton`); prune and resample it to at most ``max_joints``
joints (fewer on small meshes); solve bone-heat weights on the work mesh; carry them back to every
input vertex; drop joints whose subtree carries no weight.
"""

from __future__ import annotations

import time

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.rig import Rig
from .config import RigConfig, assemble_rig, joint_names
from .mesh import VoxelGrid, bbox_diagonal, make_work_mesh, transfer_weights, voxelize
from .skeleton import Skeleton, reeb_tree, simplify
from .skinning import bone_heat, top_k
from .source import drop_unweighted_subtrees

MIN_JOINTS = 8


def check_mesh(vertices: np.ndarray, faces: np.ndarray, source: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validated float64 (N, 3) vertices and int64 (F, 3) faces; raises :class:`InputError`."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(source, f"vertices must be a non-empty (N, 3) array, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise InputError(source, "non-finite vertex position")
    f = np.asarray(faces if faces is not None else np.zeros((0, 3)), dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise InputError(source, f"face index out of range [0, {len(v)})")
    if np.ptp(v, axis=0).max() == 0:
        raise InputError(source, "all vertices coincide")
    return v, f


def geometric_skeleton(
    vertices: np.ndarray, faces: np.ndarray, config: RigConfig = RigConfig()
) -> tuple[Skeleton, VoxelGrid]:
    """The simplified level-set skeleton of a mesh, and the voxel grid it came from.

    Parameters
    ----------
    vertices : (M, 3) work-mesh vertices; faces : (F, 3)
    """
    diag = bbox_diagonal(vertices)
    grid = voxelize(vertices, faces, adaptive_resolution(vertices, faces, config.voxel_resolution, config.max_voxels))
    tree = reeb_tree(grid, config.band)
    # A joint needs vertices to be posed by: small meshes get fewer joints (no free, unweighted ones).
    target = min(config.target_joints, config.max_joints, max(MIN_JOINTS, len(vertices) // config.vertices_per_joint))
    skeleton = simplify(
        tree, config.max_joints, target, config.prune_ratio, config.min_branch * diag, config.merge_distance * diag
    )
    return skeleton, grid


def adaptive_resolution(
    vertices: np.ndarray, faces: np.ndarray, resolution: int, max_voxels: int, probe: int = 48
) -> int:
    """The voxel resolution, lowered for bulky shapes so the solid has about ``max_voxels`` voxels.

    The solid's voxel count grows with the cube of the resolution; a coarse probe voxelisation
    measures how full the bounding box is (a ball fills half of it, a snake a few percent).
    """
    if resolution <= probe:
        return int(resolution)
    filled = int(voxelize(vertices, faces, probe).solid.sum())
    expected = filled * (resolution / probe) ** 3
    if expected <= max_voxels:
        return int(resolution)
    return int(max(probe, np.floor(probe * (max_voxels / max(filled, 1)) ** (1.0 / 3.0))))


def rig_geometric(vertices0: np.ndarray, faces: np.ndarray, config: RigConfig = RigConfig()) -> Rig:
    """Rig a mesh from its shape alone.

    Parameters
    ----------
    vertices0 : (N, 3) the rest (first-frame) mesh; faces : (F, 3) (may be non-manifold, have
        several parts, or be empty for a point set)

    Returns
    -------
    Rig with ``method="geometric"``, rest vertices ``vertices0``, at most ``config.max_joints``
    joints and ``config.influences`` weights per vertex.
    """
    start = time.perf_counter()
    v, f = check_mesh(vertices0, faces)
    work = make_work_mesh(v, f, config.decimate_to)
    skeleton, grid = geometric_skeleton(work.vertices, work.faces, config)
    dense = bone_heat(work.vertices, work.faces, skeleton.positions, skeleton.parents, grid)
    if work.source_to_work is not None:
        idx, w = top_k(dense[work.source_to_work], config.influences)
    else:
        # Decimated: blend the work mesh's weights onto the full-resolution vertices.
        wide_idx, wide_w = top_k(dense, config.influences + 2)
        idx, w = top_k(transfer_weights(work.vertices, v, wide_idx, wide_w, skeleton.num_joints), config.influences)
    extra = {
        "work_vertices": str(len(work.vertices)),
        "work_faces": str(len(work.faces)),
        "decimation": work.decimation,
        "voxel_size": f"{grid.size:.6g}",
        "seconds": f"{time.perf_counter() - start:.3f}",
    }
    rig = drop_unweighted_subtrees(
        assemble_rig(skeleton.positions, skeleton.parents, v.astype(np.float32), idx, w, "geometric", extra)
    )
    rig.joint_names = joint_names(rig.num_joints)
    return rig
