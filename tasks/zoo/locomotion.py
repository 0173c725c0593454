"""Clips continued past one loop: the root travels on, turns and changes speed."""

from __future__ import annotations

import math

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from ...models.transforms import axis_rotation

LOCOMOTION = {"walk", "run", "fly", "glide", "swim", "dart", "slither"}  # actions whose root travels


def travelling_clip(
    motion: SkeletonMotion, frames: int, turn: float = 0.0, speed_change: float = 0.0
) -> SkeletonMotion:
    """A looping motion continued to ``frames`` frames, with the root travelling on.

    Loop ``k`` repeats the joint angles and adds ``k`` strides (the loop's horizontal root
    displacement) to the root, so a walk keeps walking instead of jumping back. ``turn`` (radians
    over the clip) curves the path: the root's heading turns at a constant rate and its steps turn
    with it. ``speed_change`` (a fraction) ramps the step length linearly from ``1 - x`` to
    ``1 + x`` times the loop's, so one clip holds a speed change. Root height keeps the loop's.

    Returns a new :class:`SkeletonMotion` at the same fps.
    """
    T = motion.frames
    index = np.arange(frames) % T
    rotations = motion.local_rotations[index].copy()
    translations = motion.local_translations[index].copy()
    root = motion.local_translations[:, 0]
    steps = np.diff(root, axis=0)  # (T-1, 3)
    wrap = steps.mean(0) if len(steps) else np.zeros(3)  # the step from the last frame back to the first
    steps = np.concatenate([steps, wrap[None]])[index[:-1]]  # the loop's steps, repeated
    steps[:, 1] = 0.0  # height is the loop's own, not accumulated
    ramp = 1.0 + speed_change * np.linspace(-1.0, 1.0, max(frames - 1, 1))
    heading = turn * np.arange(frames) / max(frames - 1, 1)
    yaw = axis_rotation(heading, 1)  # (frames, 3, 3)
    steps = np.einsum("tij,tj->ti", yaw[1:], steps * ramp[:, None])
    path = root[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    translations[:, 0, [0, 2]] = path[:, [0, 2]]
    rotations[:, 0] = yaw @ rotations[:, 0]
    return SkeletonMotion(
        joint_names=list(motion.joint_names),
        parents=motion.parents,
        offsets=motion.offsets,
        local_rotations=rotations,
        local_translations=translations,
        fps=motion.fps,
    )


def lengthen(motions: dict[str, SkeletonMotion], seconds: float, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    """Every clip continued to a seeded length around ``seconds`` (0.6 to 1.4 times, so clip lengths
    vary); locomotion also gets a seeded turn (up to 90 degrees either way) and speed change (up to
    +-30%), and an in-place action simply loops."""
    out = {}
    for action, motion in motions.items():
        frames = max(motion.frames, round(seconds * motion.fps * rng.uniform(0.6, 1.4)))
        moving = action in LOCOMOTION
        turn = float(rng.uniform(-0.5, 0.5) * math.pi) if moving else 0.0
        speed = float(rng.uniform(0.0, 0.3)) if moving else 0.0
        out[action] = travelling_clip(motion, frames, turn, speed)
    return out
