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
from ...data_schemas.ingest import SkippedEntry
from ...data_schemas.zoo import MANIFEST_NAME, ZooManifest, truebones_prompt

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
WINDOW_MODES = ("all", "first")


class SourceItem(BaseModel):
    """One sequence to ingest: a file (or frame folder), one clip of it and one window of that clip."""

    source: str  # the file (or frame folder) to read
    kind: Literal["gltf", "fbx", "bvh", "meshseq", "mesh", "truebones", "diffusion4d"]
    dataset: str = "generic"
    category: str = ""
    action: str = ""
    prompt: str = ""
    clip: str | None = None  # the clip's name (None: the file's first or only clip)
    clip_index: int | None = None  # the clip's position in the file (wins over ``clip`` for the reader)
    clips: int = 1  # clips in the file (ids name the clip when there are several)
    window: int = 0  # which window of ``--frames`` frames of the clip
    windows: int = 1  # windows this run takes of the clip (ids name the window when there are several)
    frames_available: int | None = None  # frames of the whole clip at the run's fps, when known
    mesh: str | None = None  # Truebones: the creature's rigged mesh, if any
    uid: str | None = None  # Diffusion4D
    missing_reason: str | None = None  # a known failure, recorded without reading anything


class Discovery(BaseModel):
    """What a source expands to: the work items, and every entry not taken with its reason."""

    items: list[SourceItem]
    skipped: list[SkippedEntry] = []


def slug(text: str) -> str:
    """``text`` as a file-name-safe id part (letters, digits, ``_.-``)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "unnamed"


def _is_frame_folder(path: Path) -> bool:
    """A folder of OBJ/PLY frames (at least two) and no animation files of its own."""
    files = [p for p in path.iterdir() if p.is_file()]
    frames = sum(p.suffix.lower() in FRAME_EXTENSIONS for p in files)
    return frames >= 2 and not any(p.suffix.lower() in MESH_EXTENSIONS for p in files)


def has_skin(mesh: Path) -> bool:
    """Whether a GLB/glTF/FBX carries a skin (a glTF node with a mesh and a skin, an FBX skin deformer):
    only a skinned mesh can be driven by a BVH. Read from the JSON or node tree, no vertices decoded;
    an unreadable file has none (its reader names the problem when it is ingested)."""
    try:
        if mesh.suffix.lower() == ".fbx":
            from .fbx_nodes import parse_fbx_nodes
            from .fbx_scene import FbxScene

            return bool(FbxScene(parse_fbx_nodes(mesh)[1], str(mesh)).of_kind("Deformer", "Skin"))
        from .gltf import load_gltf_document

        nodes = load_gltf_document(mesh).items("nodes")
        return any(isinstance(n, dict) and "mesh" in n and "skin" in n for n in nodes)
    except InputError:
        return False


def _creature_mesh(folder: Path) -> Path | None:
    """A Truebones creature's mesh: the one named like its folder, else the first (sorted) with a skin."""
    meshes = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in TRUEBONES_MESH_EXTENSIONS)
    named = [m for m in meshes if m.stem.lower() == folder.name.lower()]
    return named[0] if named else next((m for m in meshes if has_skin(m)), None)


def _looks_like_truebones(path: Path) -> bool:
    """``<Creature>/<action>.bvh`` folders, at least one with a skinned creature mesh, and no loose
    animation files at the top; or one creature folder: BVHs and a single skinned mesh named like the
    folder. A creature mesh without a skin cannot be driven by the BVHs: such a folder is generic."""
    files = [p for p in path.iterdir() if p.is_file()]
    if any(p.suffix.lower() in MESH_EXTENSIONS for p in files):
        meshes = [p for p in files if p.suffix.lower() in TRUEBONES_MESH_EXTENSIONS]
        others = [p for p in files if p.suffix.lower() in MESH_EXTENSIONS and p.suffix.lower() != ".bvh"]
        return (
            len(meshes) == 1
            and meshes == others
            and meshes[0].stem.lower() == path.name.lower()
            and any(p.suffix.lower() == ".bvh" for p in files)
            and has_skin(meshes[0])
        )
    creatures = [d for d in path.iterdir() if d.is_dir() and any(d.glob("*.bvh"))]
    return any((mesh := _creature_mesh(d)) is not None and has_skin(mesh) for d in creatures)


def detect_kind(path: Path) -> str:
    """Guess a source's kind from its name and contents.

    A folder is a zoo (it holds ``zoo_manifest.json``), a frame folder (OBJ/PLY frames), Truebones
    (see :func:`_looks_like_truebones`) or else ``generic``: every readable file and frame folder
    below it. A file's kind comes from its extension (``.txt``: a Diffusion4D uid list).
    """
    if path.is_dir():
        if (path / "zoo_manifest.json").is_file():
            return "zoo"
        if _is_frame_folder(path):
            return "meshseq"
        if _looks_like_truebones(path):
            return "truebones"
        return "generic"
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
    """The work items of one source (see :func:`discover_source`; entries not taken are dropped here)."""
    return discover_source(path, kind, clip, objaverse_cache, captions, download).items


def discover_source(
    path: str | os.PathLike[str],
    kind: str = "auto",
    clip: str | int | None = None,
    objaverse_cache: str | None = None,
    captions: str | None = None,
    download: bool = False,
    fps: float = 30.0,
    frames: int | None = None,
    windows: str = "first",
) -> Discovery:
    """Expand one source into work items, listing every entry not taken with its reason.

    Parameters
    ----------
    path : a file, a folder (searched recursively for ``generic``), a zoo folder or a uid list
    kind : ``auto`` (:func:`detect_kind`), ``generic``, ``truebones``, ``zoo``, ``diffusion4d`` or a
        file kind (``gltf``, ``fbx``, ``bvh``, ``meshseq``, ``mesh``)
    clip : take only this clip (name or index) of each file; default every clip
    fps, frames, windows : a clip longer than ``frames`` frames at ``fps`` gives one item per window
        of ``frames`` frames (``windows="all"``) or only its first (``"first"``); ``frames=None``
        takes each clip whole

    Raises
    ------
    InputError when the source itself does not exist or cannot be expanded.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if windows not in WINDOW_MODES:
        raise InputError(path, f"unknown windows mode {windows!r} (available: {', '.join(WINDOW_MODES)})")
    kind = detect_kind(path) if kind == "auto" else kind
    if kind in ("generic", "files"):
        if path.is_file():
            kind = detect_kind(path)
        else:
            return _discover_tree(path, clip, fps, frames, windows)
    if kind == "truebones":
        return discover_truebones(path, clip, fps, frames, windows)
    if kind == "zoo":
        return discover_zoo(path, clip, fps, frames, windows)
    if kind == "diffusion4d":
        items = discover_diffusion4d(path, objaverse_cache, captions, download)
    elif kind in ("gltf", "fbx", "bvh", "meshseq", "mesh"):
        return _discover_file(path, kind, clip, fps, frames, windows)
    else:
        raise InputError(path, f"unknown source kind {kind!r}")
    return Discovery(items=[w for item in items for w in _windows_of(item, fps, frames, windows)])


def _discover_tree(root: Path, clip: str | int | None, fps: float, frames: int | None, windows: str) -> Discovery:
    """Every readable file and frame folder below ``root`` (sorted); everything else is skipped."""
    found = Discovery(items=[])
    for folder, subdirs, files in os.walk(root):
        here = Path(folder)
        subdirs.sort()
        if here != root and _is_frame_folder(here):
            found.items += _discover_file(here, "meshseq", clip, fps, frames, windows).items
            found.skipped += [
                SkippedEntry(path=str(here / f), reason=f"not a frame of the frame folder {here.name}")
                for f in sorted(files)
                if Path(f).suffix.lower() not in FRAME_EXTENSIONS
            ]
            subdirs.clear()
            continue
        part = _discover_files(here, files, clip, fps, frames, windows)
        found.items += part.items
        found.skipped += part.skipped
    return found


def _discover_files(
    here: Path, names: list[str], clip: str | int | None, fps: float, frames: int | None, windows: str
) -> Discovery:
    """The files ``names`` of the folder ``here`` as generic items (sorted); the rest skipped with reasons."""
    found = Discovery(items=[])
    frame_files = [f for f in names if Path(f).suffix.lower() in FRAME_EXTENSIONS]
    for name in sorted(names):
        entry = here / name
        suffix = entry.suffix.lower()
        if suffix in MESH_EXTENSIONS:
            part = _discover_file(entry, MESH_EXTENSIONS[suffix], clip, fps, frames, windows)
            found.items += part.items
            found.skipped += part.skipped
        elif suffix in FRAME_EXTENSIONS:
            reason = (
                "a single OBJ/PLY is a static mesh, not a sequence (a folder of frames is one)"
                if len(frame_files) == 1
                else f"OBJ/PLY frames next to animation files: put them in a folder of their own ({here})"
            )
            found.skipped.append(SkippedEntry(path=str(entry), reason=reason))
        else:
            found.skipped.append(
                SkippedEntry(path=str(entry), reason=f"not an animation format ({suffix or 'no extension'})")
            )
    return found


def _discover_file(
    path: Path, kind: str, clip: str | int | None, fps: float, frames: int | None, windows: str
) -> Discovery:
    """One file's items: one per clip (or only ``clip``), each split into windows."""
    base = SourceItem(source=str(path), kind=kind, category=path.stem, action=path.stem)
    if kind == "mesh":
        return Discovery(items=[base.model_copy(update={"clip": clip if isinstance(clip, str) else None})])
    from .clips import list_clips

    try:
        clips = list_clips(path)
    except InputError as exc:  # unreadable: one failed sequence naming the problem
        return Discovery(items=[base.model_copy(update={"missing_reason": exc.problem})])
    if not clips:
        return Discovery(items=[], skipped=[SkippedEntry(path=str(path), reason="no animation (a static mesh)")])
    if clip is not None:
        chosen = [c for c in clips if c.name == clip or (isinstance(clip, int) and c.index == clip)]
        if not chosen:
            names = ", ".join(c.name or str(c.index) for c in clips)
            return Discovery(items=[base.model_copy(update={"missing_reason": f"no clip {clip!r} (clips: {names})"})])
        clips_taken, named = chosen, True
    else:
        clips_taken, named = clips, len(clips) > 1
    items = []
    for info in clips_taken:
        action = info.name or path.stem
        item = base.model_copy(
            update={
                "clip": info.name or None,
                "clip_index": info.index,
                "clips": len(clips) if named else 1,
                "action": action,
                "prompt": truebones_prompt(path.stem, action.replace("_", " ")),
                "frames_available": info.frame_count(fps),
            }
        )
        items += _windows_of(item, fps, frames, windows)
    return Discovery(items=items)


def _windows_of(item: SourceItem, fps: float, frames: int | None, windows: str) -> list[SourceItem]:
    """``item`` once per window of ``frames`` frames its clip holds (only the first unless ``all``)."""
    if frames is None or windows == "first" or item.missing_reason:
        return [item]
    available = item.frames_available
    if available is None:
        from .clips import list_clips

        try:
            clips = list_clips(item.source)
        except InputError:
            return [item]  # the reader names the problem when the item is ingested
        available = clips[item.clip_index or 0].frame_count(fps) if clips else 1
        item = item.model_copy(update={"frames_available": available})
    if available <= frames:
        return [item]
    count = -(-available // frames)
    return [item.model_copy(update={"window": k, "windows": count}) for k in range(count)]


def discover_truebones(
    root: Path, clip: str | int | None = None, fps: float = 30.0, frames: int | None = None, windows: str = "first"
) -> Discovery:
    """``<Creature>/<action>.bvh`` (+ the creature's mesh, see :func:`_creature_mesh`); a lone creature
    folder works too. Every other entry (another mesh, a loose file, a folder without BVHs) is taken as
    a generic item when it is animated content, else listed in ``skipped`` with its reason."""
    creatures = sorted(d for d in root.iterdir() if d.is_dir() and any(d.glob("*.bvh")))
    if not creatures and any(root.glob("*.bvh")):
        creatures = [root]
    found = Discovery(items=[])
    for folder in creatures:
        category = folder.name
        mesh = _creature_mesh(folder)
        actions = sorted(folder.glob("*.bvh"))
        for bvh in actions:
            item = SourceItem(
                source=str(bvh),
                kind="truebones",
                dataset="truebones",
                category=category,
                action=bvh.stem,
                prompt=truebones_prompt(category, bvh.stem.replace("_", " ")),
                mesh=str(mesh) if mesh else None,
            )
            found.items += _windows_of(item, fps, frames, windows)
        taken = set(actions) | {mesh}
        part = _discover_others(folder, taken, set(creatures), clip, fps, frames, windows)
        found.items += part.items
        found.skipped += part.skipped
    if creatures != [root]:
        part = _discover_others(root, set(), set(creatures), clip, fps, frames, windows)
        found.items += part.items
        found.skipped += part.skipped
    return found


def _discover_others(
    folder: Path,
    taken: set[Path | None],
    creatures: set[Path],
    clip: str | int | None,
    fps: float,
    frames: int | None,
    windows: str,
) -> Discovery:
    """The entries of ``folder`` that are neither ``taken`` nor creature folders, discovered as generic."""
    found = Discovery(items=[])
    loose = [p.name for p in folder.iterdir() if p.is_file() and p not in taken]
    part = _discover_files(folder, loose, clip, fps, frames, windows)
    found.items += part.items
    found.skipped += part.skipped
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and p not in creatures):
        part = (
            _discover_file(sub, "meshseq", clip, fps, frames, windows)
            if _is_frame_folder(sub)
            else _discover_tree(sub, clip, fps, frames, windows)
        )
        found.items += part.items
        found.skipped += part.skipped
    return found


def discover_zoo(
    root: Path, clip: str | int | None = None, fps: float = 30.0, frames: int | None = None, windows: str = "first"
) -> Discovery:
    """A procedural zoo folder: its animated GLBs (dataset ``zoo``, category and prompt from the
    zoo manifest, so each creature is one character) and its Truebones-style part."""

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
    found = Discovery(items=[w for item in items for w in _windows_of(item, fps, frames, windows)])
    truebones = root / "truebones"
    if truebones.is_dir():
        part = discover_truebones(truebones, clip, fps, frames, windows)
        found.items += part.items
        found.skipped += part.skipped
    return found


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
