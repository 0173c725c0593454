"""The one-command demo (zoo -> dataset flow -> training -> evaluation -> animation of a held-out
creature), its animation exports, the evaluation report and its CLI, on a real Prefect server."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skelgen4d.models.transforms import skin_rig
from skelgen4d.tasks.evaluation import characters_from_shards
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.bvh import read_bvh
from skelgen4d.tasks.ingest.gltf import read_gltf

TINY_STEPS = {"ae": 4, "transformer": 4, "grpo": 2}
FRAMES = 30


def _artifact_keys(flow_run_id) -> set[str]:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    async def read():
        async with get_client() as client:
            runs = await client.read_flow_runs()
            children = [r.id for r in runs if r.parent_task_run_id is not None or r.id == flow_run_id]
            return await client.read_artifacts(
                artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=children))
            )

    return {a.key for a in asyncio.run(read())}


@pytest.fixture(scope="module")
def demo(tmp_path_factory, prefect_api):
    from skelgen4d.flows.demo import DemoParams, demo_flow

    out = tmp_path_factory.mktemp("demo")
    params = DemoParams(
        out=str(out), creatures=6, vertices=400, seconds=2.0, steps=TINY_STEPS, frames=FRAMES, samples=2
    )
    with prefect_api():
        state = demo_flow(params, return_state=True)
        first = state.result()
        keys = _artifact_keys(state.state_details.flow_run_id)
        second = demo_flow(params)
        from click.testing import CliRunner

        from skelgen4d.flows.cli import main

        cli = CliRunner().invoke(
            main,
            [
                "eval",
                "report",
                "--data-root",
                str(out / "data"),
                "--checkpoints",
                str(out / "checkpoints"),
                "--out",
                str(out / "cli-report"),
                "--samples",
                "2",
                "--repetitions",
                "2",
                "--device",
                "cpu",
                "--json",
            ],
        )
    return {"out": out, "first": first, "second": second, "artifacts": keys, "cli": cli}


def test_demo_writes_every_output_and_reruns_from_cache(demo):
    first, second = demo["first"], demo["second"]
    assert {"checkpoints", "outputs", "seconds"} <= set(first)
    json.dumps(first)
    assert set(first["checkpoints"]) == {"ae", "transformer", "grpo"}
    assert all(Path(p).is_file() for p in first["checkpoints"].values())
    for key in ("glb", "bvh", "preview", "evaluation_report", "evaluation_json", "dataset_report", "held_out_mesh"):
        assert Path(first["outputs"][key]).is_file(), key
    assert first["dataset"]["total"] >= first["dataset"]["succeeded"] > 0
    quality = first["held_out"]["quality"]
    assert set(quality) == {
        "max_jump_over_median", "ground_drift", "travel_body_lengths", "travel_per_4s", "heading_slip_degrees"
    }  # fmt: skip
    slip = quality.pop("heading_slip_degrees")  # None when the creature does not travel
    assert all(np.isfinite(v) for v in quality.values()) and (slip is None or 0 <= slip <= 180)
    assert {"evaluation-report", "success-rate-report", "training-report"} <= demo["artifacts"]
    # The animated creature was held out: no training sequence shows it.
    name = first["held_out"]["name"]
    assert (
        name not in characters_from_shards(Path(first["outputs"]["shards"])) and first["held_out"]["frames"] == FRAMES
    )
    # Nothing changed: every sequence and every training stage comes from the cache.
    assert second["dataset"]["served_from_cache"] == second["dataset"]["total"]
    assert all(second["training_cached"].values()) and not any(first["training_cached"].values())
    assert second["checkpoints"] == first["checkpoints"]
    # The evaluation's generated figures too; stage 1 is read afresh (it names the new dataset run).
    assert second["evaluation"]["cached"] and not first["evaluation"]["cached"]
    assert second["evaluation"]["anytop"] == first["evaluation"]["anytop"]
    assert second["evaluation"]["text_control"] == first["evaluation"]["text_control"]


def test_animation_exports_validate_round_trip_and_keep_bones(demo, validate_glb):
    outputs = demo["first"]["outputs"]
    report = validate_glb(Path(outputs["glb"]))
    assert report["errors"] == 0, report["messages"]
    back = read_gltf(outputs["glb"], SampleSpec(frames=None))
    assert (
        back.sequence.frames == FRAMES
        and back.sequence.vertices.shape[1]
        == read_gltf(outputs["held_out_mesh"], SampleSpec(frames=1), require_animation=False).sequence.vertices.shape[1]
    )
    diag = np.linalg.norm(np.ptp(back.sequence.vertices[0], axis=0))
    assert np.abs(skin_rig(back.rig, back.motion.world_transforms()) - back.sequence.vertices).max() < 1e-5 * diag
    # The BVH holds the same skeleton motion, and bones keep their rest lengths in every frame.
    motion = read_bvh(outputs["bvh"])
    joints = motion.global_positions()  # (T, J, 3)
    scale = np.ptp(joints.reshape(-1, 3), axis=0).max()
    assert np.abs(joints - back.motion.global_positions()).max() < 1e-4 * scale
    child = np.flatnonzero(motion.parents >= 0)
    lengths = np.linalg.norm(joints[:, child] - joints[:, motion.parents[child]], axis=-1)  # (T, B)
    assert np.abs(lengths - lengths[:1]).max() < 1e-4 * scale
    # And it moves: the generated poses are not the rest pose held still.
    assert np.abs(joints - joints[:1]).max() > 1e-3 * scale
    assert Path(outputs["preview"]).read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_evaluation_report_holds_stage1_grpo_and_anytop(demo):
    first = demo["first"]
    report = json.loads(Path(first["outputs"]["evaluation_json"]).read_text())
    # Pseudo-skeletons from the default rigger, as the paper trains on.
    assert report["stage1"]["config"]["rig"] == "geometric" and report["stage1"]["overall"]["success_rate"] > 0
    rewards = report["stage2"]["grpo_rewards"]
    assert set(rewards) == {"reward", "greedy_reward", "smooth", "dyn", "bone"}
    assert all(np.isfinite(rewards[t]["before"]) and np.isfinite(rewards[t]["after"]) for t in rewards)
    assert np.isfinite(rewards["reward"]["ground_truth"])
    anytop = report["anytop"]
    assert set(anytop["per_character"]) == set(characters_from_shards(Path(first["outputs"]["shards"])))
    assert 0.0 <= anytop["coverage"] <= 100.0 and anytop["local_diversity"] >= 0.0
    assert all(v["generated_motions"] == 2 for v in anytop["per_character"].values())
    markdown = Path(first["outputs"]["evaluation_report"]).read_text()
    for section in ("## Stage 1", "### Motion-GRPO reward terms", "## AnyTop metrics", "**mean ± std**"):
        assert section in markdown
    assert first["evaluation"]["success_rate"] > 0
    # Every model figure on seen-creature sequences and on the creature held out whole, with the trivial answers.
    stages = report["stage2"]["stages"]
    for split in ("val", "unseen"):
        assert {f"{split}_ae_floor_pose_error", f"{split}_repeat_last_pose_error"} <= set(stages["ae"])
        assert {f"{split}_next_frame_over_best_baseline", f"{split}_rollout_over_best_baseline"} <= set(
            stages["transformer"]
        )
    control = report["text_control"]
    assert len(control["unseen_creatures"]) == 1 and 0 < control["chance"] < 1
    assert control["action_accuracy"] is None or 0 <= control["action_accuracy"] <= 1
    # Seen creatures' pairs split into those training showed and those held out with their sequences.
    for key in ("trained_pair_accuracy", "held_out_pair_accuracy"):
        assert control[key] is None or 0 <= control[key] <= 1
    assert control["trained_pair_accuracy"] is not None
    # The classifier's ceiling: the data's own sequences, classified the same way.
    assert set(control["ground_truth_per_character"]) == set(control["per_character"])
    assert control["gt_action_accuracy"] is None or 0 <= control["gt_action_accuracy"] <= 1
    # Per action, pooled over the seen creatures: the same motions as the seen accuracy.
    if control["action_accuracy"] is not None:
        per_action = control["per_action"].values()
        assert sum(v["correct"] for v in per_action) / sum(v["total"] for v in per_action) == pytest.approx(
            control["action_accuracy"]
        )
        assert set(control["ground_truth_per_action"]) == set(control["per_action"])
        assert "| action | correct / total |" in markdown
        # What each generated action gets wrong: its features over its reference's, per action.
        assert set(control["feature_ratio_per_action"]) == set(control["per_action"])
        assert all(v > 0 for ratios in control["feature_ratio_per_action"].values() for v in ratios.values())
        assert "| action | root speed | height std |" in markdown
    assert {"gt_action_accuracy", "gt_unseen_action_accuracy", "frames", "samples"} <= set(
        first["evaluation"]["text_control"]
    )
    # Every action gets the configured number of motions, and the report says how many and how long.
    assert all(v["total"] == control["samples"] * v["actions"] for v in control["per_character"].values())
    assert f"{control['samples']} motions of {control['frames']} frames per action" in markdown
    assert "unseen" in anytop and "seen" in anytop
    # AnyTop's sanity ceiling (the ground truth against itself) and the trivial answer (hold the first pose).
    # Coverage draws n_gt_frames // 120 + 1 motions a repetition: with more, shorter clips than that
    # (this tiny zoo's), the data leaves some windows of the undrawn ones uncovered (measured 92).
    for figures in (anytop, anytop["seen"], anytop["unseen"]):
        assert figures["ground_truth_coverage"] > 80.0 and figures["ground_truth_local_diversity"] < 1e-9
        assert 0.0 <= figures["hold_first_pose_coverage"] <= 100.0
    assert "hold first pose" in markdown
    # Motion-GRPO's policy learns its std; generation samples with it.
    grpo = report["stage2"]["stages"]["grpo"]
    assert grpo["policy_sigma"] > 0 and grpo["reference_sigma"] > 0
    assert "## Text control" in markdown


def test_eval_report_cli_prints_json_and_writes_files(demo):
    result = demo["cli"]
    assert result.exit_code == 0, result.output
    payload = json.loads(result.output.strip().splitlines()[-1])
    assert Path(payload["json"]).parent == demo["out"] / "cli-report" and Path(payload["markdown"]).is_file()
    assert json.loads(Path(payload["json"]).read_text())["config"]["repetitions"] == 2
    assert payload["cached"] is False  # other settings than the demo's: computed, not served
    assert set(payload["anytop"]) >= {
        "coverage",
        "local_diversity",
        "global_diversity",
        "inter_diversity",
        "intra_diversity_diff",
    }


def test_animating_a_textured_gltf_keeps_its_uvs_materials_and_texture(demo, shared_file, validate_glb, tmp_path):
    import struct

    from skelgen4d.tasks.animate import animate_mesh
    from skelgen4d.tasks.ingest.gltf import load_gltf_document, read_accessor

    fox = shared_file("gltf/Fox.glb")
    result = animate_mesh(
        fox,
        "This model represents a fox creature or object. This animation shows the fox performing the action walk.",
        demo["out"] / "checkpoints",
        tmp_path / "fox.glb",
        rig="geometric",
        frames=12,
        device="cpu",
    )
    report = validate_glb(Path(result["outputs"]["glb"]))
    assert report["errors"] == 0, report["messages"]
    source, out = load_gltf_document(fox), load_gltf_document(result["outputs"]["glb"])
    prim = out.json["meshes"][0]["primitives"]
    assert len(prim) == 1 and "TEXCOORD_0" in prim[0]["attributes"]
    src_prim = source.json["meshes"][0]["primitives"][0]
    np.testing.assert_allclose(
        read_accessor(out, prim[0]["attributes"]["TEXCOORD_0"]),
        read_accessor(source, src_prim["attributes"]["TEXCOORD_0"]),
        atol=1e-7,
    )
    material = out.json["materials"][prim[0]["material"]]
    assert material["name"] == source.json["materials"][src_prim["material"]]["name"]
    texture = out.json["textures"][material["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    image, src_image = out.json["images"][texture["source"]], source.json["images"][0]

    def image_bytes(doc, entry):
        view = doc.json["bufferViews"][entry["bufferView"]]
        start = view.get("byteOffset", 0)
        return doc.buffers[view["buffer"]][start : start + view["byteLength"]]

    assert image_bytes(out, image) == image_bytes(source, src_image) and image["mimeType"] == "image/png"
    assert struct.unpack(">I", image_bytes(out, image)[16:20])[0] > 0  # a real PNG (its IHDR width)


def test_model_figures_key_follows_checkpoints_settings_and_shards(demo):
    from skelgen4d.tasks.evaluation_report import EvaluationConfig, model_figures_key

    data, checkpoints = demo["out"] / "data", demo["out"] / "checkpoints"
    config = EvaluationConfig(samples=2)
    key = model_figures_key(data, checkpoints, config, "cpu")
    assert key == model_figures_key(data, checkpoints, EvaluationConfig(samples=2), "cpu")
    assert key != model_figures_key(data, checkpoints, EvaluationConfig(samples=3), "cpu")
    for path in (checkpoints / "transformer" / "transformer.pt", next((data / "shards").glob("*.parquet"))):
        stat = path.stat()
        os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))  # a rewrite, as far as the key can tell
        try:
            assert model_figures_key(data, checkpoints, config, "cpu") != key, path
        finally:
            os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert model_figures_key(data, checkpoints, config, "cpu") == key


def test_eval_report_without_a_dataset_report_fails_before_generating(demo, tmp_path):
    """Shards and checkpoints but no reports/report.json: one error naming it, and nothing generated."""
    data = tmp_path / "data"
    shutil.copytree(demo["out"] / "data" / "shards", data / "shards")
    command = [sys.executable, "-m", "skelgen4d", "eval", "report", "--data-root", str(data)]
    command += ["--checkpoints", str(demo["out"] / "checkpoints"), "--samples", "2", "--device", "cpu", "--json"]
    out = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "no dataset report (reports/report.json)" in json.loads(out.stdout)["error"]
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    assert not (data / "reports" / ".model-figures").exists()
