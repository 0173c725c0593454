"""The procedural zoo: creatures, skins, motions, and the files write_zoo lays out."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from skelgen4d.models.transforms import skin_rig
from skelgen4d.tasks.export.bvh_writer import depth_first_order
from skelgen4d.tasks.export.gltf_writer import build_skinned_glb
from skelgen4d.tasks.zoo import (
    JOINT_RANGE,
    KINDS,
    MANIFEST_NAME,
    PRESETS,
    ZooManifest,
    make_creature,
    make_zoo,
    write_zoo,
)
from skelgen4d.tasks.zoo.gaits import legged_stride


def glb_json(path: Path) -> dict:
    data = path.read_bytes()
    (json_len,) = struct.unpack_from("<I", data, 12)
    return json.loads(data[20 : 20 + json_len])


@pytest.fixture(scope="module")
def creatures() -> dict[str, object]:
    return {kind: make_creature(kind, seed=0, vertices=1500) for kind in KINDS}


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_builds(creatures, kind: str) -> None:
    c = creatures[kind]
    rig = c.rig
    assert c.kind == kind and rig.method == "zoo"
    assert 10 <= rig.num_joints <= 96
    assert len(set(rig.joint_names)) == rig.num_joints and {"root", "hips", "head"} <= set(rig.joint_names)
    assert np.all(rig.parents < np.arange(rig.num_joints)) and (rig.parents < 0).sum() == 1
    assert depth_first_order(rig.parents) == list(range(rig.num_joints))  # same order as the BVH
    # Bind frames are world-aligned; rest local transforms are pure offsets.
    np.testing.assert_allclose(rig.bind_matrices[:, :3, :3], np.broadcast_to(np.eye(3), (rig.num_joints, 3, 3)))
    # One mesh with valid faces, vertex count near the budget.
    assert c.faces.dtype == np.int32 and c.faces.min() >= 0 and c.faces.max() < c.num_vertices
    assert abs(c.num_vertices - 1500) < 0.05 * 1500
    # Smooth skin: rows sum to 1, 4 influences, valid joints, and joints blend neighbouring bones.
    assert rig.weights.shape == (c.num_vertices, 4)
    np.testing.assert_allclose(rig.weights.sum(axis=1), 1.0, atol=1e-6)
    assert rig.weights.min() >= 0 and rig.weight_indices.max() < rig.num_joints
    assert np.all(rig.weights[:, 0] >= rig.weights[:, 1])
    assert (rig.weights[:, 1] > 0.2).mean() > 0.1
    assert 0 not in rig.weight_indices[rig.weights > 0]  # the ground-level root moves no skin
    # Bones of non-zero length: no joint sits on its parent.
    bones = rig.rest_joint_positions[1:] - rig.rest_joint_positions[rig.parents[1:]]
    assert np.linalg.norm(bones, axis=1).min() > 1e-4 * np.ptp(rig.rest_vertices, axis=0).max()
    assert set(np.unique(rig.weight_indices[rig.weights > 0])) <= set(range(1, rig.num_joints))
    # Several looping 30 fps motions on the rig's joints.
    assert len(c.motions) >= 3
    for action, m in c.motions.items():
        assert m.joint_names == rig.joint_names and m.fps == 30.0 and 24 <= m.frames <= 60, action
        np.testing.assert_allclose(
            m.offsets,
            rig.rest_joint_positions
            - np.where(rig.parents[:, None] >= 0, rig.rest_joint_positions[np.maximum(rig.parents, 0)], 0),
        )
        assert np.isfinite(m.local_rotations).all() and np.isfinite(m.local_translations).all()
        steps = np.abs(np.diff(m.local_rotations, axis=0)).max()
        wrap = np.abs(m.local_rotations[0] - m.local_rotations[-1]).max()
        assert wrap <= 2.0 * steps + 1e-9, f"{action} does not loop"
        assert np.abs(np.diff(m.local_rotations, axis=0)).max() > 1e-3, f"{action} does not move"


def test_locomotion_is_natural(creatures) -> None:
    dog = creatures["quadruped"]
    walk = dog.motions["walk"]
    root = walk.local_translations[:, 0]
    assert np.all(np.diff(root[:, 2]) > 0)  # walks forward (+Z)
    names = walk.joint_names

    def hip_pitch(chain: str) -> np.ndarray:
        r = walk.local_rotations[:, names.index(f"{chain}_1")]
        return np.arctan2(-r[:, 1, 2], r[:, 2, 2])  # rotation about X of R_y R_x R_z with yaw 0

    # Lateral-sequence walk: left and right legs of a pair move half a cycle apart (the swing is not a
    # sinusoid but a long stance sweep and a quick return, so half a cycle later is not quite its mirror).
    for end in ("front", "back"):
        left, right = hip_pitch(f"leg_{end}_left"), hip_pitch(f"leg_{end}_right")
        assert np.corrcoef(left, right)[0, 1] < -0.7
    # The skinned feet stay near the ground and the body does not sink through it.
    verts = skin_rig(dog.rig, walk.world_transforms())
    assert verts[..., 1].min() > -0.05 * np.ptp(dog.rig.rest_vertices[:, 1])
    snake = creatures["snake"]
    slither = snake.motions["slither"]
    pos = slither.global_positions()
    assert np.ptp(pos[:, :, 0], axis=1).max() > 0.05 * np.ptp(pos[0, :, 2])  # the body undulates


def test_joint_counts_follow_the_size_parameter() -> None:
    for kind in KINDS:
        lo, hi = JOINT_RANGE[kind]
        assert lo >= 10 and hi <= 96
        counts = [make_creature(kind, joints=n, vertices=300).num_joints for n in (5, lo, 40, 96, 500)]
        assert counts == [lo, lo, max(lo, 40), 96, 96]
    assert make_creature("snake", joints=10, vertices=300).num_joints == 10


def test_deterministic_bytes() -> None:
    a = make_creature("bird", seed=7, vertices=800)
    b = make_creature("bird", seed=7, vertices=800)
    c = make_creature("bird", seed=8, vertices=800)
    glb = lambda x: build_skinned_glb(x.rig, x.faces, x.motions["fly"], name=x.name)  # noqa: E731
    assert glb(a) == glb(b)
    assert glb(a) != glb(c)


def test_fifty_thousand_vertices_fast() -> None:
    start = time.perf_counter()
    c = make_creature("quadruped", vertices=50_000, joints=96)
    elapsed = time.perf_counter() - start
    assert abs(c.num_vertices - 50_000) < 0.02 * 50_000
    assert elapsed < 5.0
    np.testing.assert_allclose(c.rig.weights.sum(axis=1), 1.0, atol=1e-6)


def test_make_zoo_cycles_kinds() -> None:
    n = len(KINDS)
    zoo = make_zoo(seed=0, count=n + 2, vertices=300)
    assert [c.kind for c in zoo] == [*KINDS, KINDS[0], KINDS[1]]
    assert len({c.name for c in zoo}) == n + 2
    assert zoo[n].name == PRESETS["quadruped"][1].name


def test_write_zoo_layout_and_idempotence(tmp_path: Path) -> None:
    bvh = pytest.importorskip("skelgen4d.tasks.ingest.bvh")
    out = tmp_path / "zoo"
    manifest = write_zoo(out, seed=0, count=5, vertices=600)
    assert isinstance(manifest, ZooManifest) and len(manifest.creatures) == 5
    assert [c.kind for c in manifest.creatures] == list(KINDS[:5])
    on_disk = ZooManifest.model_validate_json((out / MANIFEST_NAME).read_text())
    assert on_disk.creatures == manifest.creatures and on_disk.files == manifest.files
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == sorted([*manifest.files, MANIFEST_NAME])
    assert not [f for f in files if Path(f).name.startswith(".")]  # no temp files left

    for entry in manifest.creatures:
        rest = out / "truebones" / entry.name / f"{entry.name}.glb"
        assert entry.rest_glb == str(rest.relative_to(out))
        doc = glb_json(rest)
        skin_names = [doc["nodes"][n]["name"] for n in doc["skins"][0]["joints"]]
        assert skin_names == entry.joint_names and len(skin_names) == entry.joints
        assert "animations" not in doc
        for action in entry.actions:
            assert action.gltf == f"gltf/{entry.name}_{action.name}.glb"
            assert action.bvh == f"truebones/{entry.name}/{action.name}.bvh"
            assert entry.category in action.prompt and action.name in action.prompt
            anim_doc = glb_json(out / action.gltf)
            assert [a["name"] for a in anim_doc["animations"]] == [action.name]
        # The true joint positions come back from the BVH alone.
        first = entry.actions[0]
        motion = bvh.read_bvh(out / first.bvh)
        assert motion.joint_names == entry.joint_names and motion.frames == first.frames
        truth = make_zoo(seed=0, count=5, vertices=600)[[c.name for c in manifest.creatures].index(entry.name)]
        expected = truth.motions[first.name].global_positions()
        np.testing.assert_allclose(motion.global_positions(), expected, atol=1e-6 * np.abs(expected).max())

    # Re-running writes nothing and leaves the files untouched.
    stamps = {f: (out / f).stat().st_mtime_ns for f in files}
    again = write_zoo(out, seed=0, count=5, vertices=600)
    assert again.written == [] and sorted(again.skipped) == files
    assert stamps == {f: (out / f).stat().st_mtime_ns for f in files}
    # Same seed elsewhere: identical bytes.
    other = write_zoo(tmp_path / "zoo2", seed=0, count=5, vertices=600)
    assert other.files == manifest.files
    assert (tmp_path / "zoo2" / MANIFEST_NAME).read_bytes() == (out / MANIFEST_NAME).read_bytes()
    # A changed file is rewritten.
    victim = out / manifest.creatures[0].actions[0].bvh
    victim.write_text("garbage")
    fixed = write_zoo(out, seed=0, count=5, vertices=600)
    assert fixed.written == [manifest.creatures[0].actions[0].bvh]


def test_lengthened_clips_travel_on_turn_and_vary_in_length() -> None:
    import math

    from skelgen4d.tasks.zoo import make_creature, travelling_clip

    dog = make_creature("quadruped", seed=3, vertices=300)
    walk = dog.motions["walk"]
    long = travelling_clip(walk, 3 * walk.frames)
    root = long.world_transforms()[:, 0, :3, 3]
    stride = root[walk.frames, 2] - root[0, 2]
    assert stride > 0 and abs((root[2 * walk.frames, 2] - root[walk.frames, 2]) - stride) < 1e-6  # walks on
    np.testing.assert_allclose(long.local_rotations[: walk.frames], walk.local_rotations)  # loop 1 is the clip
    turned = travelling_clip(walk, 3 * walk.frames, turn=math.pi / 2).world_transforms()[:, 0, :3, 3]
    assert abs(turned[-1, 0]) > 0.3 * abs(turned[-1, 2] - turned[0, 2])  # the path curves sideways
    lengths = {m.frames for m in make_creature("quadruped", seed=3, vertices=300, seconds=3.0).motions.values()}
    assert len(lengths) > 1 and min(lengths) >= 30  # variable clip lengths around 3 s


LEGGED = ("quadruped", "long_necked", "long_tailed", "winged_quadruped", "hexapod", "biped", "tailed_biped", "bird")


@pytest.mark.parametrize("kind", LEGGED)
def test_legged_gaits_travel_at_their_speed(creatures, kind: str) -> None:
    """Root speed = stride length x cadence from the leg's length; faster gaits go faster."""
    c = creatures[kind]
    names = c.rig.joint_names
    leg = c.rig.rest_joint_positions[names.index("leg_left_1" if "leg_left_1" in names else "leg_back_left_1")][1]
    if kind in ("hexapod", "biped"):  # their strides take the hips' height as the leg length
        leg = c.rig.rest_joint_positions[names.index("hips")][1]
    speeds = {}
    for gait in ("walk", "run", "gallop"):
        if gait not in c.motions:
            continue
        m = c.motions[gait]
        root = m.local_translations[:, 0]
        speed = (root[-1, 2] - root[0, 2]) / ((m.frames - 1) / m.fps)
        np.testing.assert_allclose(speed, legged_stride(leg, gait).speed, rtol=1e-6)
        speeds[gait] = speed
    assert list(speeds.values()) == sorted(speeds.values()) and len(speeds) >= 1
    assert "run" in speeds or kind == "bird"


@pytest.mark.parametrize("kind", ["quadruped", "long_necked", "winged_quadruped", "hexapod"])
def test_planted_feet_do_not_slide(creatures, kind: str) -> None:
    """A foot on the ground moves far slower than the body: the speed is the legs' own."""
    c = creatures[kind]
    names = c.rig.joint_names
    foot = max(
        i for i, n in enumerate(names) if n.startswith("leg_middle_left" if kind == "hexapod" else "leg_back_left")
    )
    for gait in ("walk", "run"):
        m = c.motions[gait]
        p = m.world_transforms()[:, foot, :3, 3]
        v_foot = np.linalg.norm(np.diff(p[:, [0, 2]], axis=0), axis=1) * m.fps
        v_root = np.linalg.norm(np.diff(m.local_translations[:, 0, [0, 2]], axis=0), axis=1).mean() * m.fps
        low = p[:-1, 1] <= np.quantile(p[:, 1], 0.3)
        assert np.median(v_foot[low]) < 0.3 * v_root, (gait, np.median(v_foot[low]), v_root)  # measured 0.1-0.2


def test_speeds_in_body_lengths_are_those_of_animals(creatures) -> None:
    """A dog walks about 0.5-1.5 body lengths a second and gallops 2-3x faster; a trout swims ~1."""
    dog = creatures["quadruped"]
    length = np.ptp(dog.rig.rest_vertices[:, 2])

    def body_lengths_per_second(c, action: str) -> float:
        m = c.motions[action]
        root = m.local_translations[:, 0]
        return float(np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]]) / ((m.frames - 1) / m.fps))

    walk = body_lengths_per_second(dog, "walk") / length
    assert 0.5 < walk < 1.5
    assert 2.0 < body_lengths_per_second(dog, "gallop") / length / walk < 5.0
    trout = creatures["fish"]
    assert 0.5 < body_lengths_per_second(trout, "swim") / np.ptp(trout.rig.rest_vertices[:, 2]) < 3.0
    crow = creatures["bird"]
    assert body_lengths_per_second(crow, "fly") > 2 * body_lengths_per_second(crow, "walk")


def test_idle_to_walk_starts_still_and_walks_off() -> None:
    dog = make_creature("quadruped", seed=4, vertices=300, seconds=4.0)
    clip = dog.motions["idle_to_walk"]
    root = clip.local_translations[:, 0]
    speed = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1) * clip.fps
    walk = make_creature("quadruped", seed=4, vertices=300).motions["walk"]
    walk_speed = (walk.local_translations[-1, 0, 2] - walk.local_translations[0, 0, 2]) / ((walk.frames - 1) / 30)
    assert speed[:5].max() < 0.05 * walk_speed  # standing
    assert speed[-5:].min() > 0.6 * walk_speed  # walking (speed change of the lengthened walk: +-30%)
    rotations = clip.local_rotations
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-9)
    assert np.abs(np.diff(rotations, axis=0)).max() < 0.5  # the blend has no jump


def test_proportions_vary_by_seed() -> None:
    heights = [np.ptp(make_creature("long_necked", seed=s, vertices=300).rig.rest_vertices[:, 1]) for s in range(6)]
    assert np.ptp(heights) / np.mean(heights) > 0.05


def test_new_plans_are_files_the_pipeline_reads(tmp_path: Path, validate_glb) -> None:
    """The new body plans' GLBs validate (Khronos) and their BVHs give back the true joint motion."""
    from skelgen4d.tasks.ingest.bvh import read_bvh

    manifest = write_zoo(tmp_path, seed=1, count=len(KINDS), vertices=300, seconds=1.0)
    truth = {c.name: c for c in make_zoo(seed=1, count=len(KINDS), vertices=300, seconds=1.0)}
    for entry in manifest.creatures[5:]:
        assert {"walk", "idle_to_walk"} <= {a.name for a in entry.actions}, entry.name
        for action in entry.actions:
            if action.name == "idle_to_walk":  # a blended clip: the most that can go wrong in one file
                report = validate_glb(tmp_path / action.gltf)
                assert report["errors"] == 0, (action.gltf, report["messages"])
            if action.name in ("walk", "idle_to_walk"):
                motion = read_bvh(tmp_path / action.bvh)
                expected = truth[entry.name].motions[action.name].global_positions()
                assert motion.joint_names == entry.joint_names and motion.frames == action.frames
                np.testing.assert_allclose(motion.global_positions(), expected, atol=1e-5 * np.abs(expected).max())


def test_a_speed_change_is_a_change_of_cadence(creatures) -> None:
    """Speeding up plays the stride faster: the root ends 1.3/0.7 times faster and feet stay planted."""
    from skelgen4d.tasks.zoo import travelling_clip

    dog = creatures["quadruped"]
    walk = dog.motions["walk"]
    clip = travelling_clip(walk, 4 * walk.frames, speed_change=0.3)
    root = clip.local_translations[:, 0]
    speed = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1) * clip.fps
    stride = walk.frames // legged_stride(float(dog.rig.rest_joint_positions[2][1]), "walk").cycles
    start, end = speed[:stride].mean(), speed[-stride:].mean()
    assert 1.5 < end / start < 1.9  # 1.3 / 0.7 = 1.86 at the ends, a little less over a stride
    foot = max(i for i, n in enumerate(dog.rig.joint_names) if n.startswith("leg_back_left"))
    p = clip.world_transforms()[:, foot, :3, 3]
    v_foot = np.linalg.norm(np.diff(p[:, [0, 2]], axis=0), axis=1) * clip.fps
    low = p[:-1, 1] <= np.quantile(p[:, 1], 0.3)
    assert np.median(v_foot[low] / speed[low]) < 0.3
    np.testing.assert_allclose(np.linalg.det(clip.local_rotations), 1.0, atol=1e-9)


def test_a_smaller_zoo_over_a_bigger_one_leaves_only_itself(tmp_path) -> None:
    """A zoo of 3 written where one of 4 was: the fourth creature's files go (its folder too), a
    file the user changed since stays, and the folder then holds exactly the new manifest's files."""
    out = tmp_path / "zoo"
    big = write_zoo(out, seed=0, count=4, vertices=300)
    fourth = big.creatures[-1]
    edited = out / fourth.actions[0].bvh
    edited.write_text("my own edit")
    # A stale path the user replaced by a link to a copy of the zoo's own bytes is not the zoo's file.
    linked = out / fourth.actions[1].bvh
    keep = tmp_path / "kept.bvh"
    keep.write_bytes(linked.read_bytes())
    linked.unlink()
    linked.symlink_to(keep)
    small = write_zoo(out, seed=0, count=3, vertices=300)
    assert fourth.name not in {c.name for c in small.creatures}
    gone = {f for f in big.files if f not in small.files} - {fourth.actions[0].bvh, fourth.actions[1].bvh}
    assert gone and sorted(small.removed) == sorted(gone)
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert on_disk == set(small.files) | {MANIFEST_NAME, fourth.actions[0].bvh, fourth.actions[1].bvh}
    assert linked.is_symlink() and keep.is_file()
    assert edited.read_text() == "my own edit"
    assert write_zoo(out, seed=0, count=3, vertices=300).removed == []


def test_lengthened_clips_all_start_standing_and_get_going() -> None:
    """With ``seconds``, every clip of a creature starts in the idle's first pose (only the action
    tells them apart) and is into its own motion after the start blend: a walk then travels at a
    walk's speed."""
    from skelgen4d.tasks.zoo.locomotion import START_BLEND_SECONDS

    dog = make_creature("quadruped", seed=4, vertices=300, seconds=4.0)
    idle = dog.motions["idle"]
    for action, clip in dog.motions.items():
        np.testing.assert_allclose(clip.local_rotations[0], idle.local_rotations[0], atol=1e-12, err_msg=action)
        np.testing.assert_allclose(clip.local_translations[0], idle.local_translations[0], atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(clip.local_rotations), 1.0, atol=1e-9)
    walk = make_creature("quadruped", seed=4, vertices=300).motions["walk"]
    walk_speed = (walk.local_translations[-1, 0, 2] - walk.local_translations[0, 0, 2]) / (walk.frames - 1)
    clip = dog.motions["walk"]
    speed = np.linalg.norm(np.diff(clip.local_translations[:, 0, [0, 2]], axis=0), axis=1)
    blend = round(START_BLEND_SECONDS * clip.fps)
    assert speed[:2].max() < 0.1 * walk_speed  # standing at first
    assert speed[blend + 5 :].min() > 0.6 * walk_speed  # walking (with the lengthened walk's +-30% speed change)
