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

from ...data_schemas.sequence import MeshSequence
from ...models.transforms import compose_trs, linear_blend_skinning, quaternion_to_matrix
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
from .gltf_rig import file_rig, motion_from_world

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


def _read_sampler(
    doc: GltfDocument, anim: dict, anim_index: int, sampler_index: object, with_values: bool = True
) -> _Sampler:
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
    output = get_int(doc, sampler, "output", where)
    values = read_accessor(doc, output) if with_values else np.zeros((0, 1))
    return _Sampler(key_times, values, interpolation)


def clip_end(doc: GltfDocument, index: int) -> float:
    """Last key time (seconds) of animation ``index``; clips start at 0 s (glTF key times are >= 0).

    Decodes the samplers' key times only.
    """
    anim = doc.item("animations", index)
    end = 0.0
    for j in range(len(get_list(doc, anim, "samplers", f"animations[{index}]", []))):
        key_times = _read_sampler(doc, anim, index, j, with_values=False).key_times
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
            base = read_accessor(doc, attrs["POSITION"]).astype(np.float64)  # KHR_mesh_quantization: ints
            if base.shape[1] != 3:
                raise doc.fail(f"{pwhere}: POSITION must be VEC3, got {base.shape[1]} components")
            n = base.shape[0]
            positions = np.broadcast_to(base, (n_frames, n, 3)).copy()
            morph = scene.weights.get(node_index)
            for k, target in enumerate(get_list(doc, prim, "targets", pwhere, [])):
                if not isinstance(target, dict):
                    raise doc.fail(f"{pwhere}.targets[{k}] must be an object")
                if "POSITION" in target and morph is not None and k < morph.shape[1] and np.any(morph[:, k]):
                    delta = read_accessor(doc, target["POSITION"]).astype(np.float64)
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
        rig, motion = file_rig(doc, scene, prims, skin_cache, spec.fps, rest_world)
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
