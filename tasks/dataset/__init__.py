"""The dataset stage: sequences through ingest -> rig -> fit -> shard rows, shards, manifest, reports.

Everything here is plain Python (the Prefect flow in ``flows/dataset.py`` only composes it):

- :mod:`.stages`: the stage contract (one function per stage, shared by the CLI, the flow, the
  benchmarks and the demo), :class:`StageConfig` and the success verdict;
- :mod:`.process`: one sequence through every stage with a verified cache, batches, discovery;
- :mod:`.records`: the per-sequence completion records;
- :mod:`.outputs`: shards, manifest and the success-rate report.

The data root's layout and lock are in :mod:`skelgen4d.data_schemas.dataroot`.
"""

from __future__ import annotations

import importlib

from ...data_schemas.dataroot import data_root_lock, record_path

# Where each name lives. The names are loaded on first use, so that the CLI's ``rig`` and ``fit``
# (which need only :mod:`.stages`) do not import Parquet, the manifest and the report code.
_HOMES = {
    "outputs": (
        "MANIFEST_SCHEMA",
        "build_report",
        "current_shards",
        "frames_figures",
        "report_markdown",
        "write_manifest",
        "write_report",
        "write_shards",
    ),
    "process": (
        "MAX_BATCH",
        "BatchError",
        "crashed_outcome",
        "discover_items",
        "load_sequence_meta",
        "one_compute_thread_per_worker",
        "outcomes_after_crash",
        "plan_batches",
        "process_batch",
        "process_item",
        "remove_stale_temporaries",
    ),
    "records": (
        "STAGES",
        "STATUSES",
        "SequenceOutcome",
        "StageOutput",
        "StageRecord",
        "failed_ids",
        "load_outcomes",
        "read_outcome",
        "write_outcome",
    ),
    "stages": (
        "CODE_VERSION",
        "Amplitude",
        "StageConfig",
        "Verdict",
        "fit_stage",
        "fitted_row",
        "judge_fit",
        "motion_amplitude",
        "rig_stage",
        "skeleton_row",
    ),
}
_HOME = {name: module for module, names in _HOMES.items() for name in names}


def __getattr__(name: str):
    """Load a re-exported name from its module on first use (PEP 562)."""
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_HOME[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))


__all__ = ["data_root_lock", "record_path", *_HOME]
