"""Snakes: skeleton and mesh parts, slithering along a fixed ground path, idle and strike."""

from __future__ import annotations

import math

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .pose import _body_wave, _chain_arclength, _Pose
from .presets import JITTER, TAU, Preset
from .skeleton import _Y, _allocate, _line, _Part, _Skeleton


def _build_snake(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    s = preset.scale * 2.0  # the reference python is ~2 m long
    jit = lambda: float(rng.uniform(1 - JITTER, 1 + JITTER))  # noqa: E731
    girth, head_f = 0.03 * preset.get("girth") * jit(), preset.get("head") * jit()
    jaw = joints >= 14
    n_spine, n_tail = _allocate(joints - 3 - jaw, (3, 4), (0.45, 0.55))

    sk = _Skeleton()
    sk.add("root", None, (0, 0, 0))
    r = girth * s
    hips = np.array([0, r, 0.0])
    sk.add("hips", "root", hips)
    head = hips + [0, 0, 0.42 * s]
    spine = sk.chain("spine", "hips", _line(hips, head, n_spine + 2, include_end=True)[1:-1])
    neck_j = spine[-1]
    head_j = sk.add("head", neck_j, head)
    hr = 1.1 * r * head_f
    snout = sk.tip(head_j, head + [0, -0.1 * r, 2.6 * hr])
    parts: list[_Part] = []
    if jaw:
        jaw_j = sk.add("jaw", head_j, head + [0, -0.4 * hr, 0.2 * hr])
        sk.tip(jaw_j, head + [0, -0.55 * hr, 2.2 * hr])
        parts.append(
            _Part(
                [sk.pos(jaw_j), sk.tips[jaw_j]], [[0.3 * hr, 0.8 * hr], [0.15 * hr, 0.4 * hr]], _Y, sk.segments([jaw_j])
            )
        )
    tail_end = hips - [0, 0.5 * r, 0.55 * s]
    tail = sk.chain("tail", "hips", _line(hips, tail_end, n_tail + 2, include_end=True)[1:-1])
    sk.tip(tail[-1], tail_end)
    body_pts = [tail_end, *[sk.pos(j) for j in reversed(tail)], hips, *[sk.pos(j) for j in spine], head]
    u = np.linspace(0.0, 1.0, len(body_pts))
    prof = np.interp(u, [0.0, 0.25, 0.55, 0.9, 1.0], [0.12, 0.7, 1.0, 0.7, 0.75])
    body_r = np.stack([0.85 * r * prof, r * prof], 1)
    segs = sk.segments(tail) + sk.segments(spine) + [(neck_j, sk.pos(neck_j), head)]
    parts.append(_Part(body_pts, body_r, _Y, segs, cap=(1.0, 0.3)))
    parts.append(
        _Part(
            [head - [0, 0, 0.3 * hr], head + [0, 0.05 * hr, 1.0 * hr], snout],
            [[0.65 * hr, 0.9 * hr], [0.6 * hr, 1.0 * hr], [0.3 * hr, 0.5 * hr]],
            _Y,
            sk.segments([head_j]),
        )
    )
    return sk, parts


def _snake_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    amp = float(rng.uniform(0.9, 1.1))
    spine, tail = sk.chains["spine"], sk.chains["tail"]
    head, hips = sk.index("head"), sk.index("hips")
    order = [head, *reversed(spine), hips, *tail]
    arclen = _chain_arclength(sk, order)
    length = max(arclen.values()) + float(np.linalg.norm(sk.tips[tail[-1]] - sk.pos(tail[-1])))
    body = [hips, *spine, head, *tail]
    out: dict[str, SkeletonMotion] = {}

    # Slither: the body follows a sine path fixed on the ground and slides along it, so in the body
    # frame the wave travels to the tail at the forward speed (one wavelength per loop).
    wavelength = 0.55 * length
    lateral = 0.09 * length
    p = _Pose(sk, 48, amp)

    def path_heading(u: np.ndarray, p: _Pose = p) -> np.ndarray:
        ground = wavelength * p.phase[:, None] - u[None, :]  # ground coordinate of the body point
        slope = lateral * TAU / wavelength * np.cos(TAU * ground / wavelength)
        calm = np.clip(u / (0.12 * length), 0.35, 1.0)[None, :]  # snakes steady their heads
        return np.arctan(slope) * calm

    _body_wave(p, sk, path_heading, body, arclen)
    u_hips = arclen[hips]
    p.root[:, 0] = lateral * np.sin(TAU * (wavelength * p.phase - u_hips) / wavelength) * 0.6
    p.root[:, 2] = wavelength * p.phase
    out["slither"] = p.motion()

    # Idle: head raised (the front third of the spine bends up), slow sway, a resting S curve.
    p = _Pose(sk, 60, amp)
    front = spine[len(spine) * 2 // 3 :]
    for j in front:
        p.add(j, 0, -0.9 / len(front))
    p.add(head, 0, 0.75)
    for j in spine[len(spine) // 3 : len(spine) * 2 // 3]:
        p.add(j, 0, 0.15 / max(1, len(spine) // 3))

    def rest_heading(u: np.ndarray, p: _Pose = p) -> np.ndarray:
        still = 0.5 * np.sin(TAU * u / (0.6 * length))[None, :] * np.ones((p.frames, 1))
        sway = 0.25 * np.sin(TAU * p.phase)[:, None] * np.clip(1 - u / (0.3 * length), 0, 1)[None, :]
        return still + sway

    _body_wave(p, sk, rest_heading, body, arclen)
    p.add("jaw", 0, -0.3 * np.maximum(0, p.wave(2)) ** 8)
    out["idle"] = p.motion()

    # Strike: coil the neck back (an S in the vertical plane), lunge forward, recover; 1.5 s.
    p = _Pose(sk, 45, amp)
    t = p.phase
    lunge = np.exp(-(((t - 0.55) / 0.06) ** 2))  # the fast strike
    coil = np.clip(np.sin(math.pi * np.clip(t / 0.5, 0, 1)), 0, 1) ** 2 * (t < 0.5) + np.clip(
        1 - (t - 0.5) / 0.1, 0, 1
    ) * (t >= 0.5) * (1 - lunge)
    coil = np.convolve(np.pad(coil, 2, mode="wrap"), np.ones(5) / 5, mode="valid")
    n_front = max(2, len(spine) // 2)
    for i, j in enumerate(spine[-n_front:]):
        sign = -1.0 if i < n_front / 2 else 1.0
        p.add(j, 0, (sign * 1.6 * coil - 0.9 * lunge / 2 + (-0.5 if i >= n_front / 2 else 0.0)) / n_front)
    p.add(head, 0, 0.4 * coil + 0.2)
    p.add("jaw", 0, -0.7 * lunge)
    p.root[:, 2] = 0.08 * length * lunge
    _body_wave(
        p,
        sk,
        lambda u, p=p: 0.35 * np.sin(TAU * u / (0.5 * length))[None, :] * np.ones((p.frames, 1)),
        [hips, *tail],
        arclen,
    )
    out["strike"] = p.motion()
    return out
