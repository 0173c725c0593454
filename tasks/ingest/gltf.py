"""glTF 2.0 reader: evaluates the default scene's animation as a viewer does.

Supports ``.glb`` and ``.gltf`` (external or data-URI buffers, read confined to the file's folder);
node TRS and matrix transforms over the whole hierarchy; STEP, LINEAR (slerp for rotations) and
CUBICSPLINE samplers; morph targets with animated weights (applied before skinning); skins with
JOINTS_n/WEIGHTS_n, weights normalised per vertex as three.js and Blender do; sparse and
normalised-integer accessors; many meshes and primitives.

Vertex order: scene root nodes in order, depth-first; each mesh node's primitives in order; every
POSITION element, nothing merged (DESIGN.md section 3).

The file's rig (``ReadResult.rig``) merges every skin into one joint set; meshes that are not skinned
become rigid parts of the nearest joint above them (weight 1), of a shared ``__static__`` joint
when they do not move, or of a joint of their own.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence
from ...models.transforms import compose_trs, linear_blend_skinning, nearest_rotation, quaternion_to_matrix
from .base import ReadResult, SampleSpec, sample_window
from .gltf_document import (
    CHUNK_BIN,
    CHUNK_JSON,
    GLB_MAGIC,
    GltfDocument,
    check_key_times,
    get_dict,
    get_indices,
    get_int,
    get_list,
    get_numbers,
    get_str,
    load_gltf_document,
    read_accessor,
)

__all__ = [
    "CHUNK_BIN",
    "CHUNK_JSON",
    "GLB_MAGIC",
    "GltfDocument",
    "animation_names",
    "clip_end",
    "clip_ranges",
    "load_gltf_document",
    "motion_from_world",
    "read_accessor",
    "read_gltf",
    "sample_sampler",
]

READER_VERSION = 2  # 2: normalised skin weights, rigid parts and merged skins in the rig, no padding

TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN = 4, 5, 6
PATH_WIDTH = {"translation": 3, "rotation": 4, "scale": 3}
# Bytes the evaluation allocates per sampled frame, per node and per vertex (float64 TRS, local and
# world matrices; positions, morph deltas and the skinning temporaries): the size guard's estimate.
BYTES_PER_NODE_FRAME = 640
BYTES_PER_VERTEX_FRAME = 224
STATIC_JOINT = "__static__"


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Shortest-path slerp of (T, 4) quaternion pairs at (T,) fractions (glTF appendix)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    angle = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(angle)
    near = sin < 1e-9
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1 - u, np.sin((1 - u) * angle) / safe)
    w1 = np.where(near, u, np.sin(u * angle) / safe)
    out = w0[:, None] * q0 + w1[:, None] * q1
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


def sample_sampler(
    key_times: np.ndarray, values: np.ndarray, interpolation: str, t: np.ndarray, is_rotation: bool
) -> np.ndarray:
    """Evaluate one animation sampler at times ``t``.

    Parameters
    ----------
    key_times : (K,) increasing keyframe times
    values : (K, C) for STEP/LINEAR, (3K, C) for CUBICSPLINE (in-tangent, value, out-tangent)
    interpolation : "STEP", "LINEAR" or "CUBICSPLINE"
    t : (T,) sample times; before the first key the first value holds, after the last the last
    is_rotation : slerp and renormalise quaternions

    Returns
    -------
    (T, C) array
    """
    if interpolation == "CUBICSPLINE":
        tangents_in, points, tangents_out = values[0::3], values[1::3], values[2::3]
    else:
        points = values
    if is_rotation and interpolation != "CUBICSPLINE":
        points = points / np.maximum(np.linalg.norm(points, axis=-1, keepdims=True), 1e-12)
    k = len(key_times)
    if k == 1:
        return np.repeat(points[:1], len(t), axis=0)
    i = np.clip(np.searchsorted(key_times, t, side="right") - 1, 0, k - 2)
    span = key_times[i + 1] - key_times[i]
    u = np.clip((t - key_times[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    if interpolation == "STEP":
        out = np.where((u >= 1.0)[:, None], points[i + 1], points[i])
    elif interpolation == "CUBICSPLINE":
        u2, u3 = u * u, u * u * u
        d = span[:, None]
        out = (
            (2 * u3 - 3 * u2 + 1)[:, None] * points[i]
            + (u3 - 2 * u2 + u)[:, None] * d * tangents_out[i]
            + (-2 * u3 + 3 * u2)[:, None] * points[i + 1]
            + (u3 - u2)[:, None] * d * tangents_in[i + 1]
        )
        if is_rotation:
            out = out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)
    elif is_rotation:
        out = _slerp(points[i], points[i + 1], u)
    else:
        out = points[i] + u[:, None] * (points[i + 1] - points[i])
    return out


# ----------------------------------------------------------------------------------------------
# Clips


def animation_names(doc: GltfDocument) -> list[str]:
    """Names of the animations (``animation_<i>`` for unnamed ones), in file order."""
    names = []
    for i in range(len(doc.items("animations"))):
        name = get_str(doc, doc.item("animations", i), "name", f"animations[{i}]", "")
        names.append(name or f"animation_{i}")
    return names


@dataclass
class _Sampler:
    key_times: np.ndarray  # (K,)
    values: np.ndarray  # (K or 3K, C)
    interpolation: str


def _read_sampler(doc: GltfDocument, anim: dict, anim_index: int, sampler_index: object) -> _Sampler:
    samplers = get_list(doc, anim, "samplers", f"animations[{anim_index}]", [])
    where = f"animations[{anim_index}].samplers[{sampler_index}]"
    if not isinstance(sampler_index, int) or isinstance(sampler_index, bool) or not 0 <= sampler_index < len(samplers):
        raise doc.fail(f"an animation channel refers to {where}, which does not exist")
    sampler = samplers[sampler_index]
    if not isinstance(sampler, dict):
        raise doc.fail(f"{where} must be an object")
    key_times = read_accessor(doc, get_int(doc, sampler, "input", where))
    if key_times.shape[1] != 1:
        raise doc.fail(f"{where}.input must be a SCALAR accessor of key times")
    key_times = key_times[:, 0]
    check_key_times(doc, key_times, where)
    interpolation = get_str(doc, sampler, "interpolation", where, "LINEAR")
    if interpolation not in ("STEP", "LINEAR", "CUBICSPLINE"):
        raise doc.fail(f"{where}.interpolation {interpolation!r} is not STEP, LINEAR or CUBICSPLINE")
    values = read_accessor(doc, get_int(doc, sampler, "output", where))
    return _Sampler(key_times, values, interpolation)


def clip_end(doc: GltfDocument, index: int) -> float:
    """Last key time (seconds) of animation ``index``; clips start at 0 s (glTF key times are >= 0).

    Decodes the samplers' key times only (outputs are read but not interpolated).
    """
    anim = doc.item("animations", index)
    end = 0.0
    for j in range(len(get_list(doc, anim, "samplers", f"animations[{index}]", []))):
        key_times = _read_sampler(doc, anim, index, j).key_times
        if key_times[0] < 0:
            raise doc.fail(f"animations[{index}].samplers[{j}] has a negative key time ({key_times[0]:g} s)")
        end = max(end, float(key_times[-1]))
    return end


def clip_ranges(doc: GltfDocument) -> list[tuple[str, float]]:
    """(name, end time in seconds) of each animation, in file order (see :func:`clip_end`)."""
    return [(name, clip_end(doc, i)) for i, name in enumerate(animation_names(doc))]


def _select_clip(doc: GltfDocument, names: list[str], clip: str | int | None) -> int:
    if clip is None:
        return 0
    if isinstance(clip, bool) or not isinstance(clip, (int, str)):
        raise doc.fail(f"clip must be a name or an index, got {clip!r}")
    if isinstance(clip, int) or (clip.isdigit() and clip not in names):
        index = int(clip)
        if not 0 <= index < len(names):
            raise doc.fail(f"clip index {index} out of range ({len(names)} clips)")
        return index
    if clip not in names:
        raise doc.fail(f"no clip named {clip!r} (clips: {', '.join(names)})")
    return names.index(clip)


# ----------------------------------------------------------------------------------------------
# Scene evaluation


@dataclass
class _SceneEvaluation:
    order: list[int]  # scene nodes, depth-first
    parent: dict[int, int]  # node -> parent node (-1 for scene roots)
    world: np.ndarray  # (T, n_nodes, 4, 4), indexed by node
    weights: dict[int, np.ndarray]  # node -> (T, n_targets) animated morph weights


def _scene_order(doc: GltfDocument) -> tuple[list[int], dict[int, int]]:
    """Nodes of the default scene depth-first, and each one's parent (-1 for roots)."""
    nodes = doc.items("nodes")
    if doc.items("scenes"):
        scene_index = get_int(doc, doc.json, "scene", "", 0)
        roots = get_indices(doc, doc.item("scenes", scene_index), "nodes", f"scenes[{scene_index}]")
    else:  # no scene: every node without a parent is a root
        children = {
            c for i in range(len(nodes)) for c in get_indices(doc, doc.item("nodes", i), "children", f"nodes[{i}]")
        }
        roots = [i for i in range(len(nodes)) if i not in children]
    order: list[int] = []
    parent: dict[int, int] = {}
    stack = [(r, -1) for r in reversed(roots)]
    while stack:
        node, par = stack.pop()
        if not 0 <= node < len(nodes):
            raise doc.fail(f"the scene refers to node {node}, which does not exist ({len(nodes)} nodes)")
        if node in parent:
            raise doc.fail(f"node {node} is reached twice (a cycle or a shared child)")
        parent[node] = par
        order.append(node)
        kids = get_indices(doc, doc.item("nodes", node), "children", f"nodes[{node}]")
        stack.extend((c, node) for c in reversed(kids))
    return order, parent


def _mesh_of(doc: GltfDocument, node_index: int) -> dict | None:
    mesh = get_int(doc, doc.item("nodes", node_index), "mesh", f"nodes[{node_index}]", None)
    return None if mesh is None else doc.item("meshes", mesh)


def _primitives(doc: GltfDocument, mesh: dict, where: str) -> list[dict]:
    prims = get_list(doc, mesh, "primitives", where, [])
    for k, prim in enumerate(prims):
        if not isinstance(prim, dict):
            raise doc.fail(f"{where}.primitives[{k}] must be an object")
    return prims


def _vertex_count(doc: GltfDocument, order: list[int]) -> int:
    """POSITION elements of every mesh primitive in the scene, from the accessors' counts (no decode)."""
    total = 0
    for node_index in order:
        mesh = _mesh_of(doc, node_index)
        for prim in _primitives(doc, mesh, f"meshes of nodes[{node_index}]") if mesh is not None else []:
            attrs = get_dict(doc, prim, "attributes", f"meshes of nodes[{node_index}]", {})
            if "POSITION" in attrs:
                accessor = doc.item("accessors", attrs["POSITION"])
                total += get_int(doc, accessor, "count", f"accessors[{attrs['POSITION']}]")
    return total


def _evaluate_scene(doc: GltfDocument, times: np.ndarray, clip_index: int | None) -> _SceneEvaluation:
    nodes = doc.items("nodes")
    order, parent = _scene_order(doc)
    n_frames = len(times)
    translation = np.zeros((n_frames, len(nodes), 3))
    rotation = np.zeros((n_frames, len(nodes), 4))
    rotation[..., 3] = 1.0
    scale = np.ones((n_frames, len(nodes), 3))
    static_matrix: dict[int, np.ndarray] = {}
    weights: dict[int, np.ndarray] = {}
    for i in order:
        node, where = doc.item("nodes", i), f"nodes[{i}]"
        if "matrix" in node:
            static_matrix[i] = get_numbers(doc, node, "matrix", where, [], 16).reshape(4, 4).T  # column-major
        translation[:, i] = get_numbers(doc, node, "translation", where, [0, 0, 0], 3)
        rotation[:, i] = get_numbers(doc, node, "rotation", where, [0, 0, 0, 1], 4)
        scale[:, i] = get_numbers(doc, node, "scale", where, [1, 1, 1], 3)
        mesh = _mesh_of(doc, i)
        if mesh is not None:
            mesh_where = f"meshes[{node['mesh']}]"
            prims = _primitives(doc, mesh, mesh_where)
            n_targets = max(
                (len(get_list(doc, p, "targets", f"{mesh_where}.primitives[{k}]", [])) for k, p in enumerate(prims)),
                default=0,
            )
            default = get_numbers(doc, mesh, "weights", mesh_where, [0.0] * n_targets, None)
            default = get_numbers(doc, node, "weights", where, default.tolist(), None)[:n_targets]
            weights[i] = np.tile(np.pad(default, (0, n_targets - len(default))), (n_frames, 1))
    animated: set[int] = set()
    if clip_index is not None:
        anim = doc.item("animations", clip_index)
        channels = get_list(doc, anim, "channels", f"animations[{clip_index}]", [])
        for c, ch in enumerate(channels):
            where = f"animations[{clip_index}].channels[{c}]"
            if not isinstance(ch, dict):
                raise doc.fail(f"{where} must be an object")
            target = get_dict(doc, ch, "target", where, {})
            node_index = get_int(doc, target, "node", f"{where}.target", None)
            path = get_str(doc, target, "path", f"{where}.target", None)
            if node_index is None or path not in ("translation", "rotation", "scale", "weights"):
                continue  # KHR_animation_pointer and unknown paths are not node TRS
            if node_index >= len(nodes):
                raise doc.fail(f"{where} targets node {node_index}, which does not exist ({len(nodes)} nodes)")
            if node_index not in parent:
                continue  # a node outside the default scene moves nothing that is drawn
            sampler = _read_sampler(doc, anim, clip_index, ch.get("sampler"))
            per_key = 3 if sampler.interpolation == "CUBICSPLINE" else 1
            values = sampler.values
            if path == "weights":
                if node_index not in weights:
                    raise doc.fail(f"{where} animates morph weights of node {node_index}, which has no morph targets")
                n_targets = weights[node_index].shape[1]
                if values.size != len(sampler.key_times) * per_key * n_targets:
                    raise doc.fail(
                        f"{where}: {values.size} weights for {len(sampler.key_times)} keys x {n_targets} targets"
                    )
                values = values.reshape(len(sampler.key_times) * per_key, n_targets)
            elif values.shape[1] != PATH_WIDTH[path]:
                raise doc.fail(f"{where}: {path} needs {PATH_WIDTH[path]} components per key, got {values.shape[1]}")
            if values.shape[0] != len(sampler.key_times) * per_key:
                raise doc.fail(
                    f"{where}: {values.shape[0]} outputs for {len(sampler.key_times)} keys ({sampler.interpolation})"
                )
            sampled = sample_sampler(sampler.key_times, values, sampler.interpolation, times, path == "rotation")
            if path == "translation":
                translation[:, node_index] = sampled
            elif path == "rotation":
                rotation[:, node_index] = sampled
            elif path == "scale":
                scale[:, node_index] = sampled
            else:
                weights[node_index] = sampled
            if path != "weights":
                animated.add(node_index)
    local = compose_trs(translation, quaternion_to_matrix(rotation), scale)
    for i, m in static_matrix.items():
        if i not in animated:  # glTF forbids animating a node defined by a matrix
            local[:, i] = m
    world = np.empty_like(local)
    for node in order:  # one step per node, vectorised over frames
        p = parent[node]
        world[:, node] = local[:, node] if p < 0 else world[:, p] @ local[:, node]
    with np.errstate(all="ignore"):
        finite = bool((np.abs(world[:, order]) <= 1e30).all())
    if not finite:
        raise doc.fail("node transforms are not finite (NaN, infinite or absurd translations, rotations or scales)")
    return _SceneEvaluation(order, parent, world, weights)


def _triangles(doc: GltfDocument, primitive: dict, n_vertices: int) -> np.ndarray:
    """(F, 3) int64 triangles of a primitive (strips and fans unrolled; points and lines give none)."""
    mode = get_int(doc, primitive, "mode", "a primitive", TRIANGLES)
    if "indices" in primitive:
        idx = read_accessor(doc, primitive["indices"])
        if idx.shape[1] != 1 or idx.dtype.kind not in "iu":
            raise doc.fail(f"primitive indices (accessors[{primitive['indices']}]) must be SCALAR integers")
        idx = idx[:, 0].astype(np.int64)
    else:
        idx = np.arange(n_vertices, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n_vertices):
        raise doc.fail(f"primitive index {int(idx.max())} out of range ({n_vertices} vertices)")
    if mode == TRIANGLES:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if mode == TRIANGLE_STRIP and len(idx) >= 3:
        k = np.arange(len(idx) - 2)
        tri = np.stack([idx[k], idx[k + 1], idx[k + 2]], axis=1)
        odd = k % 2 == 1
        tri[odd] = tri[odd][:, [1, 0, 2]]  # keep the winding consistent
        return tri
    if mode == TRIANGLE_FAN and len(idx) >= 3:
        k = np.arange(1, len(idx) - 1)
        return np.stack([np.full_like(k, idx[0]), idx[k], idx[k + 1]], axis=1)
    return np.zeros((0, 3), dtype=np.int64)


@dataclass
class _Primitive:
    node: int
    positions: np.ndarray  # (T, n, 3) bind-space positions with morphs applied
    faces: np.ndarray  # (F, 3) local indices
    skin: int | None
    joints: np.ndarray | None  # (n, K) joint slots of the skin
    weights: np.ndarray | None  # (n, K) normalised: rows sum to 1


def normalize_skin_weights(joints: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Skin weights scaled to sum to 1 per vertex, as three.js and Blender do on import.

    Parameters
    ----------
    joints : (n, K) joint slots (only their shape is used)
    weights : (n, K) raw weights; negative ones count as 0

    Returns
    -------
    (n, K) float64 weights whose rows sum to 1; a row without weight gets 1 in its first slot
    (three.js ``normalizeSkinWeights``)
    """
    w = np.maximum(np.asarray(weights, dtype=np.float64), 0.0)
    total = w.sum(axis=1)
    out = w / np.where(total > 0, total, 1.0)[:, None]
    out[total <= 0, 0] = 1.0
    return out.reshape(joints.shape)


def _read_primitives(doc: GltfDocument, scene: _SceneEvaluation) -> list[_Primitive]:
    out = []
    n_frames = scene.world.shape[0]
    for node_index in scene.order:
        mesh = _mesh_of(doc, node_index)
        if mesh is None:
            continue
        node, where = doc.item("nodes", node_index), f"nodes[{node_index}]"
        skin = get_int(doc, node, "skin", where, None)
        for p, prim in enumerate(_primitives(doc, mesh, where)):
            pwhere = f"the mesh of {where}, primitives[{p}]"
            attrs = get_dict(doc, prim, "attributes", pwhere, {})
            if "POSITION" not in attrs:
                continue
            base = read_accessor(doc, attrs["POSITION"])
            if base.shape[1] != 3 or base.dtype.kind != "f":
                raise doc.fail(f"{pwhere}: POSITION must be float VEC3, got {base.shape[1]} components")
            n = base.shape[0]
            positions = np.broadcast_to(base, (n_frames, n, 3)).copy()
            morph = scene.weights.get(node_index)
            for k, target in enumerate(get_list(doc, prim, "targets", pwhere, [])):
                if not isinstance(target, dict):
                    raise doc.fail(f"{pwhere}.targets[{k}] must be an object")
                if "POSITION" in target and morph is not None and k < morph.shape[1] and np.any(morph[:, k]):
                    delta = read_accessor(doc, target["POSITION"])
                    if delta.shape != base.shape:
                        raise doc.fail(f"{pwhere}: morph target {k} has {delta.shape[0]} positions, mesh has {n}")
                    positions += morph[:, k, None, None] * delta[None]
            joints = weights = None
            if skin is not None:
                slots, ws = [], []
                for set_index in range(8):
                    j_key, w_key = f"JOINTS_{set_index}", f"WEIGHTS_{set_index}"
                    if j_key not in attrs or w_key not in attrs:
                        break
                    slot = read_accessor(doc, attrs[j_key])
                    if slot.dtype.kind not in "iu":
                        raise doc.fail(f"{pwhere}: {j_key} must hold unsigned integers")
                    slots.append(slot.astype(np.int64))
                    ws.append(read_accessor(doc, attrs[w_key]))
                if not slots:
                    raise doc.fail(f"{where} has a skin but its mesh has no JOINTS_0/WEIGHTS_0")
                joints, raw = np.concatenate(slots, axis=1), np.concatenate(ws, axis=1)
                if joints.shape[0] != n or raw.shape != joints.shape:
                    raise doc.fail(f"{pwhere}: skin attributes do not match its {n} positions")
                weights = normalize_skin_weights(joints, raw)
            out.append(_Primitive(node_index, positions, _triangles(doc, prim, n), skin, joints, weights))
    return out


def _skin_matrices(doc: GltfDocument, skin_index: int, world: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Joint nodes, (J, 4, 4) inverse bind matrices and (T, J, 4, 4) joint matrices of a skin."""
    skin = doc.item("skins", skin_index)
    where = f"skins[{skin_index}]"
    joint_nodes = get_indices(doc, skin, "joints", where)
    n_nodes = world.shape[1]
    if not joint_nodes or max(joint_nodes) >= n_nodes:
        raise doc.fail(f"{where} lists no joints or a node that does not exist")
    if "inverseBindMatrices" in skin:
        ibm = read_accessor(doc, skin["inverseBindMatrices"])
        if ibm.shape != (len(joint_nodes), 16):
            raise doc.fail(
                f"{where}: {ibm.shape[0]} inverse bind matrices of {ibm.shape[1]} values for {len(joint_nodes)} joints"
            )
        ibm = ibm.reshape(-1, 4, 4).transpose(0, 2, 1)
        if np.any(np.abs(np.linalg.det(ibm[:, :3, :3])) < 1e-30):
            raise doc.fail(f"{where} has a singular inverse bind matrix")
    else:
        ibm = np.broadcast_to(np.eye(4), (len(joint_nodes), 4, 4)).copy()
    return joint_nodes, ibm, world[:, joint_nodes] @ ibm


def read_gltf(
    path: str | os.PathLike[str], spec: SampleSpec = SampleSpec(), require_animation: bool = True
) -> ReadResult:
    """Read a glTF 2.0 file and evaluate its animation.

    Parameters
    ----------
    path : ``.glb`` or ``.gltf``
    spec : clip (name or index; default the first), fps, frames per window and window
    require_animation : if False, a file without animations gives its rest pose as one frame

    Returns
    -------
    ReadResult with the world-space vertices (T, N, 3), ``frames_available`` (the clip's frames at
    ``spec.fps``) and, when the file has a skin, the file's rig (every skin merged, rigid parts for
    the other meshes; weights normalised) and its joints' motion.

    Raises
    ------
    InputError
        For every problem with the file, naming it and the element at fault.
    """
    doc = load_gltf_document(path)
    names = animation_names(doc)
    order, _ = _scene_order(doc)
    bytes_per_frame = (
        len(doc.items("nodes")) * BYTES_PER_NODE_FRAME + _vertex_count(doc, order) * BYTES_PER_VERTEX_FRAME
    )
    if names:
        clip_index: int | None = _select_clip(doc, names, spec.clip)
        end = clip_end(doc, clip_index)
        times, available = sample_window(str(doc.path), 0.0, end, spec, bytes_per_frame)
    elif require_animation:
        raise doc.fail("no animation in the file")
    else:
        clip_index, times, available = None, np.zeros(1), 1
    scene = _evaluate_scene(doc, times, clip_index)
    prims = _read_primitives(doc, scene)
    if not prims:
        raise doc.fail("no mesh with POSITION in the default scene")
    skin_cache: dict[int, tuple[list[int], np.ndarray, np.ndarray]] = {}
    world_vertices, faces, base = [], [], 0
    for prim in prims:
        if prim.skin is not None:
            if prim.skin not in skin_cache:
                skin_cache[prim.skin] = _skin_matrices(doc, prim.skin, scene.world)
            joint_nodes, _, joint_mats = skin_cache[prim.skin]
            if prim.joints.size and prim.joints.max() >= len(joint_nodes):
                raise doc.fail(
                    f"JOINTS value {int(prim.joints.max())} >= {len(joint_nodes)} joints of skins[{prim.skin}]"
                )
            # The skinned mesh node's own transform is ignored (glTF 2.0, "Skins").
            # float64: the float32 kernel's rounding (1e-6 of the size) would be the largest error left
            world_vertices.append(
                linear_blend_skinning(prim.positions, joint_mats, prim.joints, prim.weights, dtype=np.float64)
            )
        else:
            m = scene.world[:, prim.node]
            world_vertices.append(np.einsum("tij,tnj->tni", m[:, :3, :3], prim.positions) + m[:, None, :3, 3])
        faces.append(prim.faces + base)
        base += prim.positions.shape[1]
    with np.errstate(over="ignore", invalid="ignore"):
        sequence = MeshSequence(np.concatenate(world_vertices, axis=1), np.concatenate(faces, axis=0), times)
    sequence.check(doc.path)
    rig = motion = None
    if skin_cache:
        rest_world = _evaluate_scene(doc, np.zeros(1), None).world[0]  # the scene without animation
        rig, motion = _file_rig(doc, scene, prims, skin_cache, spec.fps, rest_world)
    return ReadResult(
        sequence=sequence,
        reader="gltf",
        reader_version=READER_VERSION,
        fps=spec.fps,
        rig=rig,
        motion=motion,
        clip=names[clip_index] if clip_index is not None else None,
        frames_available=available,
    )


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


def _file_rig(
    doc: GltfDocument,
    scene: _SceneEvaluation,
    prims: list[_Primitive],
    skins: dict,
    fps: float,
    rest_world: np.ndarray,
) -> tuple[Rig | None, SkeletonMotion | None]:
    """Every skin of the file merged into one :class:`Rig`, with the unskinned meshes as rigid parts.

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
