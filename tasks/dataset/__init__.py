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

from ...data_schemas.dataroot import data_root_lock, record_path
from .outputs import (
    MANIFEST_SCHEMA,
    build_report,
    current_shards,
    frames_figures,
    report_markdown,
    write_manifest,
    write_report,
    write_shards,
)
from .process import (
    MAX_BATCH,
    BatchError,
    crashed_outcome,
    discover_items,
    load_sequence_meta,
    one_compute_thread_per_worker,
    outcomes_after_crash,
    plan_batches,
    process_batch,
    process_item,
    remove_stale_temporaries,
)
from .records import (
    STAGES,
    STATUSES,
    SequenceOutcome,
    StageOutput,
    StageRecord,
    failed_ids,
    load_outcomes,
    read_outcome,
    write_outcome,
)
from .stages import (
    CODE_VERSION,
    StageConfig,
    Verdict,
    fit_stage,
    fitted_row,
    judge_fit,
    max_displacement,
    rig_stage,
    skeleton_row,
)

__all__ = [
    "CODE_VERSION",
    "MANIFEST_SCHEMA",
    "MAX_BATCH",
    "STAGES",
    "STATUSES",
    "BatchError",
    "SequenceOutcome",
    "StageConfig",
    "StageOutput",
    "StageRecord",
    "Verdict",
    "build_report",
    "crashed_outcome",
    "current_shards",
    "data_root_lock",
    "discover_items",
    "failed_ids",
    "fit_stage",
    "fitted_row",
    "frames_figures",
    "judge_fit",
    "load_outcomes",
    "load_sequence_meta",
    "max_displacement",
    "one_compute_thread_per_worker",
    "outcomes_after_crash",
    "plan_batches",
    "process_batch",
    "process_item",
    "read_outcome",
    "record_path",
    "remove_stale_temporaries",
    "report_markdown",
    "rig_stage",
    "skeleton_row",
    "write_manifest",
    "write_outcome",
    "write_report",
    "write_shards",
]
