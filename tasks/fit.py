"""The fitting stage: a source and a rig in, a :class:`PoseTrack` out."""

from __future__ import annotations

import os
from pathlib import Path

from ..data_schemas.errors import InputError
from ..data_schemas.pose import PoseTrack
from ..data_schemas.rig import Rig
from ..data_schemas.sequence import MeshSequence, load_sequence, sidecar_path
from ..models.fitting import FitConfig, FitProblem, fit, solver_device
from .ingest.base import SampleSpec
from .ingest.pipeline import read_item
from .ingest.sources import discover
from .rigging import METHODS, rig_mesh


def load_sequence_and_rig(
    source: str | os.PathLike[str],
    rig_method: str = "source",
    spec: SampleSpec = SampleSpec(),
    require_animation: bool = True,
) -> tuple[MeshSequence, Rig]:
    """A mesh sequence and the rig to fit it with, from a canonical ``.npz`` or anything ingest reads.

    ``rig_method``: ``source`` (the file's own skin) or a rigger (``geometric``, ``motion``,
    ``unirig``) run on the first frame (``motion`` on the whole sequence).
    """
    path = Path(source)
    if rig_method not in METHODS:
        raise InputError(path, f"unknown rig method {rig_method!r} (available: {', '.join(METHODS)})")
    if path.suffix == ".npz" and sidecar_path(path).exists():
        sequence, _ = load_sequence(path)
        rig_file = path.with_suffix(".rig.npz")
        file_rig = Rig.load(rig_file) if rig_file.exists() else None
    else:
        items = discover(path)
        if len(items) != 1:
            raise InputError(path, f"fit takes one sequence; this source holds {len(items)}")
        result, _, _, _ = read_item(items[0], spec, require_animation)
        if result is None:
            raise InputError(path, "a skeleton-only source has no mesh to fit")
        sequence, file_rig = result.sequence, result.rig
    if rig_method == "source" and file_rig is None:
        raise InputError(path, "the source has no skin of its own (choose a rigger: --rig geometric)")
    return sequence, rig_mesh(sequence.vertices[0], sequence.faces, rig_method, sequence=sequence, file_rig=file_rig)


def fit_source(
    source: str | os.PathLike[str],
    rig_method: str = "source",
    config: FitConfig = FitConfig(),
    spec: SampleSpec = SampleSpec(),
    out: str | os.PathLike[str] | None = None,
) -> tuple[PoseTrack, dict]:
    """Fit one source; returns the track and the summary the CLI prints."""
    sequence, rig = load_sequence_and_rig(source, rig_method, spec)
    problem = FitProblem.from_sequence(sequence, rig, str(source))
    track = fit(problem, config)
    if out is not None:
        track.save(out)
    summary = {
        "solver": config.solver,
        "device": solver_device(config),
        "rig": rig_method,
        "frames": track.frames,
        "joints": rig.num_joints,
        "vertices": sequence.num_vertices,
        "mse": track.mse,
        "max_vertex_error": track.max_vertex_error,
        "seconds": track.seconds,
        "frames_per_second": track.frames / track.seconds if track.seconds > 0 else float("inf"),
    }
    if "temporal_weight" in track.extra:
        summary.update(
            temporal_weight=track.extra["temporal_weight"],
            temporal_energy_per_vertex=track.extra["temporal_energy_per_vertex"],
        )
    return track, summary
