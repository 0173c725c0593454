"""Automatic rigging: a joint tree and skinning weights for the first frame of a mesh sequence.

Stage 1 rigs the first frame once; topology and weights then stay fixed while the fitter solves
the poses. One interface, :func:`rig_mesh`, and one function per method:

- ``geometric`` (default, no learned weights): :func:`rig_geometric`, a level-set curve
  skeleton of the solid first-frame mesh and bone-heat weights;
- ``source``: :func:`source_rig`, the skin the file came with;
- ``unirig``: :func:`rig_unirig`, an installed UniRig checkout run as an external command;
- ``motion`` (beyond the paper): :func:`rig_motion`, rigid clusters of the whole training
  sequence (SSDR-style), joints at their rotation centres.

:func:`validate_rig` names what makes a rig unusable (success criterion i).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence
from .config import METHODS, RigConfig, assemble_rig, joint_names
from .source import join_roots, source_rig
from .validate import PROBLEMS, validate_rig

if TYPE_CHECKING:
    from .geometric import check_mesh, geometric_skeleton, rig_geometric
    from .motion import rig_motion
    from .unirig import find_unirig, parse_unirig, rig_unirig, unirig_normalization, write_static_glb

# The riggers pull in scipy's spatial, graph and clustering modules (about a second of start-up):
# they load on first use, so `rig --method source` and `fit` on a file's own rig start quickly.
_LAZY_NAMES = {
    "check_mesh": ".geometric",
    "geometric_skeleton": ".geometric",
    "rig_geometric": ".geometric",
    "rig_motion": ".motion",
    "find_unirig": ".unirig",
    "parse_unirig": ".unirig",
    "rig_unirig": ".unirig",
    "unirig_normalization": ".unirig",
    "write_static_glb": ".unirig",
}


def __getattr__(name: str):
    module = _LAZY_NAMES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(module, __name__), name)


def rig_mesh(
    vertices0: np.ndarray,
    faces: np.ndarray,
    method: str | None = None,
    sequence: MeshSequence | None = None,
    config: RigConfig = RigConfig(),
    file_rig: Rig | None = None,
) -> Rig:
    """Rig a mesh by ``method`` (default ``config.method``).

    Parameters
    ----------
    vertices0 : (N, 3) the first-frame (rest) mesh; faces : (F, 3)
    method : ``geometric``, ``source``, ``unirig`` or ``motion``
    sequence : the training sequence (required by ``motion``; its frame 0 must be ``vertices0``)
    config : :class:`RigConfig`
    file_rig : the file's own rig (``ReadResult.rig``; required by ``source``)

    Returns
    -------
    Rig whose rest vertices are ``vertices0`` (``source``: the file's bind-pose mesh)

    Raises
    ------
    InputError for bad input, a missing sequence or file rig, or a missing UniRig install.
    """
    method = config.method if method is None else method
    if method not in METHODS:
        raise InputError("rig", f"unknown rig method {method!r} (available: {', '.join(METHODS)})")
    if method == "source":
        rig = source_rig(file_rig)
        if rig.rest_vertices.shape[0] != np.asarray(vertices0).reshape(-1, 3).shape[0]:
            raise InputError(
                "rig", f"the file's rig has {rig.rest_vertices.shape[0]} vertices, the mesh {len(vertices0)}"
            )
        return rig
    if method == "motion":
        if sequence is None:
            raise InputError("rig", "the motion rigger needs the training sequence")
        v0 = np.asarray(vertices0, dtype=np.float64).reshape(-1, 3)
        if sequence.num_vertices != v0.shape[0]:
            raise InputError("rig", f"sequence has {sequence.num_vertices} vertices, the mesh {v0.shape[0]}")
        first = sequence.vertices[0].astype(np.float64)
        if not np.allclose(v0, first, rtol=0.0, atol=1e-5 * (np.ptp(first, axis=0).max() or 1.0)):
            raise InputError("rig", "the motion rig's rest mesh is the sequence's frame 0; vertices0 differs from it")
        from .motion import rig_motion

        return rig_motion(sequence, config)
    if method == "unirig":
        from .geometric import check_mesh
        from .unirig import rig_unirig

        v, f = check_mesh(vertices0, faces)
        return rig_unirig(v, f, config)
    from .geometric import rig_geometric

    return rig_geometric(vertices0, faces, config)


__all__ = [
    "METHODS",
    "PROBLEMS",
    "RigConfig",
    "assemble_rig",
    "check_mesh",
    "find_unirig",
    "geometric_skeleton",
    "join_roots",
    "joint_names",
    "parse_unirig",
    "rig_geometric",
    "rig_mesh",
    "rig_motion",
    "rig_unirig",
    "source_rig",
    "unirig_normalization",
    "validate_rig",
    "write_static_glb",
]
