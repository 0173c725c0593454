"""The ingest stage: read any source into canonical sequences under ``<data_root>/sequences``.

Per sequence ``<id>``: ``<id>.npz`` + ``<id>.json`` (the canonical sequence and its sidecar, written
last: its presence marks the sequence complete), ``<id>.rig.npz`` when the source has its own rig, and
``<id>.motion.npz`` when the source carries joint motion (a skin's joints, a BVH).

The sidecar records the ingest key (source bytes, including a ``.gltf``'s external buffers and
images, + sampling + code version) and the SHA-256 of every file written, so a re-run serves the
sequence only when every output is still the one recorded; a missing, damaged or swapped file is
re-read from the source.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from ...data_schemas.atomic import write_text_atomic
from ...data_schemas.errors import InputError
from ...data_schemas.hashing import digest
from ...data_schemas.ingest import IngestedSequence, IngestFailure, IngestReport, SkippedEntry
from ...data_schemas.kinematics import chain_world_transforms, compose_trs
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence, SequenceMeta, save_sequence, sidecar_path
from ...models.transforms import linear_blend_skinning
from .base import ReadResult, SampleSpec, sample_window
from .bvh import READER_VERSION as BVH_READER_VERSION
from .bvh import read_bvh
from .sources import SourceItem, discover_source, slug

log = logging.getLogger(__name__)

# Truebones: the BVH rest pose must put the mesh's joints within this fraction of its diagonal.
REST_POSE_TOLERANCE = 0.05
# Bump when the ingest stage's output for the same input and sampling changes.
INGEST_VERSION = "ingest-2"  # 2: clips, windows, frames_available, output hashes in the sidecar


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file, or of a folder's files in sorted order (frame folders).

    Digests are remembered per (path, size, mtime) in this process, so the dataset flow's cache
    key and the ingest stage read each source once.
    """
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    if len(files) == 1:
        return _file_digest(*_identity(files[0]))
    digest = hashlib.sha256()
    for f in files:
        digest.update(bytes.fromhex(_file_digest(*_identity(f))))
    return digest.hexdigest()


def _identity(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return str(path.resolve()), st.st_size, st.st_mtime_ns


@functools.lru_cache(maxsize=1 << 16)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def sample_motion(motion: SkeletonMotion, spec: SampleSpec, source: str = "motion") -> tuple[SkeletonMotion, int]:
    """Frames of ``motion`` nearest to the times of ``spec``'s window (BVH frames are not resampled).

    Returns
    -------
    (the sampled motion, frames of the whole clip at ``spec.fps``)
    """
    bytes_per_frame = motion.num_joints * 12 * 8
    times, available = sample_window(source, 0.0, (motion.frames - 1) / motion.fps, spec, bytes_per_frame)
    index = np.clip(np.rint(times * motion.fps).astype(np.int64), 0, motion.frames - 1)
    sampled = replace(
        motion,
        local_rotations=motion.local_rotations[index],
        local_translations=motion.local_translations[index],
        fps=spec.fps,
    )
    return sampled, available


def rest_world_transforms(motion: SkeletonMotion) -> np.ndarray:
    """(J, 4, 4) joint-to-world transforms of the BVH rest pose (OFFSETs, zero rotations)."""
    return chain_world_transforms(
        compose_trs(motion.offsets, np.broadcast_to(np.eye(3), (motion.num_joints, 3, 3))), motion.parents
    )


def _normalize_joint_name(name: str) -> str:
    return name.rsplit(":", 1)[-1].strip().lower()


def read_mesh_with_rig(path: Path) -> ReadResult:
    """A rigged rest mesh (GLB/glTF/FBX); its first frame is the rest mesh."""
    if path.suffix.lower() == ".fbx":
        from .fbx import read_fbx

        return read_fbx(path, SampleSpec(frames=1))
    from .gltf import read_gltf

    return read_gltf(path, SampleSpec(frames=1), require_animation=False)


def skin_with_motion(mesh_path: Path, bvh_path: Path, motion: SkeletonMotion) -> tuple[MeshSequence, Rig]:
    """Deform a creature's rigged mesh by a BVH motion (Truebones): joints matched by name.

    The mesh's rest vertices must be posed in the BVH's rest pose; every weighted joint of the mesh
    must exist in the BVH. The returned rig binds at the BVH rest pose, so its LBS is exact.
    """
    rigged = read_mesh_with_rig(mesh_path)
    rig = rigged.rig
    if rig is None:
        raise InputError(mesh_path, "the creature mesh has no skin to animate")
    bvh_index = {_normalize_joint_name(n): i for i, n in enumerate(motion.joint_names)}
    used = np.unique(rig.weight_indices[rig.weights > 0])
    missing = [rig.joint_names[j] for j in used if _normalize_joint_name(rig.joint_names[j]) not in bvh_index]
    if missing:
        raise InputError(
            bvh_path, f"{len(missing)} skinned joints of {mesh_path.name} are not in the BVH: {', '.join(missing[:5])}"
        )
    index = np.array([bvh_index.get(_normalize_joint_name(n), -1) for n in rig.joint_names])
    rest = rest_world_transforms(motion)
    matched = index >= 0
    offset = np.linalg.norm(rest[index[matched], :3, 3] - rig.bind_matrices[matched, :3, 3], axis=1).max()
    diag = float(np.linalg.norm(np.ptp(rig.rest_vertices, axis=0)))
    if offset > REST_POSE_TOLERANCE * diag:
        raise InputError(
            bvh_path,
            f"BVH rest pose does not match the bind pose of {mesh_path.name} "
            f"(a joint is {offset:.3g} away, diagonal {diag:.3g})",
        )
    # Unmatched (unweighted) joints keep their bind transform and do not move.
    world = motion.world_transforms()  # (T, Jb, 4, 4)
    bind = np.where(matched[:, None, None], rest[np.maximum(index, 0)], rig.bind_matrices)
    joint_world = np.where(matched[None, :, None, None], world[:, np.maximum(index, 0)], bind[None])
    vertices = linear_blend_skinning(
        rig.rest_vertices, joint_world @ np.linalg.inv(bind), rig.weight_indices, rig.weights
    )
    sequence = MeshSequence(vertices, rigged.sequence.faces, np.arange(motion.frames) / motion.fps)
    bound = Rig(rig.joint_names, rig.parents, bind, rig.rest_vertices, rig.weight_indices, rig.weights, method="source")
    return sequence, bound


def item_spec(item: SourceItem, spec: SampleSpec) -> SampleSpec:
    """``spec`` with the item's clip (its index wins over its name) and window."""
    clip = item.clip_index if item.clip_index is not None else (item.clip if item.clip is not None else spec.clip)
    return replace(spec, clip=clip, window=item.window if spec.frames is not None else 0)


def read_item(
    item: SourceItem, spec: SampleSpec, require_animation: bool = True
) -> tuple[ReadResult | None, SkeletonMotion | None, str, int, int]:
    """Read one work item (its clip and window of ``spec``).

    Returns
    -------
    (mesh result or None for skeleton-only, ground-truth motion, reader, reader version,
    frames of the whole clip at ``spec.fps``)

    ``require_animation=False`` accepts static meshes (a lone OBJ/PLY, a glTF without clips) as one
    frame: what rigging and animating a new mesh start from.
    """
    source = Path(item.source)
    if item.missing_reason:
        raise InputError(source, item.missing_reason)
    spec = item_spec(item, spec)
    if item.kind in ("gltf", "diffusion4d"):
        from .gltf import read_gltf

        result = read_gltf(source, spec, require_animation=require_animation)
        return result, result.motion, result.reader, result.reader_version, result.frames_available
    if item.kind == "fbx":
        from .fbx import read_fbx

        result = read_fbx(source, spec)
        return result, result.motion, result.reader, result.reader_version, result.frames_available
    if item.kind == "mesh":
        if require_animation:
            raise InputError(source, "a single OBJ/PLY is a static mesh: give a folder of frames for a sequence")
        from .meshseq import read_mesh_frame

        vertices, faces = read_mesh_frame(source)
        sequence = MeshSequence(vertices[None], faces, np.zeros(1))
        sequence.check(source)
        return ReadResult(sequence=sequence, reader="mesh", reader_version=1, fps=spec.fps), None, "mesh", 1, 1
    if item.kind == "meshseq":
        from .meshseq import read_mesh_sequence

        result = read_mesh_sequence(source, spec)
        return result, None, result.reader, result.reader_version, result.frames_available
    if item.kind in ("bvh", "truebones"):
        motion, available = sample_motion(read_bvh(source), spec, str(source))
        if item.kind == "bvh" or item.mesh is None:
            return None, motion, "bvh", BVH_READER_VERSION, available
        sequence, rig = skin_with_motion(Path(item.mesh), source, motion)
        sequence.check(source)
        result = ReadResult(
            sequence=sequence,
            reader="truebones",
            reader_version=BVH_READER_VERSION,
            fps=spec.fps,
            rig=rig,
            motion=motion,
            frames_available=available,
        )
        return result, motion, result.reader, result.reader_version, available
    raise InputError(source, f"unknown source kind {item.kind!r}")


def sequence_id(item: SourceItem) -> str:
    """The item's sequence id: its uid, Truebones ``<creature>__<action>``, or the file's stem, plus
    ``__<clip>`` when the file has several clips (or one was asked for) and ``__w<k>`` when its
    clip is split into several windows."""
    if item.uid:
        base = slug(item.uid)
    elif item.dataset == "truebones":
        base = slug(f"{item.category}__{item.action}")
    else:
        stem = Path(item.source).stem if Path(item.source).is_file() else Path(item.source).name
        clip = item.clip or (str(item.clip_index) if item.clip_index is not None else "")
        base = slug(stem + (f"__{clip}" if clip and item.clips > 1 else ""))
    return base + (f"__w{item.window:03d}" if item.windows > 1 else "")


@functools.lru_cache(maxsize=1 << 12)
def _references(path: str, size: int, mtime_ns: int) -> tuple[Path, ...]:
    """:func:`~.resources.referenced_files` of one file version (each window asks again).

    A reference the confinement rules refuse (leading outside the model's folder, not a regular file)
    raises that InputError: the item is a named failure, never a key without its buffers."""
    from .resources import referenced_files

    return tuple(referenced_files(path))


def source_hash(item: SourceItem) -> str:
    """The content hash of an item: its source file (or folder), every file it references (a glTF's
    external buffers and images, an FBX's vertex caches, a PC2's rest mesh: READERS'
    ``referenced_files``), and its Truebones mesh (with that mesh's references).

    Raises
    ------
    InputError when a reference breaks the confinement rules of :mod:`.resources`."""
    parts = []
    for path in [Path(item.source)] + ([Path(item.mesh)] if item.mesh else []):
        parts.append(file_sha256(path))
        if path.is_file():
            parts += [file_sha256(ref) for ref in _references(*_identity(path))]
    if len(parts) == 1:
        return parts[0]
    return hashlib.sha256("".join(parts).encode()).hexdigest()


def ingest_key(item: SourceItem, spec: SampleSpec, sha: str) -> str:
    """What decides an item's ingest outputs: source bytes, item metadata, sampling, code version."""
    return digest(
        {
            "sha": sha,
            "item": item.model_dump(exclude={"missing_reason"}),
            "spec": [spec.fps, spec.frames, str(spec.clip), spec.window],
            "version": INGEST_VERSION,
        }
    )


def output_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a stage output, read in full every time (never the per-mtime memo of sources)."""
    digest_ = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest_.update(block)
    return digest_.hexdigest()


def verify_outputs(outputs: dict[str, str]) -> str:
    """``""`` when every ``path -> sha256`` still holds, else what is wrong with the first that does not."""
    for path, sha in outputs.items():
        if not Path(path).is_file():
            return f"{Path(path).name} is missing"
        if output_sha256(path) != sha:
            return f"{Path(path).name} is not the file recorded (damaged or replaced)"
    return ""


def _cached(npz: Path, key: str) -> tuple[IngestedSequence | None, str]:
    """The existing record when ``npz`` was made with ``key`` and every output file is the one its
    sidecar recorded; else None and, for an earlier output that no longer holds, why."""
    side = sidecar_path(npz)
    if not side.exists():
        return None, ""
    try:
        meta = SequenceMeta.model_validate_json(side.read_bytes())
        outputs = json.loads(meta.extra.get("outputs", "{}"))
    except ValueError:
        return None, f"{side.name} is damaged"
    if meta.extra.get("key") != key:
        return None, ""
    if problem := verify_outputs({str(npz.parent / name): sha for name, sha in outputs.items()}):
        return None, problem
    return _record(meta, npz).model_copy(update={"cached": True}), ""


def _record(meta: SequenceMeta, npz: Path) -> IngestedSequence:
    rig, motion = npz.with_suffix(".rig.npz"), npz.with_suffix(".motion.npz")
    skeleton = meta.extra.get("kind") == "skeleton"
    return IngestedSequence(
        id=meta.id,
        path=str(motion if skeleton else npz),
        kind=meta.extra.get("kind", "mesh"),
        frames=meta.frames,
        frames_available=int(meta.extra.get("frames_available", meta.frames)),
        vertices=meta.vertices,
        faces=meta.faces,
        fps=meta.fps,
        dataset=meta.dataset,
        category=meta.category,
        action=meta.action,
        prompt=meta.prompt,
        clip=meta.clip or "",
        source_sha256=meta.source_sha256,
        key=meta.extra.get("key", ""),
        outputs={str(npz.parent / name): sha for name, sha in json.loads(meta.extra.get("outputs", "{}")).items()},
        rig_path=str(rig) if rig.exists() else None,
        motion_path=str(motion) if motion.exists() else None,
    )


def ingest_item(
    item: SourceItem, data_root: str | os.PathLike[str], spec: SampleSpec = SampleSpec()
) -> IngestedSequence:
    """THE ingest stage: one work item into ``<data_root>/sequences``; idempotent, atomic.

    Parameters
    ----------
    item : what to read (file, clip, window)
    data_root : the data root (``sequences/`` is written)
    spec : fps and frames per window (the item picks clip and window)

    Returns
    -------
    IngestedSequence: ``cached`` when every output recorded for the same key was served,
    ``rebuilt`` saying why an earlier output was not (missing, damaged, replaced).

    Raises
    ------
    InputError for bad input (naming the file and the problem).
    """
    out_dir = Path(data_root) / "sequences"
    seq_id = sequence_id(item)
    npz = out_dir / f"{seq_id}.npz"
    if item.missing_reason:
        raise InputError(item.source, item.missing_reason)
    if not Path(item.source).exists():
        raise InputError(item.source, "no such file or folder")
    sha = source_hash(item)
    key = ingest_key(item, spec, sha)
    hit, rebuilt = _cached(npz, key)
    if hit is not None:
        return hit
    result, motion, reader, version, available = read_item(item, spec)
    rig_path, motion_path = npz.with_suffix(".rig.npz"), npz.with_suffix(".motion.npz")
    meta = SequenceMeta(
        id=seq_id,
        dataset=item.dataset,
        category=item.category,
        action=item.action,
        prompt=item.prompt,
        fps=spec.fps,
        clip=(result.clip if result else None) or item.clip,
        source_path=str(Path(item.source).resolve()),
        source_sha256=sha,
        reader=reader,
        reader_version=version,
        extra={"key": key, "kind": "mesh" if result else "skeleton", "frames_available": str(available)},
    )
    written: list[Path] = []
    try:
        sidecar_path(npz).unlink(missing_ok=True)  # the sidecar marks completion: drop it first
        for stale in (rig_path, motion_path, npz):
            stale.unlink(missing_ok=True)
        if result is not None and result.rig is not None:
            written.append(result.rig.save(rig_path))
        if motion is not None:
            written.append(motion.save(motion_path))
        if result is not None:
            written.append(save_sequence(npz, result.sequence, meta))
            frames = result.sequence.frames
        else:
            frames = motion.frames
        outputs = {p.name: output_sha256(p) for p in written}
        meta = meta.model_copy(update={"frames": frames, "extra": {**meta.extra, "outputs": json.dumps(outputs)}})
        if result is not None:
            meta = meta.model_copy(
                update={"vertices": result.sequence.num_vertices, "faces": int(result.sequence.faces.shape[0])}
            )
        write_text_atomic(sidecar_path(npz), meta.model_dump_json(indent=2))
        written.append(sidecar_path(npz))
    except BaseException:
        for path in written + [npz]:
            path.unlink(missing_ok=True)
        raise
    return _record(meta, npz).model_copy(update={"rebuilt": rebuilt})


def ingest_sources(
    sources: list[str],
    data_root: str | os.PathLike[str],
    kind: str = "auto",
    spec: SampleSpec = SampleSpec(),
    objaverse_cache: str | None = None,
    captions: str | None = None,
    download: bool = False,
    windows: str = "first",
) -> IngestReport:
    """Ingest every source (every clip, and with ``windows="all"`` every window of ``spec.frames``).

    A bad input becomes one line in ``failures`` and costs nothing else; every entry that discovery
    did not take is listed in ``skipped`` with its reason. The caller holds the data root's lock.
    """
    sequences: list[IngestedSequence] = []
    failures: list[IngestFailure] = []
    skipped: list[SkippedEntry] = []
    for source in sources:
        try:
            # Resolved, as the dataset stage does: ingest keys hold the source path, so the same files
            # reached from another working directory are served from the cache.
            found = discover_source(
                Path(source).resolve(),
                kind,
                spec.clip,
                objaverse_cache,
                captions,
                download,
                spec.fps,
                spec.frames,
                windows,
            )
        except (InputError, OSError, ValueError) as exc:
            failures.append(IngestFailure(source=str(source), error=str(exc)))
            continue
        skipped += found.skipped
        for item in found.items:
            try:
                sequences.append(ingest_item(item, data_root, spec))
            except InputError as exc:
                failures.append(IngestFailure(source=item.source, error=str(exc)))
            except (OSError, ValueError, KeyError, IndexError, TypeError, MemoryError) as exc:
                # Readers name their own problems; anything else is still this file's fault.
                log.debug("unexpected error reading %s", item.source, exc_info=True)
                failures.append(
                    IngestFailure(source=item.source, error=f"{item.source}: {exc.__class__.__name__}: {exc}")
                )
    return IngestReport(sequences=sequences, failures=failures, skipped=skipped)
