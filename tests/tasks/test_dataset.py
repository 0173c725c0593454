"""The dataset stage functions without Prefect: discovery, clips and windows, verdicts, skeleton rows,
the verified cache (issue 13's damage cases) and the stage contract shared with ``rig``/``fit``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from skelgen4d.data_schemas.dataroot import data_root_lock
from skelgen4d.data_schemas.errors import InputError
from skelgen4d.data_schemas.shards import SHARD_SCHEMA, read_shard, row_arrays
from skelgen4d.flows.cli import main
from skelgen4d.tasks import dataset
from skelgen4d.tasks.ingest.pipeline import sequence_id
from skelgen4d.tasks.zoo import write_zoo


@pytest.fixture(scope="module")
def zoo_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("zoo")
    write_zoo(root, seed=0, count=2, vertices=300)
    return root


def _config(**kwargs) -> dataset.StageConfig:
    return dataset.StageConfig(**{"frames": 6, "windows": "first", "rig": "source"} | kwargs)


def _run(source, root: Path, config: dataset.StageConfig, kind: str = "generic") -> tuple[dict, list]:
    """The flow's work without Prefect: discovery, every sequence, shards, manifest, report."""
    found = dataset.discover_items(source, kind, config)
    outcomes = [dataset.process_item(item, root, config) for item in found.items]
    shards = dataset.write_shards(root, outcomes, "test")
    dataset.write_manifest(root, shards)
    report = dataset.build_report(outcomes, config, 1.0, "test", found.skipped)
    dataset.write_report(root, report)
    rows = [row for shard in dataset.current_shards(root) for row in read_shard(shard)]
    return report, rows


def _glbs(zoo_dir: Path, n: int) -> list[Path]:
    return sorted((zoo_dir / "gltf").glob("*.glb"))[:n]


def _folder(tmp_path: Path, files: list[Path]) -> Path:
    folder = tmp_path / "in"
    folder.mkdir(exist_ok=True)
    for f in files:
        shutil.copy(f, folder / f.name)
    return folder


# ----------------------------------------------------------------------------------------------
# Discovery


def test_generic_discovery_is_recursive_keeps_mixed_folders_and_lists_what_it_skips(zoo_dir, tmp_path):
    folder = _folder(tmp_path, _glbs(zoo_dir, 2))
    bvh = next((zoo_dir / "truebones").glob("*/*.bvh"))
    shutil.copy(bvh, folder / "motion.bvh")
    (folder / "notes.txt").write_text("not an animation")
    (folder / "lone.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    nested = folder / "deeper" / "still"
    nested.mkdir(parents=True)
    shutil.copy(_glbs(zoo_dir, 3)[2], nested / "nested.glb")
    frames = folder / "frames"
    frames.mkdir()
    for k in range(3):
        (frames / f"f{k:02d}.obj").write_text(f"v 0 0 0\nv 1 0 {0.1 * k}\nv 0 1 0\nf 1 2 3\n")
    (frames / "readme.md").write_text("frames of a triangle")
    for kind in ("generic", "auto"):  # a mixed folder is not a Truebones folder, whatever --kind says
        found = dataset.discover_items(folder, kind, _config())
        sources = sorted(Path(i.source).name for i in found.items)
        assert sources == sorted([g.name for g in _glbs(zoo_dir, 2)] + ["motion.bvh", "nested.glb", "frames"])
        assert {i.dataset for i in found.items} == {"generic"}
        skipped = {Path(s.path).name: s.reason for s in found.skipped}
        assert set(skipped) == {"notes.txt", "lone.obj", "readme.md"}
        assert "static mesh" in skipped["lone.obj"] and "not an animation format" in skipped["notes.txt"]


def test_unreadable_files_are_failed_sequences_not_silent_drops(zoo_dir, tmp_path):
    folder = _folder(tmp_path, _glbs(zoo_dir, 1))
    (folder / "garbage.glb").write_bytes(b"not a glb" * 10)
    report, rows = _run(folder, tmp_path / "data", _config())
    records = dataset.load_outcomes(tmp_path / "data")
    assert records["garbage"].status == "failed" and "garbage.glb" in records["garbage"].reason
    assert report["overall"]["total"] == 2 and [r["id"] for r in rows] == [_glbs(zoo_dir, 1)[0].stem]


def test_every_clip_is_a_sequence_and_windows_cover_the_clip(shared_file, tmp_path):
    fox = shared_file("gltf/Fox.glb")
    first = dataset.discover_items(fox, "generic", _config(frames=24, windows="first")).items
    assert [(i.clip, i.window) for i in first] == [("Survey", 0), ("Walk", 0), ("Run", 0)]
    assert [sequence_id(i) for i in first] == ["Fox__Survey", "Fox__Walk", "Fox__Run"]
    assert "performing the action Walk" in first[1].prompt
    every = dataset.discover_items(fox, "generic", _config(frames=24, windows="all")).items
    survey = [i for i in every if i.clip == "Survey"]
    assert [i.window for i in survey] == [0, 1, 2, 3, 4] and survey[0].frames_available == 103
    assert sequence_id(survey[4]) == "Fox__Survey__w004"
    report, rows = _run(fox, tmp_path / "data", _config(frames=24, windows="all"))
    frames = {r["id"]: r["frames"] for r in rows}
    # Windows are consecutive; the last (and a short clip) keeps its true length: no padding.
    assert [frames[f"Fox__Survey__w{k:03d}"] for k in range(5)] == [24, 24, 24, 24, 7]
    assert frames["Fox__Walk"] == 22 and frames["Fox__Run__w001"] == 11
    assert report["frames"] == {"frames_used": 103 + 22 + 35, "frames_available": 103 + 22 + 35, "clips": 3}
    seq = next(r for r in rows if r["id"] == "Fox__Survey__w001")
    assert seq["window"] == 1 and seq["clip"] == "Survey" and seq["action"] == "Survey"
    assert "frames used: 160 of 160" in (tmp_path / "data" / "reports" / "report.md").read_text().lower()


# ----------------------------------------------------------------------------------------------
# Verdicts and skeleton-only rows


def test_verdict_needs_the_fit_to_explain_the_motion():
    config = dataset.StageConfig()
    good = dataset.judge_fit(1e-4, 0.05, dataset.Amplitude(0.5, 0.2), config)
    assert good.success and good.relative_error == pytest.approx(0.05) and good.rms_displacement == 0.2
    # A small MSE is not enough when the error is large against the motion (issue 12's flat bird,
    # its RMS displacement taken as a fifth of its largest, as the Parrot's is).
    bird = dataset.judge_fit(1.9e-4, 0.157, dataset.Amplitude(0.335, 0.065), config)
    assert not bird.success and "does not explain the motion" in bird.reason and bird.relative_error > 0.2
    assert not dataset.judge_fit(2e-3, 0.0, dataset.Amplitude(0.5, 0.3), config).success
    still = dataset.judge_fit(0.0, 0.0, dataset.Amplitude(1e-5, 1e-6), config)
    assert still.static and not still.success and "static" in still.reason


def test_verdict_is_rms_over_rms_so_a_rig_floor_at_one_vertex_does_not_reject_a_small_motion():
    # A breathing idle: every vertex moves a little, the fit follows it (1% of the motion) except
    # one vertex by a joint that its weights cannot follow (0.04, a fixed rig floor).
    t, n = 40, 500
    phase = np.sin(np.linspace(0, 2 * np.pi, t))[:, None, None]
    rest = np.random.default_rng(0).normal(size=(1, n, 3))
    motion = rest + 0.05 * phase * rest  # (T, N, 3)
    fitted = motion + 0.01 * (motion - rest)
    fitted[:, 0] += 0.04 * np.abs(phase[:, 0])
    error = np.linalg.norm(fitted - motion, axis=-1)  # (T, N)
    amplitude = dataset.motion_amplitude(motion)
    assert amplitude.max == pytest.approx(np.linalg.norm(motion - motion[:1], axis=-1).max())
    assert amplitude.rms == pytest.approx(np.sqrt(((motion - motion[:1]) ** 2).sum(-1).mean()))
    verdict = dataset.judge_fit(float((error**2).mean()), float(error.max()), amplitude, dataset.StageConfig())
    assert verdict.success, verdict.reason
    assert error.max() / amplitude.max > 0.1  # the largest error over the largest motion would reject it
    # The rest pose everywhere (nothing of the motion explained) is rejected whatever its MSE.
    idle = dataset.judge_fit(float(((motion - rest) ** 2).sum(-1).mean()), 0.0, amplitude, dataset.StageConfig())
    assert not idle.success and idle.relative_error == pytest.approx(1.0)


def test_verdict_on_a_real_bird_rejects_too_few_joints_and_passes_enough(shared_file):
    """The morph-animated Parrot (no skeleton): 3 motion clusters miss its wings (RMS error 0.14 of
    its motion, max 0.15: both measures reject it), 8 follow them (0.045)."""
    from skelgen4d.models.fitting import FitConfig, FitProblem, fit
    from skelgen4d.tasks.ingest.base import SampleSpec
    from skelgen4d.tasks.ingest.gltf import read_gltf
    from skelgen4d.tasks.rigging import RigConfig
    from skelgen4d.tasks.rigging.motion import rig_motion

    sequence = read_gltf(shared_file("real/Parrot.glb"), SampleSpec(frames=24)).sequence
    amplitude = dataset.motion_amplitude(sequence.normalized_vertices())
    verdicts = []
    for clusters in (3, 8):
        rig = rig_motion(sequence, RigConfig(method="motion", motion_clusters=clusters, motion_relative_error=1.0))
        track = fit(FitProblem.from_sequence(sequence, rig), FitConfig())
        verdicts.append(dataset.judge_fit(track.mse, track.max_vertex_error, amplitude, dataset.StageConfig()))
    few, enough = verdicts
    assert not few.success and "does not explain the motion" in few.reason and few.mse < 1e-3
    assert few.relative_error > 0.12 and few.max_error / few.max_displacement > 0.12
    assert enough.success and enough.relative_error < 0.07


def test_skeleton_only_bvh_gives_ground_truth_rows(shared_file, tmp_path):
    report, rows = _run(shared_file("bvh/cmu/01_01.bvh"), tmp_path / "data", _config(frames=100, windows="all"))
    assert report["overall"]["skeleton_motion"] == 7 and report["overall"]["failed"] == 0
    assert report["failure_reasons"] == {} and len(rows) == 7
    row = rows[0]
    assert row["kind"] == "skeleton" and row["success"] and row["joints"] == 31 and row["frames"] == 100
    arrays = row_arrays(row)
    assert arrays["poses"].shape == (100, 31, 6) and np.isfinite(arrays["global_positions"]).all()
    # Normalised by frame 0's joints: their bounding box fits the unit cube.
    assert np.ptp(arrays["global_positions"][0], axis=0).max() == pytest.approx(1.0, abs=1e-5)
    assert rows[-1]["frames"] == 688 - 600 and row["frames_available"] == 688 and rows[-1]["window"] == 6


# ----------------------------------------------------------------------------------------------
# One stage contract: what rig / fit print is what the flow writes


def test_rows_equal_what_rig_and_fit_print(shared_file, tmp_path):
    fox = shared_file("gltf/Fox.glb")
    config = _config(frames=8)
    _, rows = _run(fox, tmp_path / "data", config)
    row = next(r for r in rows if r["id"] == "Fox__Walk")
    runner = CliRunner()
    fitted = runner.invoke(main, ["fit", str(fox), "--clip", "Walk", "--frames", "8", "--json"])
    assert fitted.exit_code == 0, fitted.output
    printed = json.loads(fitted.stdout)
    rigged = runner.invoke(
        main, ["rig", str(fox), "--method", "source", "--clip", "Walk", "--out", str(tmp_path / "r.npz"), "--json"]
    )
    assert json.loads(rigged.stdout)["joints"] == printed["joints"] == row["joints"] == 22
    assert printed["frames"] == row["frames"] == 8 and printed["success"] == row["success"]
    for key, column in [("mse", "mse"), ("max_vertex_error", "max_error"), ("relative_error", "relative_error")]:
        assert printed[key] == pytest.approx(row[column], rel=1e-6, abs=1e-12), key
    assert printed["max_displacement"] == pytest.approx(row["max_displacement"], rel=1e-9)


def test_rig_and_fit_with_json_on_bad_input_print_one_object(tmp_path):
    (tmp_path / "bad.glb").write_bytes(b"garbage" * 5)
    for args in (["fit", str(tmp_path / "bad.glb")], ["rig", str(tmp_path / "bad.glb"), "--out", "x.npz"]):
        result = CliRunner().invoke(main, args + ["--json"])
        assert result.exit_code == 0
        payload = json.loads(result.stdout)
        assert "bad.glb" in payload["error"] and payload["problem"]


# ----------------------------------------------------------------------------------------------
# The verified cache (issue 13, items 2 and 3)


@pytest.fixture
def fitted_root(zoo_dir, tmp_path):
    folder = _folder(tmp_path, _glbs(zoo_dir, 3))
    root = tmp_path / "data"
    report, rows = _run(folder, root, _config())
    assert report["overall"]["succeeded"] == 3 and len(rows) == 3
    return folder, root, rows


def _fit_files(root: Path) -> list[Path]:
    return sorted((root / "fits").glob("*.parquet"))


def _check_rerun(folder, root, rows_before, rebuilt_outputs):
    report, rows = _run(folder, root, _config())
    assert report["rebuilt"]["outputs"] == rebuilt_outputs, report["rebuilt"]
    assert sorted(r["id"] for r in rows) == sorted(r["id"] for r in rows_before)
    by_id = {r["id"]: r for r in rows}
    for before in rows_before:
        np.testing.assert_array_equal(np.asarray(by_id[before["id"]]["poses"]), np.asarray(before["poses"]))
    return report


def test_flipped_bytes_in_a_fit_file_are_rebuilt_never_shipped(fitted_root):
    folder, root, rows = fitted_root
    path = _fit_files(root)[0]
    data = bytearray(path.read_bytes())
    for k in range(64):
        data[len(data) // 3 + k] ^= 0xFF
    path.write_bytes(bytes(data))
    _check_rerun(folder, root, rows, rebuilt_outputs=1)


def test_deleted_truncated_or_swapped_fit_files_are_rebuilt(fitted_root):
    folder, root, rows = fitted_root
    first, second, third = _fit_files(root)
    first.unlink()
    second.write_bytes(second.read_bytes()[:100])
    shutil.copy(_fit_files(root)[-1], _fit_files(root)[0])  # third copied over the truncated second
    _check_rerun(folder, root, rows, rebuilt_outputs=2)
    assert third.exists()


def test_damaged_records_and_sequences_never_stop_a_rerun(fitted_root):
    folder, root, rows = fitted_root
    records = sorted((root / "records").glob("*.json"))
    records[0].write_text(records[0].read_text()[:40])  # truncated completion record
    npz = sorted(p for p in (root / "sequences").glob("*.npz") if p.name.count(".") == 1)[1]
    npz.write_bytes(npz.read_bytes()[:200])  # truncated canonical sequence
    # The sequence, and the rig and fit that the unreadable record can no longer vouch for.
    report = _check_rerun(folder, root, rows, rebuilt_outputs=3)
    damaged = report["rebuilt"]["details"][records[0].stem]
    assert damaged == dict.fromkeys(["rig", "fit"], f"records/{records[0].name} is damaged (not a readable record)")
    assert report["overall"]["succeeded"] == 3
    assert all(dataset.read_outcome(root, r["id"]) is not None for r in rows)


def _assert_served_whole(folder, root: Path, rows_before: list[dict]) -> None:
    """A re-run on ``root`` serves every stage from its cache and keeps every shard row."""
    (shard_before,) = dataset.current_shards(root)
    report = _check_rerun(folder, root, rows_before, rebuilt_outputs=0)
    assert report["overall"]["succeeded"] == 3
    assert dataset.current_shards(root) == [shard_before]  # the same set, kept as it was
    outcomes = dataset.load_outcomes(root).values()
    assert all(rec.cached for o in outcomes for rec in o.stages.values()), [o.stages for o in outcomes]
    fits = [r for r in pq.read_table(root / "manifest.parquet").to_pylist() if r["stage"] == "fit"]
    assert {r["shard"] for r in fits} == {shard_before.name}
    for record in (root / "records").glob("*.json"):  # every recorded path is relative to the root
        data = json.loads(record.read_text())
        paths = [data[name] for name in ("fit_row", "rig_path", "sequence_path")]
        paths += [path for stage in data["outputs"].values() for path in stage["files"]]
        assert all(path.split("/")[0] in ("sequences", "rigs", "fits") for path in paths), paths


def test_a_copied_data_root_is_served_from_its_cache_with_every_shard(fitted_root, tmp_path):
    folder, root, rows = fitted_root
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    _assert_served_whole(folder, copy, rows)
    _assert_served_whole(folder, root, rows)  # the original is untouched by the copy's run


def test_a_moved_data_root_is_served_from_its_cache_with_every_shard(fitted_root, tmp_path):
    folder, root, rows = fitted_root
    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    shutil.move(root, moved)
    _assert_served_whole(folder, moved, rows)


def test_a_relative_data_root_from_another_cwd_is_served_from_its_cache(fitted_root, monkeypatch):
    folder, root, rows = fitted_root
    monkeypatch.chdir(root.parent)
    _assert_served_whole(folder, Path(root.name), rows)
    monkeypatch.chdir(folder)  # a relative source too: the ingest key holds the resolved path
    _assert_served_whole(Path("."), Path("..") / root.name, rows)


def test_records_of_the_previous_layout_are_still_served(fitted_root):
    folder, root, rows = fitted_root
    for record in (root / "records").glob("*.json"):  # the old layout: paths with the root as typed
        data = json.loads(record.read_text())
        del data["record_version"]
        for stage in data["outputs"].values():
            stage["files"] = {str(root / path): sha for path, sha in stage["files"].items()}
        for name in ("fit_row", "rig_path", "sequence_path"):
            data[name] = str(root / data[name])
        record.write_text(json.dumps(data))
    _assert_served_whole(folder, root, rows)


def test_a_row_that_does_not_verify_is_a_failure_with_a_reason_never_a_silent_drop(fitted_root):
    folder, root, rows = fitted_root
    outcomes = list(dataset.load_outcomes(root).values())
    damaged = outcomes[0]
    Path(damaged.fit_row).write_bytes(Path(damaged.fit_row).read_bytes()[:-20])
    dataset.write_shards(root, outcomes, "later")
    kept = [r["id"] for shard in dataset.current_shards(root) for r in read_shard(shard)]
    assert sorted(kept) == sorted(o.id for o in outcomes[1:])
    report = dataset.build_report(outcomes, _config(), 1.0, "later")
    assert report["overall"]["failed"] == 1
    record = dataset.read_outcome(root, damaged.id)
    assert record.status == "failed" and "shard row not verified" in record.reason
    _check_rerun(folder, root, rows, rebuilt_outputs=1)  # the next run rebuilds it, and says so


def test_changed_frames_and_threshold_reach_the_shards(fitted_root):
    folder, root, _rows = fitted_root
    report, longer = _run(folder, root, _config(frames=12))
    assert {r["frames"] for r in longer} == {12} and len({r["id"] for r in longer}) == len(longer) == 3
    strict = _config(frames=12, success_mse=1e-40)
    report, judged = _run(folder, root, strict)
    assert report["overall"]["succeeded"] == 0 and not any(r["success"] for r in judged)
    manifest = pq.read_table(root / "manifest.parquet").to_pylist()
    assert not any(r["success"] for r in manifest) and all(r["mse"] is not None for r in manifest)
    # No re-fit was needed for the new threshold.
    assert all(o.stages["fit"].cached for o in dataset.load_outcomes(root).values())


def test_shards_are_rebuilt_when_a_shard_file_is_damaged(fitted_root):
    folder, root, rows = fitted_root
    (shard,) = dataset.current_shards(root)
    shard.write_bytes(shard.read_bytes()[:-50])
    _, again = _run(folder, root, _config())
    assert sorted(r["id"] for r in again) == sorted(r["id"] for r in rows)
    assert pq.read_table(dataset.current_shards(root)[0]).schema.equals(SHARD_SCHEMA, check_metadata=False)


def test_a_gltf_external_buffer_is_part_of_the_source_hash(shared_file, tmp_path):
    # A .gltf with its buffer in a .bin next to it (the zoo writes GLBs: split one).
    from skelgen4d.tasks.ingest.pipeline import source_hash
    from skelgen4d.tasks.ingest.sources import SourceItem

    folder = tmp_path / "split"
    folder.mkdir()
    glb = shared_file("gltf/RiggedSimple.glb").read_bytes()
    json_len = int.from_bytes(glb[12:16], "little")
    doc = json.loads(glb[20 : 20 + json_len])
    bin_chunk = glb[20 + json_len + 8 :]
    doc["buffers"][0]["uri"] = "RiggedSimple.bin"
    (folder / "RiggedSimple.gltf").write_text(json.dumps(doc))
    (folder / "RiggedSimple.bin").write_bytes(bin_chunk[: doc["buffers"][0]["byteLength"]])
    item = SourceItem(source=str(folder / "RiggedSimple.gltf"), kind="gltf")
    before = source_hash(item)
    data = bytearray((folder / "RiggedSimple.bin").read_bytes())
    data[0] ^= 0x01
    (folder / "RiggedSimple.bin").write_bytes(bytes(data))
    assert source_hash(item) != before


def test_ingest_takes_the_data_root_lock(zoo_dir, tmp_path):
    root = tmp_path / "data"
    with data_root_lock(root):
        result = CliRunner().invoke(main, ["ingest", str(_glbs(zoo_dir, 1)[0]), "--out", str(root), "--json"])
    assert result.exit_code != 0 and isinstance(result.exception, InputError)
    assert "holds the lock" in str(result.exception)
