"""The training flow on a real Prefect server: it trains, then serves every stage from
its cache, and recomputes only what was deleted."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


@pytest.mark.slow  # a Prefect server (a real server)
def test_prefect_flow_trains_then_serves_from_cache(small_shards: Path, tmp_path: Path, prefect_api) -> None:
    from skelgen4d.flows.train import run_training

    steps = {"ae": 6, "transformer": 4, "grpo": 2}
    with prefect_api():
        first = run_training(small_shards, steps=steps, device="cpu", text_encoder="hash", out_dir=tmp_path)
        assert set(first) == {"checkpoints", "ae", "transformer", "grpo"}
        assert {"val_ae_floor_pose_error", "val_repeat_last_pose_error", "val_floor_over_repeat_last"} <= set(
            first["ae"]
        )
        assert {
            "val_next_frame_pose_error",
            "val_next_frame_repeat_last_pose_error",
            "val_next_frame_const_velocity_pose_error",
            "val_rollout_over_best_baseline",
        } <= set(first["transformer"])
        assert {
            "reward_before",
            "reward_after",
            "kl",
            "smooth_before",
            "smooth_after",
            "dyn_before",
            "dyn_after",
            "bone_before",
            "bone_after",
        } <= set(first["grpo"])
        assert not any(first[s]["cached"] for s in ("ae", "transformer", "grpo"))
        assert all(Path(p).exists() for p in first["checkpoints"].values())
        json.dumps(first)

        mtimes = {s: Path(p).stat().st_mtime_ns for s, p in first["checkpoints"].items()}
        second = run_training(small_shards, steps=steps, device="cpu", text_encoder="hash", out_dir=tmp_path)
        assert all(second[s]["cached"] for s in ("ae", "transformer", "grpo"))
        for s in ("ae", "transformer", "grpo"):
            assert {k: v for k, v in second[s].items() if k != "cached"} == {
                k: v for k, v in first[s].items() if k != "cached"
            }
        assert mtimes == {s: Path(p).stat().st_mtime_ns for s, p in second["checkpoints"].items()}

        # A deleted checkpoint is recomputed, not served from a stale record; upstream stays cached.
        Path(first["checkpoints"]["grpo"]).unlink()
        third = run_training(small_shards, steps=steps, device="cpu", text_encoder="hash", out_dir=tmp_path)
        assert third["ae"]["cached"] and third["transformer"]["cached"] and not third["grpo"]["cached"]
        assert Path(third["checkpoints"]["grpo"]).exists()
