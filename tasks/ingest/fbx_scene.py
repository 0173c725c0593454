"""FBX object graph (objects, property templates, connections) and animation curves and stacks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ...data_schemas.errors import InputError
from .base import check_magnitude
from .fbx_nodes import KTIME_PER_SECOND, FbxNode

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
        """(3,) float64 property ``name`` (``default`` when absent or short)."""
        values = self.prop(name)
        if values is None or len(values) < 3:
            return np.asarray(default, dtype=np.float64)
        return np.asarray(values[:3], dtype=np.float64)

    def number(self, name: str, default: float) -> float:
        """The first value of property ``name`` as a float (``default`` when absent or not a number)."""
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
        self.global_settings = _properties70(top.get("GlobalSettings"))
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
        """The curve of an ``AnimationCurve`` object (None without keys); damaged keys are an InputError."""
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
        check_magnitude(source, values, f"animation curve {obj.id} key values")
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


def pick_stack(scene: FbxScene, clip: str | int | None) -> FbxObject | None:
    """The animation stack ``clip`` names (name or index; None: the first), None when the file has none."""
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


def stack_range(stack: FbxObject | None) -> tuple[float, float]:
    """(start, stop) seconds of a stack: LocalStart/LocalStop, else Reference*, else 0."""
    if stack is None:
        return 0.0, 0.0
    start = stack.prop("LocalStart") or stack.prop("ReferenceStart") or [0]
    stop = stack.prop("LocalStop") or stack.prop("ReferenceStop") or [0]
    t0 = float(start[0]) / KTIME_PER_SECOND if isinstance(start[0], (int, float)) else 0.0
    t1 = float(stop[0]) / KTIME_PER_SECOND if isinstance(stop[0], (int, float)) else 0.0
    return t0, max(t0, t1)


# FBX TimeMode enum -> frames per second (FbxTime::EMode); 14 is custom (CustomFrameRate).
_TIME_MODES = {
    1: 120.0,
    2: 100.0,
    3: 60.0,
    4: 50.0,
    5: 48.0,
    6: 30.0,
    7: 30.0,
    8: 29.97,
    9: 29.97,
    10: 25.0,
    11: 24.0,
    12: 1000.0,
    13: 23.976,
    15: 96.0,
    16: 72.0,
    17: 59.94,
    18: 119.88,
}


def frame_rate(scene: FbxScene) -> float:
    """The file's frame rate from ``GlobalSettings`` ``TimeMode`` (``CustomFrameRate`` for custom; 30 by default)."""
    mode = scene.global_settings.get("TimeMode") or [0]
    if mode[0] == 14:
        custom = scene.global_settings.get("CustomFrameRate") or [0]
        if isinstance(custom[0], (int, float)) and 0 < custom[0] <= 1000:
            return float(custom[0])
    return _TIME_MODES.get(mode[0] if isinstance(mode[0], int) else 0, 30.0)
