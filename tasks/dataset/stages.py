"""The stage contract: one function per stage, called by the CLI, the flow, the benchmarks and the demo.

- ingest: :func:`skelgen4d.tasks.ingest.pipeline.ingest_item` (or :func:`read_item` without a data root)
- rig: :func:`rig_stage` (always :func:`skelgen4d.tasks.rigging.rig_mesh`; ``source`` cleans the file's rig)
- fit: :func:`fit_stage` (:func:`skelgen4d.models.fitting.fit`) and :func:`judge_fit` (the verdict)
- shard row: :func:`fitted_row` / :func:`skeleton_row` through :func:`skelgen4d.data_schemas.shards.build_row`

:class:`StageConfig` holds every setting that changes a stage output, so the cache keys built from
it (:meth:`StageConfig.rig_key`, :meth:`StageConfig.fit_key`) change whenever an output would.
"""

from __future__ import annotations

import os
from typing import Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, Field

from ... import __version__
from ...data_schemas.errors import InputError
from ...data_schemas.hashing import digest
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.pose import PoseTrack
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence, SequenceMeta, unit_cube_normalization
from ..ingest.base import SampleSpec
from ..ingest.pipeline import rest_world_transforms

# Bump when a stage's output for the same input and config changes.
# 1.4: motion-rig rounds, sparse LM; 1.5: geometric joints by mesh size, relaxed sweeps; 1.6: light bones;
# 1.8: the verdict's relative error is RMS over RMS (rows carry rms_displacement)
CODE_VERSION = f"{__version__}+stage1.8"


class StageConfig(BaseModel):
    """What decides a sequence's stage outputs and verdict (and so its cache keys)."""

    fps: float = Field(30.0, gt=0)
    frames: int | None = Field(24, ge=1, description="frames per window; None: each clip whole")
    windows: Literal["all", "first"] = Field("all", description="every window of a long clip, or its first")
    rig: str = "source"
    solver: str = "fast"
    device: str = "cpu"
    temporal_weight: float = 0.0
    success_mse: float = Field(1e-3, description="sequence MSE (frame-0 unit cube) must be below this")
    success_ratio: float = Field(
        0.1, description="RMS vertex error must be at most this fraction of the motion's RMS displacement from frame 0"
    )
    static_tolerance: float = Field(
        1e-3, description="a clip whose vertices move less than this (frame-0 unit cube) is static"
    )

    def spec(self) -> SampleSpec:
        """The sampling of the ingest stage (each item adds its clip and window)."""
        return SampleSpec(fps=self.fps, frames=self.frames)

    def fit_config(self):
        """The :class:`~skelgen4d.models.fitting.FitConfig` of the fit stage."""
        from ...models.fitting import FitConfig

        return FitConfig(solver=self.solver, device=self.device, temporal_weight=self.temporal_weight)

    def rig_key(self, inputs: dict[str, str]) -> str:
        """Cache key of the rig stage: its input files' hashes, the rig method and settings, the code."""
        from ..rigging import RigConfig

        return digest(
            {"inputs": sorted(inputs.values()), "rig": self.rig, "settings": RigConfig(), "code": CODE_VERSION}
        )

    def fit_key(self, inputs: dict[str, str]) -> str:
        """Cache key of the fit stage: its input files' hashes, the solver settings, the code."""
        return digest({"inputs": sorted(inputs.values()), "fit": self.fit_config(), "code": CODE_VERSION})


class Verdict(BaseModel):
    """Whether a fit explains its sequence's motion, with the numbers that decide it."""

    success: bool
    static: bool = False
    mse: float
    max_error: float
    max_displacement: float
    rms_displacement: float
    relative_error: float
    reason: str = ""


class Amplitude(NamedTuple):
    """How far a motion's points move from where they are in frame 0 (frame-0 unit cube)."""

    max: float  # the largest distance of any point in any frame
    rms: float  # the root mean square distance over every point and frame


def motion_amplitude(positions: np.ndarray) -> Amplitude:
    """The :class:`Amplitude` of a motion.

    Parameters
    ----------
    positions : (T, N, 3) vertices or joint positions (frame-0 unit cube)
    """
    if not positions.size:
        return Amplitude(0.0, 0.0)
    squared = ((positions - positions[:1]) ** 2).sum(axis=-1)  # (T, N)
    return Amplitude(float(np.sqrt(squared.max())), float(np.sqrt(squared.mean())))


def judge_fit(mse: float, max_error: float, amplitude: Amplitude, config: StageConfig) -> Verdict:
    """The success verdict of a fit (the same for shards, manifest, report and the CLI).

    A fit succeeds when its MSE is below ``config.success_mse`` and it explains the motion: its RMS
    vertex error ``sqrt(mse)`` is at most ``config.success_ratio`` of the motion's RMS displacement
    from frame 0 (both over every vertex and frame, so ``relative_error**2`` is the fraction of the
    motion's mean squared displacement the fit leaves unexplained). RMS, not the largest error over
    the largest displacement: one badly weighted vertex near a joint (a rig's floor, independent of
    the motion) must not reject a small motion the fit follows everywhere else, and a clip whose one
    moving part has a large excursion must not pass a fit that misses its small motions elsewhere.
    A clip that moves less than ``config.static_tolerance`` is static (no motion to explain: not a
    success).
    """
    rms_error = float(np.sqrt(max(mse, 0.0)))
    relative = rms_error / amplitude.rms if amplitude.rms > 0 else float("inf") if rms_error > 0 else 0.0
    static = amplitude.max < config.static_tolerance
    if static:
        reason = f"static clip (vertices move at most {amplitude.max:.3g} < {config.static_tolerance:g})"
    elif not mse < config.success_mse:
        reason = f"reconstruction MSE {mse:.3g} >= {config.success_mse:g}"
    elif not relative <= config.success_ratio:
        reason = (
            f"fit does not explain the motion: RMS vertex error {rms_error:.3g} is {relative:.3g} "
            f"of the motion's RMS displacement {amplitude.rms:.3g} (> {config.success_ratio:g})"
        )
    else:
        reason = ""
    return Verdict(
        success=not reason,
        static=static,
        mse=float(mse),
        max_error=float(max_error),
        max_displacement=amplitude.max,
        rms_displacement=amplitude.rms,
        relative_error=float(min(relative, 1e30)),
        reason=reason,
    )


def rig_stage(
    sequence: MeshSequence, file_rig: Rig | None, method: str, source: str | os.PathLike[str] = "sequence"
) -> tuple[Rig, list[str]]:
    """THE rig stage: the rig ``method`` gives the sequence's first frame, and its problems.

    Parameters
    ----------
    sequence : (T, N, 3) mesh sequence (the motion rigger uses every frame)
    file_rig : the file's own rig (``ReadResult.rig``), needed by ``source``
    method : ``source`` (the file's rig, cleaned by :func:`~skelgen4d.tasks.rigging.source_rig`),
        ``geometric``, ``motion`` or ``unirig``
    source : the file, named in errors

    Returns
    -------
    (rig, problems): problems are :func:`~skelgen4d.tasks.rigging.validate_rig`'s names (empty: valid)
    """
    from ..rigging import rig_mesh, validate_rig

    try:
        rig = rig_mesh(sequence.vertices[0], sequence.faces, method, sequence=sequence, file_rig=file_rig)
    except InputError as exc:
        raise InputError(source, exc.problem) from exc
    return rig, validate_rig(rig)


def fit_stage(sequence: MeshSequence, rig: Rig, config: StageConfig, source: str | os.PathLike[str]) -> PoseTrack:
    """THE fit stage: per-frame poses of ``rig`` that reproduce ``sequence`` (frame-0 unit cube).

    Returns
    -------
    PoseTrack with poses (T, J, 6), global_positions (T, J, 3), frame_mse and frame_max_error (T,)

    Raises
    ------
    InputError when the fit diverges (non-finite error or poses).
    """
    from ...models.fitting import FitProblem, fit

    track = fit(FitProblem.from_sequence(sequence, rig, str(source)), config.fit_config())
    if not (np.isfinite(track.frame_mse).all() and np.isfinite(track.poses).all()):
        raise InputError(source, f"fit diverged (non-finite error or poses) with solver {config.solver}")
    return track


def fitted_row(
    seq_id: str,
    meta: SequenceMeta,
    sequence: MeshSequence,
    rig: Rig,
    track: PoseTrack,
    verdict: Verdict,
    config: StageConfig,
    frames_available: int,
    window: int = 0,
) -> dict:
    """The shard row of a fit (through :func:`~skelgen4d.data_schemas.shards.build_row`)."""
    from ...data_schemas.shards import SHARD_SCHEMA_VERSION, build_row  # pyarrow: only where rows are built

    offset, scale = sequence.normalization()
    return build_row(
        {
            **sequence_columns(seq_id, "fitted", meta, window),
            "frames": track.frames,
            "frames_available": frames_available,
            "joints": rig.num_joints,
            "joint_names": rig.joint_names,
            "parents": rig.parents,
            "rest_joint_positions": (rig.rest_joint_positions + offset) * scale,
            "poses": track.poses,
            "global_positions": track.global_positions,
            "frame_mse": track.frame_mse,
            "frame_max_error": track.frame_max_error,
            **verdict_columns(verdict),
            "rig_method": config.rig,
            "solver": config.solver,
            "source_sha256": meta.source_sha256,
            "code_version": CODE_VERSION,
            "schema_version": SHARD_SCHEMA_VERSION,
        },
        seq_id,
    )


def sequence_columns(seq_id: str, kind: str, meta: SequenceMeta, window: int) -> dict:
    """The shard columns that say which sequence a row is (shared by fitted and skeleton rows)."""
    return {
        "id": seq_id,
        "kind": kind,
        "dataset": meta.dataset,
        "category": meta.category,
        "action": meta.action,
        "prompt": meta.prompt,
        "clip": meta.clip or "",
        "window": window,
        "fps": meta.fps,
    }


def verdict_columns(verdict: Verdict) -> dict:
    """The shard columns that carry a verdict."""
    return {
        "mse": verdict.mse,
        "max_error": verdict.max_error,
        "max_displacement": verdict.max_displacement,
        "rms_displacement": verdict.rms_displacement,
        "relative_error": verdict.relative_error,
        "static": verdict.static,
        "success": verdict.success,
        "failure_reason": verdict.reason,
    }


def skeleton_verdict(motion: SkeletonMotion, config: StageConfig) -> tuple[np.ndarray, np.ndarray, Verdict]:
    """Ground-truth skeleton motion in its frame-0 unit cube, and its verdict (no fit: error 0).

    Returns
    -------
    world : (T, J, 4, 4) joint transforms, translations in the frame-0 joints' unit cube
    rest : (J, 3) rest joint positions in the same frame
    verdict : success unless the motion is static
    """
    world = motion.world_transforms().copy()
    offset, scale = unit_cube_normalization(world[0, :, :3, 3])
    world[..., :3, 3] = (world[..., :3, 3] + offset) * scale
    rest_world = rest_world_transforms(motion)
    rest = (rest_world[:, :3, 3] + offset) * scale
    verdict = judge_fit(0.0, 0.0, motion_amplitude(world[..., :3, 3]), config)
    return world, rest, verdict


def skeleton_row(
    seq_id: str, meta: SequenceMeta, motion: SkeletonMotion, config: StageConfig, frames_available: int, window: int = 0
) -> dict:
    """The shard row of ground-truth skeleton motion (a BVH without a mesh): ``kind = "skeleton"``."""
    from ...data_schemas.shards import SHARD_SCHEMA_VERSION, build_row
    from ...models.fitting import world_to_poses

    world, rest, verdict = skeleton_verdict(motion, config)
    frames = motion.frames
    return build_row(
        {
            **sequence_columns(seq_id, "skeleton", meta, window),
            "frames": frames,
            "frames_available": frames_available,
            "joints": motion.num_joints,
            "joint_names": motion.joint_names,
            "parents": motion.parents,
            "rest_joint_positions": rest,
            "poses": world_to_poses(world, motion.parents),
            "global_positions": world[..., :3, 3],
            "frame_mse": np.zeros(frames),
            "frame_max_error": np.zeros(frames),
            **verdict_columns(verdict),
            "rig_method": "bvh",
            "solver": "ground-truth",
            "source_sha256": meta.source_sha256,
            "code_version": CODE_VERSION,
            "schema_version": SHARD_SCHEMA_VERSION,
        },
        seq_id,
    )
