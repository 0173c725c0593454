"""Binary FBX reader: parse the node tree, build the object graph, evaluate skin and animation.

Pure numpy. Reads binary FBX 7.x (7100-7500; 7500 switched to 64-bit record headers); ASCII FBX
and FBX 6 are refused with an :class:`InputError`.

Evaluation follows the FBX SDK as ufbx implements it:

- a model's local transform is
  ``T * Roff * Rp * Rpre * R * Rpost^-1 * Rp^-1 * Soff * Sp * S * Sp^-1`` with ``R`` built from
  ``Lcl Rotation`` in the model's ``RotationOrder`` (FBX "XYZ" means ``R = Rz Ry Rx``) and
  pre/post rotations always in XYZ (ignored, with the order, when ``RotationActive`` is 0);
  ``InheritType`` RrSs / RSrs / Rrs decide how the parent's scale is inherited;
- properties not set on an object take their default from the ``Definitions`` property template;
- a skinned vertex is ``sum_c w_c * BoneWorld_c(t) * Transform_c * G * v``, where ``G`` is the
  mesh model's geometric transform and ``Transform_c`` is the cluster's *stored* ``Transform``,
  which files hold in bone space (``TransformLink^-1 @ MeshWorld_bind``; the SDK's API reports
  ``TransformLink @ stored``). The mesh model's own world transform is not applied. Skins of
  type ``DualQuaternion`` and ``Blend`` (per-vertex ``BlendWeights``) use dual-quaternion
  skinning mixed with linear by that weight;
- blend shapes (``BlendShapeChannel`` ``DeformPercent`` with in-between ``FullWeights``) are
  added to the control points before skinning;
- unskinned meshes are ``MeshWorld(t) * G * v``.

Vertex caches (``VertexCacheDeformer``) in PC2 format are read from the file the FBX names, confined
to the FBX's folder (:func:`.fbx_geometry.vertex_cache_points`). Not supported: Maya MC caches
(refused by name), NURBS and other non-mesh geometry, TCB tangents (their stored slopes are used as given), constraints.

The file is split along its layers: :mod:`.fbx_nodes` (binary records), :mod:`.fbx_scene` (objects,
connections, animation curves), :mod:`.fbx_geometry` (meshes, blend shapes, skins) and this module
(node transforms, evaluation, the file's rig). The public names of all four are importable from here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence
from ...models.transforms import (
    compose_trs,
    euler_to_matrix,
    nearest_rotation,
    transform_points,
)
from .base import ReadResult, SampleSpec, sample_window
from .fbx_geometry import (
    SkinData,
    blend_shape_offsets,
    mesh_points,
    read_skin,
    skin_points,
    triangulate_polygons,
    vertex_cache_points,
)
from .fbx_nodes import BINARY_MAGIC, KTIME_PER_SECOND, MAX_NODE_DEPTH, FbxNode, parse_fbx_nodes
from .fbx_scene import AnimCurve, AnimEvaluator, FbxObject, FbxScene, pick_stack, stack_range

__all__ = [
    "BINARY_MAGIC",
    "KTIME_PER_SECOND",
    "MAX_NODE_DEPTH",
    "AnimCurve",
    "AnimEvaluator",
    "FbxNode",
    "FbxObject",
    "FbxScene",
    "NodeTransforms",
    "SkinData",
    "blend_shape_offsets",
    "evaluate_nodes",
    "fbx_euler_to_matrix",
    "parse_fbx_nodes",
    "read_fbx",
    "read_skin",
    "skin_points",
    "stack_range",
    "triangulate_polygons",
]

READER_VERSION = 2  # 2: windows, no padding of short stacks, absurd values refused, PC2 vertex caches
# Bytes evaluation allocates per sampled frame: per model (TRS and matrices) and per control point
# (blend shape offsets, skinning temporaries, the float64 and float32 vertex arrays).
BYTES_PER_MODEL_FRAME = 1024
BYTES_PER_POINT_FRAME = 200


# --------------------------------------------------------------------------------------------
# Node transforms
# --------------------------------------------------------------------------------------------

# FBX RotationOrder enum -> axis application order (eEulerXYZ applies X first: R = Rz Ry Rx).
_ROTATION_ORDERS = ["XYZ", "XZY", "YZX", "YXZ", "ZXY", "ZYX", "XYZ"]  # 6 = spheric, read as XYZ
# FBX InheritType enum: 0 = RrSs (componentwise parent scale), 1 = RSrs (plain matrix product),
# 2 = Rrs (parent scale ignored, Maya segment scale compensation).
_INHERIT_COMPONENTWISE, _INHERIT_NORMAL, _INHERIT_IGNORE_SCALE = 0, 1, 2


def fbx_euler_to_matrix(angles_deg: np.ndarray, order: int | str = 0) -> np.ndarray:
    """(..., 3) FBX Euler angles (degrees, X Y Z components) -> (..., 3, 3) rotation matrices.

    ``order`` is the FBX ``RotationOrder`` (0 = eEulerXYZ ...) or its name: the axes in the
    order they are applied to a column vector, so ``"XYZ"`` is ``Rz @ Ry @ Rx``.
    """
    name = order if isinstance(order, str) else _ROTATION_ORDERS[int(order) if 0 <= int(order) < 7 else 0]
    outer_first = name[::-1]  # euler_to_matrix lists the outermost rotation first
    angles = np.asarray(angles_deg, dtype=np.float64)
    return euler_to_matrix(angles[..., ["XYZ".index(a) for a in outer_first]], outer_first)


def _trs_matrix(translation: np.ndarray, rotation: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(..., 4, 4) ``T @ R @ diag(S)``."""
    return compose_trs(translation, rotation, scale)


@dataclass
class NodeTransforms:
    """Evaluated model transforms over the sample times.

    Attributes
    ----------
    world : dict model id -> (T, 4, 4) node-to-world
    geometry : dict model id -> (4, 4) geometric transform (applies to the node's geometry only)
    parent : dict model id -> parent model id (or None)
    order : model ids, parents before children (depth-first, file order)
    """

    world: dict[int, np.ndarray]
    geometry: dict[int, np.ndarray]
    parent: dict[int, int | None]
    order: list[int]


def _model_parent(scene: FbxScene, model: FbxObject) -> int | None:
    for p in scene.parents(model.id, "Model"):
        return p.id
    return None


def evaluate_nodes(scene: FbxScene, anim: AnimEvaluator) -> NodeTransforms:
    """World transforms of every Model at ``anim.times`` (FBX transform chain and inheritance)."""
    models = scene.of_kind("Model")
    parent = {m.id: _model_parent(scene, m) for m in models}
    kids: dict[int | None, list[int]] = {}
    for m in models:
        p = parent[m.id] if parent[m.id] in parent else None
        parent[m.id] = p
        kids.setdefault(p, []).append(m.id)
    order: list[int] = []
    seen: set[int] = set()
    stack = list(reversed(kids.get(None, [])))
    while stack:  # iterative depth-first walk: parents before children, file order among siblings
        mid = stack.pop()
        if mid in seen:
            continue
        seen.add(mid)
        order.append(mid)
        stack.extend(reversed(kids.get(mid, [])))
    # Models caught in a parent cycle are unreachable from the roots: treat them as roots.
    for m in models:
        if m.id not in seen:
            parent[m.id] = None
            order.append(m.id)
            seen.add(m.id)

    world: dict[int, np.ndarray] = {}
    unscaled: dict[int, np.ndarray] = {}
    inherit_scale: dict[int, np.ndarray] = {}
    geometry: dict[int, np.ndarray] = {}
    for mid in order:
        m = scene.objects[mid]
        t, r, s = _local_trs(m, anim)
        p = parent[mid]
        mode = int(m.number("InheritType", _INHERIT_NORMAL))
        if p is None:
            world[mid] = _trs_matrix(t, r, s)
            unscaled[mid] = _trs_matrix(t, r, np.ones_like(s))
            inherit_scale[mid] = s
        elif mode in (_INHERIT_COMPONENTWISE, _INHERIT_IGNORE_SCALE):
            # ufbx / FBX SDK: the parent's scale scales the child's translation, and (RrSs only)
            # multiplies the child's scale component-wise instead of shearing through rotation.
            ps = inherit_scale[p]
            s2 = s * ps if mode == _INHERIT_COMPONENTWISE else s
            t2 = t * ps
            world[mid] = unscaled[p] @ _trs_matrix(t2, r, s2)
            unscaled[mid] = unscaled[p] @ _trs_matrix(t2, r, np.ones_like(s))
            inherit_scale[mid] = s2
        else:
            local = _trs_matrix(t, r, s)
            world[mid] = world[p] @ local
            unscaled[mid] = world[p] @ _trs_matrix(t, r, np.ones_like(s))
            inherit_scale[mid] = s
        gt = m.vec3("GeometricTranslation", (0, 0, 0))
        gr = m.vec3("GeometricRotation", (0, 0, 0))
        gs = m.vec3("GeometricScaling", (1, 1, 1))
        geometry[mid] = _trs_matrix(gt, fbx_euler_to_matrix(gr, "XYZ"), gs)
    return NodeTransforms(world, geometry, parent, order)


def _local_trs(m: FbxObject, anim: AnimEvaluator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local transform of a model as (T, 3) translation, (T, 3, 3) rotation, (T, 3) scale.

    ``M = T Roff Rp Rpre R Rpost^-1 Rp^-1 Soff Sp S Sp^-1`` has linear part ``Rtot diag(S)``, so it
    is exactly a TRS with translation ``T + Roff + Rp + Rtot (Soff + Sp - S Sp - Rp)``.
    """
    val = anim.values
    t = val(m, "Lcl Translation", (0.0, 0.0, 0.0))
    euler = val(m, "Lcl Rotation", (0.0, 0.0, 0.0))
    s = val(m, "Lcl Scaling", (1.0, 1.0, 1.0))
    rp = val(m, "RotationPivot", (0.0, 0.0, 0.0))
    roff = val(m, "RotationOffset", (0.0, 0.0, 0.0))
    sp = val(m, "ScalingPivot", (0.0, 0.0, 0.0))
    soff = val(m, "ScalingOffset", (0.0, 0.0, 0.0))
    # RotationActive=0 (or limits-only) means the file's pre/post rotations and rotation order
    # are to be ignored (FBX SDK semantics, followed by ufbx).
    use_rotation_space = bool(m.number("RotationActive", 1)) and not bool(m.number("RotationSpaceForLimitOnly", 0))
    if use_rotation_space:
        order = int(m.number("RotationOrder", 0))
        pre = fbx_euler_to_matrix(val(m, "PreRotation", (0.0, 0.0, 0.0)), "XYZ")
        post = fbx_euler_to_matrix(val(m, "PostRotation", (0.0, 0.0, 0.0)), "XYZ")
        rot = pre @ fbx_euler_to_matrix(euler, order) @ np.swapaxes(post, -1, -2)
    else:
        rot = fbx_euler_to_matrix(euler, "XYZ")
    inner = soff + sp - s * sp - rp
    trans = t + roff + rp + np.einsum("tij,tj->ti", rot, inner)
    return trans, rot, s


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


def _rigid(m: np.ndarray) -> np.ndarray:
    """(..., 4, 4) affine -> the nearest rigid transform (rotation by polar decomposition)."""
    out = np.zeros(m.shape)
    out[..., :3, :3] = nearest_rotation(m[..., :3, :3])
    out[..., :3, 3] = m[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


@dataclass
class _MeshPart:
    model: int
    name: str
    points: np.ndarray  # (N, 3) geometry-space control points, blend shapes at the first sample
    faces: np.ndarray  # (F, 3) local indices
    vertices: np.ndarray  # (T, N, 3) evaluated world positions
    skin: SkinData | None
    blend_animated: bool  # blend shape offsets change over the samples


def read_fbx(path: str | os.PathLike[str], spec: SampleSpec = SampleSpec()) -> ReadResult:
    """Read a binary FBX file and evaluate its meshes over one animation stack.

    Parameters
    ----------
    path : the ``.fbx`` file
    spec : sampling; ``spec.clip`` picks a stack by name or index (default: the first one).
        Samples are ``stack start + k / spec.fps`` in the file's absolute time.

    Returns
    -------
    ReadResult with ``reader="fbx"``: the world-space control points of every mesh (in model
    order, in the file's own axes and units), the skin as a :class:`Rig` and the joints'
    animation as a :class:`SkeletonMotion` when the file is skinned.

    Raises
    ------
    InputError
        For ASCII FBX, damaged or truncated files, absurd sizes and files without meshes.
    """
    source = str(path)
    _, nodes = parse_fbx_nodes(path)
    try:
        return _evaluate(FbxScene(nodes, source), spec)
    except InputError:
        raise
    except (ValueError, TypeError, IndexError, KeyError, AttributeError, np.linalg.LinAlgError) as exc:
        # Well-formed records holding nonsense (a string where numbers belong, arrays of the wrong
        # size) end up here; the Python error stays in the traceback's cause, not in the message.
        raise InputError(
            source, "malformed FBX content: a record holds values of the wrong type or size for what it describes"
        ) from exc


def _evaluate(scene: FbxScene, spec: SampleSpec) -> ReadResult:
    """Evaluate a parsed scene (see :func:`read_fbx`)."""
    source = scene.source
    stack = pick_stack(scene, spec.clip)
    start, stop = stack_range(stack)
    models = scene.of_kind("Model")
    geometries = [g for g in scene.of_kind("Geometry") if g.node.find("Vertices") is not None]
    point_count = sum(np.size(g.node.value("Vertices", ())) // 3 for g in geometries)
    bytes_per_frame = len(models) * BYTES_PER_MODEL_FRAME + point_count * BYTES_PER_POINT_FRAME
    if stack is None:  # a static file: its one pose
        times, available = np.array([start]), 1
    else:
        times, available = sample_window(source, start, stop, spec, bytes_per_frame)
    anim = AnimEvaluator(scene, stack, times)
    xf = evaluate_nodes(scene, anim)

    parts: list[_MeshPart] = []
    for model in scene.of_kind("Model"):
        for geom in scene.children(model.id, "Geometry"):
            if geom.subclass not in ("Mesh", "") or geom.node.find("Vertices") is None:
                continue
            points = mesh_points(scene, geom)
            pvi = geom.node.value("PolygonVertexIndex", np.zeros(0, np.int32))
            faces = triangulate_polygons(pvi, len(points), source)
            offsets = blend_shape_offsets(scene, geom, anim, len(points))
            cached = vertex_cache_points(scene, geom, times, len(points))
            if cached is not None:  # the cache holds the deformed points: they replace the control points
                offsets = cached - points[None]
            base = points if offsets is None else points[None] + offsets
            g = xf.geometry[model.id]
            fallback = xf.world[model.id] @ g
            skin = None
            for skin_obj in scene.children(geom.id, "Deformer", "Skin"):
                candidate = read_skin(scene, skin_obj, len(points), g)
                if candidate.bones:
                    skin = candidate
                    break
            if skin is not None:
                bone_world = np.stack([xf.world[b] for b in skin.bones], axis=1)
                verts = skin_points(base, skin, bone_world, fallback)
            else:
                verts = transform_points(fallback, base)  # (T, N, 3)
            rest = points if offsets is None else points + offsets[0]
            animated_blend = offsets is not None and bool(np.any(offsets != offsets[:1]))
            parts.append(_MeshPart(model.id, model.name, rest, faces, verts, skin, animated_blend))
    if not parts:
        raise InputError(source, "FBX file has no mesh geometry")

    offset = np.cumsum([0] + [len(p.points) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts], axis=1)
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offset[:-1])])
    sequence = MeshSequence(vertices, faces, times)
    sequence.check(source)

    rig = motion = None
    if any(p.skin is not None for p in parts):
        rig, motion = _build_rig(scene, xf, parts, spec.fps)
    return ReadResult(
        sequence=sequence,
        reader="fbx",
        reader_version=READER_VERSION,
        fps=spec.fps,
        rig=rig,
        motion=motion,
        clip=stack.name if stack is not None else None,
        frames_available=available,
    )


def _bind_pose_matrices(scene: FbxScene) -> dict[int, np.ndarray]:
    """Model id -> world matrix from the file's BindPose records (first one wins)."""
    out: dict[int, np.ndarray] = {}
    for pose in scene.of_kind("Pose"):
        if pose.subclass != "BindPose":
            continue
        for pn in pose.node.find_all("PoseNode"):
            nid, mat = pn.value("Node"), pn.value("Matrix")
            if isinstance(nid, int) and mat is not None and len(mat) == 16 and nid not in out:
                out[nid] = np.asarray(mat, dtype=np.float64).reshape(4, 4).T
    return out


# Joint key of the shared identity joint that carries meshes which never move.
_STATIC = -(2**63)


def _build_rig(scene: FbxScene, xf: NodeTransforms, parts: list[_MeshPart], fps: float) -> tuple[Rig, SkeletonMotion]:
    """The file's skin as a Rig over all sequence vertices, and the joints' SkeletonMotion.

    Joints are the cluster bones. Vertices of unskinned meshes (and unweighted vertices of
    skinned ones) are bound rigidly: to their nearest bone ancestor when they move rigidly with
    it, else to one shared ``__static__`` joint (identity, for meshes that do not move), else to
    an extra joint for their own mesh node. So the Rig's LBS reproduces the sequence wherever the
    file uses linear skinning and no animated blend shapes.
    """
    bind: dict[int, np.ndarray] = {}
    for p in parts:
        if p.skin is not None:
            for bone, link in zip(p.skin.bones, p.skin.bind_to_world):
                bind.setdefault(bone, link)
    skin_bones = set(bind)
    pose = _bind_pose_matrices(scene)
    extra: list[int] = []
    inexact: list[str] = []

    def nearest_joint(mid: int | None) -> int | None:
        while mid is not None:
            if mid in skin_bones:
                return mid
            mid = xf.parent.get(mid)
        return None

    def rigid_binding(model: int, model_bind: np.ndarray) -> tuple[int, np.ndarray]:
        """(joint, rest-from-geometry matrix) for points that follow ``model`` rigidly."""
        g = xf.geometry[model]
        j = nearest_joint(xf.parent.get(model))
        if j is not None:
            rel = np.linalg.solve(xf.world[j], xf.world[model])
            if np.allclose(rel, rel[:1], rtol=1e-6, atol=1e-6 * max(1.0, float(np.abs(rel[0, :3, 3]).max()))):
                return j, bind[j] @ rel[0] @ g
        world_m = xf.world[model]
        if np.allclose(world_m, world_m[:1], rtol=1e-6, atol=1e-6 * max(1.0, float(np.abs(world_m[0, :3, 3]).max()))):
            if _STATIC not in bind:
                bind[_STATIC] = np.eye(4)
                extra.append(_STATIC)
            return _STATIC, world_m[0] @ g
        if model not in bind:
            bind[model] = model_bind
            extra.append(model)
        return model, bind[model] @ g

    rest_parts, idx_parts, w_parts = [], [], []
    methods = set()
    for p in parts:
        n = len(p.points)
        homo = np.concatenate([p.points, np.ones((n, 1))], axis=1)
        if p.skin is None:
            j, rest_m = rigid_binding(p.model, pose.get(p.model, xf.world[p.model][0]))
            rest_parts.append(homo @ rest_m[:3].T)
            idx_parts.append(np.full((n, 1), j, dtype=np.int64))
            w_parts.append(np.ones((n, 1)))
            continue
        skin = p.skin
        methods.add(skin.method)
        # Bind-pose mesh: geometry through the first cluster (bone bind @ geometry-to-bone).
        c0 = int(skin.influence[np.argmax(skin.weight.sum(axis=1) > 0), 0]) if skin.weight.any() else 0
        rest_m = bind[skin.bones[c0]] @ skin.geometry_to_bone[c0]
        for c, bone in enumerate(skin.bones):
            if not np.allclose(
                bind[bone] @ skin.geometry_to_bone[c], rest_m, atol=1e-5 * max(1.0, float(np.abs(rest_m).max()))
            ):
                inexact.append(f"{p.name}:{scene.objects[bone].name}")
        rest = homo @ rest_m[:3].T
        total = skin.weight.sum(axis=1)
        w = skin.weight / np.where(total > 0, total, 1.0)[:, None]
        joint_idx = np.asarray(skin.bones, dtype=np.int64)[skin.influence]
        if (total <= 0).any():
            # Unweighted vertices follow the mesh node, whose bind world is rest_m @ G^-1.
            j, rest_fallback = rigid_binding(p.model, rest_m @ np.linalg.inv(xf.geometry[p.model]))
            none = total <= 0
            rest[none] = homo[none] @ rest_fallback[:3].T
            joint_idx[none] = j
            w[none] = 0.0
            w[none, 0] = 1.0
        rest_parts.append(rest)
        idx_parts.append(joint_idx)
        w_parts.append(w)

    # Joint order: depth-first over the node tree, so parents come before children.
    joints = [m for m in xf.order if m in bind] + ([_STATIC] if _STATIC in bind else [])

    def name(m: int) -> str:
        return "__static__" if m == _STATIC else scene.objects[m].name

    index = {m: i for i, m in enumerate(joints)}

    def joint_parent(m: int) -> int:
        q = xf.parent.get(m)
        while q is not None:
            if q in index:
                return index[q]
            q = xf.parent.get(q)
        return -1

    parents = np.array([joint_parent(m) for m in joints], dtype=np.int32)
    k = max(a.shape[1] for a in idx_parts)
    n_total = sum(len(a) for a in idx_parts)
    weight_indices = np.zeros((n_total, k), dtype=np.int32)
    weights = np.zeros((n_total, k), dtype=np.float32)
    row = 0
    lookup = np.vectorize(index.__getitem__, otypes=[np.int64])
    for ji, w in zip(idx_parts, w_parts):
        n = len(ji)
        weight_indices[row : row + n, : ji.shape[1]] = np.where(w > 0, lookup(ji), 0)
        weights[row : row + n, : w.shape[1]] = w
        row += n
    bind_matrices = np.stack([bind[m] for m in joints])
    # The motion carries rigid joint transforms only, so fold each joint's constant scale (an
    # armature scale, say) into its bind matrix: G_rigid K B^-1 = G_rigid (B K^-1)^-1 keeps the
    # LBS exact. A joint whose scale changes over time cannot be represented (exact at the first
    # sample only); such joints are listed in ``extra``.
    n_t = len(next(iter(xf.world.values())))
    world_full = np.stack(
        [np.broadcast_to(np.eye(4), (n_t, 4, 4)) if m == _STATIC else xf.world[m] for m in joints], axis=1
    )
    world = _rigid(world_full)
    residual = np.linalg.solve(world, world_full)
    # Relative tolerance well above float32 noise in the file's matrices.
    spread = np.abs(residual - residual[:1]).max(axis=(0, 2, 3))
    steady = spread <= 1e-4 * np.abs(residual[0]).max(axis=(1, 2))
    bind_matrices = bind_matrices @ np.linalg.inv(residual[0])
    scaled = [name(joints[j]) for j in np.flatnonzero(~steady)]
    info = {"skinning": ",".join(sorted(methods))}
    if extra:
        info["rigid_joints"] = ",".join(name(m) for m in extra)
    if scaled:
        info["animated_scale_joints"] = ",".join(scaled[:20])
    if inexact:
        info["inexact_bind"] = ",".join(inexact[:20])
    if any(p.blend_animated for p in parts):
        # The rest mesh holds the blend shapes as they are at the first sample.
        info["animated_blend_shapes"] = ",".join(p.name for p in parts if p.blend_animated)
    rig = Rig(
        joint_names=[name(m) for m in joints],
        parents=parents,
        bind_matrices=bind_matrices,
        rest_vertices=np.concatenate(rest_parts),
        weight_indices=weight_indices,
        weights=weights,
        method="source",
        extra=info,
    )

    # Motion: rigid parts of the joints' world transforms; local = parent^-1 @ world.
    bind_rigid = _rigid(bind_matrices)
    local = world.copy()
    rest_local = bind_rigid.copy()
    has_parent = parents >= 0
    if has_parent.any():
        pw = world[:, parents[has_parent]]
        local[:, has_parent] = np.linalg.solve(pw, world[:, has_parent])
        rest_local[has_parent] = np.linalg.solve(bind_rigid[parents[has_parent]], bind_rigid[has_parent])
    motion = SkeletonMotion(
        joint_names=rig.joint_names,
        parents=parents,
        offsets=rest_local[:, :3, 3],
        local_rotations=local[..., :3, :3],
        local_translations=local[..., :3, 3],
        fps=fps,
    )
    return rig, motion
