"""Discovery: what a source expands to; every entry not taken is listed with its reason, no file disappears."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from skelgen4d.tasks.ingest.sources import detect_kind, discover_source, has_skin


def _accounted(found) -> set[str]:
    """Every file a discovery names: items' sources and creature meshes, and skipped entries."""
    names = {Path(i.source).name for i in found.items} | {Path(i.mesh).name for i in found.items if i.mesh}
    return names | {Path(s.path).name for s in found.skipped}


@pytest.mark.parametrize(
    "name, skinned",
    [("QCow", True), ("Soldier", True), ("RobotExpressive", True), ("Parrot", False), ("Flamingo", False)],
)
def test_has_skin_on_real_models(shared_file, name, skinned):
    assert has_skin(shared_file(f"real/{name}.glb")) is skinned


def test_has_skin_of_an_unreadable_file_is_false(tmp_path):
    (tmp_path / "broken.glb").write_bytes(b"glTF\x02\0\0\0")
    assert has_skin(tmp_path / "broken.glb") is False


@pytest.fixture
def parrot_root(shared_file, tmp_path):
    """root/Parrot/{Parrot.glb, Flamingo.glb, walk.bvh}: the creature mesh is morph-only (no skin)."""
    folder = tmp_path / "root" / "Parrot"
    folder.mkdir(parents=True)
    for name in ("Parrot", "Flamingo"):
        shutil.copy(shared_file(f"real/{name}.glb"), folder / f"{name}.glb")
    shutil.copy(shared_file("bvh/cmu/01_01.bvh"), folder / "walk.bvh")
    return folder.parent


def test_an_unskinned_creature_mesh_makes_the_folder_generic(parrot_root):
    assert detect_kind(parrot_root) == "generic"
    assert detect_kind(parrot_root / "Parrot") == "generic"
    auto = discover_source(parrot_root)
    generic = discover_source(parrot_root, kind="generic")
    assert [(i.kind, Path(i.source).name) for i in auto.items] == [
        ("gltf", "Flamingo.glb"),
        ("gltf", "Parrot.glb"),
        ("bvh", "walk.bvh"),
    ]
    assert auto == generic and auto.skipped == []


def test_truebones_mode_takes_other_meshes_as_generic_items(parrot_root):
    found = discover_source(parrot_root, kind="truebones")
    assert [(i.kind, Path(i.source).name, i.mesh and Path(i.mesh).name) for i in found.items] == [
        ("truebones", "walk.bvh", "Parrot.glb"),
        ("gltf", "Flamingo.glb", None),
    ]
    assert _accounted(found) == {"Parrot.glb", "Flamingo.glb", "walk.bvh"}


def test_a_skinned_creature_folder_is_truebones_and_nothing_disappears(shared_file, tmp_path):
    root = tmp_path / "zoo"
    soldier = root / "Soldier"
    (soldier / "extra").mkdir(parents=True)
    shutil.copy(shared_file("real/Soldier.glb"), soldier / "Soldier.glb")
    shutil.copy(shared_file("real/Flamingo.glb"), soldier / "Flamingo.glb")
    shutil.copy(shared_file("bvh/cmu/01_01.bvh"), soldier / "walk.bvh")
    shutil.copy(shared_file("real/Parrot.glb"), soldier / "extra" / "Parrot.glb")
    (soldier / "notes.txt").write_text("licence")
    (root / "readme.md").write_text("a zoo")
    (root / "static").mkdir()
    (root / "static" / "rock.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert detect_kind(root) == "truebones"
    found = discover_source(root)
    taken = [(i.kind, Path(i.source).name, i.mesh and Path(i.mesh).name) for i in found.items]
    assert taken == [
        ("truebones", "walk.bvh", "Soldier.glb"),
        ("gltf", "Flamingo.glb", None),
        ("gltf", "Parrot.glb", None),
    ]
    skipped = {Path(s.path).name: s.reason for s in found.skipped}
    assert skipped == {
        "notes.txt": "not an animation format (.txt)",
        "readme.md": "not an animation format (.md)",
        "rock.obj": "a single OBJ/PLY is a static mesh, not a sequence (a folder of frames is one)",
    }
    on_disk = {p.name for p in root.rglob("*") if p.is_file()}
    assert _accounted(found) == on_disk


def test_a_lone_skinned_creature_folder_is_truebones(shared_file, tmp_path):
    folder = tmp_path / "QCow"
    folder.mkdir()
    shutil.copy(shared_file("real/QCow.glb"), folder / "QCow.glb")
    shutil.copy(shared_file("bvh/cmu/01_01.bvh"), folder / "graze.bvh")
    assert detect_kind(folder) == "truebones"
    (folder / "QCow.glb").unlink()
    shutil.copy(shared_file("real/Parrot.glb"), folder / "QCow.glb")  # the same name, no skin
    assert detect_kind(folder) == "generic"
