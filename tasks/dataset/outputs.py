"""What a dataset run leaves besides its per-sequence outputs: shards, manifest, success-rate report."""

from __future__ import annotations

import json
import os
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ...data_schemas.atomic import atomic_path, write_text_atomic
from ...data_schemas.hashing import digest
from ...data_schemas.ingest import SkippedEntry
from ...data_schemas.shards import SHARD_SCHEMA_VERSION, read_shard, rows_to_table
from ..ingest.pipeline import output_sha256, verify_outputs
from .records import STAGES, SequenceOutcome, StageRecord, load_outcomes, write_outcome
from .stages import StageConfig


def _row_problem(outcome: SequenceOutcome) -> str:
    """Why the recorded row file of ``outcome`` cannot go into a shard (``""``: it verifies)."""
    output = outcome.outputs.get("fit") or outcome.outputs.get("row")
    if output is None or outcome.fit_row not in output.files:
        return "its row file is not among the recorded fit outputs"
    return verify_outputs({outcome.fit_row: output.files[outcome.fit_row]})


def _unverified_row(data_root: str | os.PathLike[str], outcome: SequenceOutcome, problem: str) -> None:
    """Mark ``outcome`` (in place, and in its record) failed because its row file does not verify:
    it is reported with the reason, never dropped in silence, and the next run rebuilds it."""
    reason = f"{outcome.fit_row}: shard row not verified ({problem}); run again to rebuild it"
    outcome.status, outcome.failed_stage, outcome.reason, outcome.success = "failed", "fit", reason, False
    if "fit" in outcome.stages:
        outcome.stages["fit"] = outcome.stages["fit"].model_copy(update={"status": "failed", "reason": reason})
    write_outcome(data_root, outcome)


def _verdict_of(outcome: SequenceOutcome) -> dict:
    """The shard columns that the run's verdict decides (the same as its report and manifest)."""
    return {
        "success": outcome.success,
        "static": outcome.static,
        "failure_reason": outcome.reason if not outcome.success else "",
    }


def write_shards(
    data_root: str | os.PathLike[str], outcomes: list[SequenceOutcome], run_id: str, target_bytes: int = 64 << 20
) -> list[str]:
    """Gather the rows of ``outcomes`` (sorted by id) into zstd shards of about ``target_bytes``.

    Every row comes from its recorded fit (or skeleton) file, verified against the recorded hash,
    with the run's verdict; a sequence whose row file does not verify is marked failed with the
    reason (in ``outcomes`` and its record, so the report and manifest say so) and the next run
    rebuilds it. New shard files get run-unique names; ``shards/_index.json`` (written last,
    atomically) names the current set with each file's hash, and files outside it are removed, so a
    kill at any point leaves either the old or the new complete set listed. When the rows and
    verdicts are the ones the current set was made from and its files verify, it is kept as it is.

    Returns
    -------
    paths of the current shard files
    """
    root = Path(data_root)
    shard_dir = root / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    chosen = []
    for outcome in sorted(outcomes, key=lambda o: o.id):
        if not outcome.fit_row:
            continue  # failed before its fit, or static: no row (the manifest and report say why)
        if problem := _row_problem(outcome):
            _unverified_row(root, outcome, problem)
            continue
        chosen.append((outcome, (outcome.outputs.get("fit") or outcome.outputs["row"]).files[outcome.fit_row]))
    inputs = digest(
        [(o.id, sha, _verdict_of(o)) for o, sha in chosen] + [target_bytes, SHARD_SCHEMA_VERSION], length=None
    )
    index_path = shard_dir / "_index.json"
    try:
        index = json.loads(index_path.read_text())
        if index.get("inputs") == inputs and not verify_outputs(
            {str(shard_dir / name): sha for name, sha in index["hashes"].items()}
        ):
            return [str(shard_dir / n) for n in index["files"]]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass  # no usable index: write the set
    written: list[str] = []
    batch: list[dict] = []
    size = 0

    def flush() -> None:
        nonlocal batch, size
        if not batch:
            return
        name = f"part-{run_id}-{len(written):05d}.parquet"
        with atomic_path(shard_dir / name) as tmp:
            pq.write_table(rows_to_table(batch, name), tmp, compression="zstd")
        written.append(name)
        batch, size = [], 0

    for outcome, _ in chosen:
        row = read_shard(outcome.fit_row)[0] | _verdict_of(outcome)
        batch.append(row)
        size += 4 * row["frames"] * row["joints"] * 12
        if size >= target_bytes:
            flush()
    flush()
    write_text_atomic(
        index_path,
        json.dumps(
            {
                "run_id": run_id,
                "schema_version": SHARD_SCHEMA_VERSION,
                "files": written,
                "hashes": {name: output_sha256(shard_dir / name) for name in written},
                "inputs": inputs,
            },
            indent=1,
        ),
    )
    for stale in shard_dir.glob("*.parquet"):
        if stale.name not in written:
            stale.unlink()
    return [str(shard_dir / n) for n in written]


def current_shards(data_root: str | os.PathLike[str]) -> list[Path]:
    """The shard files the data root's ``shards/_index.json`` names (empty before a first run, or
    when the index cannot be read: the next run writes a new set)."""
    index = Path(data_root) / "shards" / "_index.json"
    try:
        return [index.parent / name for name in json.loads(index.read_text())["files"]]
    except (OSError, ValueError, KeyError, TypeError):
        return []


MANIFEST_SCHEMA = pa.schema(
    [
        ("id", pa.string()),
        ("source", pa.string()),
        ("dataset", pa.string()),
        ("category", pa.string()),
        ("clip", pa.string()),
        ("window", pa.int32()),
        ("kind", pa.string()),
        ("stage", pa.string()),
        ("status", pa.string()),
        ("reason", pa.string()),
        ("attempts", pa.int32()),
        ("seconds", pa.float64()),
        ("cached", pa.bool_()),
        ("rebuilt", pa.string()),
        ("shard", pa.string()),
        ("run_id", pa.string()),
        ("success", pa.bool_()),
        ("static", pa.bool_()),
        ("mse", pa.float64()),
        ("max_error", pa.float64()),
        ("relative_error", pa.float64()),
    ]
)


def write_manifest(data_root: str | os.PathLike[str], shards: list[str]) -> Path:
    """One row per sequence and stage, from the completion records (the truth for re-runs), with
    each sequence's verdict and its numbers (the same as in the shards and the report)."""
    root = Path(data_root)
    shard_of: dict[str, str] = {}
    for shard in shards:
        for seq_id in pq.read_table(shard, columns=["id"]).column("id").to_pylist():
            shard_of[seq_id] = Path(shard).name
    rows = []
    for outcome in load_outcomes(root).values():
        for stage in STAGES:
            rec = outcome.stages.get(stage)
            if rec is None:
                status = "failed" if outcome.failed_stage in (stage, "crash") else "not_run"
                rec = StageRecord(status=status, reason=outcome.reason if status == "failed" else "")
            rows.append(
                {
                    "id": outcome.id,
                    "source": outcome.source,
                    "dataset": outcome.dataset,
                    "category": outcome.category,
                    "clip": outcome.clip,
                    "window": outcome.window,
                    "kind": outcome.kind,
                    "stage": stage,
                    "status": rec.status,
                    "reason": rec.reason,
                    "attempts": outcome.attempts,
                    "seconds": rec.seconds,
                    "cached": rec.cached,
                    "rebuilt": rec.rebuilt,
                    "shard": shard_of.get(outcome.id, "") if stage == "fit" else "",
                    "run_id": outcome.run_id,
                    "success": outcome.success,
                    "static": outcome.static,
                    "mse": outcome.mse,
                    "max_error": outcome.max_error,
                    "relative_error": outcome.relative_error,
                }
            )
    path = root / "manifest.parquet"
    with atomic_path(path) as tmp:
        pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA), tmp)
    return path


def _reason_kind(outcome: SequenceOutcome) -> str:
    """A failure reason without the file name, so equal problems count together."""
    text = (
        outcome.reason.split(": ", 1)[1]
        if ": " in outcome.reason and outcome.reason.startswith(("/", "."))
        else outcome.reason
    )
    if outcome.failed_stage == "fit" and text.startswith("reconstruction MSE"):
        return "fit: reconstruction error above threshold"
    if outcome.failed_stage == "fit" and text.startswith("fit does not explain"):
        return "fit: error above the motion-relative threshold"
    if text.startswith("invalid rig"):
        return f"rig: {text}"
    return f"{outcome.failed_stage}: {text[:80]}"


def _rate(items: list[SequenceOutcome], config: StageConfig) -> dict:
    """Counts and rates of a group of outcomes; rates are over its mesh sequences (skeleton-only
    motion is counted apart, static clips count as not succeeded but apart from failures)."""
    n = len(items)
    meshes = [o for o in items if o.kind == "mesh"]
    m = max(1, len(meshes))
    ok = sum(o.status == "succeeded" for o in meshes)
    explained = [o for o in meshes if o.relative_error is not None and not o.static]
    return {
        "total": n,
        "mesh_sequences": len(meshes),
        "succeeded": ok,
        "failed": sum(o.status == "failed" for o in items),
        "static": sum(o.status == "static" for o in items),
        "skeleton_motion": sum(o.kind == "skeleton" for o in items),
        "success_rate": ok / m if meshes else 0.0,
        "valid_rig_rate": sum(o.rig_valid is True for o in meshes) / m if meshes else 0.0,
        "error_below_threshold_rate": sum(o.mse is not None and o.mse < config.success_mse for o in meshes) / m
        if meshes
        else 0.0,
        "explains_motion_rate": sum(o.relative_error <= config.success_ratio for o in explained) / m if meshes else 0.0,
    }


def frames_figures(outcomes: list[SequenceOutcome]) -> dict:
    """Frames used (sum over sequences) out of frames available (sum over distinct clips)."""
    used = sum(o.frames for o in outcomes if o.status != "failed" or o.frames)
    clips = {(o.source, o.clip): o.frames_available for o in outcomes if o.frames_available}
    return {"frames_used": int(used), "frames_available": int(sum(clips.values())), "clips": len(clips)}


def build_report(
    outcomes: list[SequenceOutcome],
    config: StageConfig,
    seconds: float,
    run_id: str,
    skipped: list[SkippedEntry] | None = None,
) -> dict:
    """The success-rate report of a run (``reports/report.json``)."""
    groups: dict[str, dict[str, list[SequenceOutcome]]] = {"dataset": defaultdict(list), "category": defaultdict(list)}
    for o in outcomes:
        groups["dataset"][o.dataset or "-"].append(o)
        groups["category"][f"{o.dataset}/{o.category}" if o.category else o.dataset or "-"].append(o)
    mses = np.array([o.mse for o in outcomes if o.mse is not None and o.kind == "mesh"], dtype=np.float64)
    quantiles = (
        {f"p{q}": float(np.quantile(mses, q / 100)) for q in (50, 90, 99)} | {"max": float(mses.max())}
        if len(mses)
        else {}
    )
    cached = sum(bool(o.stages) and all(s.cached or s.status == "skipped" for s in o.stages.values()) for o in outcomes)
    return {
        "run_id": run_id,
        "config": config.model_dump(),
        "overall": _rate(outcomes, config),
        "frames": frames_figures(outcomes),
        "per_dataset": {k: _rate(v, config) for k, v in sorted(groups["dataset"].items())},
        "per_category": {k: _rate(v, config) for k, v in sorted(groups["category"].items())},
        "failure_reasons": dict(Counter(_reason_kind(o) for o in outcomes if o.status == "failed").most_common()),
        "static": sorted(o.id for o in outcomes if o.status == "static"),
        "skipped": [s.model_dump() for s in skipped or []],
        "rebuilt": {
            "sequences": sum(bool(o.rebuilt) for o in outcomes),
            "outputs": sum(len(o.rebuilt) for o in outcomes),
            "details": {o.id: {st: o.stages[st].rebuilt for st in o.rebuilt} for o in outcomes if o.rebuilt},
        },
        "mse_quantiles": quantiles,
        "throughput": {
            "seconds": seconds,
            "sequences_per_second": len(outcomes) / seconds if seconds > 0 else None,
            "fully_cached": int(cached),
        },
    }


def report_markdown(report: dict) -> str:
    """The report as Markdown (``reports/report.md`` and the Prefect artifact)."""
    o, f, c = report["overall"], report["frames"], report["config"]
    lines = [
        f"# Dataset run {report['run_id']}",
        "",
        f"**{o['succeeded']} / {o['mesh_sequences']} mesh sequences succeeded ({100 * o['success_rate']:.1f}%)**; "
        f"{o['failed']} failed, {o['static']} static, {o['skeleton_motion']} skeleton-only motion rows "
        f"({o['total']} sequences in all).",
        "",
        f"Success: valid rig ({100 * o['valid_rig_rate']:.1f}%), reconstruction MSE below {c['success_mse']:g} "
        f"({100 * o['error_below_threshold_rate']:.1f}%) and RMS vertex error at most {c['success_ratio']:g} of the "
        f"motion's RMS displacement from frame 0 ({100 * o['explains_motion_rate']:.1f}%); clips moving less than "
        f"{c['static_tolerance']:g} are static.",
        "",
        f"Frames used: {f['frames_used']} of {f['frames_available']} available in {f['clips']} clips "
        f"(--frames {c['frames'] or 'all'}, --windows {c['windows']}).",
        "",
        "## Success rate per category",
        "",
        "| category | sequences | mesh | succeeded | static | skeleton | rate | chart |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for name, r in report["per_category"].items():
        bar = "█" * round(20 * r["success_rate"]) + "░" * (20 - round(20 * r["success_rate"]))
        lines.append(
            f"| {name} | {r['total']} | {r['mesh_sequences']} | {r['succeeded']} | {r['static']} | "
            f"{r['skeleton_motion']} | {100 * r['success_rate']:.1f}% | `{bar}` |"
        )
    lines += ["", "## Failure reasons", "", "| reason | count |", "|---|---:|"]
    lines += [f"| {reason} | {count} |" for reason, count in report["failure_reasons"].items()] or ["| (none) | 0 |"]
    lines += ["", f"## Entries not taken ({len(report['skipped'])})", "", "| entry | reason |", "|---|---|"]
    lines += [f"| {s['path']} | {s['reason']} |" for s in report["skipped"]] or ["| (none) | |"]
    if report["mse_quantiles"]:
        q = report["mse_quantiles"]
        lines += [
            "",
            "## Reconstruction MSE (frame-0 unit cube)",
            "",
            "| p50 | p90 | p99 | max |",
            "|---:|---:|---:|---:|",
            f"| {q['p50']:.3g} | {q['p90']:.3g} | {q['p99']:.3g} | {q['max']:.3g} |",
        ]
    t, rebuilt = report["throughput"], report["rebuilt"]
    lines += [
        "",
        f"Throughput: {t['sequences_per_second'] or 0:.2f} sequences/s over {t['seconds']:.1f} s "
        f"({t['fully_cached']} served from earlier runs; {rebuilt['outputs']} recorded outputs of "
        f"{rebuilt['sequences']} sequences were missing or damaged and rebuilt).",
    ]
    return "\n".join(lines) + "\n"


def write_report(data_root: str | os.PathLike[str], report: dict) -> tuple[Path, Path]:
    """Write ``reports/report.json`` and ``reports/report.md`` atomically; returns both paths."""
    reports = Path(data_root) / "reports"
    write_text_atomic(reports / "report.json", json.dumps(report, indent=1))
    write_text_atomic(reports / "report.md", report_markdown(report))
    return reports / "report.json", reports / "report.md"
