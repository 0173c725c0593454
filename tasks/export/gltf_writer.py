"""Skinned, animated glTF 2.0 binary (``.glb``) export of a :class:`Rig` and its motions.

Layout of the file (what a reader, or the Khronos validator, sees):

- node 0: the skinned mesh node, a scene root with no transform (the validator warns when a skinned
  mesh node has a parent or local transforms; it would not affect the skinning but viewers differ);
- nodes 1..J: the joints in rig order, parented as ``rig.parents``; each node's TRS is the rest
  local transform (translation = the motion's offsets, rotation = the bind pose's local rotation);
  joint roots are scene roots too (under one extra ``armature`` node when the rig has several roots,
  because a skin's joints must share a common root);
- one skin whose inverse bind matrices are ``inverse(rig.bind_matrices)``, so the joint matrix of
  joint j is ``G_j(t) B_j^-1`` and the viewer's skinning equals the Rig convention
  ``v_i(t) = sum_k w_ik G_{j_ik}(t) B_{j_ik}^-1 r_i``;
- one animation per clip with LINEAR rotation and translation channels for every joint at times
  ``k / fps``.

All binary data sits in one buffer; every bufferView starts on a 4-byte boundary.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ...data_schemas.atomic import write_bytes_atomic
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...models.transforms import matrix_to_quaternion
from ..ingest.gltf import CHUNK_BIN, CHUNK_JSON, GLB_MAGIC
from ..ingest.gltf_appearance import Appearance

# glTF enums (glTF 2.0 specification, section 5).
FLOAT = 5126
UNSIGNED_SHORT = 5123
UNSIGNED_INT = 5125
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963
TRIANGLES = 4


# Influences per vertex in JOINTS_0 / WEIGHTS_0.
MAX_INFLUENCES = 4

_TYPE_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class _GlbBuilder:
    """Accumulates bufferViews and accessors over one binary buffer."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.length = 0
        self.buffer_views: list[dict] = []
        self.accessors: list[dict] = []

    def add_bytes(self, raw: bytes) -> int:
        """Append raw bytes (an image) as their own bufferView; return the bufferView index."""
        self.buffer_views.append({"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)})
        pad = (-len(raw)) % 4
        self.chunks.append(raw + b"\x00" * pad)
        self.length += len(raw) + pad
        return len(self.buffer_views) - 1

    def add(
        self,
        data: np.ndarray,
        accessor_type: str,
        component_type: int,
        target: int | None = None,
        with_bounds: bool = False,
    ) -> int:
        """Append ``data`` as its own bufferView and accessor; return the accessor index.

        Parameters
        ----------
        data : (count, width) or (count,) array, already in the component's dtype
        accessor_type : "SCALAR", "VEC2", "VEC3", "VEC4" or "MAT4"
        component_type : FLOAT, UNSIGNED_SHORT or UNSIGNED_INT
        target : bufferView target (ARRAY_BUFFER for vertex attributes, ELEMENT_ARRAY_BUFFER for
            indices, None for inverse bind matrices and animation data, as the spec asks)
        with_bounds : write accessor min/max (required for POSITION and animation inputs)
        """
        width = _TYPE_WIDTH[accessor_type]
        flat = np.ascontiguousarray(data).reshape(-1, width)
        raw = flat.tobytes()
        view: dict = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.buffer_views.append(view)
        # Pad to 4 bytes so the next view (and every accessor) is aligned for any component type.
        pad = (-len(raw)) % 4
        self.chunks.append(raw + b"\x00" * pad)
        self.length += len(raw) + pad
        accessor: dict = {
            "bufferView": len(self.buffer_views) - 1,
            "componentType": component_type,
            "count": int(flat.shape[0]),
            "type": accessor_type,
        }
        if with_bounds:
            # Bounds of the stored (e.g. float32) values: the validator compares them exactly.
            cast = float if flat.dtype.kind == "f" else int
            accessor["min"] = [cast(v) for v in flat.min(axis=0)]
            accessor["max"] = [cast(v) for v in flat.max(axis=0)]
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def binary(self) -> bytes:
        return b"".join(self.chunks)


def top_influences(
    weight_indices: np.ndarray, weights: np.ndarray, k: int = MAX_INFLUENCES
) -> tuple[np.ndarray, np.ndarray]:
    """Keep each vertex's ``k`` largest influences and renormalise them.

    Parameters
    ----------
    weight_indices : (N, K) int joint indices
    weights : (N, K) float weights
    k : influences to keep

    Returns
    -------
    joints : (N, k) uint16, 0 in unused slots
    kept : (N, k) float32, rows summing to 1 (a vertex with no weight gets 1 on its first slot,
        which keeps the file valid; the Rig contract says rows already sum to 1)
    """
    weight_indices = np.asarray(weight_indices, dtype=np.int64).copy()
    weights = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    n, slots = weights.shape
    # Merge repeated joints of a vertex into their first slot: glTF forbids a joint twice per vertex.
    for later in range(1, slots):
        for first in range(later):
            same = (weight_indices[:, later] == weight_indices[:, first]) & (weights[:, later] > 0)
            weights[same, first] += weights[same, later]
            weights[same, later] = 0.0
    if slots < k:
        weight_indices = np.concatenate([weight_indices, np.zeros((n, k - slots), np.int64)], axis=1)
        weights = np.concatenate([weights, np.zeros((n, k - slots))], axis=1)
    # Stable sort keeps equal weights in slot order, so the output is deterministic.
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    joints = np.take_along_axis(weight_indices, order, axis=1)
    kept = np.take_along_axis(weights, order, axis=1)
    total = kept.sum(axis=1, keepdims=True)
    empty = total[:, 0] <= 0
    kept[empty, 0], total[empty] = 1.0, 1.0
    kept = (kept / total).astype(np.float32)
    # Give the float32 rounding residue to the largest weight so each stored row sums to 1 as
    # closely as float32 allows (the validator checks the sum of the stored values).
    kept[:, 0] = np.float32(1.0) - kept[:, 1:].sum(axis=1, dtype=np.float32)
    joints = np.where(kept > 0, joints, 0)
    return joints.astype(np.uint16), kept


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Parameters
    ----------
    vertices : (N, 3)
    faces : (F, 3) int

    Returns
    -------
    (N, 3) float32 unit normals; vertices that touch no face (or only degenerate ones) get +Y,
    because glTF requires NORMAL to be unit length.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    face_normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for axis in range(3):
        # bincount sums each face's (area-weighted) normal onto its three corners in one pass.
        out[:, axis] = np.bincount(f.reshape(-1), np.repeat(face_normals[:, axis], 3), minlength=len(v))
    length = np.linalg.norm(out, axis=1, keepdims=True)
    bad = length[:, 0] < 1e-20
    out = out / np.where(bad[:, None], 1.0, length)
    out[bad] = (0.0, 1.0, 0.0)
    return out.astype(np.float32)


def _local_bind(rig: Rig) -> np.ndarray:
    """(J, 4, 4) bind pose local transforms ``B_parent^-1 B_j`` (``B_j`` for a root)."""
    local = rig.bind_matrices.copy()
    has_parent = rig.parents >= 0
    local[has_parent] = np.linalg.inv(rig.bind_matrices[rig.parents[has_parent]]) @ rig.bind_matrices[has_parent]
    return local


def _continuous_quaternions(rotations: np.ndarray) -> np.ndarray:
    """(T, J, 3, 3) rotations -> (T, J, 4) xyzw unit quaternions without sign flips over time.

    ``matrix_to_quaternion`` returns w >= 0, which can flip sign between frames; LINEAR (slerp)
    interpolation between q and a flipped -q would spin the long way round in some viewers.
    """
    q = matrix_to_quaternion(rotations)
    if q.shape[0] > 1:
        dots = np.einsum("tjc,tjc->tj", q[1:], q[:-1])
        # Cumulative parity of the flips: frame t keeps its sign iff an even number of flips precede it.
        flips = np.cumsum(dots < 0, axis=0) % 2
        q[1:] = np.where(flips[..., None] == 1, -q[1:], q[1:])
    return q


def _check_motion(rig: Rig, motion: SkeletonMotion, clip: str) -> None:
    if list(motion.joint_names) != rig.joint_names or not np.array_equal(motion.parents, rig.parents):
        raise ValueError(f"clip {clip!r}: motion joints must be the rig's joints in the same order")
    if motion.frames < 1 or motion.fps <= 0:
        raise ValueError(f"clip {clip!r}: needs at least one frame and a positive fps")
    if not (np.isfinite(motion.local_rotations).all() and np.isfinite(motion.local_translations).all()):
        raise ValueError(f"clip {clip!r}: non-finite transforms")


def build_skinned_glb(
    rig: Rig,
    faces: np.ndarray,
    motion: SkeletonMotion | Mapping[str, SkeletonMotion] | None = None,
    appearance: Appearance | None = None,
    name: str = "skelgen4d",
    clip_name: str | None = None,
    normals: bool = True,
) -> bytes:
    """The bytes of a skinned glTF 2.0 binary; see :func:`write_skinned_glb` for the arguments."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    vertices = np.ascontiguousarray(rig.rest_vertices, dtype=np.float32)
    n_vertices, n_joints = vertices.shape[0], rig.num_joints
    if n_vertices == 0 or faces.shape[0] == 0:
        raise ValueError("a skinned GLB needs vertices and faces")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise ValueError(f"face index out of range [0, {n_vertices})")
    if n_joints == 0 or n_joints > 65535:
        raise ValueError(f"joint count {n_joints} does not fit unsigned short JOINTS_0")
    if not np.isfinite(vertices).all() or not np.isfinite(rig.bind_matrices).all():
        raise ValueError("non-finite rest vertices or bind matrices")
    if motion is None:
        clips: dict[str, SkeletonMotion] = {}
    elif isinstance(motion, SkeletonMotion):
        clips = {clip_name or name: motion}
    else:
        clips = dict(motion)
    for clip, clip_motion in clips.items():
        _check_motion(rig, clip_motion, clip)

    gltf_builder = _GlbBuilder()
    attributes = {"POSITION": gltf_builder.add(vertices, "VEC3", FLOAT, ARRAY_BUFFER, with_bounds=True)}
    if normals:
        attributes["NORMAL"] = gltf_builder.add(vertex_normals(vertices, faces), "VEC3", FLOAT, ARRAY_BUFFER)
    if appearance is not None and appearance.texcoords is not None:
        uv = np.asarray(appearance.texcoords, dtype=np.float32).reshape(-1, 2)
        if uv.shape[0] != n_vertices:
            raise ValueError(f"{uv.shape[0]} uvs for {n_vertices} vertices")
        attributes["TEXCOORD_0"] = gltf_builder.add(uv, "VEC2", FLOAT, ARRAY_BUFFER)
    joints, weights = top_influences(rig.weight_indices, rig.weights)
    if joints.max() >= n_joints:
        raise ValueError("weight index out of the rig's joint range")
    attributes["JOINTS_0"] = gltf_builder.add(joints, "VEC4", UNSIGNED_SHORT, ARRAY_BUFFER)
    attributes["WEIGHTS_0"] = gltf_builder.add(weights, "VEC4", FLOAT, ARRAY_BUFFER)
    materials: list[dict] = []
    face_materials = np.full(faces.shape[0], -1, dtype=np.int64)
    if appearance is not None:
        if appearance.face_materials.shape != (faces.shape[0],):
            raise ValueError(f"{appearance.face_materials.shape[0]} face materials for {faces.shape[0]} faces")
        materials = [dict(m) for m in appearance.materials]
        face_materials = np.asarray(appearance.face_materials, dtype=np.int64)
    if (face_materials < 0).any():  # faces without a material of their own get a plain grey one
        materials.append(
            {
                "name": f"{name}_material",
                "pbrMetallicRoughness": {
                    "baseColorFactor": [0.8, 0.8, 0.8, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.8,
                },
            }
        )
        face_materials = np.where(face_materials < 0, len(materials) - 1, face_materials)
    primitives = []
    for material in np.unique(face_materials):  # one primitive per material, sharing the attributes
        group = faces[face_materials == material]
        # 65535 is the primitive-restart value, forbidden as an index, hence "<" and not "<=".
        if n_vertices < 65535:
            indices = gltf_builder.add(
                group.astype(np.uint16).reshape(-1), "SCALAR", UNSIGNED_SHORT, ELEMENT_ARRAY_BUFFER
            )
        else:
            indices = gltf_builder.add(
                group.astype(np.uint32).reshape(-1), "SCALAR", UNSIGNED_INT, ELEMENT_ARRAY_BUFFER
            )
        primitives.append({"attributes": attributes, "indices": indices, "material": int(material), "mode": TRIANGLES})

    inverse_bind = np.linalg.inv(rig.bind_matrices)
    inverse_bind[:, 3, :] = (0.0, 0.0, 0.0, 1.0)  # exact affine last row (the validator checks it)
    # glTF matrices are column-major: store each transposed matrix row by row.
    ibm_accessor = gltf_builder.add(np.swapaxes(inverse_bind, 1, 2).astype(np.float32).reshape(-1, 16), "MAT4", FLOAT)

    # Joint node rest TRS: the motion's offsets (so an unanimated viewer shows the same skeleton as
    # the BVH) and the bind pose's local rotations.
    local_bind = _local_bind(rig)
    rest_translation = next(iter(clips.values())).offsets if clips else local_bind[:, :3, 3]
    rest_rotation = matrix_to_quaternion(local_bind[:, :3, :3])
    joint_node0 = 1
    nodes: list[dict] = [{"name": name, "mesh": 0, "skin": 0}]
    for j, joint_name in enumerate(rig.joint_names):
        node: dict = {"name": joint_name}
        translation = [float(x) for x in rest_translation[j]]
        rotation = [float(x) for x in rest_rotation[j]]
        if any(translation):
            node["translation"] = translation
        if rotation != [0.0, 0.0, 0.0, 1.0]:
            node["rotation"] = rotation
        children = [joint_node0 + int(c) for c in np.flatnonzero(rig.parents == j)]
        if children:
            node["children"] = children
        nodes.append(node)
    roots = [joint_node0 + int(r) for r in np.flatnonzero(rig.parents < 0)]
    if len(roots) > 1:
        # A skin's joints need a common root; an identity node keeps the world transforms unchanged.
        nodes.append({"name": "armature", "children": roots})
        roots = [len(nodes) - 1]
    skin: dict = {
        "name": f"{name}_skin",
        "inverseBindMatrices": ibm_accessor,
        "joints": [joint_node0 + j for j in range(n_joints)],
    }
    skin["skeleton"] = roots[0]

    animations = []
    for clip, clip_motion in clips.items():
        exact = np.arange(clip_motion.frames, dtype=np.float64) / clip_motion.fps
        times = exact.astype(np.float32)
        # Round up to the next float32 where rounding went below k / fps, so a reader counting
        # frames as floor(duration * fps) + 1 finds all of them (the shift is ~1e-7 s).
        low = times.astype(np.float64) < exact
        times[low] = np.nextafter(times[low], np.float32(np.inf))
        time_accessor = gltf_builder.add(times, "SCALAR", FLOAT, with_bounds=True)
        quaternions = _continuous_quaternions(clip_motion.local_rotations).astype(np.float32)
        translations = clip_motion.local_translations.astype(np.float32)
        samplers, channels = [], []
        for j in range(n_joints):
            for path, values, kind in (
                ("rotation", quaternions[:, j], "VEC4"),
                ("translation", translations[:, j], "VEC3"),
            ):
                output = gltf_builder.add(values, kind, FLOAT)
                samplers.append({"input": time_accessor, "output": output, "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": joint_node0 + j, "path": path}})
        animations.append({"name": clip, "samplers": samplers, "channels": channels})

    if appearance is not None and appearance.images:
        images = [{"bufferView": gltf_builder.add_bytes(data), "mimeType": mime} for data, mime in appearance.images]
    else:
        images = []
    binary = gltf_builder.binary()
    document: dict = {
        "asset": {"version": "2.0", "generator": "skelgen4d gltf_writer"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0, *roots]}],
        "nodes": nodes,
        "meshes": [{"name": name, "primitives": primitives}],
        "materials": materials,
        "skins": [skin],
        "accessors": gltf_builder.accessors,
        "bufferViews": gltf_builder.buffer_views,
        "buffers": [{"byteLength": len(binary)}],
    }
    if animations:
        document["animations"] = animations
    if images:
        document.update(images=images, textures=appearance.textures)
        if appearance.samplers:
            document["samplers"] = appearance.samplers
    return pack_glb(document, binary)


def pack_glb(document: dict, binary: bytes) -> bytes:
    """GLB container: 12-byte header, JSON chunk padded with spaces, BIN chunk padded with zeros."""
    text = json.dumps(document, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    binary += b"\x00" * ((-len(binary)) % 4)
    total = 12 + 8 + len(text) + (8 + len(binary) if binary else 0)
    out = [struct.pack("<4sII", GLB_MAGIC, 2, total), struct.pack("<II", len(text), CHUNK_JSON), text]
    if binary:
        out += [struct.pack("<II", len(binary), CHUNK_BIN), binary]
    return b"".join(out)


def write_skinned_glb(
    path: str | os.PathLike[str],
    rig: Rig,
    faces: np.ndarray,
    motion: SkeletonMotion | Mapping[str, SkeletonMotion] | None = None,
    appearance: Appearance | None = None,
    name: str = "skelgen4d",
    clip_name: str | None = None,
    normals: bool = True,
) -> Path:
    """Write ``rig``'s mesh, skin and motions as one skinned, animated glTF 2.0 binary.

    Parameters
    ----------
    path : target ``.glb`` (written atomically)
    rig : skeleton, bind matrices ``(J, 4, 4)``, rest vertices ``(N, 3)`` and weights ``(N, K)``;
        the 4 largest influences per vertex are kept and renormalised
    faces : (F, 3) int triangle indices into the rest vertices
    motion : one :class:`SkeletonMotion` (one clip named ``clip_name``, default ``name``), a mapping
        of clip name to motion (one animation per clip, all on the rig's joints in rig order), or
        None for a rest-pose file with no animation
    appearance : optional UVs (N, 2) TEXCOORD_0 and materials with their textures and images
        (from :func:`~skelgen4d.tasks.ingest.gltf_appearance.read_appearance`); one primitive per
        material. Without it: one grey material
    name : mesh, node and scene name
    clip_name : animation name when ``motion`` is a single motion
    normals : write area-weighted vertex normals as NORMAL

    Returns
    -------
    Path of the written file.
    """
    path = Path(path)
    write_bytes_atomic(
        path,
        build_skinned_glb(rig, faces, motion, appearance=appearance, name=name, clip_name=clip_name, normals=normals),
    )
    return path
