"""Quadrupeds: skeleton and mesh parts, their gaits (walk, trot, gallop) and in-place actions."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .gaits import legged_stride
from .pose import _leg_cycle, _Pose
from .presets import FPS, JITTER, Preset
from .skeleton import _Y, _Z, _allocate, _curve, _line, _mirror, _Part, _Skeleton


def _build_quadruped(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale
    jit = lambda: float(rng.uniform(1 - JITTER, 1 + JITTER))  # noqa: E731 - per-proportion jitter
    legs, neck_l, head_l, tail_l = (
        0.52 * preset.get("legs") * jit(),
        0.26 * preset.get("neck") * jit(),
        0.24 * preset.get("head") * jit(),
        0.45 * preset.get("tail") * jit(),
    )
    girth, body_l, ears_l = 0.13 * preset.get("girth") * jit(), 0.62 * jit(), 0.08 * preset.get("ears")
    ears = joints >= 26 and preset.get("ears") > 0
    jaw = joints >= 27
    chain_weights = (0.35, 0.2 * preset.get("neck_joints"), 0.45 * preset.get("tail_joints"))
    n_spine, n_neck, n_tail = _allocate(joints - 19 - 2 * ears - jaw, (2, 1, 1), chain_weights)

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    hip_h = (legs + 0.05) * s
    hips = np.array([0, hip_h, -body_l / 2 * s])
    sk.add("hips", "root", hips)
    chest = np.array([0, hip_h + 0.02 * s, body_l / 2 * s])
    spine_pts = _curve([hips, (hips + chest) / 2 + [0, 0.03 * s, 0], chest], n_spine + 1)[1:]
    spine = sk.chain("spine", "hips", spine_pts)
    chest_j = spine[-1]
    neck_base = chest + np.array([0, 0.05, 0.07]) * s
    head = neck_base + np.array([0, 0.75, 0.55]) * neck_l * s
    neck = sk.chain("neck", chest_j, _line(neck_base, head, n_neck))
    head_j = sk.add("head", neck[-1], head)
    snout = head + np.array([0, -0.28, 0.85]) * head_l * s
    sk.tip(head_j, snout)
    parts: list[_Part] = []
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + np.array([0, -0.25, 0.2]) * head_l * s)
        sk.tip(jaw_j, head + np.array([0, -0.42, 0.85]) * head_l * s)
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]],
                [[0.1 * head_l * s, 0.14 * head_l * s], [0.05 * head_l * s, 0.08 * head_l * s]],
                _Y,
                sk.segments([jaw_j]),
            )
        )
    if ears:
        for side, label in ((1.0, "left"), (-1.0, "right")):
            base = head + _mirror((0.13 * head_l, 0.22 * head_l, 0.05 * head_l), side) * s
            ear = sk.add(f"ear_{label}", head_j, base)
            tip = sk.tip(ear, base + _mirror((0.25 * ears_l, 1.0 * ears_l, -0.2 * ears_l), side) * s)
            parts.append(
                _Part(
                    [base, tip],
                    [[0.02 * s, 0.3 * ears_l * s], [0.01 * s, 0.12 * ears_l * s]],
                    _Z,
                    sk.segments([ear]),
                    cap=(0.8, 1.0),
                )
            )
    # Front legs hang from the chest, hind legs from the hips (zig-zag: elbow back, stifle forward).
    for side, label in ((1.0, "left"), (-1.0, "right")):
        for end, anchor, top in (("front", chest_j, chest), ("back", "hips", hips)):
            width = 0.7 * girth * s
            top_p = top + np.array([side * width, -0.35 * girth * s, 0.0])
            h = top_p[1] - 0.03 * s
            if end == "front":
                rel = [(0, 0, 0), (0, -0.40 * h, -0.05 * s), (0, -0.82 * h, 0.0), (0, -h, 0.03 * s)]
            else:
                rel = [(0, 0, 0), (0, -0.36 * h, 0.08 * s), (0, -0.74 * h, -0.07 * s), (0, -h, -0.03 * s)]
            leg = sk.chain(f"leg_{end}_{label}", anchor, top_p + np.array(rel), group=f"leg_{end}_{label}")
            toe = sk.tip(leg[-1], sk.pos(leg[-1]) + np.array([0, -0.01, 0.08]) * s)
            r_top = (0.55 if end == "back" else 0.45) * girth * s
            pts = [top_p + [0, 0.4 * girth * s, 0]] + [sk.pos(j) for j in leg] + [toe]
            radii = [r_top * 1.1, r_top, 0.6 * r_top, 0.38 * r_top, 0.34 * r_top, 0.32 * r_top]
            parts.append(_Part(pts, radii, _Z, sk.segments(leg)))
    tail_root = hips + np.array([0, 0.04, -0.08]) * s
    tail_pts = _curve(
        [
            tail_root,
            tail_root + np.array([0, 0.12, -0.5]) * tail_l * s,
            tail_root + np.array([0, -0.05, -1.0]) * tail_l * s,
        ],
        n_tail + 1,
    )
    tail = sk.chain("tail", "hips", tail_pts[:-1])
    sk.tip(tail[-1], tail_pts[-1])

    # Torso from the rump to the shoulders, deeper than wide, belly tucked at the hips.
    rump = hips - np.array([0, 0, 0.14]) * s
    front = chest + np.array([0, 0.0, 0.12]) * s
    torso_pts = [rump, hips, *[sk.pos(j) for j in spine], front]
    prof = np.interp(np.linspace(0, 1, len(torso_pts)), [0, 0.3, 0.8, 1], [0.8, 0.9, 1.05, 0.9])
    torso_r = np.stack([girth * s * 1.15 * prof, girth * s * 0.85 * prof], 1)
    parts.append(_Part(torso_pts, torso_r, _Y, sk.segments([sk.index("hips"), *spine], with_parent=False)))
    neck_pts = [chest + np.array([0, 0.0, 0.02]) * s, *[sk.pos(j) for j in neck], head]
    neck_r = np.linspace(0.75 * girth * s, 0.45 * girth * s, len(neck_pts))
    parts.append(_Part(neck_pts, neck_r, _Y, sk.segments(neck) + [(neck[-1], sk.pos(neck[-1]), head)]))
    skull = head - np.array([0, -0.05, 0.15]) * head_l * s
    head_r = np.array([[0.34, 0.34], [0.27, 0.28], [0.12, 0.14]]) * head_l * s
    parts.append(_Part([skull, head + np.array([0, 0.0, 0.32]) * head_l * s, snout], head_r, _Y, sk.segments([head_j])))
    tail_pts_g = [sk.pos(j) for j in tail] + [sk.tips[tail[-1]]]
    parts.append(
        _Part(
            tail_pts_g,
            np.linspace(0.28 * girth * s, 0.08 * girth * s, len(tail_pts_g)),
            _Y,
            sk.segments(tail),
            cap=(1.5, 1.5),
        )
    )
    return sk, parts


def _quadruped_motions(
    sk: _Skeleton, rng: np.random.Generator, dress: Callable[[_Pose], None] | None = None
) -> dict[str, SkeletonMotion]:
    """Walk, run, gallop, idle and wag; ``dress`` poses extra parts (folded wings) in every one."""
    amp = float(rng.uniform(0.9, 1.1))
    leg_len = sk.pos("hips")[1]
    out: dict[str, SkeletonMotion] = {}

    out.update(_quadruped_gaits(sk, amp, dress))

    # Idle: breathing, looking around, slow tail sway, weight shifts; 2 s.
    p = _Pose(sk, 60, amp)
    p.spread("spine", 0, 0.02 * p.wave(2))
    p.spread("neck", 1, 0.5 * p.wave(1))
    p.spread("neck", 0, 0.12 * p.wave(1, 0.25) - 0.05)
    p.add("head", 2, 0.15 * p.wave(1, 0.1))
    p.add("head", 0, 0.08 * p.wave(2, 0.2))
    p.spread("tail", 1, 0.3, lag=0.3)
    p.add("hips", 2, 0.02 * p.wave(1))
    p.add("ear_left", 2, 0.25 * np.maximum(0, p.wave(1, 0.1)) ** 4)
    p.add("ear_right", 2, -0.25 * np.maximum(0, p.wave(1, 0.6)) ** 4)
    p.add("jaw", 0, -0.12 * np.maximum(0, p.wave(2, 0.4)) ** 2)
    p.root[:, 1] = 0.004 * leg_len * p.wave(2)
    if dress:
        dress(p)
    out["idle"] = p.motion()

    # Wag: happy tail wagging (3 wags a second), hips counter-sway, head tilt; 1 s.
    p = _Pose(sk, 30, amp)
    p.spread("tail", 1, 1.1, lag=0.35, cycles=3)
    p.spread("tail", 0, -0.6)
    p.add("hips", 1, -0.06 * p.wave(3))
    p.spread("spine", 1, 0.05 * p.wave(3, 0.5))
    p.add("head", 2, 0.2 * p.wave(1))
    p.spread("neck", 0, -0.15)
    p.add("ear_left", 2, 0.15 * p.wave(3))
    p.add("ear_right", 2, -0.15 * p.wave(3))
    p.add("jaw", 0, -0.25)
    if dress:
        dress(p)
    out["wag"] = p.motion()
    return out


def _quadruped_gaits(
    sk: _Skeleton, amp: float, dress: Callable[[_Pose], None] | None = None
) -> dict[str, SkeletonMotion]:
    """Walk, run (a trot) and gallop of a four-legged skeleton, each at its gait's speed for the legs.

    Footfalls: the walk is a lateral sequence (LH, LF, RH, RF a quarter stride apart), the trot moves
    diagonal pairs together, the rotary gallop lands the hind pair, then the fore pair half a stride
    later. Speeds, cadences and hip swings come from :func:`~.gaits.legged_stride` on the hind legs'
    length, so the planted feet stay put while the root travels.
    """
    leg = float(sk.pos("leg_back_left_1")[1])
    out: dict[str, SkeletonMotion] = {}
    footfalls = {
        "walk": (("leg_back_left", 0.0), ("leg_front_left", 0.25), ("leg_back_right", 0.5), ("leg_front_right", 0.75)),
        "run": (("leg_back_left", 0.0), ("leg_front_right", 0.0), ("leg_back_right", 0.5), ("leg_front_left", 0.5)),
        "gallop": (("leg_back_left", 0.0), ("leg_back_right", 0.1), ("leg_front_left", 0.5), ("leg_front_right", 0.6)),
    }
    for gait, feet in footfalls.items():
        stride = legged_stride(leg, gait)
        c = stride.cycles
        p = _Pose(sk, stride.frames, amp)
        lift = {"walk": 0.55, "run": 0.75, "gallop": 0.9}[gait]
        for chain, shift in feet:
            style = "hind" if "back" in chain else "fore"
            _leg_cycle(p, chain, shift, stride.swing, lift, style, cycles=c, duty=stride.duty)
        if gait == "gallop":  # the spine flexes and extends each stride, the head counters it
            p.spread("spine", 0, 0.35 * p.wave(c, 0.3))
            p.add("hips", 0, -0.12 * p.wave(c, 0.3))
            p.spread("neck", 0, -0.15 * p.wave(c, 0.55) + 0.15)
            p.add("head", 0, 0.1 * p.wave(c, 0.55))
            p.spread("tail", 0, -0.3 * p.wave(c, 0.4) + 0.2)
            p.spread("tail", 1, 0.15, lag=0.3, cycles=c)
            p.root[:, 1] = 0.05 * leg * p.wave(c, 0.1)
        else:
            p.spread("spine", 1, 0.08 * p.wave(c, 0.1))
            p.add("hips", 2, 0.04 * p.wave(c))
            p.add("hips", 0, 0.02 * p.wave(2 * c))
            p.spread("neck", 0, 0.06 * p.wave(2 * c, 0.3))
            p.add("head", 0, -0.05 * p.wave(2 * c, 0.3))
            p.spread("tail", 1, 0.35, lag=0.4, cycles=c)
            p.spread("tail", 0, -0.25 if gait == "walk" else 0.05)
            p.root[:, 1] = (0.012 if gait == "walk" else 0.03) * leg * p.wave(2 * c, 0.25)
        if gait != "walk":
            # Start 0.4 of a stride after the (hind) feet land, legs apart: frame 0 is the pose a
            # pipeline rigs, and at touch-down (the gallop's gathered phase: all four feet under the
            # body) the geometric rigger's skeleton misses legs (Dog gallop and Horse trot fits from
            # that frame had MSE 2.5e-3, from frames 0.25-0.75 of a stride later 1e-5).
            start = round(0.4 * stride.frames / c)
            p.angles = np.roll(p.angles, -start, axis=0)
            p.root[:, 1] = np.roll(p.root[:, 1], -start)
        p.root[:, 2] = stride.speed * p.phase * stride.frames / FPS
        if dress:
            dress(p)
        out[gait] = p.motion()
    return out
