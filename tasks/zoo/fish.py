"""Fish: skeleton and mesh parts (body, fins, tail lobes) and carangiform swimming."""

from __future__ import annotations

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .gaits import strouhal_speed
from .pose import _body_wave, _chain_arclength, _Pose
from .presets import FPS, JITTER, TAU, Preset
from .skeleton import _X, _Y, _Z, _allocate, _line, _mirror, _Part, _Skeleton


def _build_fish(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale * 0.5  # the reference trout is ~50 cm long
    jit = lambda: float(rng.uniform(1 - JITTER, 1 + JITTER))  # noqa: E731
    height, width, fins, tail_f = (
        0.2 * preset.get("height") * jit(),
        0.12 * preset.get("width") * jit(),
        preset.get("fins") * jit(),
        preset.get("tail") * jit(),
    )
    lobes = joints >= 12
    jaw = joints >= 13
    pelvic = joints >= 15
    n_spine, n_tail = _allocate(joints - 7 - 2 * lobes - jaw - 2 * pelvic, (1, 2), (0.3, 0.7))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    depth = 0.6 * s + 0.5 * height * s
    hips = np.array([0, depth, 0.0])
    sk.add("hips", "root", hips)
    head = hips + [0, 0, 0.28 * s]
    spine = sk.chain("spine", "hips", _line(hips, head, n_spine + 2, include_end=True)[1:-1])
    head_j = sk.add("head", spine[-1], head)
    snout = sk.tip(head_j, head + [0, -0.01 * s, 0.2 * s])
    tail_base = hips - [0, 0, 0.48 * s]
    tail = sk.chain("tail", "hips", _line(hips, tail_base, n_tail + 1, include_end=True)[1:])
    fin_j = sk.add("tail_fin", tail[-1], tail_base - [0, 0, 0.04 * s])
    fin_len = 0.16 * tail_f * s
    parts: list[_Part] = []
    if lobes:
        for label, up in (("top", 1.0), ("bottom", -1.0)):
            lobe = sk.add(f"tail_fin_{label}", fin_j, sk.pos(fin_j) + [0, 0.02 * up * s, -0.02 * s])
            tip = sk.tip(lobe, sk.pos(fin_j) + [0, 0.75 * up * fin_len, -fin_len])
            parts.append(
                _Part(
                    [sk.pos(fin_j), sk.pos(lobe), tip],
                    [[0.02 * s, 0.008 * s], [0.035 * s, 0.007 * s], [0.01 * s, 0.003 * s]],
                    _Z,
                    sk.segments([lobe]),
                    cap=(0.5, 1.0),
                )
            )
    else:
        tip = sk.tip(fin_j, sk.pos(fin_j) - [0, 0, fin_len])
        parts.append(
            _Part([sk.pos(fin_j), tip], [[0.04 * s, 0.008 * s], [0.1 * s, 0.004 * s]], _X, sk.segments([fin_j]))
        )
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + [0, -0.04 * s, 0.03 * s])
        sk.tip(jaw_j, head + [0, -0.045 * s, 0.17 * s])
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]],
                [[0.025 * s, 0.045 * s], [0.01 * s, 0.02 * s]],
                _Y,
                sk.segments([jaw_j]),
            )
        )
    fin_specs = [("pectoral_fin", head + [0, -0.06 * s, -0.06 * s], (0.5, -0.35, -0.8), 0.11)]
    if pelvic:
        fin_specs.append(("pelvic_fin", hips + [0, -0.08 * s, -0.1 * s], (0.35, -0.5, -0.8), 0.07))
    for prefix, base0, direction, length in fin_specs:
        for side, label in ((1.0, "left"), (-1.0, "right")):
            base = _mirror(base0, side) + [side * 0.3 * width * s, 0, 0]
            fin = sk.add(f"{prefix}_{label}", head_j if prefix == "pectoral_fin" else "hips", base)
            d = _mirror(direction, side)
            tip = sk.tip(fin, base + d / np.linalg.norm(d) * length * fins * s)
            parts.append(
                _Part(
                    [base, tip],
                    [[0.005 * s, 0.035 * fins * s], [0.002 * s, 0.012 * fins * s]],
                    _Y,
                    sk.segments([fin]),
                    cap=(0.8, 1.0),
                )
            )
    dorsal_base = hips + [0, 0.75 * height * s, 0.02 * s]
    dorsal = sk.add("dorsal_fin", "hips", dorsal_base)
    dtip = sk.tip(dorsal, dorsal_base + np.array([0, 0.1, -0.12]) * fins * s)
    parts.append(
        _Part(
            [dorsal_base - [0, 0.04 * s, 0], dorsal_base + [0, 0.0, -0.02 * s], dtip],
            [[0.004 * s, 0.06 * fins * s], [0.004 * s, 0.05 * fins * s], [0.002 * s, 0.01 * s]],
            _X,
            sk.segments([dorsal]),
        )
    )
    # Body: one tube from the snout to the caudal peduncle, tall and thin (fish are laterally flat).
    body_pts = [snout, head, *[sk.pos(j) for j in reversed(spine)], hips, *[sk.pos(j) for j in tail], sk.pos(fin_j)]
    u = np.linspace(0.0, 1.0, len(body_pts))
    prof = np.interp(u, [0.0, 0.12, 0.35, 0.7, 1.0], [0.25, 0.8, 1.0, 0.45, 0.12])
    body_r = np.stack([height * s * prof, width * s * prof], 1) * 0.5 * [1.0, 1.0]
    body_r[:, 0] *= 0.9 + 0.1 * u  # a touch taller towards the tail
    segs = sk.segments([*spine, head_j]) + sk.segments([*tail, fin_j])
    parts.append(_Part(body_pts, body_r, _Y, segs, cap=(0.6, 0.8)))
    return sk, parts


def _fish_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    spine = sk.chains.get("spine", [])
    head, hips = sk.index("head"), sk.index("hips")
    order = [head, *reversed(spine), hips, *sk.chains["tail"], sk.index("tail_fin")]
    arclen = _chain_arclength(sk, order)
    length = max(arclen.values())
    body = [hips, *spine, head, *sk.chains["tail"], sk.index("tail_fin")]
    out: dict[str, SkeletonMotion] = {}

    tip_joint = sk.index("tail_fin_top") if "tail_fin_top" in sk.names else sk.index("tail_fin")
    fin_tip = (tip_joint, sk.tips[tip_joint] - sk.pos(tip_joint))
    for action, frames, beats, a_tail, speed in (
        ("swim", 30, 2, 0.5, 0.0),
        ("dart", 24, 4, 0.8, 0.0),
        ("idle", 60, 1, 0.12, 0.05 * length),
    ):
        p = _Pose(sk, frames, amp)

        def heading(u: np.ndarray, p: _Pose = p, beats: int = beats, a_tail: float = a_tail) -> np.ndarray:
            # Carangiform wave: amplitude grows towards the tail, one wavelength over the body.
            x = u / length
            envelope = a_tail * (0.05 + x**2)
            return envelope[None, :] * np.sin(TAU * (beats * p.phase[:, None] - 0.9 * x[None, :]))

        _body_wave(p, sk, heading, body, arclen)
        for side, sign in (("left", 1.0), ("right", -1.0)):
            p.add(f"pectoral_fin_{side}", 1, sign * (0.3 + 0.35 * p.wave(beats if action != "idle" else 2, 0.2)))
            p.add(f"pectoral_fin_{side}", 2, sign * 0.2 * p.wave(beats if action != "idle" else 2, 0.45))
            p.add(f"pelvic_fin_{side}", 1, sign * 0.2 * p.wave(beats, 0.3))
        p.add("tail_fin_top", 1, 0.1 * p.wave(beats, -0.9))
        p.add("tail_fin_bottom", 1, 0.1 * p.wave(beats, -0.95))
        p.add("dorsal_fin", 1, 0.15 * p.wave(beats, -0.4))
        p.add("jaw", 0, -0.15 * (1 + p.wave(2 if action == "idle" else beats)))
        p.root[:, 1] = 0.03 * length * p.wave(1)
        if action != "idle":  # the speed the tail's beat gives (Strouhal), not a chosen number
            speed = strouhal_speed(p.motion(), fin_tip, axis=0, beats=beats)
        p.root[:, 2] = speed * p.phase * frames / FPS
        out[action] = p.motion()
    return out
