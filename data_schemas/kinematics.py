"""The forward kinematics the records themselves need (``SkeletonMotion.world_transforms``).

Schemas sit below ``models/``: these two helpers live here and ``models/transforms.py`` is where the
rest of the transform maths is (it should re-export these two rather than define its own).
"""

from __future__ import annotations

import numpy as np


def compose_trs(translation: np.ndarray, rotation: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """(..., 3) translation, (..., 3, 3) rotation, optional (..., 3) scale -> (..., 4, 4) T R S."""
    rotation = np.asarray(rotation, dtype=np.float64)
    shape = np.broadcast_shapes(np.shape(translation)[:-1], rotation.shape[:-2])
    out = np.zeros(shape + (4, 4))
    linear = rotation if scale is None else rotation * np.asarray(scale, dtype=np.float64)[..., None, :]
    out[..., :3, :3] = linear
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1
    return out


def chain_world_transforms(local: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Forward kinematics: (..., J, 4, 4) local transforms and (J,) parents -> world transforms.

    ``parents`` must list every parent before its children (any joint order that a depth-first or
    breadth-first walk of the tree gives).
    """
    world = np.empty_like(local)
    for j, p in enumerate(np.asarray(parents)):
        world[..., j, :, :] = local[..., j, :, :] if p < 0 else world[..., p, :, :] @ local[..., j, :, :]
    return world
