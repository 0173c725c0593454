"""Benchmarks of the dataset flow (figures printed by ``skelgen4d bench dataset``)."""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from pathlib import Path

import psutil

from ..tasks import dataset as stage
from ..tasks.zoo import write_zoo
from .dataset import DatasetRunParams, _discover_items, run_dataset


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

    def __enter__(self) -> "_MemorySampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def figures(self) -> dict:
        mb = [s / 2**20 for s in self.samples] or [0.0]
        quarter = max(1, len(mb) // 4)
        return {"start_mb": round(mb[0], 1), "peak_mb": round(max(mb), 1), "first_quarter_mean_mb": round(sum(mb[:quarter]) / quarter, 1), "last_quarter_mean_mb": round(sum(mb[-quarter:]) / quarter, 1)}


def bench_dataset(sequences: int = 1000, workers: int = 2, frames: int = 24, vertices: int = 300, keep: str | None = None, rig: str = "source") -> dict:
    """A zoo of about ``sequences`` sequences: a plain loop, the flow, and the flow again (cached)."""
    tmp = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="skelgen4d-bench-"))
    try:
        per_creature = 7  # about 3.6 actions, each as a GLB and as a Truebones BVH
        manifest = write_zoo(tmp / "zoo", seed=0, count=max(1, round(sequences / per_creature)), vertices=vertices)
        params = DatasetRunParams(source=str(tmp / "zoo"), data_root=str(tmp / "loop"), frames=frames, workers=workers, rig=rig)
        items, _ = _discover_items(params)
        config = params.stage_config()
        start = time.perf_counter()
        outcomes = [stage.process_item(item, tmp / "loop", config) for item in items]
        stage.write_shards(tmp / "loop", outcomes, "loop")
        loop_seconds = time.perf_counter() - start
        figures: dict = {"sequences": len(items), "creatures": len(manifest.creatures), "plain_loop_seconds": round(loop_seconds, 2)}
        for label, n_workers in (("flow_1_worker", 1), (f"flow_{workers}_workers", workers)):
            root = tmp / label
            with _MemorySampler() as memory:
                start = time.perf_counter()
                summary = run_dataset(params.model_copy(update={"data_root": str(root), "workers": n_workers}))
                seconds = time.perf_counter() - start
            figures[label] = {"seconds": round(seconds, 2), "succeeded": summary.succeeded, "memory": memory.figures(), "overhead_vs_loop": round(seconds / loop_seconds - 1, 3)}
        root = tmp / f"flow_{workers}_workers"
        with _MemorySampler() as memory:
            start = time.perf_counter()
            run_dataset(params.model_copy(update={"data_root": str(root)}))
            seconds = time.perf_counter() - start
        first = figures[f"flow_{workers}_workers"]["seconds"]
        figures["second_run_cached"] = {"seconds": round(seconds, 2), "speedup": round(first / seconds, 1), "memory": memory.figures()}
        return figures
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
