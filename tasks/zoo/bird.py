"""Birds: skeleton and mesh parts (wings, legs, tail fan), flight, gliding, walking and idle."""

from __future__ import annotations

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .gaits import legged_stride, strouhal_speed, wingbeat_loop
from .pose import _leg_cycle, _Pose
from .presets import FPS, JITTER, Preset
from .skeleton import _Y, _Z, _allocate, _curve, _line, _mirror, _Part, _Skeleton


def _build_bird(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale * 0.35  # the reference crow is ~35 cm long
    jit = lambda: float(rng.uniform(1 - JITTER, 1 + JITTER))  # noqa: E731
    wings, neck_l, legs, tail_l, girth = (
        preset.get("wings") * jit(),
        preset.get("neck") * jit(),
        preset.get("legs") * jit(),
        preset.get("tail") * jit(),
        preset.get("girth") * jit(),
    )
    n_spine, n_neck, n_tail = _allocate(joints - 19, (1, 1, 1), (0.2, 0.5, 0.3))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    leg_h = 0.32 * legs * s
    hips = np.array([0, leg_h + 0.12 * s, -0.1 * s])
    sk.add("hips", "root", hips)
    chest = hips + [0, 0.08 * s, 0.32 * s]
    spine = sk.chain("spine", "hips", _line(hips, chest, n_spine + 1, include_end=True)[1:])
    chest_j = spine[-1]
    neck_base = chest + [0, 0.04 * s, 0.05 * s]
    head = neck_base + np.array([0, 0.75, 0.45]) * 0.2 * neck_l * s
    neck = sk.chain(
        "neck",
        chest_j,
        _curve([neck_base, neck_base + np.array([0, 0.8, 0.2]) * 0.1 * neck_l * s, head], n_neck + 1)[:-1],
    )
    head_j = sk.add("head", neck[-1], head)
    beak = sk.tip(head_j, head + [0, -0.02 * s, 0.2 * s])
    parts: list[_Part] = []
    hr = 0.06 * s * max(1.0, 0.8 + 0.2 * neck_l)
    parts.append(
        _Part(
            [head - [0, 0, 0.05 * s], head + [0, 0.005 * s, 0.03 * s]],
            [[hr, 0.9 * hr], [0.95 * hr, 0.85 * hr]],
            _Y,
            sk.segments([head_j]),
        )
    )
    parts.append(
        _Part(
            [head + [0, -0.01 * s, 0.05 * s], beak],
            [[0.35 * hr, 0.3 * hr], [0.05 * hr, 0.05 * hr]],
            _Y,
            sk.segments([head_j]),
            cap=(0.5, 0.5),
        )
    )
    span = 0.55 * wings * s
    for side, label in ((1.0, "left"), (-1.0, "right")):
        shoulder = chest + _mirror((0.07 * girth * s, 0.03 * s, -0.02 * s), side)
        _add_wing(sk, parts, chest_j, shoulder, side, label, span, 0.22 * wings * s, s)
        # Legs: thigh forward-down, shin back-down, tarsus down, toes forward.
        top = hips + _mirror((0.06 * girth * s, -0.05 * s, 0.08 * s), side)
        knee = top + np.array([0.0, -0.35 * leg_h, 0.06 * s])
        ankle = top + np.array([0.0, -0.65 * leg_h, -0.04 * s])
        foot = np.array([top[0], 0.015 * s, top[2] + 0.0])
        leg = sk.chain(f"leg_{label}", "hips", np.array([top, knee, ankle, foot]))
        toe = sk.tip(leg[-1], foot + [0, -0.01 * s, 0.12 * s])
        rl = 0.035 * s
        parts.append(
            _Part([top + [0, 0.03 * s, 0], top, knee], [1.6 * rl, 1.4 * rl, 0.8 * rl], _Z, sk.segments(leg[:2]))
        )
        parts.append(
            _Part([knee, ankle, foot, toe], [0.45 * rl, 0.35 * rl, 0.3 * rl, 0.2 * rl], _Z, sk.segments(leg[1:]))
        )
    tail_root = hips + [0, 0.02 * s, -0.08 * s]
    tail_end = tail_root + np.array([0, -0.04, -0.42]) * tail_l * s
    tail_pts = _line(tail_root, tail_end, n_tail + 1, include_end=True)
    tail = sk.chain("tail", "hips", tail_pts[:-1])
    sk.tip(tail[-1], tail_end)
    tw = 0.09 * s * max(1.0, tail_l)
    parts.append(
        _Part(
            tail_pts,
            np.stack([np.full(n_tail + 1, 0.015 * s), np.linspace(0.5 * tw, tw, n_tail + 1)], 1),
            _Y,
            sk.segments(tail),
            cap=(0.6, 0.6),
        )
    )
    body_pts = [hips - [0, 0.01 * s, 0.12 * s], hips, *[sk.pos(j) for j in spine], chest + [0, 0.0, 0.08 * s]]
    prof = np.interp(np.linspace(0, 1, len(body_pts)), [0, 0.3, 0.75, 1], [0.55, 0.85, 1.0, 0.7])
    body_r = np.stack([0.13 * girth * s * prof, 0.12 * girth * s * prof], 1)
    parts.append(_Part(body_pts, body_r, _Y, sk.segments([sk.index("hips"), *spine], with_parent=False)))
    neck_r = np.linspace(0.07 * girth * s, 0.6 * hr, len(neck) + 2) * (
        1.0 if neck_l < 1.5 else np.linspace(1.0, 0.6, len(neck) + 2)
    )
    parts.append(
        _Part(
            [chest, *[sk.pos(j) for j in neck], head],
            neck_r,
            _Y,
            sk.segments(neck) + [(neck[-1], sk.pos(neck[-1]), head)],
        )
    )
    return sk, parts


def _add_wing(
    sk: _Skeleton,
    parts: list[_Part],
    parent: int,
    shoulder: np.ndarray,
    side: float,
    label: str,
    span: float,
    chord: float,
    s: float,
) -> None:
    """A spread wing ``wing_<label>_1..4`` from ``shoulder`` (3,), swept back, with its flat tube part.

    The wing reaches ``1.15 span`` sideways; its sections are thin in Y with a ``chord``-long Z axis.
    """
    pts = shoulder + np.array(
        [_mirror((x, 0.02 * x / span * s, -0.25 * x), side) for x in (0.0, 0.3 * span, 0.6 * span, 0.85 * span)]
    )
    wing = sk.chain(f"wing_{label}", parent, pts)
    tip = sk.tip(wing[-1], shoulder + _mirror((1.15 * span, 0.0, -0.45 * span), side))
    radii = [
        [0.03 * s, 0.5 * chord],
        [0.025 * s, 0.55 * chord],
        [0.02 * s, 0.5 * chord],
        [0.012 * s, 0.38 * chord],
        [0.006 * s, 0.15 * chord],
    ]
    parts.append(_Part([*pts, tip], radii, _Y, sk.segments(wing), cap=(0.3, 1.0)))


def _fold_wings(p: _Pose) -> None:
    """Wings folded along the flanks (held exactly: not scaled by the pose's amplitude jitter)."""
    for side, sign in (("left", 1.0), ("right", -1.0)):
        # Twist the chord upright (pitch about the wing's own axis), sweep it back along the
        # flank, then fold forearm and hand in the wing's plane (yaw about its normal).
        p.add(f"wing_{side}_1", 0, -1.3 / p.amplitude)
        p.add(f"wing_{side}_1", 1, sign * 1.45 / p.amplitude)
        p.add(f"wing_{side}_1", 2, -sign * 0.15 / p.amplitude)
        p.add(f"wing_{side}_2", 1, -sign * 2.8 / p.amplitude)
        p.add(f"wing_{side}_3", 1, sign * 2.7 / p.amplitude)


def _beat_wings(p: _Pose, beats: int) -> float:
    """Flapping: ``beats`` wing beats per loop, the hand folding on the upstroke.

    Returns the forward speed (m/s) the beat gives (:func:`~.gaits.strouhal_speed` of the left tip).
    """
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p.add(f"wing_{side}_1", 2, sign * (0.1 + 0.6 * p.wave(beats, 0.25)))
        p.add(f"wing_{side}_2", 2, sign * 0.2 * p.wave(beats, 0.15))
        p.add(f"wing_{side}_3", 1, sign * 0.35 * (1 + p.wave(beats, 0.0)))
        p.add(f"wing_{side}_3", 2, sign * 0.2 * p.wave(beats, 0.1))
    wing_tip = p.sk.chains["wing_left"][-1]
    return strouhal_speed(p.motion(), (wing_tip, p.sk.tips[wing_tip] - p.sk.pos(wing_tip)), axis=1, beats=beats)


def _tuck_legs(p: _Pose) -> None:
    """Legs folded under the body, as in flight."""
    for side in ("left", "right"):
        p.add(f"leg_{side}_1", 0, 1.35)
        p.add(f"leg_{side}_2", 0, 0.2)
        p.add(f"leg_{side}_3", 0, -0.3)
        p.add(f"leg_{side}_4", 0, 0.8)


def _bird_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    hip_h = sk.pos("hips")[1]
    span = abs(sk.tips[sk.chains["wing_left"][-1]][0])
    out: dict[str, SkeletonMotion] = {}

    # Fly: a crow beats about 3 times a second, bigger wings slower (:func:`~.gaits.wingbeat_loop`);
    # the hand folds on the upstroke, the body rises on the downstroke.
    wing_tip = sk.chains["wing_left"][-1]
    frames, beats = wingbeat_loop(2 * abs(float(sk.tips[wing_tip][0])))
    p = _Pose(sk, frames, amp)
    fly_speed = _beat_wings(p, beats)
    _tuck_legs(p)
    p.spread("neck", 0, 0.5)
    p.add("head", 0, -0.4)
    p.spread("tail", 0, 0.1 * p.wave(beats, 0.5))
    p.add("hips", 0, 0.05 * p.wave(beats, 0.5))
    p.root[:, 1] = 1.5 * hip_h + 0.04 * span * p.wave(beats, -0.25)
    p.root[:, 2] = fly_speed * p.phase * p.frames / FPS
    out["fly"] = p.motion()

    # Glide: wings held out, slow bank and pitch, gentle height changes; 2 s.
    p = _Pose(sk, 60, amp)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p.add(f"wing_{side}_1", 2, sign * (0.1 + 0.05 * p.wave(1, 0.25)))
        p.add(f"wing_{side}_3", 1, sign * 0.1 * (1 + p.wave(1)))
    _tuck_legs(p)
    p.spread("neck", 0, 0.5)
    p.add("head", 0, -0.4)
    p.add("hips", 2, 0.2 * p.wave(1))
    p.add("hips", 1, 0.1 * p.wave(1, 0.25))
    p.spread("tail", 2, -0.3 * p.wave(1))
    p.root[:, 1] = 1.5 * hip_h + 0.08 * span * p.wave(1, 0.25)
    p.root[:, 2] = fly_speed * p.phase * p.frames / FPS  # a glide keeps the flight's speed
    out["glide"] = p.motion()

    # Walk: alternating steps with the head bobbing (held still, then thrust forward).
    stride = legged_stride(float(sk.pos("leg_left_1")[1]), "walk")
    c = stride.cycles
    p = _Pose(sk, stride.frames, amp)
    _fold_wings(p)
    for side, shift in (("left", 0.0), ("right", 0.5)):
        _leg_cycle(p, f"leg_{side}", shift, stride.swing, 0.35, "bird", cycles=c, duty=stride.duty)
    p.spread("neck", 0, 0.25 * p.wave(2 * c, 0.1))
    p.add("head", 0, -0.25 * p.wave(2 * c, 0.1))
    p.add("hips", 2, 0.06 * p.wave(c))
    p.spread("tail", 0, -0.08 * p.wave(2 * c))
    p.root[:, 2] = stride.speed * p.phase * p.frames / FPS
    p.root[:, 1] = 0.02 * hip_h * p.wave(2 * c, 0.25)
    out["walk"] = p.motion()

    # Idle: wings folded, quick head turns, tail flicks, breathing; 2 s.
    p = _Pose(sk, 60, amp)
    _fold_wings(p)
    p.spread("neck", 1, 0.8 * np.tanh(3 * p.wave(1)))
    p.add("head", 2, 0.2 * p.wave(2, 0.1))
    p.spread("tail", 0, -0.2 * np.maximum(0, p.wave(2, 0.3)) ** 6)
    p.spread("spine", 0, 0.02 * p.wave(3))
    out["idle"] = p.motion()
    return out
