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
    dict with the outputs' paths, joints, frames and seconds per step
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
    if preview:
        from .preview import write_preview

        world = motion.world_transforms()
        outputs["preview"] = str(
            write_preview(
                preview, skin_rig(rest_rig, world), sequence.faces, world[..., :3, 3], rest_rig.parents, fps=fps
            )
        )
    timings["export"] = time.perf_counter() - start
    return {
        "outputs": outputs,
        "joints": rest_rig.num_joints,
        "frames": motion.frames,
        "rig": rig,
        "prompt": prompt,
        "seconds": {k: round(v, 3) for k, v in timings.items()},
    }
