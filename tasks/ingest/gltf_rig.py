"""The file's rig from a glTF scene: every skin merged, unskinned meshes as rigid parts, rigid motion.

Kept apart from the evaluation in :mod:`.gltf`, which calls :func:`file_rig` after skinning.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...models.transforms import compose_trs, nearest_rotation
from .gltf_document import GltfDocument, get_str

if TYPE_CHECKING:
    from .gltf import _Primitive, _SceneEvaluation

STATIC_JOINT = "__static__"


def _mesh_placement(prim: _Primitive, joint_nodes: list[int], ibm: np.ndarray, rest_world: np.ndarray) -> np.ndarray:
    """The (4, 4) placement ``M`` of a skinned primitive's rest vertices.

    The identity (the spec's mesh space) or the mesh node's rest world transform (three.js's bind
    matrix), whichever gives the joints' bind matrices ``M IBM^-1`` the scale of the joints' world
    transforms in the rest pose (weighted by how much the primitive uses each joint): then folding
    each joint's scale into its bind leaves it rigid, as the fitter assumes.
    """
    usage = np.bincount(prim.joints.ravel(), prim.weights.ravel(), minlength=len(joint_nodes))
    world_scale = np.linalg.norm(rest_world[joint_nodes][:, :3, :3], axis=1)  # (J, 3) column lengths
    best, best_error = np.eye(4), np.inf
    for m in (np.eye(4), rest_world[prim.node]):
        bind_scale = np.linalg.norm((m @ np.linalg.inv(ibm))[:, :3, :3], axis=1)
        if abs(np.linalg.det(m[:3, :3])) < 1e-12 or not (bind_scale > 0).all() or not (world_scale > 0).all():
            continue
        error = float(usage @ np.abs(np.log(bind_scale / world_scale)).mean(axis=1))
        if error < best_error - 1e-9:
            best, best_error = m, error
    return best


def _constant(m: np.ndarray) -> bool:
    """Whether (T, 4, 4) transforms are the same in every frame (to float32 precision of the file)."""
    scale = max(1.0, float(np.abs(m[0, :3, 3]).max()))
    return bool(np.allclose(m, m[:1], rtol=1e-6, atol=1e-6 * scale))


def file_rig(
    doc: GltfDocument,
    scene: _SceneEvaluation,
    prims: list[_Primitive],
    skins: dict,
    fps: float,
    rest_world: np.ndarray,
) -> tuple[Rig | None, SkeletonMotion | None]:
    """Every skin of the file merged into one :class:`Rig`, with the unskinned meshes as rigid parts.

    Parameters
    ----------
    scene : the evaluated scene; prims : its primitives; skins : skin index -> (joint nodes, (J, 4, 4)
        inverse bind matrices, (T, J, 4, 4) joint matrices); fps : the sampling rate

    Returns
    -------
    (Rig, SkeletonMotion) over every vertex of the sequence, or (None, None) when a joint lies outside
    the default scene

    A skinned primitive's rest vertices are ``M p``, ``M`` its placement (:func:`_mesh_placement`,
    from ``rest_world``, (n_nodes, 4, 4) world transforms of the scene without animation), and each
    joint's bind matrix is ``M IBM^-1``: ``B^-1 M p = IBM p``, so the rig's LBS is exactly the
    file's whatever ``M`` is, while the rest mesh and the binds sit where the file's rest pose puts
    them (a mesh node scaled by 100 over 0.01 inverse binds gives rigid binds in world units).
    Joints are keyed by node; a node bound differently by two skins or meshes becomes one joint per
    bind.

    An unskinned mesh gets weight 1 on the nearest joint above it when it moves rigidly with that
    joint, else on the shared identity ``__static__`` joint when it never moves, else on a joint of
    its own. A joint's constant scale is folded into its bind matrix, so the rig's LBS with the
    (rigid) motion reproduces the sequence.
    """
    bind_of: dict[tuple[int, int], np.ndarray] = {}  # (node, variant) -> joint-to-world at bind
    slot_keys: dict[tuple[int, int], list[tuple[int, int]]] = {}  # (skin, mesh node) -> joint key per slot
    placement: dict[tuple[int, int], np.ndarray] = {}  # (skin, mesh node) -> M
    for prim in prims:
        if prim.skin is None or (prim.skin, prim.node) in slot_keys:
            continue
        joint_nodes, ibm, _ = skins[prim.skin]
        placement[prim.skin, prim.node] = _mesh_placement(prim, joint_nodes, ibm, rest_world)
        binds = placement[prim.skin, prim.node] @ np.linalg.inv(ibm)
        keys = []
        for node, bind in zip(joint_nodes, binds):
            variant = 0
            scale = max(1.0, float(np.abs(bind[:3, 3]).max()))
            while (node, variant) in bind_of and not np.allclose(bind_of[node, variant], bind, atol=1e-6 * scale):
                variant += 1
            bind_of.setdefault((node, variant), bind)
            keys.append((node, variant))
        slot_keys[prim.skin, prim.node] = keys
    rank = {node: i for i, node in enumerate(scene.order)}
    if any(node not in rank for node, _ in bind_of):
        return None, None  # a joint outside the default scene: no tree to put it in
    joint_nodes_set = {node for node, _ in bind_of}
    world = scene.world
    n_frames = world.shape[0]

    def joint_above(node: int) -> int:
        while node >= 0 and node not in joint_nodes_set:
            node = scene.parent[node]
        return node

    rest, idx_rows, w_rows = [], [], []
    static = (-1, 0)
    width = max((p.joints.shape[1] for p in prims if p.skin is not None), default=1)
    for prim in prims:
        n = prim.positions.shape[1]
        if prim.skin is not None:
            keys = slot_keys[prim.skin, prim.node]
            idx_rows.append(np.array(keys, dtype=np.int64)[prim.joints])  # (n, K, 2)
            w_rows.append(prim.weights)
            m = placement[prim.skin, prim.node]
            rest.append(prim.positions[0] @ m[:3, :3].T + m[:3, 3])
            continue
        above = joint_above(prim.node)
        node_world = world[:, prim.node]
        if above >= 0 and _constant(rel := np.linalg.solve(world[:, above], node_world)):
            key, bind = (above, 0), bind_of[above, 0] @ rel[0]
        elif _constant(node_world):
            key, bind = static, node_world[0]
            bind_of.setdefault(static, np.eye(4))
        else:
            key = (prim.node, 0)
            bind = bind_of[above, 0] @ rel[0] if above >= 0 else node_world[0]
            bind_of.setdefault(key, bind)
            joint_nodes_set.add(prim.node)
        homo = np.concatenate([prim.positions[0], np.ones((n, 1))], axis=1)
        rest.append(homo @ bind[:3].T)
        idx_rows.append(np.broadcast_to(np.array(key, dtype=np.int64), (n, 1, 2)))
        w_rows.append(np.ones((n, 1)))

    keys = sorted(bind_of, key=lambda k: (rank.get(k[0], len(rank)), k[1]))  # parents first; static last
    index = {k: i for i, k in enumerate(keys)}
    parents = []
    for node, _ in keys:
        p = scene.parent.get(node, -1) if node >= 0 else -1
        while p >= 0 and (p, 0) not in index:
            p = scene.parent[p]
        parents.append(index[p, 0] if p >= 0 else -1)
    nodes = doc.items("nodes")
    names = []
    for node, variant in keys:
        base = STATIC_JOINT if node < 0 else get_str(doc, nodes[node], "name", f"nodes[{node}]", "") or f"node_{node}"
        names.append(base if variant == 0 else f"{base}#{variant}")
    # one lookup table over the keys: (node, variant) -> joint index, vectorised over every influence
    lut_nodes = np.array([k[0] for k in keys]) + 1
    lut = np.full((lut_nodes.max() + 1, 1 + max(k[1] for k in keys)), -1, dtype=np.int64)
    lut[lut_nodes, [k[1] for k in keys]] = np.arange(len(keys))
    n_total = sum(len(r) for r in rest)
    weight_indices = np.zeros((n_total, width), dtype=np.int64)
    weights = np.zeros((n_total, width))
    row = 0
    for key_rows, w in zip(idx_rows, w_rows):
        n, k = w.shape
        weight_indices[row : row + n, :k] = lut[key_rows[..., 0] + 1, key_rows[..., 1]]
        weights[row : row + n, :k] = w
        row += n
    world_full = np.stack(
        [np.broadcast_to(np.eye(4), (n_frames, 4, 4)) if node < 0 else world[:, node] for node, _ in keys], axis=1
    )
    rigid = compose_trs(world_full[..., :3, 3], nearest_rotation(world_full[..., :3, :3]))
    residual = np.linalg.solve(rigid, world_full)  # per-joint scale (and shear) left after the rotation
    spread = np.abs(residual - residual[:1]).max(axis=(0, 2, 3))
    steady = spread <= 1e-4 * np.abs(residual[0]).max(axis=(1, 2))
    bind_matrices = np.stack([bind_of[k] for k in keys]) @ np.linalg.inv(residual[0])
    extra = {}
    if not steady.all():
        extra["animated_scale_joints"] = ",".join(names[j] for j in np.flatnonzero(~steady)[:20])
    rig = Rig(
        names, parents, bind_matrices, np.concatenate(rest), weight_indices, weights, method="source", extra=extra
    )
    motion = motion_from_world(names, np.array(parents), world_full, fps)
    return rig, motion


def motion_from_world(names: list[str], parents: np.ndarray, world: np.ndarray, fps: float) -> SkeletonMotion:
    """A :class:`SkeletonMotion` whose FK gives back the joint positions and rotations of ``world``.

    Scale and shear are dropped (rotations are orthonormalised per joint), so joint positions
    stay exact even below scaled ancestors.

    Parameters
    ----------
    world : (T, J, 4, 4) joint-to-world transforms; ``parents`` (J,) with parents first
    """
    rotation = nearest_rotation(world[..., :3, :3])
    rigid = compose_trs(world[..., :3, 3], rotation)
    parent_rigid = np.where((parents < 0)[None, :, None, None], np.eye(4), rigid[:, np.maximum(parents, 0)])
    local = np.linalg.inv(parent_rigid) @ rigid
    return SkeletonMotion(
        joint_names=names,
        parents=parents,
        offsets=local[0, :, :3, 3],
        local_rotations=local[..., :3, :3],
        local_translations=local[..., :3, 3],
        fps=fps,
    )
