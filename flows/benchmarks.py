"""Benchmarks of the dataset flow (figures printed by ``skelgen4d bench dataset``)."""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from pathlib import Path

import psutil

from ..tasks import dataset
from ..tasks.zoo import write_zoo
from .dataset import DatasetRunParams, run_dataset


class _MemorySampler:
    """Resident memory of this process, sampled every ``interval`` seconds in a thread."""

    def __init__(self, interval: float = 0.2):
        self.interval, self.samples = interval, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        proc = psutil.Process()
        while not self._stop.is_set():
            self.samples.append(proc.memory_info().rss)
            self._stop.wait(self.interval)

    def __enter__(self) -> _MemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def figures(self) -> dict:
        """Start, peak and first/last-quarter mean resident memory in MiB."""
        mb = [s / 2**20 for s in self.samples] or [0.0]
        quarter = max(1, len(mb) // 4)
        return {
            "start_mb": round(mb[0], 1),
            "peak_mb": round(max(mb), 1),
            "first_quarter_mean_mb": round(sum(mb[:quarter]) / quarter, 1),
            "last_quarter_mean_mb": round(sum(mb[-quarter:]) / quarter, 1),
        }


def _cpu_seconds() -> float:
    """CPU time of this process and its children (the ephemeral Prefect server runs as one)."""
    me = psutil.Process()
    own = me.cpu_times()
    children = 0.0
    for child in me.children(recursive=True):
        try:
            t = child.cpu_times()
            children += t.user + t.system
        except psutil.NoSuchProcess:
            pass
    return own.user + own.system + own.children_user + own.children_system + children


def _work_seconds(data_root: Path) -> float:
    """Seconds the sequences' own stages took (ingest + rig + fit), from their completion records."""
    return sum(s.seconds for o in dataset.load_outcomes(data_root).values() for s in o.stages.values())


def _plain_loop(items: list, root: Path, config: dataset.StageConfig) -> None:
    """The flow's work without Prefect: every sequence, then shards, manifest and report."""
    start = time.perf_counter()
    outcomes = [dataset.process_item(item, root, config) for item in items]
    shards = dataset.write_shards(root, outcomes, "loop")
    dataset.write_manifest(root, shards)
    dataset.write_report(root, dataset.build_report(outcomes, config, time.perf_counter() - start, "loop"))


def _timed(run) -> tuple[float, float]:
    start, cpu = time.perf_counter(), _cpu_seconds()
    run()
    return time.perf_counter() - start, _cpu_seconds() - cpu


def bench_dataset(
    sequences: int = 1000,
    workers: int = 2,
    frames: int = 24,
    vertices: int = 300,
    keep: str | None = None,
    rig: str = "source",
    repeat: int = 1,
) -> dict:
    """A zoo of about ``sequences`` sequences: a plain loop, the flow, and the flow again (cached).

    Imports, first-call costs and the ephemeral Prefect server's start are paid by a warm-up (one
    creature through the flow, timed and reported) on scratch roots first. The plain loop and the
    one-worker flow then alternate ``repeat`` times, each on a fresh root, and the best of each is
    compared (this machine's timings drift by several percent from run to run); then the flow
    with ``workers`` workers, and that flow once more over the same root (all cached). Reported
    per flow run: wall and CPU seconds (with the server's), memory, and the share of the wall time
    the sequences' own stages took.
    """
    tmp = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="skelgen4d-bench-"))
    try:
        per_creature = 7  # about 3.6 actions, each as a GLB and as a Truebones BVH
        manifest = write_zoo(tmp / "zoo", seed=0, count=max(1, round(sequences / per_creature)), vertices=vertices)
        params = DatasetRunParams(
            source=str(tmp / "zoo"),
            data_root=str(tmp / "loop"),
            frames=frames,
            windows="first",  # one sequence per zoo clip: the sequence count stays what was asked for
            workers=workers,
            rig=rig,
        )
        config = params.stage_config()
        items = dataset.discover_items(params.source, params.kind, config).items
        for item in items[:3]:
            dataset.process_item(item, tmp / "warm-up", config)
        # The ephemeral Prefect server starts once per process (and stays up): time it on its own.
        warm_up_flow, _ = _timed(
            lambda: run_dataset(
                params.model_copy(
                    update={
                        "source": str(tmp / "zoo" / "truebones" / manifest.creatures[0].name),
                        "kind": "truebones",
                        "data_root": str(tmp / "warm-up-flow"),
                    }
                )
            )
        )
        loops, flows = [], []
        for rep in range(repeat):
            loops.append(_timed(lambda rep=rep: _plain_loop(items, tmp / f"loop-{rep}", config)))
            root = tmp / f"flow_1_worker-{rep}"
            with _MemorySampler() as memory:
                seconds, cpu = _timed(
                    lambda root=root: run_dataset(params.model_copy(update={"data_root": str(root), "workers": 1}))
                )
            flows.append((seconds, cpu, memory.figures(), _work_seconds(root)))
        loop_seconds, loop_cpu = min(loops)
        seconds, cpu, memory, work = min(flows, key=lambda f: f[0])
        figures: dict = {
            "sequences": len(items),
            "creatures": len(manifest.creatures),
            "first_flow_run_with_server_start_seconds": round(warm_up_flow, 2),
            "plain_loop_seconds": round(loop_seconds, 2),
            "plain_loop_seconds_all": [round(s, 2) for s, _ in loops],
            "plain_loop_cpu_seconds": round(loop_cpu, 1),
            "flow_1_worker": {
                "seconds": round(seconds, 2),
                "seconds_all": [round(f[0], 2) for f in flows],
                "cpu_seconds": round(cpu, 1),
                "memory": memory,
                "overhead_vs_loop": round(seconds / loop_seconds - 1, 3),
                "sequence_work_share": round(work / seconds, 3),
            },
        }
        root = tmp / f"flow_{workers}_workers"
        with _MemorySampler() as memory:
            seconds, cpu = _timed(lambda: run_dataset(params.model_copy(update={"data_root": str(root)})))
        figures[f"flow_{workers}_workers"] = {
            "seconds": round(seconds, 2),
            "cpu_seconds": round(cpu, 1),
            "memory": memory.figures(),
            "speedup_vs_loop": round(loop_seconds / seconds, 2),
            "sequence_work_share": round(_work_seconds(root) / workers / seconds, 3),
        }
        with _MemorySampler() as memory:
            cached, _ = _timed(lambda: run_dataset(params.model_copy(update={"data_root": str(root)})))
        figures["second_run_cached"] = {
            "seconds": round(cached, 2),
            "speedup": round(seconds / cached, 1),
            "memory": memory.figures(),
        }
        return figures
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
