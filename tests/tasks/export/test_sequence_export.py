"""Exported GLB/BVH: the Khronos validator, round trips through our readers, an independent BVH parser."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.models.transforms import skin_rig
from skelgen4d.tasks import dataset
from skelgen4d.tasks.export.sequence_export import export_sequence
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.bvh import read_bvh
from skelgen4d.tasks.ingest.gltf import read_gltf
from skelgen4d.tasks.ingest.sources import discover
from skelgen4d.tasks.zoo import write_zoo


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    write_zoo(root / "zoo", count=2, vertices=500)
    item = discover(root / "zoo" / "gltf" / "Human_wave.glb")[0]
    outcome = dataset.process_item(item, root / "data", dataset.StageConfig(frames=None))
    assert outcome.status == "succeeded", outcome.reason
    return root, outcome


def test_exported_glb_validates_and_reads_back(fitted, tmp_path, validate_glb):
    root, outcome = fitted
    result = export_sequence(outcome.id, root / "data", glb=str(tmp_path / "out.glb"), bvh=str(tmp_path / "out.bvh"))
    report = validate_glb(tmp_path / "out.glb")
    assert report["errors"] == 0, report["messages"]
    back = read_gltf(tmp_path / "out.glb", SampleSpec(frames=None))
    original = read_gltf(root / "zoo" / "gltf" / "Human_wave.glb", SampleSpec(frames=None))
    diag = np.linalg.norm(np.ptp(original.sequence.vertices[0], axis=0))
    # Our LBS of the exported rig and motion, and the reader's evaluation of the file, agree.
    ours = skin_rig(back.rig, back.motion.world_transforms())
    assert np.abs(ours - back.sequence.vertices).max() < 1e-5 * diag
    # And the export reproduces the source animation (the fit is exact for the source rig).
    assert back.sequence.frames == original.sequence.frames == result["frames"]
    assert np.abs(back.sequence.vertices - original.sequence.vertices).max() < 1e-4 * diag


def test_exported_bvh_round_trips_and_parses_independently(fitted, tmp_path):
    root, outcome = fitted
    export_sequence(outcome.id, root / "data", bvh=str(tmp_path / "out.bvh"))
    motion = read_bvh(tmp_path / "out.bvh")
    original = read_gltf(root / "zoo" / "gltf" / "Human_wave.glb", SampleSpec(frames=None)).motion
    scale = np.ptp(original.global_positions().reshape(-1, 3), axis=0).max()
    assert np.abs(motion.global_positions() - original.global_positions()).max() < 1e-4 * scale
    bvhio = pytest.importorskip("bvhio", reason="bvhio (independent BVH parser) not installed")
    hierarchy = bvhio.readAsHierarchy(str(tmp_path / "out.bvh"))
    names = [joint.Name for joint, _, _ in hierarchy.layout()]
    assert names[: motion.num_joints] == motion.joint_names


def test_zoo_glbs_validate(tmp_path, validate_glb):
    write_zoo(tmp_path, count=5, vertices=300)
    for glb in sorted((tmp_path / "gltf").glob("*.glb"))[:6] + sorted((tmp_path / "truebones").glob("*/*.glb")):
        report = validate_glb(glb)
        assert report["errors"] == 0, (glb.name, report["messages"])


def test_a_damaged_data_root_is_refused_not_exported(fitted, tmp_path):
    root, outcome = fitted
    data = tmp_path / "copy"
    shutil.copytree(root / "data", data)
    moved = dataset.read_outcome(data, outcome.id)
    fit = Path(str(moved.fit_row).replace(str(root / "data"), str(data)))
    fit.write_bytes(fit.read_bytes()[:-10])
    text = (data / "records" / f"{outcome.id}.json").read_text().replace(str(root / "data"), str(data))
    (data / "records" / f"{outcome.id}.json").write_text(text)
    with pytest.raises(InputError, match="not the file recorded"):
        export_sequence(outcome.id, data, bvh=str(tmp_path / "out.bvh"))
    assert not (tmp_path / "out.bvh").exists()
