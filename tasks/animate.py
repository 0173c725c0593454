"""Text-driven animation of any mesh: rig it, generate skeleton motion from a prompt, skin, export.

The stage-2 models work on poses in a sequence's frame-0 unit cube (the fitting frame), so the
new mesh is rigged, normalised the same way, started from its rest pose ``P_1`` and the generated
poses are mapped back to the mesh's own units before export.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from ..data_schemas.errors import InputError
from ..models.fitting import FitProblem, world_to_poses
from ..models.rotations import matrix_to_yaw
from ..models.transforms import skin_rig
from .export.bvh_writer import write_bvh
from .export.gltf_writer import write_skinned_glb
from .export.sequence_export import source_appearance, track_to_motion
from .fit import load_sequence_and_rig
from .ingest.base import SampleSpec
from .training import STAGE_CHECKPOINTS, MotionGenerator

GENERATOR_STAGES = ("grpo", "transformer")  # GRPO's policy when fine-tuned, else the pre-trained one


def find_generator(checkpoints: str | os.PathLike[str]) -> Path:
    """The motion generator in a training output folder: GRPO's if trained, else the transformer's."""
    root = Path(checkpoints)
    if root.is_file():
        return root
    for stage in GENERATOR_STAGES:
        if (root / STAGE_CHECKPOINTS[stage]).exists():
            return root / STAGE_CHECKPOINTS[stage]
    raise InputError(
        root,
        "no trained motion generator here (expected grpo/grpo.pt or transformer/transformer.pt; run 'skelgen4d train')",
    )


def animation_quality(
    vertices: np.ndarray, root: np.ndarray, fps: float, root_rotation: np.ndarray | None = None
) -> dict:
    """What a person sees first in an animation, as numbers.

    vertices (T, N, 3) the animated mesh (Y up); root (T, 3) the root joint's path; root_rotation
    (T, 3, 3) its world rotations. Returns ``max_jump_over_median`` (the largest frame-to-frame mean
    vertex motion over the median one: a teleport shows as a large ratio), ``ground_drift`` (largest
    change of the mesh's lowest point from frame 1, in body heights), ``travel_body_lengths`` (the
    root's horizontal distance from frame 1 to the last frame, in body lengths, the frame-1 mesh's
    longest horizontal extent), ``travel_per_4s`` (the same scaled to 4 seconds) and, with the
    rotations, ``heading_slip_degrees`` (:func:`heading_slip`).
    """
    step = np.linalg.norm(np.diff(vertices, axis=0), axis=-1).mean(-1) if len(vertices) > 1 else np.zeros(1)
    lowest = vertices[..., 1].min(-1)
    height = max(float(np.ptp(vertices[0, :, 1])), 1e-9)
    length = max(float(np.ptp(vertices[0][:, [0, 2]], axis=0).max()), 1e-9)
    travel = float(np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]]))
    seconds = max((len(vertices) - 1) / fps, 1e-9)
    out = {
        "max_jump_over_median": float(step.max() / max(np.median(step), 1e-12)),
        "ground_drift": float(np.abs(lowest - lowest[0]).max() / height),
        "travel_body_lengths": travel / length,
        "travel_per_4s": travel / length * 4.0 / seconds,
    }
    if root_rotation is not None:
        out["heading_slip_degrees"] = heading_slip(root, root_rotation, fps, min_travel=0.01 * length)
    return out


def heading_slip(
    root: np.ndarray, root_rotation: np.ndarray, fps: float = 30.0, min_travel: float = 0.0
) -> float | None:
    """How far a travelling creature's path strays from where its body faces, in degrees.

    root (T, 3) positions and root_rotation (T, 3, 3) world rotations of the root (Y up). At each frame
    the travel direction over the next sixth of a second (evening out a gait's sway) is compared with
    the root's turn about +Y since frame 1; the offset between them when the creature sets off (its
    first second of travel) is its forward direction, and the result is the median over the
    travelling frames of how far the offset moves from that: 0 for a creature that walks where it
    faces, however it turns, 90 for one that ends up walking sideways. A frame travels when the root
    covers more than ``min_travel`` and a quarter of the median in that sixth of a second; None when
    fewer than two do (a creature standing still). The zoo's walks, runs and gallops measure 1-6 degrees.
    """
    window = max(1, round(fps / 6))
    if len(root) <= window:
        return None
    travel = root[window:, [0, 2]] - root[:-window, [0, 2]]  # (T - w, 2)
    speed = np.linalg.norm(travel, axis=-1)
    moving = np.flatnonzero((speed > 0.25 * np.median(speed)) & (speed > min_travel))
    if len(moving) < 2:
        return None
    facing = matrix_to_yaw(torch.from_numpy(root_rotation @ root_rotation[0].T)).numpy()[: len(travel)]
    offset = np.exp(1j * (np.arctan2(travel[:, 0], travel[:, 1]) - facing))  # (T - w,) unit phasors
    setting_off = offset[moving[: max(2, round(fps))]].mean()
    return float(np.degrees(np.median(np.abs(np.angle(offset[moving] / setting_off)))))


def animate_mesh(
    mesh: str | os.PathLike[str],
    prompt: str,
    checkpoints: str | os.PathLike[str],
    out_glb: str | os.PathLike[str],
    rig: str = "geometric",
    frames: int = 120,
    seed: int = 0,
    temperature: float = 1.0,
    fps: float = 30.0,
    bvh: str | os.PathLike[str] | None = None,
    preview: str | os.PathLike[str] | None = None,
    device: str = "auto",
) -> dict:
    """Rig ``mesh`` (its first frame is the rest mesh), generate ``frames`` of motion, export.

    A glTF mesh keeps its UVs, materials and textures in the exported GLB.

    The generator's rotations drive every joint and its translations move the roots; the other
    joints keep the rig's offsets, so bone lengths are exactly the rig's.

    Returns
    -------
    dict with the outputs' paths, :func:`animation_quality` figures, joints, frames and seconds per step
    """
    timings: dict[str, float] = {}
    start = time.perf_counter()
    sequence, rest_rig = load_sequence_and_rig(mesh, rig, SampleSpec(frames=1, fps=fps), require_animation=False)
    sequence.vertices = sequence.vertices[:1]
    sequence.times = sequence.times[:1]
    timings["rig"] = time.perf_counter() - start
    if len(rest_rig.joint_names) > 96:
        raise InputError(mesh, f"the rig has {rest_rig.num_joints} joints; the models take at most 96")

    start = time.perf_counter()
    problem = FitProblem.from_sequence(sequence, rest_rig, str(mesh))
    first_pose = world_to_poses(problem.bind[None], problem.parents)[0]  # (J, 6): the rest pose
    generator = MotionGenerator(find_generator(checkpoints), device=device)
    poses = generator.generate(first_pose, problem.parents, prompt, frames, temperature=temperature, seed=seed)[
        0
    ]  # (T, J, 6)
    if not np.isfinite(poses).all():
        raise InputError(mesh, "the generator produced non-finite poses")
    # A skeletal animation keeps the rig's bones: only roots take the generated translations.
    bones = problem.parents >= 0
    poses[:, bones, 3:] = first_pose[bones, 3:]
    timings["generate"] = time.perf_counter() - start

    start = time.perf_counter()
    offset, scale = sequence.normalization()
    motion = track_to_motion(poses, rest_rig.parents, rest_rig.joint_names, offset, scale, fps)
    look = source_appearance(mesh, sequence.num_vertices, len(sequence.faces))
    outputs = {
        "glb": str(
            write_skinned_glb(
                out_glb,
                rest_rig,
                sequence.faces,
                motion,
                appearance=look,
                name=Path(mesh).stem,
                clip_name=prompt[:60] or "generated",
            )
        )
    }
    if bvh:
        outputs["bvh"] = str(write_bvh(bvh, motion))
    world = motion.world_transforms()
    skinned = skin_rig(rest_rig, world)  # (T, N, 3)
    if preview:
        from .preview import write_preview

        outputs["preview"] = str(
            write_preview(preview, skinned, sequence.faces, world[..., :3, 3], rest_rig.parents, fps=fps)
        )
    timings["export"] = time.perf_counter() - start
    return {
        "outputs": outputs,
        "quality": animation_quality(skinned, world[:, 0, :3, 3], fps, world[:, 0, :3, :3]),
        "joints": rest_rig.num_joints,
        "frames": motion.frames,
        "rig": rig,
        "prompt": prompt,
        "seconds": {k: round(v, 3) for k, v in timings.items()},
    }
