"""Creatures and zoos: a body plan's builder and motions put together into a skinned, animated rig."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.zoo import truebones_prompt
from ...models.transforms import compose_trs
from .biped import _biped_motions, _build_biped
from .bird import _bird_motions, _build_bird
from .fish import _build_fish, _fish_motions
from .hexapod import _build_hexapod, _hexapod_motions
from .locomotion import lengthen
from .mesh import _build_mesh
from .presets import DEFAULT_VERTICES, JOINT_RANGE, KINDS, PRESETS, Preset
from .quadruped import _build_quadruped, _quadruped_motions
from .skeleton import _Part, _Skeleton
from .snake import _build_snake, _snake_motions
from .tailed_biped import _build_tailed_biped, _tailed_biped_motions
from .winged import _build_winged_quadruped, _winged_quadruped_motions


@dataclass
class Creature:
    """One zoo creature.

    Attributes
    ----------
    kind : one of :data:`KINDS`
    name : display name, unique within a zoo (``Dog``, ``Crow_2``); file names use it
    category : object class for prompts (``dog``, ``crow``)
    rig : skeleton, bind pose, rest mesh ``(N, 3)`` and weights ``(N, 4)`` (``method="zoo"``)
    faces : (F, 3) int32 triangles of the rest mesh
    motions : action name -> looping :class:`SkeletonMotion` on the rig's joints, 30 fps
    end_sites : leaf joint name -> (3,) local offset of the bone's tip (BVH End Site)
    """

    kind: str
    name: str
    category: str
    rig: Rig
    faces: np.ndarray
    motions: dict[str, SkeletonMotion]
    end_sites: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_joints(self) -> int:
        """J, the rig's joint count."""
        return self.rig.num_joints

    @property
    def num_vertices(self) -> int:
        """N, the rest mesh's vertex count."""
        return int(self.rig.rest_vertices.shape[0])

    def prompt(self, action: str) -> str:
        """The Truebones-style prompt of this creature performing ``action``."""
        return truebones_prompt(self.category, action)


_BUILDERS: dict[str, Callable[[Preset, int, np.random.Generator], tuple[_Skeleton, list[_Part]]]] = {
    "quadruped": _build_quadruped,
    "biped": _build_biped,
    "bird": _build_bird,
    "fish": _build_fish,
    "snake": _build_snake,
    "hexapod": _build_hexapod,
    "long_necked": _build_quadruped,
    "tailed_biped": _build_tailed_biped,
    "winged_quadruped": _build_winged_quadruped,
    "long_tailed": _build_quadruped,
}


_MOTIONS: dict[str, Callable[[_Skeleton, np.random.Generator], dict[str, SkeletonMotion]]] = {
    "quadruped": _quadruped_motions,
    "biped": _biped_motions,
    "bird": _bird_motions,
    "fish": _fish_motions,
    "snake": _snake_motions,
    "hexapod": _hexapod_motions,
    "long_necked": _quadruped_motions,
    "tailed_biped": _tailed_biped_motions,
    "winged_quadruped": _winged_quadruped_motions,
    "long_tailed": _quadruped_motions,
}


def _preset(kind: str, variant: int | str) -> Preset:
    if kind not in PRESETS:
        raise ValueError(f"unknown creature kind {kind!r}; expected one of {KINDS}")
    presets = PRESETS[kind]
    if isinstance(variant, str):
        for preset in presets:
            if preset.name.lower() == variant.lower():
                return preset
        raise ValueError(f"unknown {kind} variant {variant!r}; expected one of {[p.name for p in presets]}")
    return presets[variant % len(presets)]


def make_creature(
    kind: str,
    seed: int = 0,
    vertices: int | None = None,
    joints: int | None = None,
    variant: int | str = 0,
    name: str | None = None,
    seconds: float | None = None,
) -> Creature:
    """Build one creature.

    Parameters
    ----------
    kind : one of :data:`KINDS` (a body plan)
    seed : jitters proportions and motion amplitudes (same seed, same creature, same bytes)
    vertices : mesh vertex budget (default 4000); the result is within a few percent above a few
        hundred (small budgets hit each part's minimum resolution)
    joints : joint count, clamped to the kind's range (:data:`JOINT_RANGE`, within 10..96); the
        extra joints subdivide spine, neck and tail and add ears, jaw, fingers, fins
    variant : preset index or name (``Dog``, ``Horse``, ...) giving proportions and defaults
    name : display name (default: the preset's)
    seconds : continue every clip to about this long (:func:`lengthen`: the root travels on, with
        turns and speed changes); None keeps the single loops

    Returns
    -------
    :class:`Creature` with ``rig.method == "zoo"``.
    """
    preset = _preset(kind, variant)
    lo, hi = JOINT_RANGE[kind]
    n_joints = int(np.clip(preset.joints if joints is None else joints, lo, hi))
    n_vertices = int(DEFAULT_VERTICES if vertices is None else vertices)
    if n_vertices < 1:
        raise ValueError(f"vertices must be positive, got {vertices}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind), sum(map(ord, preset.name))])
    sk, parts = _BUILDERS[kind](preset, n_joints, rng)
    sk.reorder_depth_first(parts)
    if len(sk.names) != n_joints:  # pragma: no cover - builder bookkeeping error
        raise AssertionError(f"{preset.name}: built {len(sk.names)} joints, expected {n_joints}")
    size = preset.scale
    rest, faces, w_idx, w = _build_mesh(parts, n_vertices, size)
    positions = np.array(sk.positions)
    bind = compose_trs(positions, np.broadcast_to(np.eye(3), (len(positions), 3, 3)))
    rig = Rig(
        joint_names=list(sk.names),
        parents=np.array(sk.parents),
        bind_matrices=bind,
        rest_vertices=rest.astype(np.float32),
        weight_indices=w_idx,
        weights=w,
        method="zoo",
        extra={"kind": kind, "variant": preset.name, "seed": str(int(seed))},
    )
    motions = _MOTIONS[kind](sk, np.random.default_rng([int(seed), KINDS.index(kind), 7]))
    if seconds is not None:
        motions = lengthen(motions, seconds, np.random.default_rng([int(seed), KINDS.index(kind), 11]))
    end_sites = {
        sk.names[j]: tip - sk.positions[j]
        for j, tip in sorted(sk.tips.items())
        if not np.any(np.array(sk.parents) == j)
    }
    return Creature(
        kind=kind,
        name=name or preset.name,
        category=preset.name.lower(),
        rig=rig,
        faces=faces.astype(np.int32),
        motions=motions,
        end_sites=end_sites,
    )


def make_zoo(
    seed: int = 0, count: int = 5, vertices: int | None = None, seconds: float | None = None
) -> list[Creature]:
    """``count`` creatures cycling through :data:`KINDS` and their presets, with jittered sizes
    (``seconds``: clips continued to about that long, see :func:`make_creature`).

    The i-th creature is kind ``KINDS[i % len(KINDS)]``, preset ``i // len(KINDS)`` of that kind, joint count the
    preset's default plus a seeded offset; names repeat with a suffix after every preset was used.
    """
    rng = np.random.default_rng([int(seed), 1234])
    creatures: list[Creature] = []
    seen: dict[str, int] = {}
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        preset = _preset(kind, i // len(KINDS))
        lo, hi = JOINT_RANGE[kind]
        joints = int(np.clip(preset.joints + rng.integers(-3, 4), lo, hi))
        seen[preset.name] = seen.get(preset.name, 0) + 1
        name = preset.name if seen[preset.name] == 1 else f"{preset.name}_{seen[preset.name]}"
        creatures.append(
            make_creature(
                kind,
                seed=int(seed) * 1000 + i,
                vertices=vertices,
                joints=joints,
                variant=preset.name,
                name=name,
                seconds=seconds,
            )
        )
    return creatures
