"""An independent glTF 2.0 evaluator for tests: json + struct + numpy, sharing no code with the reader.

It follows the specification text directly (and three.js where the spec leaves a choice: skin weights
are normalised per vertex, a vertex without weight follows its first joint slot). Slow paths are
fine here, but it stays vectorised over vertices. Only what the shared assets use is supported.
"""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np

_DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}


class Reference:
    """A loaded glTF file and the evaluation of its default scene at given times."""

    def __init__(self, path: str | Path):
        path = Path(path)
        self._decoded: dict[int, np.ndarray] = {}
        raw = path.read_bytes()
        chunk = None
        if raw[:4] == b"glTF":
            json_len = struct.unpack("<I", raw[12:16])[0]
            self.gltf = json.loads(raw[20 : 20 + json_len])
            rest = 20 + json_len
            if rest + 8 <= len(raw):
                bin_len = struct.unpack("<I", raw[rest : rest + 4])[0]
                chunk = raw[rest + 8 : rest + 8 + bin_len]
        else:
            self.gltf = json.loads(raw)
        self.buffers = []
        for buf in self.gltf.get("buffers", []):
            uri = buf.get("uri")
            if uri is None:
                self.buffers.append(chunk)
            elif uri.startswith("data:"):
                self.buffers.append(base64.b64decode(uri.split(",", 1)[1]))
            else:
                self.buffers.append((path.parent / unquote(uri)).read_bytes())

    def accessor(self, index: int) -> np.ndarray:
        """(count, width) float64 values of an accessor (dequantised when normalised); decoded once."""
        if index not in self._decoded:
            self._decoded[index] = self._decode(index)
        return self._decoded[index]

    def _decode(self, index: int) -> np.ndarray:
        acc = self.gltf["accessors"][index]
        width, count, dtype = _WIDTH[acc["type"]], acc["count"], np.dtype(_DTYPES[acc["componentType"]])
        out = np.zeros((count, width))
        if "bufferView" in acc:
            view = self.gltf["bufferViews"][acc["bufferView"]]
            data = self.buffers[view["buffer"]]
            start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
            stride = view.get("byteStride") or dtype.itemsize * width
            element = dtype.itemsize * width
            if count:
                raw = np.frombuffer(data, np.uint8, (count - 1) * stride + element, start)
                picked = raw[np.arange(count)[:, None] * stride + np.arange(element)[None, :]]  # (count, bytes)
                out = picked.copy().view(dtype).reshape(count, width).astype(np.float64)
        if "sparse" in acc:
            sp = acc["sparse"]
            iv = self.gltf["bufferViews"][sp["indices"]["bufferView"]]
            vv = self.gltf["bufferViews"][sp["values"]["bufferView"]]
            idx = np.frombuffer(
                self.buffers[iv["buffer"]],
                _DTYPES[sp["indices"]["componentType"]],
                sp["count"],
                iv.get("byteOffset", 0) + sp["indices"].get("byteOffset", 0),
            ).astype(np.int64)
            val = np.frombuffer(
                self.buffers[vv["buffer"]],
                dtype,
                sp["count"] * width,
                vv.get("byteOffset", 0) + sp["values"].get("byteOffset", 0),
            ).reshape(-1, width)
            out[idx] = val
        if acc.get("normalized"):
            out = np.maximum(out / _NORM[acc["componentType"]], -1.0)
        return out

    # --- animation -----------------------------------------------------------------------------

    def clip_end(self, clip: int) -> float:
        anim = self.gltf["animations"][clip]
        return max(self.accessor(s["input"])[:, 0].max() for s in anim["samplers"])

    def _sample(self, sampler: dict, t: float, rotation: bool, width: int | None = None) -> np.ndarray:
        keys = self.accessor(sampler["input"])[:, 0]
        values = self.accessor(sampler["output"])
        if width is not None:  # morph weights: one scalar per target per key
            values = values.reshape(-1, width)
        mode = sampler.get("interpolation", "LINEAR")
        if mode == "CUBICSPLINE":
            a, v, b = values[0::3], values[1::3], values[2::3]
        else:
            v = values
        if t <= keys[0] or len(keys) == 1:
            out = v[0].copy()
        elif t >= keys[-1]:
            out = v[-1].copy()
        else:
            k = int(np.nonzero(keys <= t)[0][-1])
            d = keys[k + 1] - keys[k]
            s = (t - keys[k]) / d
            if mode == "STEP":
                out = v[k].copy()
            elif mode == "CUBICSPLINE":
                out = (
                    (2 * s**3 - 3 * s**2 + 1) * v[k]
                    + d * (s**3 - 2 * s**2 + s) * b[k]
                    + (-2 * s**3 + 3 * s**2) * v[k + 1]
                    + d * (s**3 - s**2) * a[k + 1]
                )
            elif rotation:
                out = _slerp_by_powers(v[k] / np.linalg.norm(v[k]), v[k + 1] / np.linalg.norm(v[k + 1]), s)
            else:
                out = (1 - s) * v[k] + s * v[k + 1]
        if rotation:
            out = out / np.linalg.norm(out)
        return out

    def world_at(self, t: float, clip: int | None) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """World matrix per scene node and morph weights per mesh node at time ``t``."""
        nodes = self.gltf["nodes"]
        trs = {
            i: [
                np.array(n.get("translation", [0, 0, 0]), float),
                np.array(n.get("rotation", [0, 0, 0, 1]), float),
                np.array(n.get("scale", [1, 1, 1]), float),
            ]
            for i, n in enumerate(nodes)
        }
        morph = {}
        for i, n in enumerate(nodes):
            if "mesh" in n:
                mesh = self.gltf["meshes"][n["mesh"]]
                count = len(mesh["primitives"][0].get("targets", []))
                morph[i] = np.array(n.get("weights", mesh.get("weights", [0.0] * count)), float)
        animated = set()
        if clip is not None:
            anim = self.gltf["animations"][clip]
            for ch in anim["channels"]:
                target = ch["target"]
                if "node" not in target:
                    continue
                sampler = anim["samplers"][ch["sampler"]]
                path = target["path"]
                width = len(morph[target["node"]]) if path == "weights" else None
                value = self._sample(sampler, t, path == "rotation", width)
                if path == "weights":
                    morph[target["node"]] = value.reshape(-1)
                else:
                    trs[target["node"]][["translation", "rotation", "scale"].index(path)] = value.reshape(-1)
                    animated.add(target["node"])
        world = {}
        scene = self.gltf["scenes"][self.gltf.get("scene", 0)] if "scenes" in self.gltf else None
        roots = scene["nodes"] if scene else range(len(nodes))

        def visit(i: int, parent: np.ndarray) -> None:
            n = nodes[i]
            if "matrix" in n and i not in animated:
                local = np.array(n["matrix"], float).reshape(4, 4).T
            else:
                tr, q, sc = trs[i]
                local = np.eye(4)
                local[:3, :3] = _quaternion_matrix(q) * sc[None, :]
                local[:3, 3] = tr
            world[i] = parent @ local
            for c in n.get("children", []):
                visit(c, world[i])

        for r in roots:
            visit(r, np.eye(4))
        return world, morph

    def vertices_at(self, t: float, clip: int | None) -> np.ndarray:
        """(N, 3) world positions of every POSITION of the default scene at time ``t``."""
        world, morph = self.world_at(t, clip)
        out = []
        for i in _depth_first(self.gltf):
            n = self.gltf["nodes"][i]
            if "mesh" not in n:
                continue
            for prim in self.gltf["meshes"][n["mesh"]]["primitives"]:
                attrs = prim["attributes"]
                if "POSITION" not in attrs:
                    continue
                p = self.accessor(attrs["POSITION"])
                for k, target in enumerate(prim.get("targets", [])):
                    if "POSITION" in target and k < len(morph.get(i, [])) and morph[i][k] != 0:
                        p = p + morph[i][k] * self.accessor(target["POSITION"])
                homo = np.concatenate([p, np.ones((len(p), 1))], axis=1)
                if "skin" in n:
                    skin = self.gltf["skins"][n["skin"]]
                    ibm = (
                        self.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
                        if "inverseBindMatrices" in skin
                        else np.tile(np.eye(4), (len(skin["joints"]), 1, 1))
                    )
                    mats = np.stack([world[j] for j in skin["joints"]]) @ ibm
                    sets = sorted(int(key[7:]) for key in attrs if key.startswith("JOINTS_"))
                    joints = np.concatenate([self.accessor(attrs[f"JOINTS_{s}"]) for s in sets], axis=1).astype(int)
                    weights = np.concatenate([self.accessor(attrs[f"WEIGHTS_{s}"]) for s in sets], axis=1)
                    total = weights.sum(axis=1, keepdims=True)
                    weights = np.where(total > 0, weights / np.where(total > 0, total, 1), 0.0)
                    weights[total[:, 0] <= 0, 0] = 1.0  # three.js normalizeSkinWeights
                    blended = np.einsum("nk,nkij->nij", weights, mats[joints])
                    out.append(np.einsum("nij,nj->ni", blended, homo)[:, :3])
                else:
                    out.append((homo @ world[i].T)[:, :3])
        return np.concatenate(out)


def _depth_first(gltf: dict) -> list[int]:
    nodes = gltf["nodes"]
    roots = gltf["scenes"][gltf.get("scene", 0)]["nodes"] if "scenes" in gltf else range(len(nodes))
    order = []

    def visit(i: int) -> None:
        order.append(i)
        for c in nodes[i].get("children", []):
            visit(c)

    for r in roots:
        visit(r)
    return order


def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of an xyzw unit quaternion (the spec's convention), via the Rodrigues formula."""
    x, y, z, w = q / np.linalg.norm(q)
    axis = np.array([x, y, z])
    s = np.linalg.norm(axis)
    if s < 1e-15:
        return np.eye(3)
    angle = 2 * np.arctan2(s, w)
    k = axis / s
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _slerp_by_powers(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Shortest-path slerp written as ``q0 (q0^-1 q1)^s`` (a different formulation from the reader's)."""
    if np.dot(q0, q1) < 0:
        q1 = -q1
    conj = q0 * np.array([-1, -1, -1, 1])
    delta = _quat_mul(conj, q1)
    vec = delta[:3]
    sin_half = np.linalg.norm(vec)
    half = np.arctan2(sin_half, delta[3])
    if sin_half < 1e-12:
        return q0 + s * (q1 - q0)
    axis = vec / sin_half
    power = np.concatenate([axis * np.sin(s * half), [np.cos(s * half)]])
    return _quat_mul(q0, power)
