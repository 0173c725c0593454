"""Dataset sources: what a run ingests, as a list of small work items.

A :class:`SourceItem` names one sequence to make (a file, a clip, a Truebones creature/action pair or
a Diffusion4D uid) with its metadata; it carries no arrays, so it can cross task boundaries.
"""

from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel

from ...data_schemas.errors import InputError

MESH_EXTENSIONS = {
    ".glb": "gltf",
    ".gltf": "gltf",
    ".fbx": "fbx",
    ".bvh": "bvh",
    ".pc2": "meshseq",
    ".npz": "meshseq",
    ".npy": "meshseq",
}
# A lone OBJ/PLY is a static mesh (one frame): something to rig or animate, not a dataset sequence.
STATIC_EXTENSIONS = {".obj": "mesh", ".ply": "mesh"}
FRAME_EXTENSIONS = {".obj", ".ply"}
TRUEBONES_MESH_EXTENSIONS = (".glb", ".gltf", ".fbx")


def truebones_prompt(category: str, action: str) -> str:
    """The paper's prompt template for Truebones Zoo."""
    return f"This model represents a {category} creature or object. This animation shows the {category} performing the action {action}."


class SourceItem(BaseModel):
    """One sequence to ingest."""

    source: str  # the file (or frame folder) to read
    kind: Literal["gltf", "fbx", "bvh", "meshseq", "mesh", "truebones", "diffusion4d"]
    dataset: str = "generic"
    category: str = ""
    action: str = ""
    prompt: str = ""
    clip: str | None = None
    mesh: str | None = None  # Truebones: the creature's rigged mesh, if any
    uid: str | None = None  # Diffusion4D
    missing_reason: str | None = None  # a known failure, recorded without reading anything


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "unnamed"


def detect_kind(path: Path) -> str:
    """Guess a source's kind from its name and contents."""
    if path.is_dir():
        if (path / "zoo_manifest.json").is_file():
            return "zoo"
        entries = list(path.iterdir())
        if any(e.is_dir() and any(e.glob("*.bvh")) for e in entries):
            return "truebones"
        if any(e.suffix.lower() in FRAME_EXTENSIONS for e in entries):
            return "meshseq"
        if any(e.suffix.lower() == ".bvh" for e in entries):
            return "truebones"
        if any(e.suffix.lower() in MESH_EXTENSIONS for e in entries):
            return "files"
        raise InputError(
            path, "cannot tell what this folder holds (no animated files, BVH, OBJ/PLY frames or creature folders)"
        )
    suffix = path.suffix.lower()
    if suffix in MESH_EXTENSIONS:
        return MESH_EXTENSIONS[suffix]
    if suffix in STATIC_EXTENSIONS:
        return STATIC_EXTENSIONS[suffix]
    if suffix == ".txt":
        return "diffusion4d"
    raise InputError(path, f"unsupported format {suffix or '(no extension)'!r}")


def discover(
    path: str | os.PathLike[str],
    kind: str = "auto",
    clip: str | None = None,
    objaverse_cache: str | None = None,
    captions: str | None = None,
    download: bool = False,
) -> list[SourceItem]:
    """Expand one CLI source into work items; raises :class:`InputError` if it cannot be expanded."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    kind = detect_kind(path) if kind == "auto" else kind
    if kind == "files":  # a generic folder: every readable file in it, in name order
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
        return [item for f in files for item in discover(f, "auto", clip)]
    if kind == "truebones":
        return discover_truebones(path)
    if kind == "zoo":
        return discover_zoo(path)
    if kind == "diffusion4d":
        return discover_diffusion4d(path, objaverse_cache, captions, download)
    if kind in ("gltf", "fbx", "bvh", "meshseq", "mesh"):
        return [SourceItem(source=str(path), kind=kind, category=path.parent.name, action=path.stem, clip=clip)]
    raise InputError(path, f"unknown source kind {kind!r}")


def discover_truebones(root: Path) -> list[SourceItem]:
    """``<Creature>/<action>.bvh`` (+ the creature's rigged mesh); a lone creature folder works too."""
    creatures = sorted(d for d in root.iterdir() if d.is_dir() and any(d.glob("*.bvh")))
    if not creatures and any(root.glob("*.bvh")):
        creatures = [root]
    items = []
    for folder in creatures:
        category = folder.name
        meshes = sorted(p for p in folder.iterdir() if p.suffix.lower() in TRUEBONES_MESH_EXTENSIONS)
        preferred = [m for m in meshes if m.stem.lower() == category.lower()] or meshes
        for bvh in sorted(folder.glob("*.bvh")):
            action = bvh.stem
            items.append(
                SourceItem(
                    source=str(bvh),
                    kind="truebones",
                    dataset="truebones",
                    category=category,
                    action=action,
                    prompt=truebones_prompt(category, action.replace("_", " ")),
                    mesh=str(preferred[0]) if preferred else None,
                )
            )
    return items


def discover_zoo(root: Path) -> list[SourceItem]:
    """A procedural zoo folder: its animated GLBs (dataset ``zoo``, category and prompt from the
    zoo manifest, so each creature is one character) and its Truebones-style part."""
    from ..zoo import MANIFEST_NAME, ZooManifest

    try:
        manifest = ZooManifest.model_validate_json((root / MANIFEST_NAME).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(root / MANIFEST_NAME, f"not a readable zoo manifest ({str(exc).splitlines()[0]})") from exc
    items = [
        SourceItem(
            source=str(root / action.gltf),
            kind="gltf",
            dataset="zoo",
            category=creature.name,
            action=action.name,
            prompt=action.prompt,
        )
        for creature in manifest.creatures
        for action in creature.actions
    ]
    truebones = root / "truebones"
    return items + (discover_truebones(truebones) if truebones.is_dir() else [])


def read_uid_list(path: Path) -> list[str]:
    """Uids one per line (``ObjV1_curated.txt`` format: no final newline, some 27-character uids)."""
    uids = [line.strip() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    bad = [u for u in uids if not re.fullmatch(r"[0-9a-zA-Z_-]+", u)]
    if bad:
        raise InputError(path, f"not a uid list: line {uids.index(bad[0]) + 1} is {bad[0][:40]!r}")
    return uids


def read_captions(path: Path) -> dict[str, str]:
    """Captions by uid, from JSON (``{uid: caption}`` or a list of ``{uid, caption}``) or CSV."""
    if path.suffix.lower() == ".json":
        data = json.loads(path.read_text())
        if isinstance(data, dict):
            return {str(k): str(v) for k, v in data.items()}
        return {str(r["uid"]): str(r["caption"]) for r in data}
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if rows and [c.lower() for c in rows[0][:2]] == ["uid", "caption"]:
        rows = rows[1:]
    return {r[0]: r[1] for r in rows if len(r) >= 2}


def index_objaverse_cache(cache: Path) -> dict[str, Path]:
    """uid -> path over the Objaverse cache layout ``glbs/<shard>/<uid>.glb``, one directory scan."""
    base = cache / "glbs" if (cache / "glbs").is_dir() else cache
    return {p.stem: p for p in base.glob("*/*.glb")}


def download_objaverse(uids: list[str], cache: Path) -> None:
    """Fetch missing objects through the ``objaverse`` package (the explicit ``--download`` option)."""
    try:
        import objaverse
    except ImportError as exc:
        raise InputError(cache, "downloading needs the 'objaverse' package: pip install 'skelgen4d[download]'") from exc
    objaverse.BASE_PATH = str(cache)
    objaverse._VERSIONED_PATH = str(cache)
    objaverse.load_objects(uids=uids)


def discover_diffusion4d(uid_list: Path, cache: str | None, captions: str | None, download: bool) -> list[SourceItem]:
    """Diffusion4D: uids from the list, GLBs from the local Objaverse cache; missing ones are failures."""
    uids = read_uid_list(uid_list)
    if cache is None:
        raise InputError(
            uid_list, "a Diffusion4D uid list needs --objaverse-cache DIR (the folder holding glbs/<shard>/<uid>.glb)"
        )
    cache_dir = Path(cache)
    index = index_objaverse_cache(cache_dir)
    if download:
        missing = [u for u in uids if u not in index]
        if missing:
            download_objaverse(missing, cache_dir)
            index = index_objaverse_cache(cache_dir)
    caption_of = read_captions(Path(captions)) if captions else {}
    items = []
    for uid in uids:
        glb = index.get(uid)
        items.append(
            SourceItem(
                source=str(glb) if glb else str(cache_dir / "glbs" / "?" / f"{uid}.glb"),
                kind="diffusion4d",
                dataset="diffusion4d",
                uid=uid,
                action=uid,
                prompt=caption_of.get(uid, ""),
                missing_reason=None
                if glb
                else f"uid {uid} is not in the Objaverse cache {cache_dir} (use --download to fetch it)",
            )
        )
    return items
