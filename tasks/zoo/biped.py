"""Bipeds: skeleton and mesh parts (hands with 0, 2 or 5 fingers), human gait curves, idle and wave."""

from __future__ import annotations

import math

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .gaits import legged_stride
from .pose import _human_leg, _Pose
from .presets import FPS, JITTER, TAU, Preset
from .skeleton import _Y, _Z, _allocate, _curve, _line, _mirror, _Part, _Skeleton


def _build_biped(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale
    jit = lambda: float(rng.uniform(1 - JITTER, 1 + JITTER))  # noqa: E731
    legs, arms, girth, head_l = (
        preset.get("legs") * jit(),
        preset.get("arms") * jit(),
        preset.get("girth") * jit(),
        preset.get("head") * jit(),
    )
    extra = joints - 22
    jaw = extra >= 1
    fingers = 5 if extra - jaw >= 30 else (2 if extra - jaw >= 12 else 0)
    n_spine, n_neck = _allocate(joints - 19 - jaw - 6 * fingers, (2, 1), (0.7, 0.3))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    leg_len = 0.88 * legs * s
    hips = np.array([0, leg_len + 0.07 * s, 0])
    sk.add("hips", "root", hips)
    torso_h = 0.5 * s
    chest = hips + [0, torso_h, -0.01 * s]
    spine = sk.chain("spine", "hips", _curve([hips, hips + [0, torso_h / 2, 0.02 * s], chest], n_spine + 1)[1:])
    chest_j = spine[-1]
    neck_base = chest + [0, 0.06 * s, 0.0]
    head = neck_base + [0, 0.1 * s, 0.02 * s]
    neck = sk.chain("neck", chest_j, _line(neck_base, head, n_neck))
    head_j = sk.add("head", neck[-1], head)
    hr = 0.105 * head_l * s
    crown = sk.tip(head_j, head + [0, 2.1 * hr, 0.1 * hr])
    parts: list[_Part] = []
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + [0, 0.4 * hr, 0.15 * hr])
        sk.tip(jaw_j, head + [0, 0.2 * hr, 0.7 * hr])
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]], [[0.4 * hr, 0.6 * hr], [0.3 * hr, 0.4 * hr]], _Z, sk.segments([jaw_j])
            )
        )
    # Arms hang 12 degrees out from vertical: elbows then bend in the sagittal plane about the
    # parent's X axis, and the hands clear the thighs (each tube is skinned only to its own bones).
    down = math.radians(78)
    for side, label in ((1.0, "left"), (-1.0, "right")):
        clav = chest + _mirror((0.03 * girth * s, -0.02 * s, 0.0), side)
        shoulder = chest + _mirror((0.17 * girth * s, -0.04 * s, -0.01 * s), side)
        d = _mirror((math.cos(down), -math.sin(down), 0.0), side)
        elbow = shoulder + d * 0.29 * arms * s
        wrist = elbow + d * 0.26 * arms * s + [0, 0, 0.01 * s]
        arm = sk.chain(f"arm_{label}", chest_j, np.array([clav, shoulder, elbow, wrist]))
        hand_len = 0.19 * arms * s
        ra = 0.048 * girth * s
        parts.append(
            _Part(
                [shoulder - d * 0.03 * s, shoulder, elbow, wrist],
                [1.2 * ra, ra, 0.75 * ra, 0.55 * ra],
                _Y,
                sk.segments(arm),
            )
        )
        if fingers:
            knuckles = wrist + d * 0.45 * hand_len
            sk.tip(arm[-1], knuckles)
            parts.append(
                _Part([wrist, knuckles], [[0.3 * ra, 0.9 * ra], [0.3 * ra, 0.85 * ra]], _Y, sk.segments([arm[-1]]))
            )
            spread = np.linspace(-0.035, 0.035, 4) * s if fingers == 5 else np.array([0.0])
            for f in range(fingers):
                if f == 0:  # thumb: from the wrist, forward and along the hand
                    base = wrist + d * 0.1 * hand_len + [0, -0.01 * s, 0.035 * s]
                    direction = (d + np.array([0.0, 0.0, 0.9])) / np.linalg.norm(d + np.array([0.0, 0.0, 0.9]))
                    length = 0.5 * hand_len
                else:
                    base = knuckles + [0, 0, spread[f - 1] if fingers == 5 else 0.0]
                    direction, length = d, 0.55 * hand_len * (1.0 if fingers == 2 else (1.0, 1.08, 1.0, 0.85)[f - 1])
                pts = base + direction * np.array([0.0, 0.4, 0.72])[:, None] * length
                finger = sk.chain(f"finger_{label}_{f + 1}", arm[-1], pts, group=f"finger_{label}_{f + 1}")
                sk.tip(finger[-1], base + direction * length)
                fr = (0.2 if fingers == 5 else 0.45) * ra
                parts.append(
                    _Part(
                        [*pts, base + direction * length], [fr, 0.9 * fr, 0.8 * fr, 0.7 * fr], _Y, sk.segments(finger)
                    )
                )
        else:
            sk.tip(arm[-1], wrist + d * hand_len)
            parts.append(
                _Part(
                    [wrist, wrist + d * hand_len],
                    [[0.3 * ra, 0.9 * ra], [0.25 * ra, 0.6 * ra]],
                    _Y,
                    sk.segments([arm[-1]]),
                )
            )
    for side, label in ((1.0, "left"), (-1.0, "right")):
        top = hips + _mirror((0.1 * girth * s, -0.04 * s, 0.0), side)
        knee = np.array([top[0], 0.5 * leg_len + 0.05 * s, 0.015 * s])
        ankle = np.array([top[0], 0.08 * s, -0.01 * s])
        ball = np.array([top[0], 0.025 * s, 0.13 * s])
        leg = sk.chain(f"leg_{label}", "hips", np.array([top, knee, ankle, ball]))
        toe = sk.tip(leg[-1], ball + [0, 0, 0.07 * s])
        rl = 0.075 * girth * s
        parts.append(
            _Part(
                [top + [0, 0.05 * s, 0], top, knee, ankle],
                [1.05 * rl, rl, 0.65 * rl, 0.45 * rl],
                _Z,
                sk.segments(leg[:3]) + [(leg[2], ankle, ball)],
            )
        )
        parts.append(
            _Part(
                [ankle + [0, -0.02 * s, -0.05 * s], ball, toe],
                [[0.4 * rl, 0.6 * rl], [0.3 * rl, 0.6 * rl], [0.22 * rl, 0.5 * rl]],
                _Y,
                [(leg[2], ankle, ball), (leg[3], ball, toe)],
            )
        )
    pelvis = hips - [0, 0.1 * s, 0]
    torso_pts = [pelvis, hips, *[sk.pos(j) for j in spine], chest + [0, 0.05 * s, 0]]
    prof = np.interp(np.linspace(0, 1, len(torso_pts)), [0, 0.2, 0.5, 0.85, 1], [0.95, 1.0, 0.85, 1.05, 0.8])
    torso_r = np.stack([0.1 * girth * s * prof, 0.16 * girth * s * prof], 1)
    parts.append(
        _Part(torso_pts, torso_r, _Z, sk.segments([sk.index("hips"), *spine], with_parent=False), cap=(0.7, 0.6))
    )
    parts.append(
        _Part([neck_base - [0, 0.03 * s, 0], *[sk.pos(j) for j in neck], head], 0.05 * girth * s, _Z, sk.segments(neck))
    )
    parts.append(
        _Part(
            [head + [0, 0.1 * hr, -0.1 * hr], head + [0, 1.0 * hr, 0.1 * hr], crown],
            [[0.85 * hr, 0.8 * hr], [1.0 * hr, 0.9 * hr], [0.6 * hr, 0.55 * hr]],
            _Z,
            sk.segments([head_j]),
        )
    )
    return sk, parts


def _biped_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    leg_len = sk.pos("hips")[1]
    out: dict[str, SkeletonMotion] = {}
    # Cadence, stride and speed of each gait from the leg's length (:func:`~.gaits.legged_stride`).
    for action, lean in (("walk", 0.03), ("run", 0.2)):
        run = action == "run"
        stride = legged_stride(leg_len, action)
        c = stride.cycles
        p = _Pose(sk, stride.frames, amp)
        for side, shift in (("left", 0.0), ("right", 0.5)):
            hip = _human_leg(p, side, shift, run, cycles=c)
            # Arms swing against the same-side leg; elbows bend more when running.
            p.add(f"arm_{side}_2", 0, (0.6 if run else 0.8) * (hip - hip.mean()))
            p.add(
                f"arm_{side}_3",
                0,
                -(1.3 if run else 0.25) - (0.3 if run else 0.15) * (1 + np.cos(TAU * (c * p.phase + shift + 0.5))),
            )
        # The pelvis turns with the forward leg, the chest against it; the body is lowest at
        # double support (twice a stride).
        p.add("hips", 1, -0.09 * np.cos(TAU * c * p.phase))
        p.spread("spine", 1, 0.14 * np.cos(TAU * c * p.phase))
        p.add("hips", 2, 0.04 * np.sin(TAU * c * p.phase))  # the swing side's hip drops
        p.spread("spine", 0, lean)
        p.spread("neck", 0, -0.6 * lean)
        p.root[:, 2] = stride.speed * p.phase * stride.frames / FPS
        p.root[:, 1] = (0.03 if run else -0.02) * leg_len * np.cos(
            2 * TAU * (c * p.phase - (0.35 if run else 0.0))
        ) - 0.12 * lean * leg_len
        out[action] = p.motion()

    p = _Pose(sk, 60, amp)
    p.spread("spine", 0, 0.03 * p.wave(2))
    p.add("hips", 2, 0.03 * p.wave(1))
    p.add("hips", 0, -0.01)
    p.add("leg_left_1", 2, -0.03 * p.wave(1))
    p.add("leg_right_1", 2, -0.03 * p.wave(1))
    p.spread("neck", 1, 0.35 * p.wave(1, 0.2))
    p.add("head", 0, 0.08 * p.wave(2))
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p.add(f"arm_{side}_2", 2, sign * 0.04 * p.wave(2, 0.1))
        p.add(f"arm_{side}_3", 0, -0.2)
    p.root[:, 0] = 0.01 * leg_len * p.wave(1)
    out["idle"] = p.motion()

    # Wave: the right arm raised, the forearm waving (2 waves a second).
    p = _Pose(sk, 45, amp)
    p.add("arm_right_2", 2, -2.1)
    p.add("arm_right_3", 2, -0.5 - 0.4 * p.wave(3))
    p.add("arm_right_2", 0, -0.2)
    p.spread("spine", 2, 0.05 + 0.02 * p.wave(3, 0.2))
    p.add("head", 2, 0.1)
    p.spread("neck", 1, -0.2)
    p.add("jaw", 0, -0.15 * np.maximum(0, p.wave(3)) ** 2)
    out["wave"] = p.motion()
    return out
