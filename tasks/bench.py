"""Benchmarks that print figures (speed and memory targets live here, never in tests)."""

from __future__ import annotations

import contextlib
import os
import statistics
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from .export.gltf_writer import write_skinned_glb
from .ingest.base import SampleSpec
from .ingest.gltf import read_gltf
from .ingest.pipeline import ingest_sources
from .zoo import make_creature, write_zoo


@contextlib.contextmanager
def one_core() -> Iterator[None]:
    """Pin this process to one CPU (Linux), so figures read 'on one core'."""
    if not hasattr(os, "sched_getaffinity"):
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def _best_of(repeat: int, fn) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def bench_ingest(
    vertices: int = 30000, joints: int = 60, frames: int = 24, zoo_count: int = 5, repeat: int = 3
) -> dict:
    """Ingest time of a large skinned GLB on one core, and of the whole zoo (files + ingest)."""
    with tempfile.TemporaryDirectory(prefix="skelgen4d-bench-") as tmp:
        tmp_path = Path(tmp)
        creature = make_creature("quadruped", seed=0, vertices=vertices, joints=joints)
        motion = next(iter(creature.motions.values()))
        glb = tmp_path / "large.glb"
        write_skinned_glb(glb, creature.rig, creature.faces, motion)
        file_mb = round(glb.stat().st_size / 2**20, 2)
        spec = SampleSpec(frames=frames)
        with one_core():
            best, median = _best_of(repeat, lambda: read_gltf(glb, spec))
        start = time.perf_counter()
        manifest = write_zoo(tmp_path / "zoo", count=zoo_count)
        zoo_write = time.perf_counter() - start
        start = time.perf_counter()
        report = ingest_sources(
            [str(tmp_path / "zoo" / "gltf"), str(tmp_path / "zoo" / "truebones")],
            tmp_path / "data",
            spec=SampleSpec(frames=None),
        )
        zoo_ingest = time.perf_counter() - start
        start = time.perf_counter()
        ingest_sources(
            [str(tmp_path / "zoo" / "gltf"), str(tmp_path / "zoo" / "truebones")],
            tmp_path / "data",
            spec=SampleSpec(frames=None),
        )
        zoo_rerun = time.perf_counter() - start
    return {
        "large_glb": {
            "vertices": creature.num_vertices,
            "joints": creature.num_joints,
            "frames": frames,
            "file_mb": file_mb,
            "seconds_best": round(best, 4),
            "seconds_median": round(median, 4),
            "cores": 1,
        },
        "zoo": {
            "creatures": len(manifest.creatures),
            "sequences": len(report.sequences),
            "failures": len(report.failures),
            "write_seconds": round(zoo_write, 3),
            "ingest_seconds": round(zoo_ingest, 3),
            "rerun_seconds": round(zoo_rerun, 3),
        },
    }


def _shared_fox() -> Path | None:
    root = Path(os.environ.get("SKELGEN4D_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    fox = root / "gltf" / "Fox.glb"
    return fox if fox.exists() else None


def default_fit_inputs(tmp: Path, rig: str = "source") -> list[tuple[str, object]]:
    """(label, FitProblem) pairs: Fox's three clips (when ../shared is there) and one zoo creature,
    fitted with the file's own rig or with a rigger's rig of the first frame."""
    from ..models.fitting import FitProblem
    from .rigging import rig_mesh

    def problem(result):
        chosen = rig_mesh(
            result.sequence.vertices[0], result.sequence.faces, rig, sequence=result.sequence, file_rig=result.rig
        )
        return FitProblem.from_sequence(result.sequence, chosen)

    inputs = []
    fox = _shared_fox()
    if fox is not None:
        for clip in ("Survey", "Walk", "Run"):
            inputs.append((f"Fox:{clip}", problem(read_gltf(fox, SampleSpec(clip=clip, frames=None)))))
    creature = make_creature("quadruped", seed=1, vertices=3000, joints=30)
    glb = tmp / "zoo_dog.glb"
    write_skinned_glb(glb, creature.rig, creature.faces, creature.motions["walk"])
    inputs.append(("zoo:Dog_walk", problem(read_gltf(glb, SampleSpec(frames=None)))))
    return inputs


def large_fit_input(vertices: int = 20000, joints: int = 64, frames: int = 100):
    """A zoo creature of ``vertices`` and ``joints`` with a looping motion tiled to ``frames``."""
    import numpy as np

    from ..data_schemas.sequence import MeshSequence
    from ..models.fitting import FitProblem
    from ..models.transforms import skin_rig

    creature = make_creature("biped", seed=2, vertices=vertices, joints=joints)
    motion = creature.motions[sorted(creature.motions)[0]]
    index = np.arange(frames) % motion.frames
    world = motion.world_transforms()[index]
    sequence = MeshSequence(skin_rig(creature.rig, world), creature.faces, np.arange(frames) / motion.fps)
    return f"zoo:{creature.name} {creature.num_vertices}v {creature.num_joints}j {frames}f", FitProblem.from_sequence(
        sequence, creature.rig
    )


def dem_bones_transforms(problem, target_mse: float, max_sweeps: int = 400, repeat: int = 3) -> dict | None:
    """Dem Bones' transforms-only solve (weights fixed, bones free of the hierarchy) on the same
    problem, with the fewest sweeps that reach ``target_mse``; None when ``py-dem-bones`` is not
    installed.

    The sweep count is found one sweep per call (untimed, its error measured between calls); the
    time is then that of one call doing all of them, best of ``repeat``: every call recomputes
    Dem Bones' data moments, so timing the one-sweep calls would charge it a data pass per sweep.
    """
    try:
        from py_dem_bones import _py_dem_bones
    except ImportError:
        return None
    import numpy as np

    from ..models.fitting import skin_problem

    t, n, j = problem.frames, problem.rest.shape[0], problem.joints
    dense = np.zeros((j, n))
    np.add.at(
        dense,
        (problem.weight_indices.T, np.broadcast_to(np.arange(n), problem.weight_indices.T.shape)),
        problem.weights.T,
    )

    def solver(sweeps: int):
        dem = _py_dem_bones.DemBones()
        dem.nV, dem.nB, dem.nF, dem.nS = n, j, t, 1
        dem.fStart, dem.subjectID = np.array([0, t]), np.zeros(t, dtype=int)
        dem.transAffine = 0.0  # its default (10) regularises towards affine-free bones and stalls near 1e-7
        dem.nTransIters = sweeps
        dem.set_rest_pose(np.ascontiguousarray(problem.rest.T))
        dem.set_animated_poses(np.ascontiguousarray(problem.targets.transpose(0, 2, 1).reshape(3 * t, n)))
        dem.set_weights(dense)
        dem.set_transformations(np.tile(np.eye(4), (t, j)))
        return dem

    def mse_of(dem) -> float:
        pred = skin_problem(problem, np.asarray(dem.m).reshape(t, 4, j, 4).transpose(0, 2, 1, 3))
        return float(np.mean(np.sum((pred - problem.targets) ** 2, axis=-1)))

    stepping, sweeps, mse = solver(1), 0, float("inf")
    while sweeps < max_sweeps and mse > target_mse:
        stepping.computeTranformations()
        sweeps += 1
        mse = mse_of(stepping)
    best = float("inf")
    for _ in range(repeat):
        dem = solver(sweeps)
        start = time.perf_counter()
        dem.computeTranformations()
        best = min(best, time.perf_counter() - start)
    return {"seconds": best, "mse": mse_of(dem), "sweeps": sweeps}


def _fit_row(
    label: str,
    solver: str,
    problem,
    seconds: float,
    mse: float,
    max_vertex_error: float | None,
    extra: dict | None = None,
) -> dict:
    """One bench row; ``extra`` is the track's solver counters (``fast``: frames finished by LM and
    frames that ended on the sweep + LM budget)."""
    extra = extra or {}
    return {
        "input": label,
        "solver": solver,
        "frames": problem.frames,
        "joints": problem.joints,
        "vertices": int(problem.rest.shape[0]),
        "seconds": round(seconds, 4),
        "frames_per_second": round(problem.frames / seconds, 2),
        "mse": mse,
        "max_vertex_error": max_vertex_error,
        "lm_frames": extra.get("lm_frames"),
        "capped_frames": extra.get("capped_frames"),
    }


def bench_fit(
    sources: list[str],
    solvers: list[str],
    large: bool = False,
    device: str = "cpu",
    rig: str = "source",
    max_frames: int | None = None,
) -> dict:
    """Solvers side by side on the same inputs in one process; speed-ups against adam-paper.

    ``max_frames`` keeps only each input's first frames (the per-frame solvers cost ~1 s a frame).
    """
    from ..models.fitting import FitConfig, FitProblem, fit
    from .fit import load_sequence_and_rig

    rows = []
    with tempfile.TemporaryDirectory(prefix="skelgen4d-bench-") as tmp:
        if sources:
            inputs = []
            for source in sources:
                sequence, chosen = load_sequence_and_rig(source, rig, SampleSpec(frames=None))
                inputs.append((source, FitProblem.from_sequence(sequence, chosen, source)))
        else:
            inputs = default_fit_inputs(Path(tmp), rig)
        if max_frames is not None:
            inputs = [(label, replace(problem, targets=problem.targets[:max_frames])) for label, problem in inputs]
        if large:
            inputs.append(large_fit_input())
        # Loads the compiled kernels (numba's on-disk cache, or a first compile) outside the timings.
        fit(replace(inputs[0][1], targets=inputs[0][1].targets[:2]), FitConfig(device=device))

        def timed(problem, config: FitConfig):
            """fast (milliseconds) best of 3, as Dem Bones is; the per-frame solvers once."""
            tracks = [fit(problem, config) for _ in range(3 if config.solver == "fast" else 1)]
            return min(tracks, key=lambda track: track.seconds)

        for label, problem in inputs:
            per_input = []
            for solver in solvers:
                if large and label == inputs[-1][0] and solver != "fast":
                    continue  # the per-frame solvers would take hours at this size
                track = timed(problem, FitConfig(solver=solver, device=device))
                per_input.append(
                    _fit_row(label, solver, problem, track.seconds, track.mse, track.max_vertex_error, track.extra)
                )
            fast = next((r for r in per_input if r["solver"] == "fast"), None)
            target = max(fast["mse"], 1e-10) if fast else 1e-10
            dem = (
                None
                if rig != "source"
                else dem_bones_transforms(problem, target_mse=target)
                if not (large and label == inputs[-1][0])
                else None
            )
            if dem is not None:
                per_input.append(
                    _fit_row(label, f"dem-bones({dem['sweeps']} sweeps)", problem, dem["seconds"], dem["mse"], None)
                )
                # The same stopping rule for ours: done once the MSE is below Dem Bones' target.
                track = timed(problem, FitConfig(solver="fast", device=device, tolerance=target))
                per_input.append(
                    _fit_row(
                        label,
                        f"fast(to {target:.0e})",
                        problem,
                        track.seconds,
                        track.mse,
                        track.max_vertex_error,
                        track.extra,
                    )
                )
            reference = next((r for r in per_input if r["solver"] == "adam-paper"), None)
            for row in per_input:
                row["speedup_vs_adam_paper"] = round(reference["seconds"] / row["seconds"], 1) if reference else None
            rows.extend(per_input)
    return {
        "rig": rig,
        "results": rows,
        "torch_threads": __import__("torch").get_num_threads(),
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
    }


def bench_rig(
    methods: tuple[str, ...] | list[str] = ("geometric", "motion", "source"),
    frames: int | None = None,
    large_vertices: int = 50000,
) -> dict:
    """Rig quality (the stage-1 MSE each rig allows) per method and asset, and rigging time."""
    from ..data_schemas.sequence import MeshSequence
    from ..models.fitting import FitConfig, FitProblem, fit
    from ..models.transforms import skin_rig
    from .rigging import rig_mesh, validate_rig

    assets = []
    for kind, action in (("quadruped", "walk"), ("biped", "wave"), ("fish", "swim")):
        creature = make_creature(kind, seed=0, vertices=3000)
        motion = creature.motions[action]
        sequence = MeshSequence(
            skin_rig(creature.rig, motion.world_transforms()), creature.faces, np.arange(motion.frames) / motion.fps
        )
        assets.append((f"zoo:{creature.name}_{action}", sequence, creature.rig))
    fox = _shared_fox()
    if fox is not None:
        result = read_gltf(fox, SampleSpec(clip="Survey", frames=frames))
        assets.append(("Fox:Survey", result.sequence, result.rig))
    rows = []
    for label, sequence, file_rig in assets:
        for method in methods:
            start = time.perf_counter()
            rig = rig_mesh(sequence.vertices[0], sequence.faces, method, sequence=sequence, file_rig=file_rig)
            rig_seconds = time.perf_counter() - start
            track = fit(FitProblem.from_sequence(sequence, rig), FitConfig())
            rows.append(
                {
                    "input": label,
                    "method": method,
                    "joints": rig.num_joints,
                    "valid": not validate_rig(rig),
                    "rig_seconds": round(rig_seconds, 3),
                    "fit_seconds": round(track.seconds, 3),
                    "mse": track.mse,
                }
            )
    big = make_creature("biped", seed=3, vertices=large_vertices)
    start = time.perf_counter()
    rig_mesh(big.rig.rest_vertices, big.faces, "geometric")
    return {
        "results": rows,
        "geometric_large": {"vertices": big.num_vertices, "seconds": round(time.perf_counter() - start, 2)},
    }


def _stage_seconds(outcome) -> float:
    """A sequence outcome's ingest + rig + fit seconds."""
    return sum(stage.seconds for stage in outcome.stages.values())


def bench_dataset_files(
    sources: list[str],
    rig: str = "geometric",
    frames: int | None = 24,
    windows: str = "all",
    solver: str = "fast",
    repeat: int = 3,
) -> dict:
    """The dataset stages (no Prefect) over real files: seconds per file and per sequence.

    Every clip and window of every file under ``sources`` goes through
    :func:`skelgen4d.tasks.dataset.process_item` on a fresh scratch data root ``repeat`` times,
    after one warm-up sequence (imports, compiled kernels); a sequence's seconds (ingest + rig +
    fit) are its best run, as ``timeit`` does, so one scheduler hiccup does not pick the slowest.
    Reported: per file its sequences, vertices, joints and seconds; per sequence the seconds per
    1,000 vertices, and the slowest sequence against the median of that figure (the bounded-fit
    target: at most 2x), both per 1,000 of the file's vertices and per 1,000 distinct vertex
    positions (glTF splits a vertex at every UV or normal seam, 1-4x on the real files; the rigger
    welds them back, see :func:`skelgen4d.tasks.rigging.mesh.weld`).
    """
    from ..data_schemas.sequence import load_sequence
    from . import dataset
    from .rigging.mesh import weld

    config = dataset.StageConfig(frames=frames, windows=windows, rig=rig, solver=solver)
    items = []
    skipped = []
    for source in sources:
        found = dataset.discover_items(source, "generic", config)
        items += found.items
        skipped += found.skipped
    runs: list[list] = []
    with tempfile.TemporaryDirectory(prefix="skelgen4d-bench-") as tmp:
        if items:
            dataset.process_item(items[0], Path(tmp) / "warm-up", config)
        for run in range(max(1, repeat)):
            runs.append([dataset.process_item(item, Path(tmp) / f"data-{run}", config) for item in items])
        outcomes = [min(tries, key=_stage_seconds) for tries in zip(*runs, strict=True)]  # each one's best run
        distinct = {
            o.id: len(weld(sequence.vertices[0], sequence.faces)[0])
            for o in outcomes
            if o.kind == "mesh" and o.vertices
            for sequence in [load_sequence(o.sequence_path)[0]]
        }
    per_file: dict[str, dict] = {}
    per_sequence = []
    for outcome in outcomes:
        seconds = _stage_seconds(outcome)
        entry = per_file.setdefault(
            outcome.source, {"sequences": 0, "succeeded": 0, "seconds": 0.0, "vertices": 0, "joints": 0}
        )
        entry["sequences"] += 1
        entry["succeeded"] += outcome.status == "succeeded"
        entry["seconds"] += seconds
        entry["vertices"], entry["joints"] = outcome.vertices, max(entry["joints"], outcome.joints)
        if outcome.id in distinct:
            fit = outcome.stages.get("fit")
            per_sequence.append(
                {
                    "id": outcome.id,
                    "vertices": outcome.vertices,
                    "distinct_vertices": distinct[outcome.id],
                    "joints": outcome.joints,
                    "frames": outcome.frames,
                    "status": outcome.status,
                    "relative_error": round(outcome.relative_error, 4) if outcome.relative_error is not None else None,
                    "seconds": round(seconds, 3),
                    "rig_seconds": round(outcome.stages["rig"].seconds, 3) if "rig" in outcome.stages else None,
                    "fit_seconds": round(fit.seconds, 3) if fit else None,
                    "seconds_per_1k_vertices": seconds / outcome.vertices * 1000,
                    "seconds_per_1k_distinct_vertices": seconds / distinct[outcome.id] * 1000,
                }
            )
    figures = {
        "config": config.model_dump() | {"repeat": max(1, repeat)},
        "files": {Path(k).name: v | {"seconds": round(v["seconds"], 3)} for k, v in per_file.items()},
        "sequences": len(outcomes),
        "succeeded": sum(o.status == "succeeded" for o in outcomes),
        "skipped": len(skipped),
        "total_seconds": round(sum(v["seconds"] for v in per_file.values()), 2),
    }
    for suffix in ("", "_distinct"):
        rate = f"seconds_per_1k{suffix}_vertices"
        median = statistics.median(s[rate] for s in per_sequence) if per_sequence else 0.0
        slowest = max(per_sequence, key=lambda s: s[rate], default=None)
        figures[f"median_{rate}"] = round(median, 4)
        figures[f"slowest{suffix}"] = slowest["id"] if slowest else None
        figures[f"slowest_vs_median{suffix}"] = round(slowest[rate] / median, 2) if slowest and median else None
    for s in per_sequence:
        for rate in ("seconds_per_1k_vertices", "seconds_per_1k_distinct_vertices"):
            s[rate] = round(s[rate], 4)
    return figures | {"per_sequence": per_sequence}
