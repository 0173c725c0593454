"""The ingest stage end to end: many sources, failures recorded, caching, sources, CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from skelgen4d.data_schemas.motion import SkeletonMotion
from skelgen4d.data_schemas.rig import Rig
from skelgen4d.data_schemas.sequence import load_sequence
from skelgen4d.flows.cli import main
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.pipeline import ingest_sources
from skelgen4d.tasks.ingest.sources import read_uid_list


def _no_partial_files(root):
    leftovers = [p.name for p in (root / "sequences").iterdir() if p.name.startswith(".")]
    assert not leftovers, leftovers
    for npz in (root / "sequences").glob("*.npz"):
        if npz.name.endswith((".rig.npz", ".motion.npz")):
            continue
        assert npz.with_suffix(".json").exists(), f"{npz} has no sidecar"


def test_mixed_sources_with_broken_files(shared_file, tmp_path):
    fox = shared_file("gltf/Fox.glb")
    bvh = shared_file("bvh/cmu/01_01.bvh")
    broken = tmp_path / "in"
    broken.mkdir()
    (broken / "empty.glb").write_bytes(b"")
    (broken / "truncated.glb").write_bytes(fox.read_bytes()[:5000])
    (broken / "mesh.xyz").write_text("1 2 3")
    root = tmp_path / "data"
    report = ingest_sources(
        [
            str(fox),
            str(bvh),
            str(broken / "empty.glb"),
            str(broken / "truncated.glb"),
            str(broken / "mesh.xyz"),
            str(tmp_path / "missing.glb"),
        ],
        root,
    )
    # Every clip of a file is its own sequence (Fox holds three), named by the clip.
    assert [s.id for s in report.sequences] == ["Fox__Survey", "Fox__Walk", "Fox__Run", "01_01"]
    assert [s.clip for s in report.sequences[:3]] == ["Survey", "Walk", "Run"]
    assert len(report.failures) == 4
    for failure in report.failures:
        assert failure.source in failure.error and ": " in failure.error
    messages = " | ".join(f.error for f in report.failures)
    assert (
        "empty file" in messages
        and "truncated" in messages
        and "unsupported format" in messages
        and "no such file" in messages
    )
    _no_partial_files(root)

    fox_record, bvh_record = report.sequences[0], report.sequences[3]
    assert fox_record.frames_available == 103 and bvh_record.frames_available == 688
    assert fox_record.frames == 24 and fox_record.vertices == 1728 and fox_record.fps == 30
    sequence, meta = load_sequence(fox_record.path)
    assert meta.source_sha256 == fox_record.source_sha256 and meta.reader == "gltf"
    normalized = sequence.normalized_vertices()[0]
    extent = np.ptp(normalized, axis=0)
    assert extent.max() == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose((normalized.max(0) + normalized.min(0)) / 2, 0.0, atol=1e-5)
    rig = Rig.load(fox_record.rig_path)
    assert rig.num_joints == 24 and rig.method == "source"
    motion = SkeletonMotion.load(bvh_record.path)
    assert bvh_record.vertices == 0 and motion.num_joints == 31 and motion.frames == 24


def test_rerun_is_cached_and_changed_source_reprocessed(shared_file, tmp_path):
    src = tmp_path / "RiggedSimple.glb"
    shutil.copy(shared_file("gltf/RiggedSimple.glb"), src)
    root = tmp_path / "data"
    first = ingest_sources([str(src)], root).sequences[0]
    side = root / "sequences" / "RiggedSimple.json"
    stamp = side.stat().st_mtime_ns
    again = ingest_sources([str(src)], root).sequences[0]
    assert again.cached and not first.cached and side.stat().st_mtime_ns == stamp  # nothing rewritten
    assert again.model_copy(update={"cached": False}) == first
    # Other sampling settings re-read the file.
    longer = ingest_sources([str(src)], root, spec=SampleSpec(frames=30)).sequences[0]
    assert longer.frames == 30
    # A changed source (same name) is re-processed.
    shutil.copy(shared_file("gltf/Fox.glb"), src)
    changed = ingest_sources([str(src)], root, spec=SampleSpec(frames=30)).sequences[0]
    assert changed.vertices == 1728 and changed.source_sha256 != first.source_sha256


def test_diffusion4d_uid_list_cache_and_captions(shared_file, tmp_path):
    curated = read_uid_list(shared_file("objaverse_ids/diffusion4d/ObjV1_curated.txt"))
    assert len(curated) == 11087 and sum(len(u) == 27 for u in curated) == 5
    present, absent = curated[0], curated[1]
    cache = tmp_path / "objaverse"
    (cache / "glbs" / "000-001").mkdir(parents=True)
    shutil.copy(shared_file("gltf/Fox.glb"), cache / "glbs" / "000-001" / f"{present}.glb")
    uid_list = tmp_path / "uids.txt"
    uid_list.write_text(f"{present}\n{absent}")
    captions = tmp_path / "captions.csv"
    captions.write_text(f"uid,caption\n{present},a fox looks around\n")
    report = ingest_sources([str(uid_list)], tmp_path / "data", objaverse_cache=str(cache), captions=str(captions))
    assert [s.id for s in report.sequences] == [present]
    record = report.sequences[0]
    assert record.dataset == "diffusion4d" and record.prompt == "a fox looks around" and record.frames == 24
    assert (
        len(report.failures) == 1
        and absent in report.failures[0].error
        and "not in the Objaverse cache" in report.failures[0].error
    )


def test_diffusion4d_without_cache_is_a_clear_failure(shared_file, tmp_path):
    report = ingest_sources([str(shared_file("objaverse_ids/diffusion4d/sample.txt"))], tmp_path / "data")
    assert not report.sequences and "--objaverse-cache" in report.failures[0].error


def test_cli_ingest_json(shared_file, tmp_path):
    result = CliRunner().invoke(
        main,
        [
            "ingest",
            str(shared_file("gltf/Fox.glb")),
            str(tmp_path / "nope.glb"),
            "--out",
            str(tmp_path / "d"),
            "--clip",
            "Walk",
            "--frames",
            "all",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    (seq,) = payload["sequences"]
    assert set(seq) == {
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
    assert seq["id"] == "Fox__Walk" and seq["frames"] == 22 and seq["path"].endswith(".npz")
    assert seq["clip"] == "Walk" and seq["frames_available"] == 22 and seq["kind"] == "mesh"
    assert payload["failures"][0]["source"].endswith("nope.glb") and payload["skipped"] == []


@pytest.fixture(scope="module")
def small_zoo(tmp_path_factory):
    from skelgen4d.tasks.zoo import write_zoo

    root = tmp_path_factory.mktemp("zoo")
    manifest = write_zoo(root, seed=0, count=5, vertices=600)
    return root, manifest


def test_truebones_folder_matches_the_glb_animation(small_zoo, tmp_path):
    """Skinning a creature's rest mesh with its BVH gives the same mesh as the GLB clip."""
    root, manifest = small_zoo
    creature = manifest.creatures[0]
    action = creature.actions[0]
    report = ingest_sources(
        [str(root / "truebones"), str(root / action.gltf)], tmp_path / "data", spec=SampleSpec(frames=None)
    )
    assert not report.failures, report.failures
    by_id = {s.id: s for s in report.sequences}
    tb = by_id[f"{creature.name}__{action.name}"]
    assert tb.dataset == "truebones" and tb.category == creature.name
    assert (
        tb.prompt == f"This model represents a {creature.name} creature or object. "
        f"This animation shows the {creature.name} performing the action {action.name.replace('_', ' ')}."
    )
    glb = by_id[f"{creature.name}_{action.name}"]
    seq_tb, _ = load_sequence(tb.path)
    seq_glb, _ = load_sequence(glb.path)
    diag = np.linalg.norm(np.ptp(seq_glb.vertices[0], axis=0))
    assert np.abs(seq_tb.vertices - seq_glb.vertices).max() < 1e-4 * diag
    gt = SkeletonMotion.load(tb.motion_path)
    assert gt.num_joints == creature.joints and gt.frames == action.frames
    expected_sequences = sum(len(c.actions) for c in manifest.creatures)
    assert sum(s.dataset == "truebones" for s in report.sequences) == expected_sequences


def test_truebones_joint_mismatch_and_bvh_only(small_zoo, tmp_path):
    root, manifest = small_zoo
    creature = manifest.creatures[1]
    folder = tmp_path / "tb" / creature.name
    folder.mkdir(parents=True)
    shutil.copy(root / creature.rest_glb, folder / f"{creature.name}.glb")
    bvh = (root / creature.actions[0].bvh).read_text()
    renamed = bvh.replace(creature.joint_names[1], "NotAJoint")
    (folder / "good.bvh").write_text(bvh)
    (folder / "renamed.bvh").write_text(renamed)
    only = tmp_path / "tb" / "Lonely"
    only.mkdir()
    (only / "hop.bvh").write_text(bvh)
    report = ingest_sources([str(tmp_path / "tb")], tmp_path / "data")
    ids = sorted(s.id for s in report.sequences)
    assert ids == sorted(["Lonely__hop", f"{creature.name}__good"])
    lonely = next(s for s in report.sequences if s.id == "Lonely__hop")
    assert lonely.kind == "skeleton" and lonely.vertices == 0
    (failure,) = report.failures
    assert (
        "renamed.bvh" in failure.error
        and "not in the BVH" in failure.error
        and creature.joint_names[1] in failure.error
    )
    _no_partial_files(tmp_path / "data")


def test_zoo_gltf_folder_ingests(small_zoo, tmp_path):
    root, manifest = small_zoo
    result = CliRunner().invoke(main, ["ingest", str(root / "gltf"), "--out", str(tmp_path / "d"), "--json"])
    assert result.exit_code == 0
    payload = json.loads(result.stdout)
    assert len(payload["sequences"]) == sum(len(c.actions) for c in manifest.creatures) and not payload["failures"]


def test_an_unskinned_creature_folder_ingests_every_file(shared_file, tmp_path):
    """Parrot/{Parrot.glb, Flamingo.glb, walk.bvh}: morph-only meshes cannot be driven by the BVH, so
    auto discovery is generic and every file becomes a sequence (none is dropped, none fails)."""
    folder = tmp_path / "in" / "Parrot"
    folder.mkdir(parents=True)
    for name in ("Parrot", "Flamingo"):
        shutil.copy(shared_file(f"real/{name}.glb"), folder / f"{name}.glb")
    shutil.copy(shared_file("bvh/cmu/01_01.bvh"), folder / "walk.bvh")
    report = ingest_sources([str(folder.parent)], tmp_path / "data", spec=SampleSpec(fps=10, frames=8))
    assert sorted(s.id for s in report.sequences) == ["Flamingo", "Parrot", "walk"]
    assert report.failures == [] and report.skipped == []


def test_a_reference_outside_the_folder_is_a_named_failure_never_a_stale_key(tmp_path):
    """A .gltf with an external .bin and an unused image ``../outside.png``: the reader never opens the
    image, but the model breaks the confinement rule, so it fails with that rule's words; changing
    its .bin never serves the old vertices."""
    from .test_gltf import TRIANGLE, tiny_gltf

    model = tmp_path / "model"
    model.mkdir()
    (tmp_path / "outside.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (model / "inside.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    doc, blob = tiny_gltf(TRIANGLE, external="tri.bin")
    (model / "tri.bin").write_bytes(blob)
    path = model / "tri.gltf"
    root, spec = tmp_path / "data", SampleSpec(fps=2, frames=3)

    doc["images"] = [{"uri": "inside.png"}]
    path.write_text(json.dumps(doc))
    first = ingest_sources([str(path)], root, spec=spec)
    assert [s.id for s in first.sequences] == ["tri"] and first.failures == []
    before = load_sequence(first.sequences[0].path)[0].vertices

    doc["images"] = [{"uri": "../outside.png"}]
    path.write_text(json.dumps(doc))
    positions = np.frombuffer(blob[: TRIANGLE.size * 4], np.float32) * 2
    (model / "tri.bin").write_bytes(positions.tobytes() + blob[positions.nbytes :])
    for _ in range(2):  # twice: a refused model is never cached either
        report = ingest_sources([str(path)], root, spec=spec)
        assert report.sequences == []
        [failure] = report.failures
        assert str(path) in failure.error
        assert "images[0] uri '../outside.png' leads outside the model's folder" in failure.error

    doc["images"] = [{"uri": "inside.png"}]
    path.write_text(json.dumps(doc))
    again = ingest_sources([str(path)], root, spec=spec)
    assert [s.cached for s in again.sequences] == [False]
    # doubled rest positions: each frame moves by the rest positions once more
    np.testing.assert_allclose(load_sequence(again.sequences[0].path)[0].vertices, before + TRIANGLE, atol=1e-6)
