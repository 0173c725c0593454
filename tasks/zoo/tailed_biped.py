"""Bipeds with tails (raptor, tyrannosaur, kangaroo): a body balanced over two legs by a long tail.

The torso leans forward from the hips (``upright`` 0: horizontal like a theropod, 1: steep like a
kangaroo), short arms hang from the chest, the legs are digitigrade (thigh forward, shin back,
long foot) and the tail counterweights the neck and head.
"""

from __future__ import annotations

import math

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .gaits import legged_stride
from .pose import _leg_cycle, _Pose
from .presets import FPS, JITTER, Preset
from .skeleton import _Y, _Z, _allocate, _curve, _mirror, _Part, _Skeleton


def _build_tailed_biped(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale
    jit = lambda: float(rng.uniform(1 - JITTER, 1 + JITTER))  # noqa: E731
    legs, arms, neck_l, head_l, tail_l, girth = (
        0.7 * preset.get("legs") * jit(),
        0.3 * preset.get("arms") * jit(),
        0.32 * preset.get("neck") * jit(),
        0.22 * preset.get("head") * jit(),
        1.0 * preset.get("tail") * jit(),
        0.14 * preset.get("girth") * jit(),
    )
    upright = float(preset.shape.get("upright", 0.0))
    n_spine, n_neck, n_tail = _allocate(joints - 18, (3, 2, 7), (0.25, 0.25, 0.5))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    hips = np.array([0.0, (legs + 0.06) * s, 0.0])
    sk.add("hips", "root", hips)
    lean = 0.12 + 0.95 * upright  # the torso's angle above the horizontal
    along = np.array([0.0, math.sin(lean), math.cos(lean)])
    chest = hips + along * 0.5 * s
    spine = sk.chain("spine", "hips", _curve([hips, (hips + chest) / 2 + [0, 0.03 * s, 0], chest], n_spine + 1)[1:])
    chest_j = spine[-1]
    neck_dir = np.array([0.0, 0.75 - 0.2 * upright, 0.66])
    head = chest + neck_dir / np.linalg.norm(neck_dir) * neck_l * s
    neck = sk.chain(
        "neck", chest_j, _curve([chest, (chest + head) / 2 + [0, 0.02 * s, 0.02 * s], head], n_neck + 2)[1:-1]
    )
    head_j = sk.add("head", neck[-1], head)
    snout = sk.tip(head_j, head + np.array([0, -0.2, 1.0]) * head_l * s)
    jaw_j = sk.add("jaw", head_j, head + np.array([0, -0.22, 0.1]) * head_l * s)
    sk.tip(jaw_j, head + np.array([0, -0.35, 0.9]) * head_l * s)
    parts: list[_Part] = [
        _Part(
            [sk.pos(jaw_j), sk.tips[jaw_j]],
            [[0.1 * head_l * s, 0.2 * head_l * s], [0.05, 0.1]],
            _Y,
            sk.segments([jaw_j]),
        )
    ]
    parts[0].radii[1] *= head_l * s
    parts.append(
        _Part(
            [head - np.array([0, -0.05, 0.15]) * head_l * s, head + np.array([0, 0, 0.4]) * head_l * s, snout],
            np.array([[0.32, 0.3], [0.26, 0.26], [0.12, 0.12]]) * head_l * s,
            _Y,
            sk.segments([head_j]),
        )
    )
    for side, label in ((1.0, "left"), (-1.0, "right")):
        # Short arms hang forward from the chest: shoulder, elbow, wrist, then the hand's tip.
        shoulder = chest + _mirror((0.8 * girth * s, -0.35 * girth * s, 0.02 * s), side)
        elbow = shoulder + _mirror((0.1, -0.6, 0.35), side) * arms * s
        wrist = elbow + _mirror((0.0, -0.25, 0.55), side) * arms * s
        arm = sk.chain(f"arm_{label}", chest_j, np.array([shoulder, elbow, wrist]))
        hand = sk.tip(arm[-1], wrist + _mirror((0.0, -0.15, 0.35), side) * arms * s)
        ra = 0.25 * girth * s
        parts.append(_Part([shoulder, elbow, wrist, hand], [ra, 0.75 * ra, 0.55 * ra, 0.35 * ra], _Z, sk.segments(arm)))
        # Digitigrade legs: thigh forward-down, shin back-down, long foot down to the toes.
        top = hips + _mirror((0.75 * girth * s, -0.2 * girth * s, 0.0), side)
        h = top[1]
        knee = top + np.array([0.0, -0.4 * h, 0.12 * s])
        ankle = top + np.array([0.0, -0.82 * h, -0.1 * s])
        foot = np.array([top[0], 0.03 * s, top[2] + 0.02 * s])
        leg = sk.chain(f"leg_{label}", "hips", np.array([top, knee, ankle, foot]))
        toe = sk.tip(leg[-1], foot + np.array([0.0, -0.02, 0.18]) * s)
        rl = 0.5 * girth * s
        parts.append(_Part([top + [0, 0.4 * rl, 0], top, knee], [1.2 * rl, rl, 0.55 * rl], _Z, sk.segments(leg[:2])))
        parts.append(
            _Part([knee, ankle, foot, toe], [0.4 * rl, 0.3 * rl, 0.25 * rl, 0.15 * rl], _Z, sk.segments(leg[1:]))
        )
    # The tail leaves the hips backwards; a steep body's tail reaches down to the ground behind it.
    tail_root = hips - along * 0.12 * s
    tail_end = tail_root + np.array([0.0, -(0.1 + 0.75 * upright) * tail_root[1], -tail_l * s])
    tail_end[1] = max(tail_end[1], 0.04 * s)
    middle = (tail_root + tail_end) / 2 + np.array([0.0, 0.05 * s * (1 - upright), 0.0])
    tail_pts = _curve([tail_root, middle, tail_end], n_tail + 1)
    tail = sk.chain("tail", "hips", tail_pts[:-1])
    sk.tip(tail[-1], tail_pts[-1])
    torso_pts = [hips - along * 0.15 * s, hips, *[sk.pos(j) for j in spine], chest + along * 0.08 * s]
    prof = np.interp(np.linspace(0, 1, len(torso_pts)), [0, 0.3, 0.8, 1], [0.8, 1.0, 0.95, 0.75])
    parts.append(
        _Part(
            torso_pts,
            np.stack([girth * s * prof, 0.85 * girth * s * prof], 1),
            _Y,
            sk.segments([sk.index("hips"), *spine], with_parent=False),
        )
    )
    neck_pts = [chest, *[sk.pos(j) for j in neck], head]
    parts.append(
        _Part(
            neck_pts,
            np.linspace(0.6 * girth * s, 0.35 * girth * s, len(neck_pts)),
            _Y,
            sk.segments(neck) + [(neck[-1], sk.pos(neck[-1]), head)],
        )
    )
    tail_geom = [sk.pos(j) for j in tail] + [sk.tips[tail[-1]]]
    parts.append(
        _Part(tail_geom, np.linspace(0.7 * girth * s, 0.08 * girth * s, len(tail_geom)), _Y, sk.segments(tail))
    )
    return sk, parts


def _tailed_biped_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    leg = float(sk.pos("leg_left_1")[1])
    out: dict[str, SkeletonMotion] = {}
    for gait, lift in (("walk", 0.45), ("run", 0.75)):
        stride = legged_stride(leg, gait)
        c = stride.cycles
        p = _Pose(sk, stride.frames, amp)
        for side, shift in (("left", 0.0), ("right", 0.5)):
            _leg_cycle(p, f"leg_{side}", shift, stride.swing, lift, "bird", cycles=c, duty=stride.duty)
            p.add(f"arm_{side}_1", 0, 0.1 * p.wave(c, shift))
        # The tail sways against the stepping leg and the head stays level (counter-pitch).
        p.spread("tail", 1, 0.25 * p.wave(c, 0.25), lag=0.0)
        p.spread("tail", 1, 0.12, lag=0.5, cycles=c)
        p.add("hips", 1, 0.05 * p.wave(c, 0.25))
        p.add("hips", 0, 0.03 * p.wave(2 * c))
        p.spread("neck", 0, -0.03 * p.wave(2 * c) + (0.15 if gait == "run" else 0.0))
        p.add("head", 0, 0.03 * p.wave(2 * c))
        p.root[:, 1] = (0.015 if gait == "walk" else 0.04) * leg * p.wave(2 * c, 0.25)
        p.root[:, 2] = stride.speed * p.phase * p.frames / FPS
        out[gait] = p.motion()

    # Idle: breathing, looking around, tail swaying, jaw working; 2 s.
    p = _Pose(sk, 60, amp)
    p.spread("spine", 0, 0.02 * p.wave(2))
    p.spread("neck", 1, 0.45 * p.wave(1))
    p.spread("neck", 0, 0.1 * p.wave(1, 0.25))
    p.add("head", 2, 0.12 * p.wave(1, 0.1))
    p.spread("tail", 1, 0.3, lag=0.4)
    p.add("jaw", 0, 0.15 * np.maximum(0, p.wave(2, 0.4)) ** 2)
    p.root[:, 1] = 0.004 * leg * p.wave(2)
    out["idle"] = p.motion()

    # Roar: the neck rears up, the jaw opens wide, the tail lifts; 1.5 s.
    p = _Pose(sk, 45, amp)
    roar = np.sin(np.pi * p.phase) ** 2
    p.spread("neck", 0, -0.5 * roar)
    p.add("head", 0, -0.2 * roar)
    p.add("jaw", 0, 0.8 * roar)
    p.spread("tail", 0, -0.3 * roar)
    p.spread("spine", 0, -0.1 * roar)
    for side in ("left", "right"):
        p.add(f"arm_{side}_1", 0, -0.4 * roar)
    out["roar"] = p.motion()
    return out
