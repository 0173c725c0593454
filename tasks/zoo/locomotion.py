"""Clips continued past one loop: the root travels on, turns and changes speed."""

from __future__ import annotations

import math

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from ...models.transforms import axis_rotation, matrix_to_quaternion, quaternion_to_matrix

# Actions whose root travels (``idle_to_walk``: a lengthened clip that starts standing and walks off).
LOCOMOTION = {"walk", "run", "gallop", "fly", "glide", "swim", "dart", "slither", "idle_to_walk"}


def _blend_rotations(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotations ``a`` and ``b`` (T, J, 3, 3) blended by weights ``w`` (T,) (normalised quaternion lerp).

    Quaternions of each pair are put on the same hemisphere first, so the blend takes the short way.
    """
    qa, qb = matrix_to_quaternion(a), matrix_to_quaternion(b)
    qb = np.where(np.sum(qa * qb, axis=-1, keepdims=True) < 0, -qb, qb)
    return quaternion_to_matrix((1 - w)[:, None, None] * qa + w[:, None, None] * qb)


def travelling_clip(
    motion: SkeletonMotion, frames: int, turn: float = 0.0, speed_change: float = 0.0
) -> SkeletonMotion:
    """A looping motion continued to ``frames`` frames, with the root travelling on.

    Loop ``k`` repeats the joint angles and adds ``k`` strides (the loop's horizontal root
    displacement) to the root, so a walk keeps walking instead of jumping back. ``turn`` (radians
    over the clip) curves the path: the root's heading turns at a constant rate and its steps turn
    with it. ``speed_change`` (a fraction) ramps the cadence linearly from ``1 - x`` to ``1 + x``
    times the loop's: the clip plays the loop faster and faster (joint rotations interpolated between
    frames), so the speed changes as stride x cadence does and planted feet stay planted. Root
    height keeps the loop's.

    Returns a new :class:`SkeletonMotion` at the same fps.
    """
    T = motion.frames
    rate = 1.0 + speed_change * np.linspace(-1.0, 1.0, frames)  # loop frames played per clip frame
    phase = np.concatenate([[0.0], np.cumsum((rate[1:] + rate[:-1]) / 2)])
    lo = np.floor(phase).astype(np.int64)
    frac = phase - lo
    here, there = lo % T, (lo + 1) % T
    rotations = motion.local_rotations[here].copy()
    translations = motion.local_translations[here].copy()
    if np.any(frac > 0):
        rotations = _blend_rotations(rotations, motion.local_rotations[there], frac)
        w = frac[:, None, None]
        translations = (1 - w) * translations + w * motion.local_translations[there]
    root = motion.local_translations[:, 0]
    # One loop's stride: its own steps plus the step from the last frame back to the first (their mean).
    stride = (root[-1] - root[0]) * T / max(T - 1, 1)
    stride[1] = 0.0  # height is the loop's own, not accumulated

    def unwrapped(n: np.ndarray) -> np.ndarray:
        return root[n % T] + (n // T)[:, None] * stride

    travelled = (1 - frac[:, None]) * unwrapped(lo) + frac[:, None] * unwrapped(lo + 1)
    steps = np.diff(travelled, axis=0)
    steps[:, 1] = 0.0
    heading = turn * np.arange(frames) / max(frames - 1, 1)
    yaw = axis_rotation(heading, 1)  # (frames, 3, 3)
    steps = np.einsum("tij,tj->ti", yaw[1:], steps)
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


def transition_clip(
    first: SkeletonMotion,
    second: SkeletonMotion,
    frames: int,
    start: int,
    blend: int,
    turn: float = 0.0,
    speed_change: float = 0.0,
) -> SkeletonMotion:
    """``first`` until frame ``start``, then a ``blend``-frame cross-fade into ``second`` (e.g. idle -> walk).

    Both are continued to ``frames`` (:func:`travelling_clip`; ``turn`` and ``speed_change`` are the
    second's); joint rotations are blended (quaternion lerp), and so are the root's steps and height,
    so the root's speed ramps from the first motion's to the second's over the blend.

    Returns a :class:`SkeletonMotion` of ``frames`` frames at ``first``'s fps.
    """
    a, b = travelling_clip(first, frames), travelling_clip(second, frames, turn, speed_change)
    u = np.clip((np.arange(frames) - start) / max(blend, 1), 0.0, 1.0)
    w = u * u * (3 - 2 * u)  # smoothstep: no jerk where the blend starts or ends
    rotations = _blend_rotations(a.local_rotations, b.local_rotations, w)
    translations = b.local_translations.copy()
    root_a, root_b = a.local_translations[:, 0], b.local_translations[:, 0]
    steps = (1 - w[1:, None]) * np.diff(root_a, axis=0) + w[1:, None] * np.diff(root_b, axis=0)
    path = root_a[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    path[:, 1] = (1 - w) * root_a[:, 1] + w * root_b[:, 1]
    translations[:, 0] = path
    return SkeletonMotion(
        joint_names=list(first.joint_names),
        parents=first.parents,
        offsets=first.offsets,
        local_rotations=rotations,
        local_translations=translations,
        fps=first.fps,
    )


START_BLEND_SECONDS = 0.5  # how long a clip takes to get from standing into its action


def lengthen(motions: dict[str, SkeletonMotion], seconds: float, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    """Every clip continued to a seeded length around ``seconds`` (0.6 to 1.4 times, so clip lengths
    vary); locomotion also gets a seeded turn (up to 90 degrees either way) and speed change (up to
    +-30%), and an in-place action simply loops. With an idle, every other clip starts standing, in
    the idle's first pose, and gets into its action over ``START_BLEND_SECONDS`` (:func:`transition_clip`),
    so all clips of a creature start from one pose and only the action tells them apart (as a
    generator starts from the mesh's one rest pose and a prompt). A creature with an idle and a walk
    also gets ``idle_to_walk``: it stands for a seeded while, then walks off."""
    out = {}
    idle = motions.get("idle")
    for action, motion in motions.items():
        frames = max(motion.frames, round(seconds * motion.fps * rng.uniform(0.6, 1.4)))
        moving = action in LOCOMOTION
        turn = float(rng.uniform(-0.5, 0.5) * math.pi) if moving else 0.0
        speed = float(rng.uniform(0.0, 0.3)) if moving else 0.0
        if idle is None or action == "idle":
            out[action] = travelling_clip(motion, frames, turn, speed)
        else:
            blend = round(START_BLEND_SECONDS * motion.fps)
            out[action] = transition_clip(idle, motion, frames, 0, blend, turn, speed)
    if idle is not None and "walk" in motions:  # a longer stand: idle, then walk off
        frames = max(idle.frames, round(seconds * idle.fps * rng.uniform(0.8, 1.4)))
        start = int(rng.integers(frames // 5, frames // 2))
        out["idle_to_walk"] = transition_clip(
            idle, motions["walk"], frames, start, round(START_BLEND_SECONDS * idle.fps)
        )
    return out
