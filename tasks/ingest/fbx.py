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

Not supported: vertex caches (``VertexCacheDeformer``: the rest mesh is returned), NURBS and
other non-mesh geometry, TCB tangents (their stored slopes are used as given), constraints.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...data_schemas.errors import InputError
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence
from ...models.transforms import (
    compose_trs,
    euler_to_matrix,
    matrix_to_quaternion,
    nearest_rotation,
    quaternion_to_matrix,
    transform_points,
)
from .base import ReadResult, SampleSpec, guard_allocation, sample_times

READER_VERSION = 1

# FBX time unit: ticks per second (FbxTime, FBX 7.x).
KTIME_PER_SECOND = 46186158000

BINARY_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
MAX_NODE_DEPTH = 64

# Array property type code -> (numpy dtype, bytes per item).
_ARRAY_TYPES: dict[str, tuple[str, int]] = {
    "f": ("<f4", 4),
    "d": ("<f8", 8),
    "l": ("<i8", 8),
    "i": ("<i4", 4),
    "b": ("u1", 1),
}
# Scalar property type code -> struct format.
_SCALAR_TYPES: dict[str, str] = {"Y": "<h", "C": "?", "I": "<i", "F": "<f", "D": "<d", "L": "<q"}


# --------------------------------------------------------------------------------------------
# Binary node tree
# --------------------------------------------------------------------------------------------


@dataclass
class FbxNode:
    """One record of the FBX node tree: a name, its property values and its children."""

    name: str
    props: list[Any]
    children: list[FbxNode] = field(default_factory=list)

    def find(self, name: str) -> FbxNode | None:
        """First child called ``name``, or None."""
        for child in self.children:
            if child.name == name:
                return child
        return None

    def find_all(self, name: str) -> list[FbxNode]:
        return [child for child in self.children if child.name == name]

    def value(self, name: str, default: Any = None) -> Any:
        """First property of the first child called ``name`` (``default`` when absent)."""
        child = self.find(name)
        if child is None or not child.props:
            return default
        return child.props[0]


class _BinaryReader:
    """Recursive-descent parser over the whole file's bytes, raising InputError on any damage."""

    def __init__(self, data: bytes, source: str):
        self.data = data
        self.source = source
        self.size = len(data)

    def fail(self, problem: str) -> InputError:
        return InputError(self.source, problem)

    def parse(self) -> tuple[int, list[FbxNode]]:
        data = self.data
        if len(data) < 27 or not data.startswith(BINARY_MAGIC):
            raise self.fail("not a binary FBX file (bad magic)")
        version = struct.unpack_from("<I", data, 23)[0]
        if not 7000 <= version < 8000:
            raise self.fail(f"unsupported FBX version {version} (only 7.x binary files are read)")
        # 7500 widened the record header's offsets and counts from 32 to 64 bits.
        self.header = struct.Struct("<QQQB" if version >= 7500 else "<IIIB")
        nodes: list[FbxNode] = []
        offset = 27
        while True:
            if offset + self.header.size > self.size:
                raise self.fail(f"truncated file: ends at byte {self.size} without the end-of-records marker")
            node, offset = self._node(offset, 0)
            if node is None:
                break
            nodes.append(node)
        if not nodes:
            raise self.fail("empty FBX file: no top-level records")
        return version, nodes

    def _node(self, offset: int, depth: int) -> tuple[FbxNode | None, int]:
        """Parse the record at ``offset``: (node or None for the null terminator, end offset)."""
        if depth > MAX_NODE_DEPTH:
            raise self.fail(f"node nesting deeper than {MAX_NODE_DEPTH} at byte {offset}")
        if offset + self.header.size > self.size:
            raise self.fail(f"truncated file: record header at byte {offset} runs past the end ({self.size} bytes)")
        end, num_props, props_len, name_len = self.header.unpack_from(self.data, offset)
        if end == 0 and num_props == 0 and props_len == 0 and name_len == 0:
            return None, offset + self.header.size  # null record: a header of zeros
        pos = offset + self.header.size
        if end > self.size or end < pos + name_len + props_len:
            raise self.fail(f"record at byte {offset} has an out-of-range end offset {end} (file is {self.size} bytes)")
        name = self.data[pos : pos + name_len].decode("latin-1")
        pos += name_len
        props_end = pos + props_len
        if num_props > props_len:
            raise self.fail(f"record {name!r} at byte {offset} claims {num_props} properties in {props_len} bytes")
        props = []
        for _ in range(num_props):
            value, pos = self._prop(pos, props_end, name)
            props.append(value)
        if pos != props_end:
            raise self.fail(f"record {name!r} at byte {offset}: property list length mismatch")
        children: list[FbxNode] = []
        while pos < end:
            child, pos = self._node(pos, depth + 1)
            if child is None:
                break
            children.append(child)
        if pos != end:
            raise self.fail(f"record {name!r} at byte {offset}: children end at {pos}, record says {end}")
        return FbxNode(name, props, children), end

    def _prop(self, pos: int, limit: int, owner: str) -> tuple[Any, int]:
        """Parse one property value starting at ``pos`` (not past ``limit``)."""
        data = self.data
        if pos >= limit:
            raise self.fail(f"record {owner!r}: property data runs past its list at byte {pos}")
        code = chr(data[pos])
        pos += 1
        if code in _SCALAR_TYPES:
            fmt = _SCALAR_TYPES[code]
            size = struct.calcsize(fmt)
            if pos + size > limit:
                raise self.fail(f"record {owner!r}: truncated {code} property at byte {pos}")
            return struct.unpack_from(fmt, data, pos)[0], pos + size
        if code in _ARRAY_TYPES:
            if pos + 12 > limit:
                raise self.fail(f"record {owner!r}: truncated array header at byte {pos}")
            count, encoding, comp_len = struct.unpack_from("<III", data, pos)
            pos += 12
            dtype, item = _ARRAY_TYPES[code]
            guard_allocation(self.source, count, item, f"array element ({owner})")
            if pos + comp_len > limit:
                raise self.fail(f"record {owner!r}: array data at byte {pos} runs past the end ({comp_len} bytes)")
            raw = data[pos : pos + comp_len]
            if encoding == 1 and count == 0:
                raw = b""  # decompress(max_length=0) would mean "no limit"
            elif encoding == 1:
                try:
                    # Cap the output so a zip bomb cannot exceed the declared size.
                    inflater = zlib.decompressobj()
                    raw = inflater.decompress(raw, count * item)
                except zlib.error as exc:
                    raise self.fail(f"record {owner!r}: corrupt zlib array data at byte {pos} ({exc})") from exc
            elif encoding != 0:
                raise self.fail(f"record {owner!r}: unknown array encoding {encoding} at byte {pos}")
            if len(raw) != count * item:
                raise self.fail(f"record {owner!r}: array holds {len(raw)} bytes, expected {count * item}")
            arr = np.frombuffer(raw, dtype=dtype, count=count)
            return (arr.astype(bool) if code == "b" else arr.copy()), pos + comp_len
        if code in ("S", "R"):
            if pos + 4 > limit:
                raise self.fail(f"record {owner!r}: truncated string header at byte {pos}")
            length = struct.unpack_from("<I", data, pos)[0]
            pos += 4
            if pos + length > limit:
                raise self.fail(f"record {owner!r}: string at byte {pos} runs past the end ({length} bytes)")
            raw = bytes(data[pos : pos + length])
            return (raw.decode("utf-8", errors="replace") if code == "S" else raw), pos + length
        raise self.fail(f"record {owner!r}: unknown property type {code!r} at byte {pos - 1}")


def parse_fbx_nodes(path: str | os.PathLike[str]) -> tuple[int, list[FbxNode]]:
    """Read a binary FBX file's node tree.

    Returns
    -------
    version : int, e.g. 7400
    nodes : the top-level records (``FBXHeaderExtension``, ``Objects``, ``Connections``...)
    """
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(source, f"cannot read file ({exc.strerror or exc})") from exc
    if not data:
        raise InputError(source, "empty file")
    head = data[:1024].lstrip(b"\xef\xbb\xbf \t\r\n")
    if not data.startswith(BINARY_MAGIC[:18]) and (head.startswith(b";") or b"FBXHeaderExtension" in head):
        raise InputError(source, "ASCII FBX is not supported (only binary FBX files are read)")
    return _BinaryReader(data, source).parse()


# --------------------------------------------------------------------------------------------
# Object graph
# --------------------------------------------------------------------------------------------


@dataclass
class FbxObject:
    """An entry of ``Objects``: ``Model``, ``Geometry``, ``Deformer``, ``AnimationCurve``..."""

    id: int
    kind: str
    name: str
    subclass: str
    node: FbxNode
    props: dict[str, list[Any]]
    template: dict[str, list[Any]]

    def prop(self, name: str, default: Any = None) -> list[Any] | None:
        """Values of property ``name``: the object's own, else its template's, else ``default``."""
        if name in self.props:
            return self.props[name]
        if name in self.template:
            return self.template[name]
        return default

    def vec3(self, name: str, default: tuple[float, float, float]) -> np.ndarray:
        values = self.prop(name)
        if values is None or len(values) < 3:
            return np.asarray(default, dtype=np.float64)
        return np.asarray(values[:3], dtype=np.float64)

    def number(self, name: str, default: float) -> float:
        values = self.prop(name)
        if not values or not isinstance(values[0], (int, float)):
            return float(default)
        return float(values[0])


def _properties70(node: FbxNode | None) -> dict[str, list[Any]]:
    """``Properties70`` children ``P: name, type, label, flags, values...`` -> {name: values}."""
    out: dict[str, list[Any]] = {}
    if node is None:
        return out
    props = node.find("Properties70")
    if props is None:
        return out
    for p in props.children:
        if p.name == "P" and p.props and isinstance(p.props[0], str):
            out.setdefault(p.props[0], list(p.props[4:]))
    return out


def _split_name(raw: Any) -> tuple[str, str]:
    """``"joint1\\x00\\x01Model"`` -> ("joint1", "Model")."""
    text = raw if isinstance(raw, str) else str(raw)
    if "\x00\x01" in text:
        name, cls = text.split("\x00\x01", 1)
        return name, cls
    if "::" in text:  # ASCII-style names, kept for robustness
        cls, name = text.split("::", 1)
        return name, cls
    return text, ""


class FbxScene:
    """Objects, templates and connections of one file, with the lookups evaluation needs."""

    def __init__(self, nodes: list[FbxNode], source: str):
        self.source = source
        top = {n.name: n for n in reversed(nodes)}
        objects = top.get("Objects")
        if objects is None:
            raise InputError(source, "FBX file has no Objects section")
        templates = self._templates(top.get("Definitions"))
        self.objects: dict[int, FbxObject] = {}
        self.order: list[int] = []
        for node in objects.children:
            if len(node.props) < 2 or not isinstance(node.props[0], int):
                continue
            name, _ = _split_name(node.props[1])
            sub = node.props[2] if len(node.props) > 2 and isinstance(node.props[2], str) else ""
            obj = FbxObject(
                node.props[0], node.name, name, sub, node, _properties70(node), templates.get(node.name, {})
            )
            if obj.id not in self.objects:
                self.order.append(obj.id)
            self.objects[obj.id] = obj
        # Connections: child -> parents (OO) and child -> [(parent, property)] (OP), in file order.
        self.oo_parents: dict[int, list[int]] = {}
        self.oo_children: dict[int, list[int]] = {}
        self.op_parents: dict[int, list[tuple[int, str]]] = {}
        self.op_children: dict[int, list[tuple[int, str]]] = {}
        conns = top.get("Connections")
        for c in conns.children if conns is not None else []:
            if c.name != "C" or len(c.props) < 3 or not isinstance(c.props[1], int) or not isinstance(c.props[2], int):
                continue
            kind, child, parent = c.props[0], c.props[1], c.props[2]
            if kind == "OO":
                self.oo_parents.setdefault(child, []).append(parent)
                self.oo_children.setdefault(parent, []).append(child)
            elif kind == "OP" and len(c.props) > 3:
                self.op_parents.setdefault(child, []).append((parent, str(c.props[3])))
                self.op_children.setdefault(parent, []).append((child, str(c.props[3])))

    @staticmethod
    def _templates(definitions: FbxNode | None) -> dict[str, dict[str, list[Any]]]:
        """Per object type, the default property values of its ``PropertyTemplate``."""
        out: dict[str, dict[str, list[Any]]] = {}
        if definitions is None:
            return out
        for otype in definitions.find_all("ObjectType"):
            if not otype.props:
                continue
            merged: dict[str, list[Any]] = {}
            for tmpl in otype.find_all("PropertyTemplate"):
                # One template per type in practice (FbxNode, FbxAnimStack...); merge if several.
                for k, v in _properties70(tmpl).items():
                    merged.setdefault(k, v)
            out[str(otype.props[0])] = merged
        return out

    def children(self, obj_id: int, kind: str | None = None, subclass: str | None = None) -> list[FbxObject]:
        """OO children of ``obj_id`` (objects connected to it), optionally filtered by type."""
        out = []
        for cid in self.oo_children.get(obj_id, []):
            obj = self.objects.get(cid)
            if (
                obj is not None
                and (kind is None or obj.kind == kind)
                and (subclass is None or obj.subclass == subclass)
            ):
                out.append(obj)
        return out

    def parents(self, obj_id: int, kind: str | None = None) -> list[FbxObject]:
        """OO parents of ``obj_id`` (objects it is connected to), optionally filtered by type."""
        out = []
        for pid in self.oo_parents.get(obj_id, []):
            obj = self.objects.get(pid)
            if obj is not None and (kind is None or obj.kind == kind):
                out.append(obj)
        return out

    def of_kind(self, kind: str, subclass: str | None = None) -> list[FbxObject]:
        """All objects of a type, in file order."""
        out = []
        for oid in self.order:
            obj = self.objects[oid]
            if obj.kind == kind and (subclass is None or obj.subclass == subclass):
                out.append(obj)
        return out


# --------------------------------------------------------------------------------------------
# Animation curves
# --------------------------------------------------------------------------------------------

# KeyAttrFlags bits (FbxAnimCurveDef).
_INTERP_CONSTANT = 0x00000002
_INTERP_LINEAR = 0x00000004
_INTERP_CUBIC = 0x00000008
_CONSTANT_NEXT = 0x00000100
_WEIGHTED_RIGHT = 0x01000000
_WEIGHTED_NEXT_LEFT = 0x02000000
_DEFAULT_TANGENT_WEIGHT = 1.0 / 3.0


@dataclass
class AnimCurve:
    """One animated scalar: keys, values and per-key interpolation.

    Attributes
    ----------
    times : (K,) float64 seconds, ascending
    values : (K,) float64
    flags : (K,) int64, KeyAttrFlags expanded to one entry per key
    slopes : (K, 2) float64, right slope of key k and left slope of key k+1 (value per second)
    weights : (K, 2) float64, the matching tangent weights (fraction of the key interval)
    """

    times: np.ndarray
    values: np.ndarray
    flags: np.ndarray
    slopes: np.ndarray
    weights: np.ndarray

    @classmethod
    def from_object(cls, obj: FbxObject, source: str) -> AnimCurve | None:
        node = obj.node
        key_time = node.value("KeyTime")
        key_value = node.value("KeyValueFloat")
        if key_value is None:
            key_value = node.value("KeyValueDouble")
        if key_time is None or key_value is None or len(key_time) == 0:
            return None
        if len(key_time) != len(key_value):
            raise InputError(source, f"animation curve {obj.id}: {len(key_time)} key times but {len(key_value)} values")
        count = len(key_time)
        times = np.asarray(key_time, dtype=np.int64).astype(np.float64) / KTIME_PER_SECOND
        values = np.asarray(key_value, dtype=np.float64)
        flags_raw = np.asarray(node.value("KeyAttrFlags", np.array([_INTERP_LINEAR])), dtype=np.int64)
        data_raw = np.asarray(node.value("KeyAttrDataFloat", np.zeros(4, np.float32)), dtype=np.float32)
        refs = np.asarray(node.value("KeyAttrRefCount", np.array([count])), dtype=np.int64)
        # Attributes are shared: attribute a applies to the next refs[a] keys.
        n_attr = min(len(flags_raw), len(refs), len(data_raw) // 4)
        if n_attr == 0:
            attr_of_key = np.zeros(count, dtype=np.int64)
            flags_raw, data_raw = np.array([_INTERP_LINEAR]), np.zeros(4, np.float32)
        else:
            attr_of_key = np.repeat(np.arange(n_attr), np.clip(refs[:n_attr], 0, None))
            if len(attr_of_key) < count:  # short ref counts: the last attribute continues
                attr_of_key = np.concatenate([attr_of_key, np.full(count - len(attr_of_key), n_attr - 1)])
            attr_of_key = attr_of_key[:count]
        flags = flags_raw[attr_of_key]
        data = data_raw[: 4 * max(n_attr, 1)].reshape(-1, 4)[attr_of_key]
        slopes = data[:, :2].astype(np.float64)
        # Tangent weights are two int16 (x 1/9999) packed into the third float's bits.
        packed = data[:, 2].copy().view(np.int32).astype(np.int64)
        w_right = (packed & 0xFFFF).astype(np.int16).astype(np.float64) / 9999.0
        w_left = ((packed >> 16) & 0xFFFF).astype(np.int16).astype(np.float64) / 9999.0
        # 1/3 (the unweighted default) cannot be stored in 1/9999 steps: writers store 3332 or
        # 3333. Snapping those back to 1/3 matches the authoring tool (3ds Max reference frames
        # agree to 1e-6 instead of 4e-5 of the bounding box).
        w_right = np.where(np.abs(w_right - _DEFAULT_TANGENT_WEIGHT) < 1.5e-4, _DEFAULT_TANGENT_WEIGHT, w_right)
        w_left = np.where(np.abs(w_left - _DEFAULT_TANGENT_WEIGHT) < 1.5e-4, _DEFAULT_TANGENT_WEIGHT, w_left)
        weights = np.stack(
            [
                np.where(flags & _WEIGHTED_RIGHT, w_right, _DEFAULT_TANGENT_WEIGHT),
                np.where(flags & _WEIGHTED_NEXT_LEFT, w_left, _DEFAULT_TANGENT_WEIGHT),
            ],
            axis=1,
        )
        order = np.argsort(times, kind="stable")
        return cls(times[order], values[order], flags[order], slopes[order], weights[order])

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """(T,) values at times ``t`` (seconds); constant extrapolation outside the keys."""
        t = np.asarray(t, dtype=np.float64)
        k = len(self.times)
        if k == 1:
            return np.full(t.shape, self.values[0])
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, k - 2)
        t0, t1 = self.times[i], self.times[i + 1]
        v0, v1 = self.values[i], self.values[i + 1]
        dt = t1 - t0
        safe_dt = np.where(dt > 0, dt, 1.0)
        u = np.clip((t - t0) / safe_dt, 0.0, 1.0)
        flags = self.flags[i]
        out = v0 + (v1 - v0) * u  # linear
        cubic = (flags & _INTERP_CUBIC) != 0
        if cubic.any():
            # Bezier segment with control points at (w_r*dt, slope_r*w_r*dt) after key i and
            # (-w_l*dt, -slope_l*w_l*dt) before key i+1; solve x(s) = u for the curve parameter s.
            w_r = np.clip(self.weights[i, 0], 0.0, 1.0)
            w_l = np.clip(self.weights[i, 1], 0.0, 1.0)
            x1, x2 = w_r, 1.0 - w_l
            y1 = v0 + self.slopes[i, 0] * w_r * dt
            y2 = v1 - self.slopes[i, 1] * w_l * dt
            s = _solve_bezier_x(x1, x2, u)
            r = 1.0 - s
            bez = r**3 * v0 + 3 * r * r * s * y1 + 3 * r * s * s * y2 + s**3 * v1
            out = np.where(cubic, bez, out)
        const = (flags & _INTERP_CONSTANT) != 0
        if const.any():
            held = np.where(flags & _CONSTANT_NEXT, v1, v0)
            out = np.where(const, np.where(u >= 1.0, v1, held), out)
        # Exactly on or outside the keys, the key value itself.
        out = np.where(t <= self.times[0], self.values[0], out)
        out = np.where(t >= self.times[-1], self.values[-1], out)
        return out


def _solve_bezier_x(x1: np.ndarray, x2: np.ndarray, u: np.ndarray, iterations: int = 48) -> np.ndarray:
    """Parameter s in [0, 1] with ``3(1-s)^2 s x1 + 3(1-s) s^2 x2 + s^3 = u`` (bisection; x is monotone)."""
    lo = np.zeros_like(u)
    hi = np.ones_like(u)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        r = 1.0 - mid
        x = 3 * r * r * mid * x1 + 3 * r * mid * mid * x2 + mid**3
        below = x < u
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


class AnimEvaluator:
    """Property values over time for one animation stack (all its layers)."""

    def __init__(self, scene: FbxScene, stack: FbxObject | None, times: np.ndarray):
        self.scene = scene
        self.times = times
        self._curves: dict[int, AnimCurve | None] = {}
        # (object id, property) -> [(layer weight, blend mode, curve node), ...] in layer order.
        self.bindings: dict[tuple[int, str], list[tuple[float, int, FbxObject]]] = {}
        if stack is None:
            return
        for layer in scene.children(stack.id, "AnimationLayer"):
            weight = layer.number("Weight", 100.0) / 100.0
            mode = int(layer.number("BlendMode", 0))
            if layer.number("Mute", 0):
                continue
            for cnode in scene.children(layer.id, "AnimationCurveNode"):
                for target, prop in scene.op_parents.get(cnode.id, []):
                    self.bindings.setdefault((target, prop), []).append((weight, mode, cnode))

    def _curve(self, obj_id: int) -> AnimCurve | None:
        if obj_id not in self._curves:
            obj = self.scene.objects.get(obj_id)
            self._curves[obj_id] = AnimCurve.from_object(obj, self.scene.source) if obj is not None else None
        return self._curves[obj_id]

    def _curve_node_values(self, cnode: FbxObject, static: np.ndarray) -> np.ndarray:
        """(T, C) channel values of a curve node: its curves, else its own ``d|X`` defaults."""
        channels = [k for k in cnode.props if k.startswith("d|")]
        curves = {prop: cid for cid, prop in self.scene.op_children.get(cnode.id, [])}
        out = np.broadcast_to(static, (len(self.times), static.shape[0])).copy()
        for c in range(static.shape[0]):
            # Channels are named d|X, d|Y, d|Z (vectors) or d|<Property> (scalars): take them in order.
            name = channels[c] if c < len(channels) else None
            cid = curves.get(name) if name is not None else None
            if cid is None and name is None and c < len(curves):
                cid = list(curves.values())[c]
            curve = self._curve(cid) if cid is not None else None
            if curve is not None:
                out[:, c] = curve.evaluate(self.times)
            elif name is not None and cnode.props[name] and isinstance(cnode.props[name][0], (int, float)):
                out[:, c] = float(cnode.props[name][0])
        return out

    def values(self, obj: FbxObject, prop: str, default: tuple[float, ...]) -> np.ndarray:
        """(T, len(default)) values of ``obj.prop`` over the sample times."""
        raw = obj.prop(prop)
        static = np.asarray(default, dtype=np.float64)
        if raw is not None:
            nums = [float(v) for v in raw if isinstance(v, (int, float))]
            if len(nums) >= len(default):
                static = np.asarray(nums[: len(default)], dtype=np.float64)
        out = np.broadcast_to(static, (len(self.times), static.shape[0])).copy()
        for i, (weight, mode, cnode) in enumerate(self.bindings.get((obj.id, prop), [])):
            layer_values = self._curve_node_values(cnode, static)
            if i == 0:
                out = layer_values
            elif mode == 0:  # additive layer
                out = out + weight * layer_values
            else:  # override layers blend towards their value by the layer weight
                out = out + weight * (layer_values - out)
        return out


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
        elif mode == _INHERIT_COMPONENTWISE or mode == _INHERIT_IGNORE_SCALE:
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
# Geometry, blend shapes and skin
# --------------------------------------------------------------------------------------------


def triangulate_polygons(polygon_vertex_index: np.ndarray, num_points: int, source: str) -> np.ndarray:
    """Fan-triangulate FBX ``PolygonVertexIndex`` (negative = last corner, stored as ``~index``).

    Parameters
    ----------
    polygon_vertex_index : (I,) int, corners of all polygons
    num_points : control point count, for the range check

    Returns
    -------
    (F, 3) int64 triangles in polygon order; polygons with fewer than three corners are dropped
    """
    pvi = np.asarray(polygon_vertex_index, dtype=np.int64)
    if pvi.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    corners = np.where(pvi < 0, ~pvi, pvi)
    if corners.max() >= num_points:
        raise InputError(
            source, f"polygon vertex index {int(corners.max())} out of range (mesh has {num_points} points)"
        )
    ends = np.flatnonzero(pvi < 0)
    if ends.size == 0 or ends[-1] != pvi.size - 1:
        # A trailing polygon without its end marker still counts as closed.
        ends = np.append(ends, pvi.size - 1)
    starts = np.concatenate([[0], ends[:-1] + 1])
    sizes = ends - starts + 1
    tris: list[np.ndarray] = []
    poly_of_tri: list[np.ndarray] = []
    for size in np.unique(sizes):
        if size < 3:
            continue
        group = np.flatnonzero(sizes == size)
        first = starts[group][:, None]
        k = np.arange(1, size - 1)[None, :]
        tri = np.stack([np.broadcast_to(first, (group.size, size - 2)), first + k, first + k + 1], axis=-1)
        tris.append(corners[tri.reshape(-1, 3)])
        poly_of_tri.append(np.repeat(group, size - 2))
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    faces = np.concatenate(tris)
    # Restore polygon order (the loop went by polygon size).
    return faces[np.argsort(np.concatenate(poly_of_tri), kind="stable")]


def _mesh_points(scene: FbxScene, geom: FbxObject) -> np.ndarray:
    """(N, 3) float64 control points of a Geometry."""
    verts = geom.node.value("Vertices")
    if verts is None:
        return np.zeros((0, 3))
    verts = np.asarray(verts, dtype=np.float64)
    if verts.size % 3:
        raise InputError(scene.source, f"geometry {geom.name!r}: Vertices length {verts.size} is not a multiple of 3")
    return verts.reshape(-1, 3)


def _number_of(obj: FbxObject, name: str, default: float) -> float:
    """A number stored either as a ``Properties70`` entry or as a direct child record."""
    value = obj.prop(name)
    if value and isinstance(value[0], (int, float)):
        return float(value[0])
    direct = obj.node.value(name)
    return float(direct) if isinstance(direct, (int, float)) else float(default)


def blend_shape_offsets(scene: FbxScene, geom: FbxObject, anim: AnimEvaluator, n_points: int) -> np.ndarray | None:
    """(T, N, 3) blend shape displacement of a geometry over time, or None without blend shapes.

    Each ``BlendShapeChannel`` has one or more target ``Shape`` geometries (in-betweens) at
    ``FullWeights`` percentages; ``DeformPercent`` (animatable) interpolates linearly between
    consecutive targets, starting from the undeformed mesh at 0 %.
    """
    total = None
    for blend in scene.children(geom.id, "Deformer", "BlendShape"):
        for channel in scene.children(blend.id, "Deformer", "BlendShapeChannel"):
            shapes = [s for s in scene.children(channel.id, "Geometry") if s.subclass == "Shape"]
            if not shapes:
                continue
            # 7.x stores DeformPercent as a child record, so pass it in as the static default.
            static = _number_of(channel, "DeformPercent", 0.0)
            percent = anim.values(channel, "DeformPercent", (static,))[:, 0]
            full = channel.node.value("FullWeights")
            full = np.asarray(full, dtype=np.float64) if full is not None and len(full) == len(shapes) else None
            if full is None:
                full = 100.0 * np.arange(1, len(shapes) + 1) / len(shapes)
            order = np.argsort(full, kind="stable")
            targets = np.concatenate([[0.0], full[order]])
            offsets = np.zeros((len(shapes) + 1, n_points, 3))
            for slot, si in enumerate(order, start=1):
                idx = shapes[si].node.value("Indexes")
                delta = _mesh_points(scene, shapes[si])
                if idx is None or len(idx) != len(delta):
                    raise InputError(scene.source, f"blend shape {shapes[si].name!r}: Indexes and Vertices disagree")
                idx = np.asarray(idx, dtype=np.int64)
                if idx.size and (idx.min() < 0 or idx.max() >= n_points):
                    raise InputError(scene.source, f"blend shape {shapes[si].name!r}: vertex index out of range")
                offsets[slot, idx] = delta
            # Segment of the piecewise-linear in-between curve, extrapolating past the last target.
            seg = np.clip(np.searchsorted(targets, percent, side="right") - 1, 0, len(targets) - 2)
            span = targets[seg + 1] - targets[seg]
            frac = (percent - targets[seg]) / np.where(span > 0, span, 1.0)
            contrib = offsets[seg] + frac[:, None, None] * (offsets[seg + 1] - offsets[seg])
            total = contrib if total is None else total + contrib
    return total


@dataclass
class SkinData:
    """One Skin deformer flattened into per-vertex influences.

    Attributes
    ----------
    bones : list of C bone model ids (one per cluster that has a bone)
    geometry_to_bone : (C, 4, 4) ``Transform_c @ G``: mesh geometry to bone space at bind
    bind_to_world : (C, 4, 4) ``TransformLink_c``: bone-to-world at bind
    influence : (N, K) int, cluster index per influence (0 in unused slots)
    weight : (N, K) float64, raw file weights (0 in unused slots)
    method : ``linear``, ``dual_quaternion`` or ``blend``
    dq_weight : (N,) float64, per-vertex DQ share (``blend``; 1 for ``dual_quaternion``)
    """

    bones: list[int]
    geometry_to_bone: np.ndarray
    bind_to_world: np.ndarray
    influence: np.ndarray
    weight: np.ndarray
    method: str
    dq_weight: np.ndarray


def _fbx_matrix(values: Any, what: str, source: str) -> np.ndarray:
    """16 column-major doubles -> (4, 4)."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != 16:
        raise InputError(source, f"{what}: expected 16 matrix values, got {arr.size}")
    return arr.reshape(4, 4).T.copy()


def read_skin(scene: FbxScene, skin: FbxObject, n_points: int, geometry_matrix: np.ndarray) -> SkinData:
    """Flatten a Skin deformer and its Cluster subdeformers (see :class:`SkinData`)."""
    src = scene.source
    bones, g2b, b2w = [], [], []
    rows, cols, vals = [], [], []
    for cluster in scene.children(skin.id, "Deformer", "Cluster"):
        bone = next(iter(scene.children(cluster.id, "Model")), None)
        if bone is None:
            continue
        node = cluster.node
        # ufbx / Blender: the stored Transform is already mesh-to-bone (TransformLink^-1 @ mesh
        # world at bind), although the SDK API reports it in world space.
        transform = _fbx_matrix(node.value("Transform", np.eye(4).ravel()), f"cluster {cluster.name!r} Transform", src)
        link = _fbx_matrix(
            node.value("TransformLink", np.eye(4).ravel()), f"cluster {cluster.name!r} TransformLink", src
        )
        c = len(bones)
        bones.append(bone.id)
        g2b.append(transform @ geometry_matrix)
        b2w.append(link)
        idx = node.value("Indexes")
        w = node.value("Weights")
        if idx is None or w is None:
            continue
        idx = np.asarray(idx, dtype=np.int64)
        w = np.asarray(w, dtype=np.float64)
        if len(idx) != len(w):
            raise InputError(src, f"cluster {cluster.name!r}: {len(idx)} indexes but {len(w)} weights")
        if idx.size and (idx.min() < 0 or idx.max() >= n_points):
            raise InputError(src, f"cluster {cluster.name!r}: vertex index out of range [0, {n_points})")
        keep = w != 0
        rows.append(idx[keep])
        cols.append(np.full(int(keep.sum()), c))
        vals.append(w[keep])
    row = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    col = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    val = np.concatenate(vals) if vals else np.zeros(0)
    # Pack (vertex, cluster, weight) triples into padded (N, K) rows, strongest first.
    order = np.lexsort((-val, row))
    row, col, val = row[order], col[order], val[order]
    counts = np.bincount(row, minlength=n_points)
    k = max(int(counts.max()) if counts.size else 0, 1)
    guard_allocation(src, n_points * k, 16, "skin influence")
    slot = np.arange(row.size) - np.repeat(np.cumsum(counts) - counts, counts)
    influence = np.zeros((n_points, k), dtype=np.int64)
    weight = np.zeros((n_points, k))
    influence[row, slot] = col
    weight[row, slot] = val

    kind = str(skin.node.value("SkinningType", "Linear")).lower()
    method = {"dualquaternion": "dual_quaternion", "blend": "blend"}.get(kind, "linear")
    dq_weight = np.full(n_points, 1.0 if method == "dual_quaternion" else 0.0)
    if method == "blend":
        bw = skin.node.value("BlendWeights")
        bidx = skin.node.value("Indexes")
        if bw is not None and bidx is not None and len(bw) == len(bidx):
            bidx = np.asarray(bidx, dtype=np.int64)
            ok = (bidx >= 0) & (bidx < n_points)
            dq_weight[bidx[ok]] = np.clip(np.asarray(bw, dtype=np.float64)[ok], 0.0, 1.0)
        if not dq_weight.any():
            method = "linear"
    eye = np.eye(4)[None]
    return SkinData(
        bones,
        np.stack(g2b) if g2b else eye[:0],
        np.stack(b2w) if b2w else eye[:0],
        influence,
        weight,
        method,
        dq_weight,
    )


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) xyzw quaternions."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _decompose_trs(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 4, 4) affine -> translation (..., 3), xyzw rotation (..., 4), scale (..., 3).

    Scale is the column lengths (one axis negated for mirrored matrices); any shear is dropped.
    """
    lin = m[..., :3, :3]
    scale = np.linalg.norm(lin, axis=-2)
    scale = np.where(scale > 0, scale, 1.0)
    flip = np.linalg.det(lin) < 0
    scale[..., 0] = np.where(flip, -scale[..., 0], scale[..., 0])
    rot = lin / scale[..., None, :]
    return m[..., :3, 3], matrix_to_quaternion(rot), scale


def skin_points(points: np.ndarray, skin: SkinData, cluster_world: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Deform geometry-space points by a skin.

    Parameters
    ----------
    points : (N, 3) or (T, N, 3) geometry-space positions (blend shapes already applied)
    skin : the flattened skin
    cluster_world : (T, C, 4, 4) bone world transforms of the skin's clusters
    fallback : (T, 4, 4) geometry-to-world of the mesh, for vertices without any weight

    Returns
    -------
    (T, N, 3) float64 world positions
    """
    n_t = cluster_world.shape[0]
    n, k = skin.influence.shape
    points = np.broadcast_to(points, (n_t, n, 3))
    # Per-cluster geometry-to-world: BoneWorld(t) @ Transform @ G.
    mats = cluster_world @ skin.geometry_to_bone[None]
    total = skin.weight.sum(axis=1)
    has = total > 0
    w = skin.weight / np.where(has, total, 1.0)[:, None]
    out = np.empty((n_t, n, 3))
    # Chunk over time so the (t, N, K, 4, 4) gather stays bounded.
    step = max(1, int(2_000_000 // max(n * k, 1)))
    for a in range(0, n_t, step):
        b = min(n_t, a + step)
        gathered = mats[a:b][:, skin.influence]  # (t, N, K, 4, 4)
        linear = np.einsum("nk,tnkij->tnij", w, gathered)
        if skin.method != "linear":
            linear = _blend_dual_quaternion(gathered, w, skin.dq_weight, linear)
        # Vertices with no weights follow the mesh node (ufbx's fallback).
        linear[:, ~has] = fallback[a:b, None]
        out[a:b] = np.einsum("tnij,tnj->tni", linear[..., :3, :3], points[a:b]) + linear[..., :3, 3]
    return out


def _blend_dual_quaternion(
    gathered: np.ndarray, w: np.ndarray, dq_weight: np.ndarray, linear: np.ndarray
) -> np.ndarray:
    """Mix dual-quaternion skinning matrices into ``linear`` by the per-vertex ``dq_weight``.

    Parameters
    ----------
    gathered : (t, N, K, 4, 4) influence matrices per vertex
    w : (N, K) normalised weights
    dq_weight : (N,) DQ share (0 = linear, 1 = dual quaternion)
    linear : (t, N, 4, 4) linear blend matrices

    Returns
    -------
    (t, N, 4, 4) ``(1 - b) * linear + b * DQ``, with DQ's scale blended linearly
    """
    trans, quat, scale = _decompose_trs(gathered)
    # Antipodality fix against each vertex's strongest influence.
    sign = np.where(np.sum(quat * quat[:, :, :1], axis=-1) < 0, -1.0, 1.0)
    wq = w[None] * sign  # (t, N, K)
    real = np.einsum("tnk,tnkc->tnc", wq, quat)
    tq = np.concatenate([trans, np.zeros(trans.shape[:-1] + (1,))], axis=-1)
    dual = np.einsum("tnk,tnkc->tnc", wq, 0.5 * _quat_mul(tq, quat))
    blended_scale = np.einsum("nk,tnkc->tnc", w, scale)
    norm = np.linalg.norm(real, axis=-1, keepdims=True)
    norm = np.where(norm > 0, norm, 1.0)
    real, dual = real / norm, dual / norm
    conj = real * np.array([-1.0, -1.0, -1.0, 1.0])
    translation = 2.0 * _quat_mul(dual, conj)[..., :3]
    dq = compose_trs(translation, quaternion_to_matrix(real), blended_scale)
    b = dq_weight[None, :, None, None]
    return (1.0 - b) * linear + b * dq


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


def _pick_stack(scene: FbxScene, clip: str | int | None) -> FbxObject | None:
    stacks = scene.of_kind("AnimationStack")
    if clip is None:
        return stacks[0] if stacks else None
    if isinstance(clip, int) and not isinstance(clip, bool):
        if not 0 <= clip < len(stacks):
            raise InputError(scene.source, f"clip index {clip} out of range ({len(stacks)} animation stacks)")
        return stacks[clip]
    for s in stacks:
        if s.name == clip:
            return s
    names = ", ".join(repr(s.name) for s in stacks) or "none"
    raise InputError(scene.source, f"no animation stack named {clip!r} (stacks: {names})")


def _stack_range(stack: FbxObject | None) -> tuple[float, float]:
    """(start, stop) seconds of a stack: LocalStart/LocalStop, else Reference*, else 0."""
    if stack is None:
        return 0.0, 0.0
    start = stack.prop("LocalStart") or stack.prop("ReferenceStart") or [0]
    stop = stack.prop("LocalStop") or stack.prop("ReferenceStop") or [0]
    t0 = float(start[0]) / KTIME_PER_SECOND if isinstance(start[0], (int, float)) else 0.0
    t1 = float(stop[0]) / KTIME_PER_SECOND if isinstance(stop[0], (int, float)) else 0.0
    return t0, max(t0, t1)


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
    except (ValueError, TypeError, IndexError, KeyError, np.linalg.LinAlgError) as exc:
        # Well-formed records holding nonsense (wrong types, inconsistent sizes) end up here.
        raise InputError(source, f"malformed FBX content ({type(exc).__name__}: {exc})") from exc


def _evaluate(scene: FbxScene, spec: SampleSpec) -> ReadResult:
    """Evaluate a parsed scene (see :func:`read_fbx`)."""
    source = scene.source
    stack = _pick_stack(scene, spec.clip)
    start, stop = _stack_range(stack)
    times = sample_times(start, stop, spec)
    anim = AnimEvaluator(scene, stack, times)
    xf = evaluate_nodes(scene, anim)

    parts: list[_MeshPart] = []
    total_points = 0
    for model in scene.of_kind("Model"):
        for geom in scene.children(model.id, "Geometry"):
            if geom.subclass not in ("Mesh", "") or geom.node.find("Vertices") is None:
                continue
            points = _mesh_points(scene, geom)
            # Output is (T, N, 3) float64 per part plus temporaries: refuse absurd totals early.
            total_points += len(points)
            guard_allocation(source, len(times) * total_points * 3, 8 * 4, "evaluated vertex")
            pvi = geom.node.value("PolygonVertexIndex", np.zeros(0, np.int32))
            faces = triangulate_polygons(pvi, len(points), source)
            offsets = blend_shape_offsets(scene, geom, anim, len(points))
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
