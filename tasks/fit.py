"""``skelgen4d rig`` and ``skelgen4d fit`` on one source: the dataset flow's stages on one file.

:func:`load_sequence_and_rig` reads the source as the ingest stage does (the same clip, window and
sampling) and rigs it with :func:`skelgen4d.tasks.dataset.rig_stage`; :func:`fit_source` fits it with
:func:`skelgen4d.tasks.dataset.fit_stage` and judges it with :func:`skelgen4d.tasks.dataset.judge_fit`,
so what these commands print for a file is what a dataset run writes for it.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..data_schemas.errors import InputError
from ..data_schemas.pose import PoseTrack
from ..data_schemas.rig import Rig
from ..data_schemas.sequence import MeshSequence, load_sequence, sidecar_path
from .dataset.stages import StageConfig, fit_stage, judge_fit, motion_amplitude, rig_stage
from .ingest.base import SampleSpec
from .ingest.pipeline import read_item
from .ingest.sources import MESH_EXTENSIONS, STATIC_EXTENSIONS, SourceItem, detect_kind

RIG_METHODS = ("geometric", "source", "unirig", "motion")


def source_item(path: Path, spec: SampleSpec) -> SourceItem:
    """The work item of one file or frame folder: ``spec``'s clip (name or index) and window."""
    kind = detect_kind(path)
    if path.is_dir() and kind != "meshseq":
        raise InputError(path, "rig and fit take one file or frame folder (use 'dataset run' for a folder)")
    if not path.is_dir() and path.suffix.lower() not in MESH_EXTENSIONS | STATIC_EXTENSIONS:
        raise InputError(path, f"unsupported format {path.suffix or '(no extension)'!r}")
    clip = spec.clip
    return SourceItem(
        source=str(path),
        kind=kind,
        clip=clip if isinstance(clip, str) else None,
        clip_index=clip if isinstance(clip, int) else None,
        window=spec.window,
    )


def rig_source(
    source: str | os.PathLike[str],
    rig_method: str = "source",
    spec: SampleSpec = SampleSpec(),
    require_animation: bool = True,
) -> tuple[MeshSequence, Rig, list[str], int]:
    """Read a source and rig it: the ingest and rig stages of the dataset flow on one file.

    Parameters
    ----------
    source : a canonical ``.npz`` (with its sidecar) or anything ingest reads
    rig_method : ``source`` (the file's own skin, cleaned), ``geometric``, ``motion`` or ``unirig``
    spec : fps, frames per window, clip (name or index) and window
    require_animation : refuse a static mesh (``False``: rig or animate a still mesh)

    Returns
    -------
    (sequence (T, N, 3), rig, rig problems (empty: valid), frames of the whole clip)
    """
    path = Path(source)
    if rig_method not in RIG_METHODS:
        raise InputError(path, f"unknown rig method {rig_method!r} (available: {', '.join(RIG_METHODS)})")
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.suffix == ".npz" and sidecar_path(path).exists():
        sequence, meta = load_sequence(path)
        rig_file = path.with_suffix(".rig.npz")
        file_rig = Rig.load(rig_file) if rig_file.exists() else None
        available = int(meta.extra.get("frames_available", sequence.frames))
    else:
        result, _, _, _, available = read_item(source_item(path, spec), spec, require_animation)
        if result is None:
            raise InputError(path, "a skeleton-only source has no mesh to rig or fit")
        sequence, file_rig = result.sequence, result.rig
    rig, problems = rig_stage(sequence, file_rig, rig_method, path)
    return sequence, rig, problems, available


def load_sequence_and_rig(
    source: str | os.PathLike[str],
    rig_method: str = "source",
    spec: SampleSpec = SampleSpec(),
    require_animation: bool = True,
) -> tuple[MeshSequence, Rig]:
    """(sequence, rig) of :func:`rig_source` (what animating a mesh starts from)."""
    sequence, rig, _, _ = rig_source(source, rig_method, spec, require_animation)
    return sequence, rig


def fit_source(
    source: str | os.PathLike[str],
    config: StageConfig = StageConfig(),
    spec: SampleSpec | None = None,
    out: str | os.PathLike[str] | None = None,
) -> tuple[PoseTrack | None, dict]:
    """Fit one source as the dataset flow does; returns the track and the summary the CLI prints.

    Parameters
    ----------
    source : a file, frame folder or canonical ``.npz``
    config : rig method, solver and success thresholds (the dataset run's settings)
    spec : sampling, clip and window (default ``config.spec()``: the first clip's first window)
    out : also write the :class:`PoseTrack` here (``.npz``)

    Returns
    -------
    (track, summary): the summary holds the joints, the rig's problems, the fit's numbers and the
    verdict; with an invalid rig there is no fit (track None, ``success`` false), as in the flow.
    """
    spec = spec or config.spec()
    sequence, rig, problems, available = rig_source(source, config.rig, spec)
    from ..models.fitting import solver_device  # after the input is read: bad input fails fast

    summary: dict = {
        "solver": config.solver,
        "device": solver_device(config.fit_config()),
        "rig": config.rig,
        "joints": rig.num_joints,
        "rig_valid": not problems,
        "rig_problems": problems,
        "vertices": sequence.num_vertices,
        "frames": sequence.frames,
        "frames_available": available,
    }
    if problems:
        return None, summary | {"success": False, "reason": "invalid rig: " + ", ".join(problems)}
    track = fit_stage(sequence, rig, config, source)
    if out is not None:
        track.save(out)
    verdict = judge_fit(track.mse, track.max_vertex_error, motion_amplitude(sequence.normalized_vertices()), config)
    summary.update(
        mse=verdict.mse,
        max_vertex_error=verdict.max_error,
        max_displacement=verdict.max_displacement,
        rms_displacement=verdict.rms_displacement,
        relative_error=verdict.relative_error,
        static=verdict.static,
        success=verdict.success,
        reason=verdict.reason,
        seconds=track.seconds,
        frames_per_second=track.frames / track.seconds if track.seconds > 0 else float("inf"),
    )
    summary.update({k: v for k, v in track.extra.items()})
    return track, summary
