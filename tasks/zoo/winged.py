"""Winged quadrupeds (dragon, griffin, pegasus): a quadruped with a bird's wings on its shoulders.

On the ground the wings stay folded along the flanks while the legs walk, trot and gallop; in the
air the legs tuck under the body and the wings beat, the speed following the beat (Strouhal).
"""

from __future__ import annotations

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .bird import _add_wing, _beat_wings, _fold_wings
from .gaits import wingbeat_loop
from .pose import _Pose
from .presets import FPS, Preset
from .quadruped import _build_quadruped, _quadruped_motions
from .skeleton import _mirror, _Part, _Skeleton

WING_JOINTS = 8  # two wings of four joints


def _build_winged_quadruped(preset: Preset, joints: int, rng: np.random.Generator) -> tuple[_Skeleton, list[_Part]]:
    sk, parts = _build_quadruped(preset, joints - WING_JOINTS, rng)
    s = preset.scale
    girth = 0.13 * preset.get("girth") * s
    chest_j = sk.chains["spine"][-1]
    chest = sk.pos(chest_j)
    wings = preset.get("wings") * float(rng.uniform(0.9, 1.1))
    for side, label in ((1.0, "left"), (-1.0, "right")):
        shoulder = chest + _mirror((0.55 * girth, 0.75 * girth, -0.05 * s), side)
        _add_wing(sk, parts, chest_j, shoulder, side, label, 0.85 * wings * s, 0.32 * wings * s, 0.6 * s)
    return sk, parts


def _winged_quadruped_motions(sk: _Skeleton, rng: np.random.Generator) -> dict[str, SkeletonMotion]:
    out = _quadruped_motions(sk, rng, dress=_fold_wings)
    amp = float(rng.uniform(0.9, 1.1))
    leg = float(sk.pos("leg_back_left_1")[1])
    # Fly: large wings beat slowly (:func:`~.gaits.wingbeat_loop`), legs folded back, neck stretched forward.
    wing_tip = sk.chains["wing_left"][-1]
    frames, beats = wingbeat_loop(2 * abs(float(sk.tips[wing_tip][0])))
    p = _Pose(sk, frames, amp)
    speed = _beat_wings(p, beats)
    for end, sign in (("front", -1.0), ("back", 1.0)):
        for side in ("left", "right"):
            p.add(f"leg_{end}_{side}_1", 0, sign * 0.9)
            p.add(f"leg_{end}_{side}_2", 0, -sign * 0.6)
    p.spread("neck", 0, 0.4)
    p.add("head", 0, -0.3)
    p.spread("tail", 1, 0.2, lag=0.5, cycles=1)
    p.add("hips", 0, 0.04 * p.wave(beats, 0.5))
    p.root[:, 1] = 1.2 * leg + 0.05 * leg * p.wave(beats, -0.25)
    p.root[:, 2] = speed * p.phase * p.frames / FPS
    out["fly"] = p.motion()
    return out
