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

from ..data_schemas.errors import InputError
from ..models.fitting import FitProblem, world_to_poses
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


def animation_quality(vertices: np.ndarray, root: np.ndarray, fps: float) -> dict:
    """What a person sees first in an animation, as numbers.

    vertices (T, N, 3) the animated mesh (Y up); root (T, 3) the root joint's path. Returns
    ``max_jump_over_median`` (the largest frame-to-frame mean vertex motion over the median one: a
    teleport shows as a large ratio), ``ground_drift`` (largest change of the mesh's lowest point
    from frame 1, in body heights), ``travel_body_lengths`` (the root's horizontal distance from
    frame 1 to the last frame, in body lengths, the frame-1 mesh's longest horizontal extent) and
    ``travel_per_4s`` (the same scaled to 4 seconds).
    """
    step = np.linalg.norm(np.diff(vertices, axis=0), axis=-1).mean(-1) if len(vertices) > 1 else np.zeros(1)
    lowest = vertices[..., 1].min(-1)
    height = max(float(np.ptp(vertices[0, :, 1])), 1e-9)
    length = max(float(np.ptp(vertices[0][:, [0, 2]], axis=0).max()), 1e-9)
    travel = float(np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]]))
    seconds = max((len(vertices) - 1) / fps, 1e-9)
    return {
        "max_jump_over_median": float(step.max() / max(np.median(step), 1e-12)),
        "ground_drift": float(np.abs(lowest - lowest[0]).max() / height),
        "travel_body_lengths": travel / length,
        "travel_per_4s": travel / length * 4.0 / seconds,
    }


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
        "quality": animation_quality(skinned, world[:, 0, :3, 3], fps),
        "joints": rest_rig.num_joints,
        "frames": motion.frames,
        "rig": rig,
        "prompt": prompt,
        "seconds": {k: round(v, 3) for k, v in timings.items()},
    }
