"""The zoo on disk: skinned animated GLBs, a Truebones-style folder and the manifest."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from ...data_schemas.atomic import write_bytes_atomic
from ...data_schemas.zoo import MANIFEST_NAME, ZooAction, ZooCreature, ZooManifest
from ..export.bvh_writer import bvh_text
from ..export.gltf_writer import build_skinned_glb
from .creature import make_zoo


def _write_if_changed(path: Path, data: bytes) -> bool:
    """Write ``data`` atomically unless ``path`` already holds exactly these bytes."""
    if (
        path.is_file()
        and path.stat().st_size == len(data)
        and hashlib.sha256(path.read_bytes()).digest() == hashlib.sha256(data).digest()
    ):
        return False
    write_bytes_atomic(path, data)
    return True


def write_zoo(
    out_dir: str | os.PathLike[str],
    seed: int = 0,
    count: int = 5,
    vertices: int | None = None,
    seconds: float | None = None,
) -> ZooManifest:
    """Write the zoo's files under ``out_dir``; files already holding the same bytes are kept
    (``seconds``: clips continued to about that long, with travel, turns and speed changes).

    Layout::

        gltf/<Creature>_<action>.glb          skinned mesh + one animation clip
        truebones/<Creature>/<Creature>.glb   rigged rest mesh and skin, no animation
        truebones/<Creature>/<action>.bvh     one BVH per action, the GLB skin's joint names
        zoo_manifest.json                     :class:`ZooManifest`

    A zoo written before into the same folder by other settings leaves nothing behind: the files
    its manifest lists that this zoo does not write are removed when they still hold the bytes it
    wrote (a file changed since is kept), so a dataset run over the folder sees only this zoo.

    Returns
    -------
    :class:`ZooManifest` (with ``written`` / ``skipped`` / ``removed`` listing this run's file actions).
    """
    out = Path(out_dir)
    previous = _previous_files(out / MANIFEST_NAME)
    files: dict[str, str] = {}
    written: list[str] = []
    skipped: list[str] = []

    def emit(relative: str, data: bytes) -> str:
        files[relative] = hashlib.sha256(data).hexdigest()
        (written if _write_if_changed(out / relative, data) else skipped).append(relative)
        return relative

    entries = []
    for creature in make_zoo(seed=seed, count=count, vertices=vertices, seconds=seconds):
        rig, name = creature.rig, creature.name
        rest = emit(f"truebones/{name}/{name}.glb", build_skinned_glb(rig, creature.faces, None, name=name))
        actions = []
        for action, motion in creature.motions.items():
            glb = emit(
                f"gltf/{name}_{action}.glb", build_skinned_glb(rig, creature.faces, motion, name=name, clip_name=action)
            )
            bvh = emit(
                f"truebones/{name}/{action}.bvh",
                bvh_text(motion, order="ZXY", end_sites=creature.end_sites).encode("utf-8"),
            )
            actions.append(
                ZooAction(
                    name=action, frames=motion.frames, fps=motion.fps, prompt=creature.prompt(action), gltf=glb, bvh=bvh
                )
            )
        entries.append(
            ZooCreature(
                name=name,
                kind=creature.kind,
                category=creature.category,
                joints=rig.num_joints,
                joint_names=rig.joint_names,
                vertices=creature.num_vertices,
                faces=int(creature.faces.shape[0]),
                rest_glb=rest,
                actions=actions,
            )
        )
    manifest = ZooManifest(seed=int(seed), count=int(count), vertices=vertices, creatures=entries, files=files)
    text = json.dumps(manifest.model_dump(mode="json"), indent=2, sort_keys=False) + "\n"
    (written if _write_if_changed(out / MANIFEST_NAME, text.encode("utf-8")) else skipped).append(MANIFEST_NAME)
    manifest.written, manifest.skipped = written, skipped
    manifest.removed = _remove_stale(out, {k: v for k, v in previous.items() if k not in files})
    return manifest


def _previous_files(manifest: Path) -> dict[str, str]:
    """The files (relative path -> sha256) an earlier zoo's manifest lists; none if unreadable."""
    try:
        return ZooManifest.model_validate_json(manifest.read_bytes()).files
    except (OSError, ValueError):
        return {}


def _remove_stale(out: Path, stale: dict[str, str]) -> list[str]:
    """Remove the earlier zoo's files that still hold its bytes, then their emptied folders."""
    removed = []
    root = out.resolve()
    for relative, sha in sorted(stale.items()):
        if (out / relative).is_symlink():
            continue  # a link the zoo never writes
        path = (out / relative).resolve()
        if root not in path.parents or not path.is_file():
            continue  # only regular files inside the zoo folder
        if hashlib.sha256(path.read_bytes()).hexdigest() != sha:
            continue  # changed since the zoo wrote it: not the zoo's any more
        path.unlink()
        removed.append(relative)
        for parent in path.parents:
            if parent == root or any(parent.iterdir()):
                break
            parent.rmdir()
    return removed
