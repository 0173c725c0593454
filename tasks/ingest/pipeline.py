"""The ingest stage: read any source into canonical sequences under ``<data_root>/sequences``.

Per sequence ``<id>``: ``<id>.npz`` + ``<id>.json`` (the canonical sequence and its sidecar, written
last: its presence marks the sequence complete), ``<id>.rig.npz`` when the source has its own rig, and
``<id>.motion.npz`` when the source carries joint motion (a skin's joints, a BVH).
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
from ...data_schemas.ingest import IngestedSequence, IngestFailure, IngestReport
from ...data_schemas.motion import SkeletonMotion
from ...data_schemas.rig import Rig
from ...data_schemas.sequence import MeshSequence, SequenceMeta, load_sequence, save_sequence, sidecar_path
from ...models.transforms import chain_world_transforms, compose_trs, linear_blend_skinning
from .base import ReadResult, SampleSpec, sample_times
from .bvh import READER_VERSION as BVH_READER_VERSION
from .bvh import read_bvh
from .sources import SourceItem, discover, slug

log = logging.getLogger(__name__)

# Truebones: the BVH rest pose must put the mesh's joints within this fraction of its diagonal.
REST_POSE_TOLERANCE = 0.05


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


def sample_motion(motion: SkeletonMotion, spec: SampleSpec) -> SkeletonMotion:
    """Frames of ``motion`` nearest to the times ``spec`` asks for (BVH frames are not resampled)."""
    times = sample_times(0.0, (motion.frames - 1) / motion.fps, spec)
    index = np.clip(np.rint(times * motion.fps).astype(np.int64), 0, motion.frames - 1)
    return replace(
        motion,
        local_rotations=motion.local_rotations[index],
        local_translations=motion.local_translations[index],
        fps=spec.fps,
    )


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
            f"BVH rest pose does not match the bind pose of {mesh_path.name} (a joint is {offset:.3g} away, diagonal {diag:.3g})",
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


def read_item(
    item: SourceItem, spec: SampleSpec, require_animation: bool = True
) -> tuple[ReadResult | None, SkeletonMotion | None, str, int]:
    """Read one work item: (mesh result or None for skeleton-only, ground-truth motion, reader, version).

    ``require_animation=False`` accepts static meshes (a lone OBJ/PLY, a glTF without clips) as one
    frame: what rigging and animating a new mesh start from.
    """
    source = Path(item.source)
    if item.missing_reason:
        raise InputError(source, item.missing_reason)
    spec = replace(spec, clip=item.clip if item.clip is not None else spec.clip)
    if item.kind in ("gltf", "diffusion4d"):
        from .gltf import read_gltf

        result = read_gltf(source, spec, require_animation=require_animation)
        return result, result.motion, result.reader, result.reader_version
    if item.kind == "fbx":
        from .fbx import read_fbx

        result = read_fbx(source, spec)
        return result, result.motion, result.reader, result.reader_version
    if item.kind == "mesh":
        if require_animation:
            raise InputError(source, "a single OBJ/PLY is a static mesh: give a folder of frames for a sequence")
        from .meshseq import read_mesh_frame

        vertices, faces = read_mesh_frame(source)
        sequence = MeshSequence(vertices[None], faces, np.zeros(1))
        sequence.check(source)
        return ReadResult(sequence=sequence, reader="mesh", reader_version=1, fps=spec.fps), None, "mesh", 1
    if item.kind == "meshseq":
        from .meshseq import read_mesh_sequence

        result = read_mesh_sequence(source, spec)
        return result, None, result.reader, result.reader_version
    if item.kind in ("bvh", "truebones"):
        motion = sample_motion(read_bvh(source), spec)
        if item.kind == "bvh" or item.mesh is None:
            return None, motion, "bvh", BVH_READER_VERSION
        sequence, rig = skin_with_motion(Path(item.mesh), source, motion)
        sequence.check(source)
        result = ReadResult(
            sequence=sequence,
            reader="truebones",
            reader_version=BVH_READER_VERSION,
            fps=spec.fps,
            rig=rig,
            motion=motion,
        )
        return result, motion, result.reader, result.reader_version
    raise InputError(source, f"unknown source kind {item.kind!r}")


def sequence_id(item: SourceItem) -> str:
    if item.uid:
        return slug(item.uid)
    if item.dataset == "truebones":
        return slug(f"{item.category}__{item.action}")
    stem = Path(item.source).stem if Path(item.source).is_file() else Path(item.source).name
    return slug(stem + (f"__{item.clip}" if item.clip else ""))


def source_hash(item: SourceItem) -> str:
    """The content hash of an item: its source file (or folder) and, if any, its mesh."""
    digest = file_sha256(item.source)
    if item.mesh:
        digest = hashlib.sha256((digest + file_sha256(item.mesh)).encode()).hexdigest()
    return digest


def _cached(npz: Path, sha: str, spec: SampleSpec) -> IngestedSequence | None:
    """The existing record when ``npz`` was made from the same bytes with the same sampling."""
    side = sidecar_path(npz)
    if not side.exists():
        return None
    meta = SequenceMeta.model_validate(json.loads(side.read_text()))
    if meta.source_sha256 != sha or meta.extra.get("spec") != _spec_key(spec):
        return None
    return _record(meta, npz)


def _spec_key(spec: SampleSpec) -> str:
    return f"fps={spec.fps};frames={spec.frames};clip={spec.clip}"


def _record(meta: SequenceMeta, npz: Path) -> IngestedSequence:
    rig, motion = npz.with_suffix(".rig.npz"), npz.with_suffix(".motion.npz")
    return IngestedSequence(
        id=meta.id,
        path=str(npz),
        kind=meta.extra.get("kind", "mesh"),
        frames=meta.frames,
        vertices=meta.vertices,
        faces=meta.faces,
        fps=meta.fps,
        dataset=meta.dataset,
        category=meta.category,
        action=meta.action,
        prompt=meta.prompt,
        source_sha256=meta.source_sha256,
        rig_path=str(rig) if rig.exists() else None,
        motion_path=str(motion) if motion.exists() else None,
    )


def ingest_item(
    item: SourceItem, data_root: str | os.PathLike[str], spec: SampleSpec = SampleSpec()
) -> IngestedSequence:
    """Ingest one work item into ``<data_root>/sequences``; idempotent, atomic, raises InputError."""
    out_dir = Path(data_root) / "sequences"
    seq_id = sequence_id(item)
    npz = out_dir / f"{seq_id}.npz"
    if item.missing_reason:
        raise InputError(item.source, item.missing_reason)
    if not Path(item.source).exists():
        raise InputError(item.source, "no such file or folder")
    sha = source_hash(item)
    if (hit := _cached(npz, sha, spec)) is not None:
        return hit
    result, motion, reader, version = read_item(item, spec)
    rig_path, motion_path = npz.with_suffix(".rig.npz"), npz.with_suffix(".motion.npz")
    meta = SequenceMeta(
        id=seq_id,
        dataset=item.dataset,
        category=item.category,
        action=item.action,
        prompt=item.prompt,
        fps=spec.fps,
        clip=result.clip if result else None,
        source_path=str(Path(item.source).resolve()),
        source_sha256=sha,
        reader=reader,
        reader_version=version,
        extra={"spec": _spec_key(spec), "kind": "mesh" if result else "skeleton"},
    )
    written: list[Path] = []
    try:
        sidecar_path(npz).unlink(missing_ok=True)  # the sidecar marks completion: drop it first
        for stale in (rig_path, motion_path):
            stale.unlink(missing_ok=True)
        if result is not None and result.rig is not None:
            written.append(result.rig.save(rig_path))
        if motion is not None:
            written.append(motion.save(motion_path))
        if result is not None:
            written.append(save_sequence(npz, result.sequence, meta))
            meta = load_sequence(npz)[1]
        else:  # skeleton-only: the sidecar describes the motion file
            meta = meta.model_copy(update={"frames": motion.frames})
            write_text_atomic(sidecar_path(npz), meta.model_dump_json(indent=2))
        written.append(sidecar_path(npz))
    except BaseException:
        for path in written + [npz]:
            path.unlink(missing_ok=True)
        raise
    record = _record(meta, npz)
    if result is None:
        record = record.model_copy(update={"path": str(motion_path)})
    return record


def ingest_sources(
    sources: list[str],
    data_root: str | os.PathLike[str],
    kind: str = "auto",
    spec: SampleSpec = SampleSpec(),
    objaverse_cache: str | None = None,
    captions: str | None = None,
    download: bool = False,
) -> IngestReport:
    """Ingest every source; a bad input becomes one line in ``failures`` and costs nothing else."""
    sequences: list[IngestedSequence] = []
    failures: list[IngestFailure] = []
    for source in sources:
        try:
            items = discover(
                source, kind, spec.clip if isinstance(spec.clip, str) else None, objaverse_cache, captions, download
            )
        except (InputError, OSError, ValueError) as exc:
            failures.append(IngestFailure(source=str(source), error=str(exc)))
            continue
        for item in items:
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
    return IngestReport(sequences=sequences, failures=failures)
