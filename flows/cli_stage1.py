"""Stage 1 commands: ``ingest``, ``rig``, ``fit``, ``dataset run|report`` and ``export``."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import click

from ..data_schemas.errors import InputError
from .cli_common import _clip_option, _emit, _fail_json, _flow_server, _frames_option


@click.command()
@click.argument("sources", nargs=-1, required=True)
@click.option(
    "--out", "data_root", required=True, type=click.Path(file_okay=False), help="Data root to write sequences/ into."
)
@click.option(
    "--kind",
    type=click.Choice(["auto", "generic", "gltf", "fbx", "bvh", "meshseq", "diffusion4d", "truebones"]),
    default="auto",
    show_default=True,
)
@click.option("--clip", default=None, help="Only this animation clip (name or index; default: every clip).")
@click.option("--fps", type=float, default=30.0, show_default=True)
@click.option("--frames", default="24", show_default=True, help="Frames per window, or 'all' (each clip whole).")
@click.option(
    "--windows",
    type=click.Choice(["first", "all"]),
    default="first",
    show_default=True,
    help="A clip longer than --frames: its first window, or every window of --frames frames.",
)
@click.option("--wait", is_flag=True, help="Wait for another writer of the data root instead of refusing.")
@click.option(
    "--objaverse-cache",
    type=click.Path(file_okay=False),
    default=None,
    help="Diffusion4D: folder with glbs/<shard>/<uid>.glb.",
)
@click.option(
    "--captions", type=click.Path(dir_okay=False), default=None, help="Diffusion4D: captions by uid (CSV or JSON)."
)
@click.option("--download", is_flag=True, help="Diffusion4D: fetch missing uids with the objaverse package (network).")
@click.option("--json", "as_json", is_flag=True)
def ingest(
    sources, data_root, kind, clip, fps, frames, windows, wait, objaverse_cache, captions, download, as_json
) -> None:
    """Read animated meshes (glTF, FBX, BVH, mesh sequences, Diffusion4D, Truebones) into canonical sequences."""
    from ..data_schemas.dataroot import data_root_lock
    from ..tasks.ingest.base import SampleSpec
    from ..tasks.ingest.pipeline import ingest_sources

    try:
        spec = SampleSpec(fps=fps, frames=_frames_option(frames), clip=_clip_option(clip))
    except click.BadParameter as exc:
        raise click.UsageError(f"--frames: {exc}") from exc
    with data_root_lock(data_root, wait=wait, command="ingest"):
        report = ingest_sources(list(sources), data_root, kind, spec, objaverse_cache, captions, download, windows)
    for failure in report.failures:
        logging.getLogger("skelgen4d.ingest").warning("failed: %s", failure.error)
    payload = {
        "sequences": [
            s.model_dump(
                include={
                    "id",
                    "path",
                    "kind",
                    "clip",
                    "frames",
                    "frames_available",
                    "vertices",
                    "faces",
                    "fps",
                    "dataset",
                    "category",
                    "action",
                    "prompt",
                    "source_sha256",
                }
            )
            for s in report.sequences
        ],
        "failures": [f.model_dump() for f in report.failures],
        "skipped": [s.model_dump() for s in report.skipped],
    }
    _emit(
        payload,
        as_json,
        f"ingested {len(report.sequences)} sequences into {data_root}, {len(report.failures)} failures, "
        f"{len(report.skipped)} entries not taken",
    )


@click.command("rig")
@click.argument("source")
@click.option(
    "--method", type=click.Choice(["geometric", "source", "unirig", "motion"]), default="geometric", show_default=True
)
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Rig file (.npz).")
@click.option(
    "--export-glb",
    default=None,
    type=click.Path(dir_okay=False),
    help="Also write the rigged rest mesh as a skinned GLB.",
)
@click.option("--clip", default=None, help="Animation clip by name or index (default: the first).")
@click.option("--fps", type=float, default=30.0, show_default=True)
@click.option("--frames", default="all", show_default=True, help="Frames the motion rigger may use.")
@click.option("--window", type=int, default=0, show_default=True, help="Which window of --frames frames.")
@click.option("--json", "as_json", is_flag=True)
def rig_command(source, method, out, export_glb, clip, fps, frames, window, as_json) -> None:
    """Rig the first frame of a sequence or mesh (the motion rigger uses the whole sequence)."""
    import time

    from ..tasks.fit import rig_source
    from ..tasks.ingest.base import SampleSpec

    spec = SampleSpec(fps=fps, frames=_frames_option(frames), clip=_clip_option(clip), window=window)
    start = time.perf_counter()
    try:
        sequence, rig, problems, available = rig_source(source, method, spec, require_animation=False)
    except InputError as exc:
        _fail_json(exc, as_json, method=method, valid=False)
        return
    seconds = time.perf_counter() - start
    rig.save(out)
    if export_glb:
        from ..tasks.export.gltf_writer import write_skinned_glb

        write_skinned_glb(export_glb, rig, sequence.faces, None, name=Path(source).stem)
    _emit(
        {
            "method": method,
            "joints": rig.num_joints,
            "valid": not problems,
            "problems": problems,
            "frames": sequence.frames,
            "frames_available": available,
            "seconds": seconds,
        },
        as_json,
        f"{method} rig: {rig.num_joints} joints, "
        f"{'valid' if not problems else 'problems: ' + ', '.join(problems)} -> {out}",
    )


@click.command("fit")
@click.argument("source")
@click.option(
    "--rig",
    "rig_method",
    type=click.Choice(["source", "geometric", "motion", "unirig"]),
    default="source",
    show_default=True,
    help="The file's own skin, or a rigger.",
)
@click.option(
    "--solver", type=click.Choice(["fast", "adam-paper", "lstsq", "anneal"]), default="fast", show_default=True
)
@click.option(
    "--device",
    type=click.Choice(["cpu", "cuda", "auto"]),
    default="cpu",
    show_default=True,
    help="For the torch solvers; fast always runs on the CPU (the JSON says where it ran).",
)
@click.option("--clip", default=None, help="Animation clip by name or index (default: the first).")
@click.option("--fps", type=float, default=30.0, show_default=True)
@click.option("--frames", default="24", show_default=True, help="Frames per window, or 'all'.")
@click.option("--window", type=int, default=0, show_default=True, help="Which window of --frames frames.")
@click.option(
    "--temporal-weight",
    type=float,
    default=0.0,
    show_default=True,
    help="fast: weight of the bones' frame-to-frame motion against the data term.",
)
@click.option("--success-mse", type=float, default=1e-3, show_default=True, help="Verdict: MSE below this.")
@click.option(
    "--success-ratio",
    type=float,
    default=0.1,
    show_default=True,
    help="Verdict: RMS vertex error at most this fraction of the motion's RMS displacement from frame 0.",
)
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the PoseTrack (.npz).")
@click.option("--json", "as_json", is_flag=True)
def fit_command(
    source,
    rig_method,
    solver,
    device,
    clip,
    fps,
    frames,
    window,
    temporal_weight,
    success_mse,
    success_ratio,
    out,
    as_json,
) -> None:
    """Fit per-frame skeleton poses to one sequence, as a dataset run does (errors in the frame-0 unit cube)."""
    from ..tasks.dataset.stages import StageConfig
    from ..tasks.fit import fit_source
    from ..tasks.ingest.base import SampleSpec

    if temporal_weight and solver != "fast":
        raise click.UsageError("--temporal-weight applies to the fast solver")
    config = StageConfig(
        fps=fps,
        frames=_frames_option(frames),
        rig=rig_method,
        solver=solver,
        device=device,
        temporal_weight=temporal_weight,
        success_mse=success_mse,
        success_ratio=success_ratio,
    )
    spec = SampleSpec(fps=fps, frames=config.frames, clip=_clip_option(clip), window=window)
    try:
        _, summary = fit_source(source, config, spec, out)
    except InputError as exc:
        _fail_json(exc, as_json, rig=rig_method, solver=solver, success=False)
        return
    _emit(summary, as_json, " ".join(f"{k}={v}" for k, v in summary.items()))


@click.group()
def dataset() -> None:
    """Dataset processing: sources -> Parquet pseudo-skeleton shards (a Prefect flow)."""


@dataset.command("run")
@click.option("--source", required=True, type=click.Path(exists=True))
@click.option(
    "--kind",
    type=click.Choice(["auto", "zoo", "generic", "truebones", "diffusion4d"]),
    default="auto",
    show_default=True,
)
@click.option("--data-root", required=True, type=click.Path(file_okay=False))
@click.option(
    "--rig", type=click.Choice(["geometric", "motion", "unirig", "source"]), default="geometric", show_default=True
)
@click.option(
    "--solver", type=click.Choice(["fast", "adam-paper", "lstsq", "anneal"]), default="fast", show_default=True
)
@click.option("--runner", type=click.Choice(["threads", "processes", "dask"]), default="threads", show_default=True)
@click.option("--dask-address", default=None, help="Address of a running Dask scheduler (default: a LocalCluster).")
@click.option("--workers", type=int, default=2, show_default=True)
@click.option("--fps", type=float, default=30.0, show_default=True)
@click.option("--frames", default="24", show_default=True, help="Frames per window, or 'all' (each clip whole).")
@click.option(
    "--windows",
    type=click.Choice(["all", "first"]),
    default="all",
    show_default=True,
    help="A clip longer than --frames: every window of --frames frames (all), or only its first.",
)
@click.option(
    "--success-mse", type=float, default=1e-3, show_default=True, help="Verdict: MSE below this (frame-0 unit cube)."
)
@click.option(
    "--success-ratio",
    type=float,
    default=0.1,
    show_default=True,
    help="Verdict: RMS vertex error at most this fraction of the motion's RMS displacement from frame 0.",
)
@click.option("--only-failed", is_flag=True, help="Re-process exactly the sequences the manifest marks failed.")
@click.option("--objaverse-cache", default=None)
@click.option("--captions", default=None)
@click.option("--wait", is_flag=True, help="Wait for another run on the same data root instead of refusing.")
@click.option("--json", "as_json", is_flag=True)
def dataset_run(
    source,
    kind,
    data_root,
    rig,
    solver,
    runner,
    dask_address,
    workers,
    fps,
    frames,
    windows,
    success_mse,
    success_ratio,
    only_failed,
    objaverse_cache,
    captions,
    wait,
    as_json,
) -> None:
    """Run the dataset flow (ephemeral Prefect unless PREFECT_API_URL points at a server)."""
    from .dataset import DatasetRunParams, run_dataset

    params = DatasetRunParams(
        source=source,
        data_root=data_root,
        kind=kind,
        rig=rig,
        solver=solver,
        runner=runner,
        workers=workers,
        dask_address=dask_address,
        fps=fps,
        frames=_frames_option(frames),
        windows=windows,
        success_mse=success_mse,
        success_ratio=success_ratio,
        only_failed=only_failed,
        objaverse_cache=objaverse_cache,
        captions=captions,
        wait_for_lock=wait,
    )
    with _flow_server():
        summary = run_dataset(params)
    payload = summary.model_dump(exclude={"seconds"})
    _emit(
        payload,
        as_json,
        f"run {summary.run_id}: {summary.succeeded}/{summary.total - summary.skeleton_motion} mesh sequences "
        f"succeeded ({summary.static} static, {summary.skeleton_motion} skeleton-only rows, "
        f"{len(summary.skipped)} entries not taken); report {summary.report}",
    )


@dataset.command("report")
@click.option("--data-root", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True)
def dataset_report(data_root, as_json) -> None:
    """Print the last run's success-rate report."""
    report = Path(data_root) / "reports" / "report.json"
    if not report.exists():
        raise InputError(data_root, "no report yet: run 'skelgen4d dataset run' first")
    payload = json.loads(report.read_text())
    _emit(payload, as_json, (report.with_suffix(".md")).read_text())


@click.command("export")
@click.argument("sequence_id")
@click.option("--data-root", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--glb", default=None, help="Write a skinned, animated GLB here.")
@click.option("--bvh", default=None, help="Write the skeleton motion as BVH here.")
@click.option("--json", "as_json", is_flag=True)
def export_command(sequence_id, data_root, glb, bvh, as_json) -> None:
    """Export a dataset sequence's fitted pseudo-skeleton as GLB and/or BVH."""
    from ..tasks.export.sequence_export import export_sequence

    if not glb and not bvh:
        raise click.UsageError("give --glb and/or --bvh")
    result = export_sequence(sequence_id, data_root, glb, bvh)
    _emit(result, as_json, " ".join(f"{k}={v}" for k, v in result.items()))


# Put on the ``skelgen4d`` group by :mod:`.cli`.
COMMANDS = [
    ingest,
    rig_command,
    fit_command,
    dataset,
    export_command,
]
