"""Export a dataset sequence's fitted pseudo-skeleton as skeletal animation (GLB, BVH)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import load_sequence
from ...data_schemas.shards import read_shard
from ...models.fitting import poses_to_world
from ..ingest.gltf import motion_from_world
from ..ingest.gltf_appearance import Appearance, has_appearance, read_appearance
from .bvh_writer import write_bvh
from .gltf_writer import write_skinned_glb

log = logging.getLogger(__name__)


def track_to_motion(
    poses: np.ndarray, parents: np.ndarray, names: list[str], offset: np.ndarray, scale: float, fps: float
) -> SkeletonMotion:
    """Fitted local poses (T, J, 6) in the frame-0 unit cube -> a motion in the source's units.

    World translations are mapped back with ``x / scale - offset``; rotations are unchanged.
    """
    world = poses_to_world(poses.astype(np.float64), parents)
    world[..., :3, 3] = world[..., :3, 3] / scale - offset
    return motion_from_world(names, parents, world, fps)


def source_appearance(source: str | os.PathLike[str], n_vertices: int, n_faces: int) -> Appearance | None:
    """The UVs and materials of a glTF source, when its vertices and faces are the mesh's (else None)."""
    if not has_appearance(source) or not Path(source).is_file():
        return None
    look = read_appearance(source)
    uv_ok = look.texcoords is None or look.texcoords.shape[0] == n_vertices
    if not uv_ok or look.face_materials.shape[0] != n_faces:
        log.warning(
            "%s: its UVs/materials do not match the mesh (%d vertices, %d faces); exporting without them",
            source,
            n_vertices,
            n_faces,
        )
        return None
    return look


def export_sequence(
    seq_id: str, data_root: str | os.PathLike[str], glb: str | None = None, bvh: str | None = None
) -> dict:
    """Write the fitted skeleton of ``seq_id`` (from the last dataset run) as GLB and/or BVH.

    Every file the export reads (sequence, rig, fit row) is checked against the hash its completion
    record holds: a damaged data root is an :class:`InputError` saying to re-run, never a bad export.

    Returns
    -------
    dict: id, frames, joints, mse and the paths written (``glb``, ``bvh``)
    """
    from ..dataset import read_outcome
    from ..ingest.pipeline import verify_outputs

    root = Path(data_root)
    outcome = read_outcome(root, seq_id)
    if outcome is None:
        raise InputError(root, f"no sequence {seq_id!r} in this data root (see manifest.parquet)")
    if not outcome.fit_row or "fit" not in outcome.outputs:
        raise InputError(root, f"sequence {seq_id!r} has no fitted skeleton ({outcome.reason or 'not fitted'})")
    recorded = {**outcome.outputs["ingest"].files, **outcome.outputs["rig"].files, **outcome.outputs["fit"].files}
    if problem := verify_outputs(recorded):
        raise InputError(root, f"sequence {seq_id!r}: {problem}; run 'skelgen4d dataset run' again to rebuild it")
    row = read_shard(outcome.fit_row)[0]
    sequence, meta = load_sequence(outcome.sequence_path)
    rig = Rig.load(outcome.rig_path)
    offset, scale = sequence.normalization()
    poses = np.asarray(row["poses"], dtype=np.float64).reshape(row["frames"], row["joints"], 6)
    motion = track_to_motion(poses, rig.parents, rig.joint_names, offset, scale, row["fps"])
    written = {}
    if glb:
        look = source_appearance(outcome.source, sequence.num_vertices, len(sequence.faces))
        written["glb"] = str(
            write_skinned_glb(
                glb, rig, sequence.faces, motion, appearance=look, name=seq_id, clip_name=meta.action or seq_id
            )
        )
    if bvh:
        written["bvh"] = str(write_bvh(bvh, motion))
    return {"id": seq_id, "frames": motion.frames, "joints": motion.num_joints, "mse": row["mse"], **written}
