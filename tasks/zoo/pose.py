"""Looping motions as angle curves: the pose builder, leg gait cycles and travelling body waves."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from ...models.transforms import axis_rotation
from .gaits import stance_swing
from .presets import FPS, TAU
from .skeleton import _Skeleton


class _Pose:
    """Angle curves of a looping motion: per joint pitch (X), yaw (Y), roll (Z), plus root motion.

    The local rotation is ``R_y(yaw) R_x(pitch) R_z(roll)``; with world-aligned rest frames, a
    positive pitch swings a downward bone backwards and a forward bone down, a positive yaw turns a
    forward bone to the creature's left (+X), a positive roll lifts a left-pointing bone.
    """

    def __init__(self, sk: _Skeleton, frames: int, amplitude: float = 1.0) -> None:
        self.sk = sk
        self.frames = frames
        self.phase = np.arange(frames) / frames  # loop phase in [0, 1)
        self.angles = np.zeros((frames, len(sk.names), 3))
        self.root = np.zeros((frames, 3))
        self.amplitude = amplitude

    def wave(self, cycles: float, shift: float = 0.0) -> np.ndarray:
        """(T,) sin(2 pi (cycles * phase + shift)): loops when ``cycles`` is an integer."""
        return np.sin(TAU * (cycles * self.phase + shift))

    def add(self, joint: str | int, axis: int, values: np.ndarray | float) -> None:
        if isinstance(joint, str):
            if joint not in self.sk.names:
                return  # optional feature (ears, jaw, ...) absent in this creature
            joint = self.sk.index(joint)
        self.angles[:, joint, axis] += self.amplitude * np.asarray(values, dtype=np.float64)

    def spread(
        self,
        chain: str,
        axis: int,
        total: np.ndarray | float,
        lag: float = 0.0,
        cycles: float = 1.0,
        taper: float = 0.0,
    ) -> None:
        """Bend a chain by ``total`` (or a wave of that amplitude with a phase lag along it).

        The angle is divided among the chain's joints so the chain's overall bend does not depend
        on how many joints subdivide it; ``lag`` (in cycles over the chain) makes a travelling wave,
        ``taper`` > 0 puts more of the bend towards the chain's end.
        """
        joints = self.sk.chains.get(chain, [])
        n = len(joints)
        for i, j in enumerate(joints):
            u = (i + 0.5) / max(n, 1)
            share = (1.0 + taper * (2 * u - 1)) / n
            if lag:
                self.add(j, axis, share * np.asarray(total) * self.wave(cycles, -lag * u))
            else:
                self.add(j, axis, share * np.asarray(total))

    def motion(self) -> SkeletonMotion:
        names = self.sk.names
        parents = np.array(self.sk.parents)
        positions = np.array(self.sk.positions)
        offsets = positions - np.where(parents[:, None] >= 0, positions[np.maximum(parents, 0)], 0.0)
        pitch, yaw, roll = (self.angles[..., a] for a in range(3))
        rotations = axis_rotation(yaw, 1) @ axis_rotation(pitch, 0) @ axis_rotation(roll, 2)
        translations = np.repeat(offsets[None], self.frames, axis=0)
        translations[:, 0] += self.root
        return SkeletonMotion(
            joint_names=list(names),
            parents=parents,
            offsets=offsets,
            local_rotations=rotations,
            local_translations=translations,
            fps=FPS,
        )


def _bump(phase: np.ndarray, centre: float, width: float) -> np.ndarray:
    """Periodic Gaussian bump over the loop phase (T,): 1 at ``centre``, ~0 beyond 2 widths."""
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return np.exp(-((d / width) ** 2))


def _leg_cycle(
    p: _Pose,
    chain: str,
    shift: float,
    swing: float,
    lift: float,
    style: str,
    cycles: float = 1.0,
    duty: float = 0.5,
) -> None:
    """One animal leg's gait: hip swing, and joint flexion while the foot travels forward.

    The hip sweeps the foot back at constant speed for the ``duty`` fraction of each of the loop's
    ``cycles`` strides (the stance, :func:`~.gaits.stance_swing`) and brings it forward in the rest;
    ``swing`` (radians, not scaled by the pose's amplitude jitter, so a speed derived from it stays
    exact) is the hip's amplitude. ``style`` picks the flexion pattern of the 4-joint leg during
    the swing: ``hind`` (stifle back, hock forward), ``fore`` (elbow forward, wrist folds back),
    ``bird`` (knee forward, ankle back).
    """
    joints = p.sk.chains.get(chain, [])
    if len(joints) < 3:
        return
    position, up = stance_swing(cycles * p.phase + shift, duty)
    p.add(joints[0], 0, -swing * position / p.amplitude)  # the foot is forward at touch-down
    pattern = {"hind": (1.0, -1.1, 0.5), "fore": (-0.5, 1.6, -0.3), "bird": (-0.6, 1.2, 0.7)}[style]
    for j, k in zip(joints[1:], pattern):
        p.add(j, 0, k * lift * up**1.5)


def _human_leg(p: _Pose, side: str, shift: float, run: bool, cycles: int = 1) -> np.ndarray:
    """Sagittal joint angles of a human gait cycle (heel strike at phase 0), after gait-lab curves.

    Hip: flexed at heel strike, extended at toe-off; knee: a small loading bump, then the large
    swing flexion (~60 degrees walking, ~100 running); ankle: dorsiflexion in stance, push-off
    plantarflexion, toes up in swing; ``cycles`` strides per loop. Returns the hip flexion curve (T,) for the arm swing.
    """
    q = (cycles * p.phase + shift) % 1.0
    if run:
        hip = 0.12 + 0.55 * np.cos(TAU * (q - 0.03))
        knee = 0.45 * _bump(q, 0.18, 0.09) + 1.75 * _bump(q, 0.68, 0.14)
        ankle = 0.25 * _bump(q, 0.25, 0.1) - 0.45 * _bump(q, 0.48, 0.07) + 0.1 * _bump(q, 0.8, 0.1)
    else:
        hip = 0.05 + 0.38 * np.cos(TAU * (q - 0.02))
        knee = 0.22 * _bump(q, 0.14, 0.07) + 1.05 * _bump(q, 0.72, 0.11)
        ankle = 0.15 * _bump(q, 0.42, 0.1) - 0.35 * _bump(q, 0.62, 0.05) + 0.12 * _bump(q, 0.82, 0.08)
    p.add(f"leg_{side}_1", 0, -hip)  # flexion swings the thigh forward
    p.add(f"leg_{side}_2", 0, knee)  # the shin folds back
    p.add(f"leg_{side}_3", 0, -ankle)  # dorsiflexion lifts the toes (a forward bone pitches up)
    p.add(f"leg_{side}_4", 0, -0.5 * _bump(q, 0.56, 0.06))  # toes bend at push-off
    return hip


def _body_wave(
    p: _Pose,
    sk: _Skeleton,
    heading: Callable[[np.ndarray], np.ndarray],
    joints: Sequence[int],
    arclength: dict[int, float],
) -> None:
    """Set yaw so each bone follows ``heading(u)`` (T, len(u)) at its arclength ``u`` from the head.

    World yaw of a bone = heading at its middle; local yaw = own world yaw minus the parent's.
    """
    u = np.array([arclength[j] for j in joints])
    world = heading(u)  # (T, n)
    column = {j: i for i, j in enumerate(joints)}
    for i, j in enumerate(joints):
        parent = sk.parents[j]
        p.add(j, 1, (world[:, i] - (world[:, column[parent]] if parent in column else 0.0)) / p.amplitude)


def _chain_arclength(sk: _Skeleton, head_first: Sequence[int]) -> dict[int, float]:
    """Arclength from the head of each bone's middle, for joints listed head to tail."""
    pts = np.array([sk.pos(j) for j in head_first])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return {j: float(c) for j, c in zip(head_first, cum)}
