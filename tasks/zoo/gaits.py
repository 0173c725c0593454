"""Gait-consistent speeds: how far and how fast a creature's root travels for its gait and its body.

Legged gaits follow dynamic similarity (Alexander 1976, 1989): animals of any size use a gait at about
the same Froude number ``Fr = v^2 / (g L)`` (``L`` the hip height), with a stride length of
``2.3 L Fr^0.3``. So a gait's speed is ``sqrt(Fr g L)``, its cadence speed / stride, and the leg's
swing angle follows from the stance: the foot stays planted while the hip passes over it, so the
foot's travel relative to the hip during stance, ``2 L sin(swing)``, is duty factor x stride.
Flapping and swimming follow the Strouhal number ``St = f A / U`` (about 0.2 to 0.4 for flying and
swimming animals, Taylor et al. 2003): the speed is the beat frequency times the peak-to-peak tip
excursion over St.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from .presets import FPS

GRAVITY = 9.81
MIN_LOOP_FRAMES = 24  # a loop holds whole strides and at least this many frames
STROUHAL = 0.3


@dataclass(frozen=True)
class Gait:
    """A legged gait: its Froude number and the fraction of a stride each foot is on the ground."""

    froude: float
    duty: float


GAITS = {
    "walk": Gait(0.25, 0.65),
    "run": Gait(1.2, 0.45),  # a quadruped's trot, a biped's run
    "gallop": Gait(3.0, 0.35),
}


@dataclass(frozen=True)
class Stride:
    """One gait of one body.

    Attributes
    ----------
    speed : root speed in metres per second (exactly ``cycles`` strides per loop)
    length : stride length in metres
    frames : loop length in frames (whole strides, at least :data:`MIN_LOOP_FRAMES`)
    cycles : strides per loop
    swing : hip swing amplitude in radians that keeps the stance foot planted
    duty : the gait's duty factor
    """

    speed: float
    length: float
    frames: int
    cycles: int
    swing: float
    duty: float


def legged_stride(leg_length: float, gait: str, max_swing: float = 0.7, fps: float = FPS) -> Stride:
    """The stride of ``gait`` (a key of :data:`GAITS`) for a leg ``leg_length`` metres long (hip height).

    The loop holds the fewest whole strides that make it at least 24 frames; the speed is what those
    strides cover over the loop, so a clip continued loop after loop travels at exactly this speed.
    The swing is capped at ``max_swing`` (a gallop's flight phase covers the rest of its stride).
    """
    g = GAITS[gait]
    speed = math.sqrt(g.froude * GRAVITY * leg_length)
    length = 2.3 * leg_length * g.froude**0.3
    period = length / speed * fps  # frames per stride
    cycles = max(1, math.ceil(MIN_LOOP_FRAMES / period))
    frames = max(MIN_LOOP_FRAMES, round(cycles * period))
    swing = math.asin(min(g.duty * length / (2.0 * leg_length), math.sin(max_swing)))
    return Stride(cycles * length / (frames / fps), length, frames, cycles, swing, g.duty)


def strouhal_speed(motion: SkeletonMotion, tip: tuple[int, np.ndarray], axis: int, beats: float) -> float:
    """Forward speed (m/s) of a flapping or swimming loop: beat frequency x tip excursion / St.

    Parameters
    ----------
    motion : the loop in place (its root's travel does not change the excursion)
    tip : (joint index, (3,) local offset of the tip from that joint): a wing tip, a tail fin's end
    axis : the excursion's world axis (1: a wing's up-down beat, 0: a tail's side-to-side sweep)
    beats : beats per loop
    """
    joint, offset = tip
    world = motion.world_transforms()[:, joint]
    points = world[:, :3, :3] @ np.asarray(offset, dtype=np.float64) + world[:, :3, 3]
    amplitude = float(np.ptp(points[:, axis]))
    frequency = beats * motion.fps / motion.frames
    return frequency * amplitude / STROUHAL


def wingbeat_loop(span: float, fps: float = FPS) -> tuple[int, int]:
    """(loop frames, beats per loop) of a flapping flight for a wingspan of ``span`` metres.

    Bigger wings beat slower: about ``2.6 / sqrt(span)`` beats a second (a crow's 0.8 m, about 3 Hz;
    an eagle's 2 m, under 2 Hz), the fewest whole beats making a loop of at least 24 frames.
    """
    frequency = 2.6 / math.sqrt(max(span, 1e-3))
    beats = max(1, math.ceil(MIN_LOOP_FRAMES * frequency / fps))
    return max(MIN_LOOP_FRAMES, round(beats * fps / frequency)), beats


def stance_swing(phase: np.ndarray, duty: float) -> tuple[np.ndarray, np.ndarray]:
    """A foot's fore-aft position and lift over a stride.

    Parameters
    ----------
    phase : (T,) stride phase (any real; taken modulo 1), 0 at touch-down
    duty : fraction of the stride on the ground

    Returns
    -------
    position : (T,) 1 at touch-down falling linearly to -1 at lift-off (the planted foot moves back
        at constant speed relative to the hip), then a smooth (C1 Hermite) return forward
    lift : (T,) 0 in stance, a half-sine bump in the swing
    """
    q = np.mod(phase, 1.0)
    stance = q < duty
    u = np.clip((q - duty) / (1.0 - duty), 0.0, 1.0)
    slope = -2.0 * (1.0 - duty) / duty  # the stance slope, in swing-phase units: C1 at both ends
    back = -(2 * u**3 - 3 * u**2 + 1) + slope * (u**3 - 2 * u**2 + u) + (-2 * u**3 + 3 * u**2) + slope * (u**3 - u**2)
    position = np.where(stance, 1.0 - 2.0 * q / duty, back)
    lift = np.where(stance, 0.0, np.sin(math.pi * u))
    return position, lift
