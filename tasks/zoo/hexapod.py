"""Hexapods (beetle, ant, cricket): six sprawled legs on a segmented body, antennae, an abdomen.

The legs leave the thorax sideways (coxa, femur up and out, tibia down to the ground, tarsus); they
swing about the vertical (protraction and retraction, a yaw of the coxa) and lift by rolling it.
Walk and run are alternating tripods (front and hind of one side with the middle of the other).
"""

from __future__ import annotations

import math

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .gaits import legged_stride, stance_swing
from .pose import _Pose
from .presets import FPS, JITTER, Preset
from .skeleton import _Y, _Z, _allocate, _line, _mirror, _Part, _Skeleton

LEG_PAIRS = ("front", "middle", "back")


def _build_hexapod(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale * 0.4  # the reference beetle is ~40 cm long (a giant, so its mesh stays coarse)
    jit = lambda: float(rng.uniform(1 - JITTER, 1 + JITTER))  # noqa: E731
    legs, girth, abdomen, antennae, hind = (
        preset.get("legs") * jit(),
        preset.get("girth") * jit(),
        preset.get("abdomen") * jit(),
        preset.get("antennae") * jit(),
        preset.get("hind"),
    )
    n_spine, n_tail = _allocate(joints - 31, (2, 2), (0.4, 0.6))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    height = 0.14 * legs * s
    hips = np.array([0.0, height, -0.08 * s])
    sk.add("hips", "root", hips)
    head = hips + np.array([0.0, 0.01 * s, 0.3 * s])
    spine = sk.chain("spine", "hips", _line(hips, head, n_spine + 1)[1:])
    head_j = sk.add("head", spine[-1], head)
    sk.tip(head_j, head + np.array([0.0, -0.02, 0.1]) * s)
    r_body = 0.07 * girth * s
    parts: list[_Part] = [
        _Part(
            [head - [0, 0, 0.02 * s], head + [0, 0, 0.05 * s], head + [0, -0.015 * s, 0.09 * s]],
            [[0.8 * r_body, r_body], [0.75 * r_body, 0.9 * r_body], [0.4 * r_body, 0.5 * r_body]],
            _Y,
            sk.segments([head_j]),
        )
    ]
    for side, label in ((1.0, "left"), (-1.0, "right")):
        base = head + _mirror((0.03 * s, 0.035 * s, 0.06 * s), side)
        pts = base + np.array([[0, 0, 0], _mirror((0.05, 0.06, 0.12), side)]) * antennae * s
        antenna = sk.chain(f"antenna_{label}", head_j, pts)
        tip = sk.tip(antenna[-1], base + _mirror((0.1, 0.1, 0.26), side) * antennae * s)
        parts.append(_Part([*pts, tip], [0.008 * s, 0.006 * s, 0.004 * s], _Z, sk.segments(antenna)))
        for pair, anchor, dz, reach in (
            ("front", spine[-1], 0.07, 1.0),
            ("middle", spine[0], 0.0, 1.05),
            ("back", "hips", -0.09, 1.15 * hind),
        ):
            coxa = sk.pos(anchor) + np.array([side * 0.8 * r_body, -0.3 * r_body, 0.0])
            femur = coxa + np.array([side * 0.04 * s, 0.0, 0.2 * dz * s])
            knee = femur + np.array([side * 0.15 * reach * legs * s, 0.6 * height, 0.5 * dz * s])
            foot = np.array([knee[0] + side * 0.1 * reach * legs * s, 0.01 * s, knee[2] + dz * s])
            leg = sk.chain(f"leg_{pair}_{label}", anchor, np.array([coxa, femur, knee, foot]))
            toe = sk.tip(leg[-1], foot + np.array([side * 0.04 * s, -0.005 * s, 0.6 * dz * s]))
            rl = 0.018 * girth * s
            parts.append(
                _Part(
                    [coxa, femur, knee, foot, toe],
                    [1.3 * rl, 1.2 * rl, 0.8 * rl, 0.5 * rl, 0.3 * rl],
                    _Y,
                    sk.segments(leg),
                )
            )
    abdomen_end = hips + np.array([0.0, 0.015 * s, -0.38 * abdomen * s])
    tail_pts = _line(hips, abdomen_end, n_tail + 2, include_end=True)
    tail = sk.chain("tail", "hips", tail_pts[1:-1])
    sk.tip(tail[-1], abdomen_end)
    prof = np.interp(np.linspace(0, 1, len(tail_pts)), [0, 0.15, 0.55, 1], [0.8, 1.3, 1.4, 0.5])
    parts.append(
        _Part(tail_pts, np.stack([1.05 * r_body * prof, 1.2 * r_body * prof], 1), _Y, sk.segments(tail), cap=(0.5, 1.0))
    )
    thorax = [hips - [0, 0, 0.02 * s], hips, *[sk.pos(j) for j in spine]]
    parts.append(
        _Part(thorax, [[0.9 * r_body, r_body]], _Y, sk.segments([sk.index("hips"), *spine], with_parent=False))
    )
    return sk, parts


def _hexapod_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    height = float(sk.pos("hips")[1])
    out: dict[str, SkeletonMotion] = {}
    for gait, lift in (("walk", 0.35), ("run", 0.5)):
        stride = legged_stride(height, gait)
        c = stride.cycles
        p = _Pose(sk, stride.frames, amp)
        for pair in LEG_PAIRS:
            for side, label in ((1.0, "left"), (-1.0, "right")):
                joints = sk.chains[f"leg_{pair}_{label}"]
                # The horizontal reach of the foot from the coxa sets the yaw that plants the foot.
                reach = float(np.linalg.norm((sk.tips[joints[-1]] - sk.pos(joints[0]))[[0, 2]]))
                swing = math.asin(min(stride.duty * stride.length / (2.0 * reach), math.sin(0.6)))
                tripod = 0.0 if (pair == "middle") == (label == "right") else 0.5
                position, up = stance_swing(c * p.phase + tripod, stride.duty)
                p.add(joints[0], 1, -side * swing * position / p.amplitude)  # forward at touch-down
                p.add(joints[0], 2, side * lift * up)  # the coxa rolls the leg up in the swing
                p.add(joints[2], 2, -side * 0.5 * lift * up)  # and the tibia folds in
        p.spread("tail", 1, 0.05 * p.wave(c), lag=0.3, cycles=c)
        for label, sign in (("left", 1.0), ("right", -1.0)):
            p.spread(f"antenna_{label}", 1, sign * 0.15 * p.wave(c, 0.2))
        p.root[:, 1] = 0.02 * height * p.wave(2 * c)
        p.root[:, 2] = stride.speed * p.phase * p.frames / FPS
        out[gait] = p.motion()

    # Idle: antennae sweep and tap, the abdomen pulses, the body shifts; 2 s.
    p = _Pose(sk, 60, amp)
    for label, sign in (("left", 1.0), ("right", -1.0)):
        p.spread(f"antenna_{label}", 1, sign * 0.4 * p.wave(1, 0.25 * sign))
        p.spread(f"antenna_{label}", 0, -0.3 * np.maximum(0, p.wave(2, 0.1 * sign)) ** 2)
    p.spread("tail", 0, 0.06 * p.wave(3))
    p.add("hips", 2, 0.04 * p.wave(1))
    p.add("head", 1, 0.15 * p.wave(1, 0.3))
    out["idle"] = p.motion()
    return out
