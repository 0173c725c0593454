"""Species and the zoo's constants: body-plan kinds, presets with their proportions, joint ranges."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

KINDS = (
    "quadruped",
    "biped",
    "bird",
    "fish",
    "snake",
    "hexapod",
    "long_necked",
    "tailed_biped",
    "winged_quadruped",
    "long_tailed",
)
FPS = 30.0
MIN_JOINTS, MAX_JOINTS = 10, 96
DEFAULT_VERTICES = 4000
TAU = 2.0 * math.pi
# Each proportion (leg, neck, tail, head length, girth, ...) is the preset's times 1 +- this, per seed.
JITTER = 0.15


@dataclass(frozen=True)
class Preset:
    """A species: proportions and defaults of one creature kind.

    Attributes
    ----------
    name : display name
    kind : builder used
    scale : overall size in metres (the kind's reference size is 1)
    joints : default joint count
    shape : proportion multipliers read by the kind's builder (missing keys mean 1)
    """

    name: str
    kind: str
    scale: float
    joints: int
    shape: dict[str, float] = field(default_factory=dict)

    def get(self, key: str) -> float:
        """The proportion multiplier ``key`` (1 when the preset leaves it out)."""
        return float(self.shape.get(key, 1.0))


PRESETS: dict[str, tuple[Preset, ...]] = {
    "quadruped": (
        Preset("Dog", "quadruped", 1.0, 34),
        Preset(
            "Horse",
            "quadruped",
            2.1,
            44,
            {"legs": 1.35, "neck": 1.7, "head": 1.15, "tail": 0.9, "girth": 0.95, "ears": 0.8},
        ),
        Preset(
            "Cat",
            "quadruped",
            0.55,
            40,
            {"legs": 0.85, "neck": 0.7, "head": 0.8, "tail": 1.5, "girth": 0.85, "ears": 1.3},
        ),
        Preset(
            "Bear",
            "quadruped",
            1.9,
            30,
            {"legs": 0.8, "neck": 0.7, "head": 1.05, "tail": 0.2, "girth": 1.5, "ears": 0.7},
        ),
    ),
    "biped": (
        Preset("Human", "biped", 1.0, 28),
        Preset("Ogre", "biped", 1.35, 26, {"legs": 0.8, "arms": 1.15, "girth": 1.6, "head": 0.9}),
        Preset("Goblin", "biped", 0.6, 54, {"legs": 0.85, "arms": 1.2, "girth": 0.9, "head": 1.5}),
    ),
    "bird": (
        Preset("Crow", "bird", 1.0, 28),
        Preset("Eagle", "bird", 1.9, 32, {"wings": 1.35, "neck": 0.8, "tail": 1.1, "legs": 0.9}),
        Preset("Flamingo", "bird", 2.4, 40, {"wings": 0.9, "neck": 3.0, "legs": 2.6, "tail": 0.6, "girth": 0.9}),
    ),
    "fish": (
        Preset("Trout", "fish", 1.0, 20),
        Preset("Shark", "fish", 4.0, 30, {"height": 0.9, "width": 1.2, "fins": 1.5, "tail": 1.1}),
        Preset("Goldfish", "fish", 0.25, 16, {"height": 1.6, "width": 1.3, "fins": 1.6, "tail": 0.8}),
    ),
    "snake": (
        Preset("Python", "snake", 1.0, 40),
        Preset("Cobra", "snake", 0.8, 60, {"girth": 0.7, "head": 1.2}),
        Preset("Viper", "snake", 0.5, 24, {"girth": 1.2, "head": 1.3}),
    ),
}

# Joint-count ranges per kind (fixed joints plus the minimum chain lengths, up to the global cap).
PRESETS.update(
    {
        "hexapod": (
            Preset("Beetle", "hexapod", 1.0, 36),
            Preset("Ant", "hexapod", 0.7, 40, {"legs": 1.35, "girth": 0.7, "abdomen": 1.2, "antennae": 1.4}),
            Preset("Cricket", "hexapod", 0.8, 38, {"legs": 1.2, "hind": 1.8, "girth": 0.8, "antennae": 2.0}),
        ),
        "long_necked": (
            Preset(
                "Giraffe", "quadruped", 2.6, 46, {"legs": 1.6, "neck": 3.4, "head": 1.0, "tail": 0.9, "neck_joints": 4}
            ),
            Preset(
                "Llama", "quadruped", 1.5, 40, {"legs": 1.25, "neck": 2.3, "head": 0.9, "tail": 0.4, "neck_joints": 3}
            ),
            Preset(
                "Sauropod",
                "quadruped",
                5.0,
                64,
                {"legs": 1.1, "neck": 3.8, "head": 0.6, "tail": 3.0, "girth": 1.4, "ears": 0.0, "neck_joints": 4},
            ),
        ),
        "tailed_biped": (
            Preset("Raptor", "tailed_biped", 1.0, 44),
            Preset("Tyrannosaur", "tailed_biped", 3.2, 48, {"arms": 0.45, "head": 1.6, "girth": 1.3, "tail": 1.1}),
            Preset("Kangaroo", "tailed_biped", 0.9, 40, {"upright": 1.0, "legs": 1.2, "arms": 0.9, "neck": 0.6}),
        ),
        "winged_quadruped": (
            Preset("Dragon", "winged_quadruped", 2.4, 56, {"tail": 2.0, "neck": 1.6, "wings": 1.2, "tail_joints": 2}),
            Preset("Griffin", "winged_quadruped", 1.6, 46, {"legs": 0.9, "neck": 0.9, "wings": 1.0, "ears": 0.6}),
            Preset("Pegasus", "winged_quadruped", 2.1, 50, {"legs": 1.35, "neck": 1.7, "head": 1.15, "wings": 0.9}),
        ),
        "long_tailed": (
            Preset("Leopard", "quadruped", 1.0, 42, {"legs": 0.8, "tail": 2.1, "girth": 0.9, "tail_joints": 2.5}),
            Preset(
                "Monkey", "quadruped", 0.5, 40, {"legs": 0.9, "neck": 0.6, "tail": 2.6, "ears": 1.2, "tail_joints": 3}
            ),
            Preset(
                "Lizard",
                "quadruped",
                0.6,
                44,
                {"legs": 0.45, "neck": 0.6, "tail": 2.4, "girth": 0.8, "ears": 0.0, "tail_joints": 3},
            ),
        ),
    }
)

# Joint-count ranges per kind (fixed joints plus the minimum chain lengths, up to the global cap).
JOINT_RANGE = {
    "quadruped": (23, 96),
    "biped": (22, 96),
    "bird": (22, 96),
    "fish": (10, 96),
    "snake": (10, 96),
    "hexapod": (35, 96),
    "long_necked": (23, 96),
    "tailed_biped": (30, 96),
    "winged_quadruped": (31, 96),
    "long_tailed": (23, 96),
}
