"""The procedural zoo: articulated creatures with rest meshes, skins and looping motions.

Built-in demo and test data, deterministic by seed. Every creature has

- a joint tree with named joints (``root`` at the ground origin carries the locomotion, ``hips``
  the body; then ``spine_1..``, ``neck_1..``, ``head``, ``tail_1..``, ``leg_front_left_1..4`` and so
  on), listed depth-first so a BVH file lists the joints in the same order as the rig;
- a bind pose whose joint frames are world-aligned (identity rotations, like a BVH rest pose), so
  the rest local transforms are pure offsets;
- one rest mesh made of swept tubes with rounded caps (torso, limbs, neck, head, tail, fins, wings)
  concatenated into one triangle mesh; its vertex count follows a budget (a few hundred to 50k+);
- smooth skinning weights from the distance to the bone segments of the tube's own chain (inverse
  sixth power, top 4, normalised), so vertices near a joint blend the two bones that meet there;
- named motions made of sinusoids of joint angles (gait phases per leg, travelling body waves,
  wing beats) with root translation, looping over ``frames`` at 30 fps.

Axes: +Y up, the creature faces +Z, its left side is +X (glTF's conventions). Units: metres.
A chain's motion is defined per chain (an angle spread over its joints), so a creature built with
more joints (a finer subdivision of its spine, neck or tail) moves the same way.

Modules: ``presets`` (kinds, species, constants), ``skeleton`` (joint trees, parts, curves), ``mesh``
(sweeps and skinning), ``pose`` (angle curves, gait cycles, body waves), one module per body plan
(``quadruped`` also for the long-necked and long-tailed kinds, ``biped``, ``bird``, ``fish``, ``snake``,
``hexapod``, ``tailed_biped``, ``winged``: skeleton builder and motions), ``gaits`` (gait-consistent
speeds: Froude-number strides for legs, Strouhal numbers for wings and tails),
``locomotion`` (clips continued with travel, turns, speed changes), ``creature`` (``make_creature``,
``make_zoo``) and ``writer`` (``write_zoo``); the manifest records and the prompt template live in
``data_schemas.zoo``.
"""

from ...data_schemas.zoo import MANIFEST_NAME, ZOO_FORMAT_VERSION, ZooAction, ZooCreature, ZooManifest, truebones_prompt
from .creature import Creature, make_creature, make_zoo
from .locomotion import LOCOMOTION, lengthen, transition_clip, travelling_clip
from .mesh import skin_weights
from .presets import DEFAULT_VERTICES, FPS, JOINT_RANGE, KINDS, MAX_JOINTS, MIN_JOINTS, PRESETS, Preset
from .writer import write_zoo

__all__ = [
    "DEFAULT_VERTICES",
    "FPS",
    "JOINT_RANGE",
    "KINDS",
    "LOCOMOTION",
    "MANIFEST_NAME",
    "MAX_JOINTS",
    "MIN_JOINTS",
    "PRESETS",
    "ZOO_FORMAT_VERSION",
    "Creature",
    "Preset",
    "ZooAction",
    "ZooCreature",
    "ZooManifest",
    "lengthen",
    "make_creature",
    "make_zoo",
    "skin_weights",
    "transition_clip",
    "travelling_clip",
    "truebones_prompt",
    "write_zoo",
]
