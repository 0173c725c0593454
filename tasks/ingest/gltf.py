"""glTF 2.0 reader: evaluates the default scene's animation as a viewer does.

Supports ``.glb`` and ``.gltf`` (external or data-URI buffers); node TRS and matrix transforms over the
whole hierarchy; STEP, LINEAR (slerp for rotations) and CUBICSPLINE samplers; morph targets with
animated weights (applied before skinning); skins with JOINTS_0/WEIGHTS_0 and JOINTS_1/WEIGHTS_1;
sparse and normalised-integer accessors; many meshes and primitives.

Vertex order: scene root nodes in order, depth-first; each mesh node's primitives in order; every
POSITION element, nothing merged (DESIGN.md section 3).
"""

from __future__ import annotations

import base64
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence
from ...models.transforms import compose_trs, linear_blend_skinning, nearest_rotation, quaternion_to_matrix
from .base import ReadResult, SampleSpec, guard_allocation, sample_times

READER_VERSION = 1

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
COMPONENT_DTYPES = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Normalised integers map to [0, 1] or [-1, 1] (glTF 2.0, "Animations" and "Meshes" sections).
NORMALIZED_SCALE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0, 5125: 4294967295.0}
TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN = 4, 5, 6


@dataclass
class GltfDocument:
    """The parsed JSON and the bytes of each buffer."""

    path: Path
    json: dict
    buffers: list[bytes]

    def items(self, key: str) -> list[dict]:
        value = self.json.get(key, [])
        if not isinstance(value, list):
            raise InputError(self.path, f"'{key}' must be a list")
        return value

    def item(self, key: str, index: object) -> dict:
        items = self.items(key)
        if not isinstance(index, int) or not 0 <= index < len(items):
            raise InputError(self.path, f"{key}[{index}] is out of range ({len(items)} {key})")
        return items[index]


def load_gltf_document(path: str | os.PathLike[str]) -> GltfDocument:
    """Parse a ``.glb`` or ``.gltf`` file and load its buffers; raises :class:`InputError`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read file ({exc.strerror})") from exc
    if not data:
        raise InputError(path, "empty file")
    glb_bin: bytes | None = None
    if data[:4] == GLB_MAGIC:
        doc_json, glb_bin = _parse_glb(path, data)
    else:
        try:
            doc_json = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(path, f"not glTF: no 'glTF' magic and not JSON ({exc.__class__.__name__})") from exc
    if not isinstance(doc_json, dict) or "asset" not in doc_json:
        raise InputError(path, "not glTF: JSON has no 'asset'")
    version = str(doc_json["asset"].get("version", ""))
    if not version.startswith("2."):
        raise InputError(path, f"unsupported glTF version {version!r} (need 2.x)")
    buffers = []
    for i, buf in enumerate(doc_json.get("buffers", [])):
        buffers.append(_load_buffer(path, i, buf, glb_bin))
    return GltfDocument(path, doc_json, buffers)


def _parse_glb(path: Path, data: bytes) -> tuple[dict, bytes | None]:
    if len(data) < 20:
        raise InputError(path, f"truncated GLB header ({len(data)} bytes)")
    _, version, length = struct.unpack_from("<4sII", data, 0)
    if version != 2:
        raise InputError(path, f"unsupported GLB container version {version}")
    if length > len(data):
        raise InputError(path, f"truncated GLB: header says {length} bytes, file has {len(data)}")
    offset, doc_json, bin_chunk = 12, None, None
    while offset + 8 <= length:
        chunk_len, chunk_type = struct.unpack_from("<II", data, offset)
        start, end = offset + 8, offset + 8 + chunk_len
        if end > length:
            raise InputError(path, f"truncated GLB chunk at byte {offset}: {chunk_len} bytes past the end")
        if chunk_type == CHUNK_JSON and doc_json is None:
            try:
                doc_json = json.loads(data[start:end].decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise InputError(path, f"GLB JSON chunk is not valid JSON ({exc})") from exc
        elif chunk_type == CHUNK_BIN and bin_chunk is None:
            bin_chunk = data[start:end]
        offset = end + (-chunk_len % 4)
    if doc_json is None:
        raise InputError(path, "GLB has no JSON chunk")
    return doc_json, bin_chunk


def _load_buffer(path: Path, index: int, buf: dict, glb_bin: bytes | None) -> bytes:
    uri = buf.get("uri")
    length = int(buf.get("byteLength", 0))
    if uri is None:
        if glb_bin is None:
            raise InputError(path, f"buffers[{index}] has no uri and the file has no GLB binary chunk")
        data = glb_bin
    elif uri.startswith("data:"):
        try:
            data = base64.b64decode(uri.split(",", 1)[1], validate=False)
        except (IndexError, ValueError) as exc:
            raise InputError(path, f"buffers[{index}] has a malformed data URI") from exc
    else:
        external = path.parent / unquote(uri)
        try:
            data = external.read_bytes()
        except OSError as exc:
            raise InputError(path, f"buffers[{index}] file {uri!r} cannot be read ({exc.strerror})") from exc
    if len(data) < length:
        raise InputError(path, f"buffers[{index}] holds {len(data)} bytes, byteLength says {length}")
    return data


def read_accessor(doc: GltfDocument, index: int) -> np.ndarray:
    """Decode an accessor to a ``(count, components)`` array (float64 when normalised or float).

    Handles byte strides, accessors without a buffer view (zeros), sparse substitution and
    normalised integers. Every range is checked before any view is made.
    """
    acc = doc.item("accessors", index)
    try:
        dtype = COMPONENT_DTYPES[acc["componentType"]]
        width = TYPE_COMPONENTS[acc["type"]]
        count = int(acc["count"])
    except KeyError as exc:
        raise InputError(doc.path, f"accessors[{index}] has a bad or missing {exc}") from exc
    guard_allocation(str(doc.path), count, width * 8, f"accessors[{index}] element")
    if "bufferView" in acc:
        values = _strided_view(
            doc, acc["bufferView"], int(acc.get("byteOffset", 0)), dtype, width, count, f"accessors[{index}]"
        )
    else:
        values = np.zeros((count, width), dtype=dtype)
    if "sparse" in acc:
        values = values.copy()
        sparse = acc["sparse"]
        n = int(sparse["count"])
        idx_dtype = COMPONENT_DTYPES[sparse["indices"]["componentType"]]
        indices = _strided_view(
            doc,
            sparse["indices"]["bufferView"],
            int(sparse["indices"].get("byteOffset", 0)),
            idx_dtype,
            1,
            n,
            f"accessors[{index}].sparse.indices",
            tight=True,
        )[:, 0]
        subst = _strided_view(
            doc,
            sparse["values"]["bufferView"],
            int(sparse["values"].get("byteOffset", 0)),
            dtype,
            width,
            n,
            f"accessors[{index}].sparse.values",
            tight=True,
        )
        if n and indices.max() >= count:
            raise InputError(doc.path, f"accessors[{index}] sparse index {int(indices.max())} >= count {count}")
        values[indices.astype(np.int64)] = subst
    if acc.get("normalized") and acc["componentType"] in NORMALIZED_SCALE:
        return np.maximum(values.astype(np.float64) / NORMALIZED_SCALE[acc["componentType"]], -1.0)
    if dtype.kind == "f":
        return values.astype(np.float64)
    return np.array(values)


def _strided_view(
    doc: GltfDocument,
    view_index: int,
    offset: int,
    dtype: np.dtype,
    width: int,
    count: int,
    what: str,
    tight: bool = False,
) -> np.ndarray:
    view = doc.item("bufferViews", view_index)
    buffer = _buffer_of(doc, view)
    element = dtype.itemsize * width
    stride = element if tight else int(view.get("byteStride", element) or element)
    start = int(view.get("byteOffset", 0)) + offset
    view_end = int(view.get("byteOffset", 0)) + int(view.get("byteLength", 0))
    need = start + (stride * (count - 1) + element if count else 0)
    if start < 0 or need > view_end or view_end > len(buffer):
        raise InputError(
            doc.path,
            f"{what} reads bytes up to {need}, past bufferViews[{view_index}] (ends at {min(view_end, len(buffer))})",
        )
    if count == 0:
        return np.zeros((0, width), dtype=dtype)
    return np.ndarray((count, width), dtype=dtype, buffer=buffer, offset=start, strides=(stride, dtype.itemsize))


def _buffer_of(doc: GltfDocument, view: dict) -> bytes:
    index = view.get("buffer")
    if not isinstance(index, int) or not 0 <= index < len(doc.buffers):
        raise InputError(doc.path, f"bufferView refers to missing buffer {index}")
    return doc.buffers[index]


# ----------------------------------------------------------------------------------------------
# Animation sampling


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
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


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
            out = out / np.linalg.norm(out, axis=-1, keepdims=True)
    elif is_rotation:
        out = _slerp(points[i], points[i + 1], u)
    else:
        out = points[i] + u[:, None] * (points[i + 1] - points[i])
    return out


def list_clips(doc: GltfDocument) -> list[str]:
    """Names of the animations (``animation_<i>`` for unnamed ones)."""
    return [a.get("name") or f"animation_{i}" for i, a in enumerate(doc.items("animations"))]


def _select_clip(doc: GltfDocument, clip: str | int | None) -> int:
    names = list_clips(doc)
    if clip is None:
        return 0
    if isinstance(clip, int) or (isinstance(clip, str) and clip.isdigit() and clip not in names):
        index = int(clip)
        if not 0 <= index < len(names):
            raise InputError(doc.path, f"clip index {index} out of range ({len(names)} clips)")
        return index
    if clip not in names:
        raise InputError(doc.path, f"no clip named {clip!r} (clips: {', '.join(names)})")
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
    scenes = doc.items("scenes")
    nodes = doc.items("nodes")
    if scenes:
        scene = doc.item("scenes", doc.json.get("scene", 0))
        roots = scene.get("nodes", [])
    else:  # no scene: every node without a parent is a root
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    order: list[int] = []
    parent: dict[int, int] = {}
    stack = [(r, -1) for r in reversed(roots)]
    while stack:
        node, par = stack.pop()
        if not isinstance(node, int) or not 0 <= node < len(nodes):
            raise InputError(doc.path, f"scene refers to missing node {node}")
        if node in parent:
            raise InputError(doc.path, f"node {node} is reached twice (a cycle or a shared child)")
        parent[node] = par
        order.append(node)
        stack.extend((c, node) for c in reversed(nodes[node].get("children", [])))
    return order, parent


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
    for i, node in enumerate(nodes):
        if "matrix" in node:
            static_matrix[i] = np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
        translation[:, i] = node.get("translation", [0, 0, 0])
        rotation[:, i] = node.get("rotation", [0, 0, 0, 1])
        scale[:, i] = node.get("scale", [1, 1, 1])
        if "mesh" in node:
            mesh = doc.item("meshes", node["mesh"])
            n_targets = max((len(p.get("targets", [])) for p in mesh.get("primitives", [])), default=0)
            default = node.get("weights", mesh.get("weights", [0.0] * n_targets))
            weights[i] = np.tile(np.asarray(default, dtype=np.float64)[:n_targets], (n_frames, 1))
    animated: set[int] = set()
    if clip_index is not None:
        anim = doc.item("animations", clip_index)
        samplers = anim.get("samplers", [])
        for ch in anim.get("channels", []):
            target = ch.get("target", {})
            node_index, path = target.get("node"), target.get("path")
            if node_index is None or path not in ("translation", "rotation", "scale", "weights"):
                continue  # KHR_animation_pointer and unknown paths are not node TRS
            if not isinstance(node_index, int) or not 0 <= node_index < len(nodes):
                raise InputError(doc.path, f"animation channel targets missing node {node_index}")
            sampler_index = ch.get("sampler")
            if not isinstance(sampler_index, int) or not 0 <= sampler_index < len(samplers):
                raise InputError(doc.path, f"animation channel refers to missing sampler {sampler_index}")
            sampler = samplers[sampler_index]
            key_times = read_accessor(doc, sampler["input"])[:, 0]
            values = read_accessor(doc, sampler["output"])
            interpolation = sampler.get("interpolation", "LINEAR")
            if interpolation not in ("STEP", "LINEAR", "CUBICSPLINE"):
                raise InputError(doc.path, f"unknown interpolation {interpolation!r}")
            per_key = 3 if interpolation == "CUBICSPLINE" else 1
            if len(key_times) == 0 or not np.isfinite(key_times).all() or np.any(np.diff(key_times) < 0):
                raise InputError(doc.path, f"sampler {sampler_index} has empty, non-finite or decreasing key times")
            if path == "weights":
                if node_index not in weights:
                    raise InputError(doc.path, f"weights animation on node {node_index}, which has no morph targets")
                n_targets = weights[node_index].shape[1]
                values = values.reshape(-1, n_targets) if n_targets else values.reshape(len(key_times) * per_key, 0)
            if values.shape[0] != len(key_times) * per_key:
                raise InputError(
                    doc.path,
                    f"sampler {sampler_index}: {values.shape[0]} outputs for {len(key_times)} keys ({interpolation})",
                )
            sampled = sample_sampler(key_times, values, interpolation, times, path == "rotation")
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
    for node in order:
        p = parent[node]
        world[:, node] = local[:, node] if p < 0 else world[:, p] @ local[:, node]
    if not np.isfinite(world[:, order]).all():
        raise InputError(doc.path, "node transforms are not finite")
    return _SceneEvaluation(order, parent, world, weights)


def _triangles(doc: GltfDocument, primitive: dict, n_vertices: int) -> np.ndarray:
    mode = primitive.get("mode", TRIANGLES)
    if "indices" in primitive:
        idx = read_accessor(doc, primitive["indices"])[:, 0].astype(np.int64)
    else:
        idx = np.arange(n_vertices, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n_vertices):
        raise InputError(doc.path, f"primitive index {int(idx.max())} out of range ({n_vertices} vertices)")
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
    return np.zeros((0, 3), dtype=np.int64)  # points and lines carry no faces


@dataclass
class _Primitive:
    node: int
    positions: np.ndarray  # (T, n, 3) bind-space positions with morphs applied
    faces: np.ndarray  # (F, 3) local indices
    skin: int | None
    joints: np.ndarray | None  # (n, K) joint slots of the skin
    weights: np.ndarray | None  # (n, K)


def _read_primitives(doc: GltfDocument, scene: _SceneEvaluation) -> list[_Primitive]:
    nodes = doc.items("nodes")
    out = []
    n_frames = scene.world.shape[0]
    for node_index in scene.order:
        node = nodes[node_index]
        if "mesh" not in node:
            continue
        mesh = doc.item("meshes", node["mesh"])
        for prim in mesh.get("primitives", []):
            attrs = prim.get("attributes", {})
            if "POSITION" not in attrs:
                continue
            base = read_accessor(doc, attrs["POSITION"])
            n = base.shape[0]
            guard_allocation(str(doc.path), n_frames * n, 3 * 8, "vertex x frame")
            positions = np.broadcast_to(base, (n_frames, n, 3)).copy()
            targets = prim.get("targets", [])
            morph = scene.weights.get(node_index)
            for k, target in enumerate(targets):
                if "POSITION" in target and morph is not None and k < morph.shape[1] and np.any(morph[:, k]):
                    delta = read_accessor(doc, target["POSITION"])
                    if delta.shape != base.shape:
                        raise InputError(doc.path, f"morph target {k} has {delta.shape[0]} positions, mesh has {n}")
                    positions += morph[:, k, None, None] * delta[None]
            skin = node.get("skin")
            joints = weights = None
            if skin is not None:
                slots, ws = [], []
                for set_index in range(8):
                    j_key, w_key = f"JOINTS_{set_index}", f"WEIGHTS_{set_index}"
                    if j_key not in attrs or w_key not in attrs:
                        break
                    slots.append(read_accessor(doc, attrs[j_key]).astype(np.int64))
                    ws.append(read_accessor(doc, attrs[w_key]))
                if not slots:
                    raise InputError(doc.path, f"node {node_index} has a skin but its mesh has no JOINTS_0/WEIGHTS_0")
                joints, weights = np.concatenate(slots, axis=1), np.concatenate(ws, axis=1)
                if joints.shape[0] != n or weights.shape != joints.shape:
                    raise InputError(doc.path, f"skin attributes of node {node_index} do not match its {n} positions")
            out.append(_Primitive(node_index, positions, _triangles(doc, prim, n), skin, joints, weights))
    return out


def _skin_matrices(doc: GltfDocument, skin_index: int, world: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Joint nodes, (J, 4, 4) inverse bind matrices and (T, J, 4, 4) joint matrices of a skin."""
    skin = doc.item("skins", skin_index)
    joint_nodes = skin.get("joints", [])
    n_nodes = world.shape[1]
    if not joint_nodes or any(not isinstance(j, int) or not 0 <= j < n_nodes for j in joint_nodes):
        raise InputError(doc.path, f"skins[{skin_index}] lists no joints or a missing node")
    if "inverseBindMatrices" in skin:
        ibm = read_accessor(doc, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
        if ibm.shape[0] != len(joint_nodes):
            raise InputError(
                doc.path, f"skins[{skin_index}] has {ibm.shape[0]} inverse bind matrices for {len(joint_nodes)} joints"
            )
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
    spec : clip (name or index; default the first), fps and frame count
    require_animation : if False, a file without animations gives its rest pose as one frame

    Returns
    -------
    ReadResult with the world-space vertices (T, N, 3) and, when every mesh is skinned, the file's
    rig (bind pose, inverse bind matrices, JOINTS/WEIGHTS) and its joints' motion.
    """
    doc = load_gltf_document(path)
    clips = list_clips(doc)
    if clips:
        clip_index: int | None = _select_clip(doc, spec.clip)
        anim = doc.item("animations", clip_index)
        ends = [read_accessor(doc, s["input"])[:, 0].max(initial=0.0) for s in anim.get("samplers", []) if "input" in s]
        times = sample_times(0.0, float(max(ends, default=0.0)), spec)
    elif require_animation:
        raise InputError(doc.path, "no animation in the file")
    else:
        clip_index, times = None, np.zeros(1)
    scene = _evaluate_scene(doc, times, clip_index)
    prims = _read_primitives(doc, scene)
    if not prims:
        raise InputError(doc.path, "no mesh with POSITION in the default scene")
    skin_cache: dict[int, tuple[list[int], np.ndarray, np.ndarray]] = {}
    world_vertices, faces, base = [], [], 0
    for prim in prims:
        if prim.skin is not None:
            if prim.skin not in skin_cache:
                skin_cache[prim.skin] = _skin_matrices(doc, prim.skin, scene.world)
            joint_nodes, _, joint_mats = skin_cache[prim.skin]
            if prim.joints.size and prim.joints.max() >= len(joint_nodes):
                raise InputError(
                    doc.path,
                    f"JOINTS value {int(prim.joints.max())} >= {len(joint_nodes)} joints of skins[{prim.skin}]",
                )
            # The skinned mesh node's own transform is ignored (glTF 2.0, "Skins").
            world_vertices.append(linear_blend_skinning(prim.positions, joint_mats, prim.joints, prim.weights))
        else:
            m = scene.world[:, prim.node].astype(np.float32)
            world_vertices.append(
                np.einsum("tij,tnj->tni", m[:, :3, :3], prim.positions.astype(np.float32)) + m[:, None, :3, 3]
            )
        faces.append(prim.faces + base)
        base += prim.positions.shape[1]
    sequence = MeshSequence(np.concatenate(world_vertices, axis=1), np.concatenate(faces, axis=0), times)
    sequence.check(doc.path)
    rig, motion = _file_rig(doc, scene, prims, skin_cache, spec.fps)
    return ReadResult(
        sequence=sequence,
        reader="gltf",
        reader_version=READER_VERSION,
        fps=spec.fps,
        rig=rig,
        motion=motion,
        clip=clips[clip_index] if clip_index is not None else None,
    )


def _file_rig(
    doc: GltfDocument, scene: _SceneEvaluation, prims: list[_Primitive], skins: dict, fps: float
) -> tuple[Rig | None, SkeletonMotion | None]:
    """The union of the file's skins as one :class:`Rig`, when every primitive is skinned.

    A joint shared by several skins must have the same inverse bind matrix in each (otherwise one
    bind pose per joint cannot express the file, and no rig is returned).
    """
    if not skins or any(p.skin is None for p in prims):
        return None, None
    ibm_of: dict[int, np.ndarray] = {}
    for joint_nodes, ibm, _ in skins.values():
        for node, m in zip(joint_nodes, ibm):
            if node in ibm_of and not np.allclose(ibm_of[node], m, atol=1e-6):
                return None, None
            ibm_of.setdefault(node, m)
    rank = {node: i for i, node in enumerate(scene.order)}
    if any(node not in rank for node in ibm_of):
        return None, None  # a joint outside the default scene
    joint_nodes = sorted(ibm_of, key=rank.__getitem__)  # parents before children
    slot = {node: i for i, node in enumerate(joint_nodes)}
    parents = []
    for node in joint_nodes:
        p = scene.parent[node]
        while p >= 0 and p not in slot:
            p = scene.parent[p]
        parents.append(slot[p] if p >= 0 else -1)
    nodes = doc.items("nodes")
    names = [nodes[n].get("name") or f"node_{n}" for n in joint_nodes]
    bind = np.linalg.inv(np.stack([ibm_of[n] for n in joint_nodes]))
    rest, idx, w = [], [], []
    width = max(p.joints.shape[1] for p in prims)
    for prim in prims:
        skin_nodes = skins[prim.skin][0]
        remap = np.array([slot[n] for n in skin_nodes])
        pad = width - prim.joints.shape[1]
        idx.append(np.pad(remap[prim.joints], ((0, 0), (0, pad))))
        w.append(np.pad(prim.weights, ((0, 0), (0, pad))))
        rest.append(prim.positions[0])
    rig = Rig(names, parents, bind, np.concatenate(rest), np.concatenate(idx), np.concatenate(w), method="source")
    motion = motion_from_world(names, np.array(parents), scene.world[:, joint_nodes], fps)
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
