"""The ``unirig`` rig: an adapter around an installed UniRig checkout (an external command).

UniRig (Zhang et al. 2025) predicts a skeleton and skinning weights with learned models; it is a
separate install (its own Python, CUDA and Blender), so it runs as a subprocess. The adapter

1. writes the first frame as a static GLB, already normalised the way UniRig normalises its input
   (bounding-box centre to the origin, the largest half-extent to 1), so UniRig's own
   normalisation is the identity and the transform back is known;
2. runs the configured commands in the checkout (``RigConfig.unirig_commands``);
3. reads ``predict_skeleton.npz`` (``joints (J, 3)``, ``tails (J, 3)``, ``parents`` with None
   for the root, ``names``) and ``predict_skin.npz`` (``skin (Ns, J)`` on the sampled points
   ``vertices (Ns, 3)``), undoes the normalisation (and an axis swap such as Blender's Z-up
   import, detected by matching the sampled points to the mesh) and carries the sampled skin to
   every vertex by nearest neighbour.
"""

from __future__ import annotations

import json
import os
import shlex
import struct
import subprocess
import tempfile
import time
from itertools import permutations, product
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ...data_schemas.errors import InputError
from ...data_schemas.rig import Rig
from .config import RigConfig, assemble_rig
from .mesh import transfer_weights, voxelize
from .skinning import bone_heat, top_k

ENV_VAR = "SKELGEN4D_UNIRIG"
SKELETON_FILE = "predict_skeleton.npz"
SKIN_FILE = "predict_skin.npz"


def unirig_normalization(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """UniRig's input normalisation: ``(v - centre) / scale`` lies in [-1, 1].

    Returns
    -------
    centre : (3,) bounding-box centre; scale : largest half-extent (1 for a degenerate box)
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    half = float((hi - lo).max()) / 2.0
    return (lo + hi) / 2.0, (half if half > 0 else 1.0)


def write_static_glb(path: str | os.PathLike[str], vertices: np.ndarray, faces: np.ndarray) -> Path:
    """A minimal glTF 2.0 binary: one mesh, one triangle primitive, no materials.

    Parameters
    ----------
    vertices : (N, 3) positions (written as float32); faces : (F, 3) indices (uint32)
    """
    path = Path(path)
    pos = np.ascontiguousarray(vertices, dtype="<f4")
    idx = np.ascontiguousarray(faces, dtype="<u4").reshape(-1)
    pos_bytes, idx_bytes = pos.tobytes(), idx.tobytes()
    pad = (-len(pos_bytes)) % 4
    binary = pos_bytes + b"\x00" * pad + idx_bytes
    binary += b"\x00" * ((-len(binary)) % 4)
    doc = {
        "asset": {"version": "2.0", "generator": "skelgen4d rigging"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "mesh"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(pos_bytes), "target": 34962},
            {"buffer": 0, "byteOffset": len(pos_bytes) + pad, "byteLength": len(idx_bytes), "target": 34963},
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": len(pos),
                "type": "VEC3",
                "min": pos.min(axis=0).tolist(),
                "max": pos.max(axis=0).tolist(),
            },
            {"bufferView": 1, "componentType": 5125, "count": len(idx), "type": "SCALAR"},
        ],
    }
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return path


def find_unirig(config: RigConfig = RigConfig()) -> Path:
    """The UniRig checkout from the config or ``$SKELGEN4D_UNIRIG``; InputError when missing."""
    where = config.unirig_path or os.environ.get(ENV_VAR)
    if not where:
        raise InputError(
            "unirig", f"UniRig is not installed: point ${ENV_VAR} (or RigConfig.unirig_path) at a UniRig checkout"
        )
    root = Path(where).expanduser()
    if not root.is_dir():
        raise InputError(root, "no UniRig checkout here (not a folder)")
    if (
        config.unirig_commands == RigConfig().unirig_commands
        and not (root / "launch" / "inference" / "generate_skeleton.sh").is_file()
    ):
        raise InputError(root, "not a UniRig checkout (launch/inference/generate_skeleton.sh is missing)")
    return root


def rig_unirig(vertices0: np.ndarray, faces: np.ndarray, config: RigConfig = RigConfig()) -> Rig:
    """Rig a mesh with UniRig (see the module docstring); raises InputError when it fails."""
    root = find_unirig(config)
    v = np.asarray(vertices0, dtype=np.float64)
    centre, scale = unirig_normalization(v)
    with tempfile.TemporaryDirectory(prefix="skelgen4d_unirig_") as tmp:
        work = Path(tmp)
        mesh_path = write_static_glb(work / "mesh.glb", (v - centre) / scale, np.asarray(faces).reshape(-1, 3))
        started = time.time()
        fields = {
            "input": shlex.quote(str(mesh_path)),
            "work": shlex.quote(str(work)),
            "unirig": shlex.quote(str(root)),
        }
        for command in config.unirig_commands:
            line = command.format(**fields)
            left = config.unirig_timeout - (time.time() - started)
            try:
                done = subprocess.run(
                    line, shell=True, cwd=root, capture_output=True, text=True, timeout=max(left, 1.0), check=False
                )
            except subprocess.TimeoutExpired as exc:
                raise InputError(root, f"UniRig timed out after {config.unirig_timeout:.0f} s ({line})") from exc
            if done.returncode != 0:
                tail = (done.stderr or done.stdout or "").strip().splitlines()[-3:]
                raise InputError(
                    root, f"UniRig command failed with exit code {done.returncode}: {line}: {' | '.join(tail)}"
                )
        skeleton = _newest(SKELETON_FILE, [work, root], started)
        if skeleton is None:
            raise InputError(root, f"UniRig wrote no {SKELETON_FILE}")
        skin = _newest(SKIN_FILE, [work, root], started)
        rig = parse_unirig(skeleton, skin, v, faces, (centre, scale), config)
    return rig


def _newest(name: str, folders: list[Path], since: float) -> Path | None:
    """The most recently written ``name`` under any of ``folders`` (written after ``since``)."""
    found = [p for folder in folders for p in folder.rglob(name) if p.is_file() and p.stat().st_mtime >= since - 1.0]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def _load_npz(path: Path) -> dict:
    """UniRig saves lists with None (object arrays), so its files need pickle: only ever used on
    the files the command just wrote."""
    try:
        with np.load(path, allow_pickle=True) as data:
            return {k: data[k][()] if data[k].dtype == object and data[k].ndim == 0 else data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not a UniRig output file ({exc})") from exc


def parse_unirig(
    skeleton_path: str | os.PathLike[str],
    skin_path: str | os.PathLike[str] | None,
    vertices0: np.ndarray,
    faces: np.ndarray,
    normalization: tuple[np.ndarray, float] | None = None,
    config: RigConfig = RigConfig(),
) -> Rig:
    """A :class:`Rig` from UniRig's output files.

    Parameters
    ----------
    skeleton_path : ``predict_skeleton.npz``
    skin_path : ``predict_skin.npz``, or None for bone-heat weights on UniRig's skeleton
    vertices0 : (N, 3) the mesh in its own units; faces : (F, 3)
    normalization : (centre, scale) that was applied to the exported mesh (default: recomputed
        with :func:`unirig_normalization`)

    Returns
    -------
    Rig with ``method="unirig"``; ``extra["axes"]`` names the axis map that was undone.
    """
    skeleton_path = Path(skeleton_path)
    v = np.asarray(vertices0, dtype=np.float64)
    centre, scale = normalization if normalization is not None else unirig_normalization(v)
    sk = _load_npz(skeleton_path)
    if "joints" not in sk or "parents" not in sk:
        raise InputError(skeleton_path, "missing 'joints' or 'parents'")
    joints = np.asarray(sk["joints"], dtype=np.float64).reshape(-1, 3)
    j = len(joints)
    if j == 0:
        raise InputError(skeleton_path, "UniRig predicted no joints")
    parents = np.array(
        [
            -1 if p is None or (isinstance(p, (int, np.integer, float)) and p < 0) else int(p)
            for p in list(sk["parents"])
        ],
        dtype=np.int64,
    )
    if parents.shape != (j,):
        raise InputError(skeleton_path, f"{len(parents)} parents for {j} joints")
    if np.any(parents >= j):
        raise InputError(skeleton_path, "parent index out of range")
    names_raw = sk.get("names")
    names = (
        [str(n) for n in list(names_raw)]
        if names_raw is not None and np.ndim(names_raw) > 0 and len(names_raw) == j
        else None
    )
    skin = skin_pts = None
    if skin_path is not None:
        sd = _load_npz(Path(skin_path))
        if "skin" not in sd:
            raise InputError(skin_path, "missing 'skin'")
        skin = np.asarray(sd["skin"], dtype=np.float64)
        skin_pts = (
            np.asarray(sd["vertices"], dtype=np.float64).reshape(-1, 3) if sd.get("vertices") is not None else None
        )
        if skin.ndim != 2 or j not in skin.shape:
            raise InputError(skin_path, f"skin has shape {skin.shape}, expected (samples, {j})")
        if skin.shape[1] != j or (
            skin_pts is not None and skin.shape[0] != len(skin_pts) and skin.shape[1] == len(skin_pts)
        ):
            skin = skin.T  # RawSkin documents (J, N); the writer stores (N, J)
        if skin_pts is not None and len(skin_pts) != skin.shape[0]:
            raise InputError(skin_path, f"{len(skin_pts)} sampled vertices for {skin.shape[0]} skin rows")
    # The axis map from UniRig's frame back to the normalised mesh: checked on points UniRig saw.
    probe = (
        skin_pts
        if skin_pts is not None
        else (np.asarray(sk["vertices"], dtype=np.float64).reshape(-1, 3) if sk.get("vertices") is not None else None)
    )
    normed = (v - centre) / scale
    axes, label = _register_axes(probe, normed)
    joints_w = (joints @ axes) * scale + centre
    order = _parents_first(parents)
    if not np.array_equal(order, np.arange(j)):
        new = np.empty(j, dtype=np.int64)
        new[order] = np.arange(j)
        parents = np.where(parents[order] >= 0, new[np.maximum(parents[order], 0)], -1)
        joints_w = joints_w[order]
        names = [names[o] for o in order] if names else None
        skin = skin[:, order] if skin is not None else None
    if skin is None:
        grid = voxelize(v, np.asarray(faces).reshape(-1, 3), 128) if len(faces) else None
        dense = bone_heat(v, np.asarray(faces, dtype=np.int64).reshape(-1, 3), joints_w, parents, grid)
        idx, w = top_k(dense, config.influences)
    else:
        skin = np.clip(np.nan_to_num(skin), 0.0, None)
        pts_w = (skin_pts @ axes) * scale + centre if skin_pts is not None else None
        if pts_w is None:
            if skin.shape[0] != len(v):
                raise InputError(skin_path, "skin without sampled 'vertices' must have one row per mesh vertex")
            dense = skin
        else:
            wide = min(j, 16)
            sidx = np.argsort(-skin, axis=1)[:, :wide]
            dense = transfer_weights(pts_w, v, sidx, np.take_along_axis(skin, sidx, axis=1), j, neighbours=1)
        empty = dense.sum(axis=1) <= 0
        if empty.any():  # rows UniRig left blank take the nearest joint
            d = np.linalg.norm(v[empty, None] - joints_w[None], axis=-1)
            dense[empty, np.argmin(d, axis=1)] = 1.0
        idx, w = top_k(dense, config.influences)
    extra = {
        "axes": label,
        "normalize_centre": json.dumps(np.round(centre, 9).tolist()),
        "normalize_scale": f"{scale:.9g}",
    }
    return assemble_rig(joints_w, parents, v.astype(np.float32), idx, w, "unirig", extra, names=names)


def _parents_first(parents: np.ndarray) -> np.ndarray:
    """A joint order (old indices) with every parent before its children; InputError on cycles."""
    j = len(parents)
    if np.all(parents < np.arange(j)):
        return np.arange(j)  # already parents-first (UniRig promises parent[k] < k)
    order: list[int] = []
    placed = np.zeros(j, dtype=bool)
    for _ in range(j):
        ready = np.flatnonzero(~placed & ((parents < 0) | placed[np.maximum(parents, 0)]))
        if len(ready) == 0:
            break
        order.extend(ready.tolist())
        placed[ready] = True
        if placed.all():
            break
    if not placed.all():
        raise InputError("unirig", "the predicted skeleton has a cycle")
    return np.array(order, dtype=np.int64)


def _signed_permutations() -> list[tuple[np.ndarray, str]]:
    """The 24 axis-aligned rotations, identity first, with readable labels (``x,-z,y``)."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1, -1), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                # Output axis k of ``p @ m`` is +-p_i for the i with m[i, k] != 0.
                src = np.argmax(np.abs(m), axis=0)
                label = ",".join(("-" if m[i, k] < 0 else "") + "xyz"[i] for k, i in enumerate(src))
                out.append((m, label))
    out.sort(key=lambda item: item[1] != "x,y,z")
    return out


def _register_axes(probe: np.ndarray | None, normed: np.ndarray, samples: int = 2000) -> tuple[np.ndarray, str]:
    """The axis map A (row vectors: ``normed ~ probe @ A``) that best lays UniRig's points on the mesh."""
    rotations = _signed_permutations()
    if probe is None or len(probe) == 0:
        return rotations[0]
    rng = np.random.default_rng(0)
    pts = probe[rng.choice(len(probe), min(samples, len(probe)), replace=False)]
    tree = cKDTree(normed)
    scores = [float(np.mean(tree.query(pts @ m)[0])) for m, _ in rotations]
    best = int(np.argmin(scores))
    # Prefer the identity unless another map is clearly better (symmetric shapes tie).
    if scores[0] <= 1.05 * scores[best] + 1e-9:
        best = 0
    return rotations[best]
