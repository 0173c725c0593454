"""Automatic rigging: valid rigs on the zoo and real assets, joints near the true ones, local and
smooth weights, fit errors of geometric and motion rigs, the UniRig adapter on files in its
format, and validate_rig on hand-broken rigs."""

from __future__ import annotations

import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse.csgraph
from scipy.spatial import cKDTree

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.data_schemas.rig import Rig
from skelgen4d.data_schemas.sequence import MeshSequence
from skelgen4d.models.fitting import FitConfig, FitProblem, fit
from skelgen4d.models.transforms import compose_trs, skin_rig
from skelgen4d.tasks.ingest.base import SampleSpec
from skelgen4d.tasks.ingest.gltf import read_gltf
from skelgen4d.tasks.rigging import (
    RigConfig,
    join_roots,
    parse_unirig,
    rig_geometric,
    rig_mesh,
    rig_motion,
    rig_unirig,
    source_rig,
    unirig_normalization,
    validate_rig,
    write_static_glb,
)
from skelgen4d.tasks.rigging.mesh import bbox_diagonal, edge_graph
from skelgen4d.tasks.zoo import KINDS, make_creature


def dense_weights(rig: Rig) -> np.ndarray:
    """(N, J) weights of a rig."""
    n = len(rig.rest_vertices)
    w = np.zeros((n, rig.num_joints))
    np.add.at(w, (np.repeat(np.arange(n), rig.weights.shape[1]), rig.weight_indices.ravel()), rig.weights.ravel())
    return w


def zoo_sequence(kind: str, action: str | None = None, vertices: int = 1500, frames: int | None = None):
    creature = make_creature(kind, seed=0, vertices=vertices)
    motion = creature.motions[action or next(iter(creature.motions))]
    world = motion.world_transforms()[:frames]
    verts = skin_rig(creature.rig, world)
    return creature, MeshSequence(verts, creature.faces, np.arange(len(verts)) / 30.0)


@pytest.fixture(scope="module")
def zoo_rigs():
    out = {}
    for kind in KINDS:
        creature = make_creature(kind, seed=0, vertices=2500)
        out[kind] = (creature, rig_geometric(creature.rig.rest_vertices, creature.faces))
    return out


# ----------------------------------------------------------------------------------------------
# geometric on the zoo


@pytest.mark.parametrize("kind", KINDS)
def test_geometric_zoo_rig_is_valid(zoo_rigs, kind):
    creature, rig = zoo_rigs[kind]
    assert validate_rig(rig) == []
    assert rig.method == "geometric" and 2 <= rig.num_joints <= 96
    assert rig.joint_names[0] == "joint_00" and len(set(rig.joint_names)) == rig.num_joints
    assert rig.weights.shape == (creature.num_vertices, 4)
    np.testing.assert_array_equal(rig.rest_vertices, creature.rig.rest_vertices)
    np.testing.assert_allclose(rig.bind_matrices[:, :3, :3], np.broadcast_to(np.eye(3), (rig.num_joints, 3, 3)))
    # The root sits in the body, near the centre of mass.
    v = creature.rig.rest_vertices
    assert np.linalg.norm(rig.rest_joint_positions[0] - v.mean(axis=0)) < 0.25 * bbox_diagonal(v)


@pytest.mark.parametrize("kind", KINDS)
def test_geometric_joints_near_true_joints(zoo_rigs, kind):
    """Every true joint (but the ground-level locomotion ``root``) has a geometric joint nearby."""
    creature, rig = zoo_rigs[kind]
    diag = bbox_diagonal(creature.rig.rest_vertices)
    body = np.array([n != "root" for n in creature.rig.joint_names])
    dist, _ = cKDTree(rig.rest_joint_positions).query(creature.rig.rest_joint_positions[body])
    assert dist.mean() / diag < 0.04  # measured 0.005 (snake) .. 0.02 (dog)
    assert dist.max() / diag < 0.15


@pytest.mark.parametrize("kind", KINDS)
def test_geometric_weights_local_and_smooth(zoo_rigs, kind):
    creature, rig = zoo_rigs[kind]
    v = rig.rest_vertices.astype(np.float64)
    faces = creature.faces
    diag = bbox_diagonal(v)
    w = dense_weights(rig)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)
    assert np.all(rig.weights >= 0)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    graph = edge_graph(v, faces, bridge=2 * np.median(length))  # the zoo's parts interpenetrate
    connected, spreads = [], []
    for j in np.flatnonzero(w.sum(axis=0) > 1e-6):
        wj = w[:, j]
        centre = (wj[:, None] * v).sum(0) / wj.sum()
        spreads.append(np.sqrt((wj * ((v - centre) ** 2).sum(1)).sum() / wj.sum()) / diag)
        support = np.flatnonzero(wj > 0.01)
        _, piece = scipy.sparse.csgraph.connected_components(graph[support][:, support], directed=False)
        mass = np.bincount(piece, weights=wj[support])
        connected.append(mass.max() / mass.sum() >= 0.9)
    assert max(spreads) < 0.15  # compact (measured <= 0.08)
    assert np.mean(connected) >= 0.9  # one region each (a torso ring cut by fins may split in two)
    # Smooth: a hard nearest-bone assignment jumps (|dw|_1 = 2 over one edge) on 12-28 % of the
    # edges at this gradient; bone heat on under 5 %, like the generator's own smooth weights.
    gradient = np.abs(w[edges[:, 0]] - w[edges[:, 1]]).sum(1) / (length / diag)
    assert np.mean(gradient > 100) < 0.05


def test_geometric_respects_config():
    creature = make_creature("quadruped", seed=1, vertices=1500)
    rig = rig_geometric(
        creature.rig.rest_vertices, creature.faces, RigConfig(max_joints=20, target_joints=40, influences=2)
    )
    assert validate_rig(rig, max_joints=20) == []
    assert rig.num_joints <= 20 and rig.weights.shape == (creature.num_vertices, 2)


def test_geometric_fifty_thousand_vertices_fast():
    creature = make_creature("quadruped", seed=0, vertices=50000)
    start = time.perf_counter()
    rig = rig_geometric(creature.rig.rest_vertices, creature.faces)
    seconds = time.perf_counter() - start
    assert validate_rig(rig) == []
    assert int(rig.extra["work_faces"]) <= RigConfig().decimate_to
    assert seconds < 30.0, f"{seconds:.1f} s"


def test_geometric_robust_inputs():
    """Triangle soup, disconnected parts, non-manifold fans, flipped winding, a bare point set."""
    creature = make_creature("bird", seed=0, vertices=1500)
    v, f = creature.rig.rest_vertices, creature.faces
    far = v + np.array([5.0, 0.0, 0.0], dtype=np.float32)  # a second, separate copy
    fan = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, -1, 0], [1, 0, 0]], dtype=np.float32) * 0.3 + v.mean(0)
    fan_faces = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]]) + 2 * len(v)  # one edge, three faces
    cases = {
        "soup": (v[f].reshape(-1, 3), np.arange(f.size).reshape(-1, 3)),
        "parts_and_fan": (np.concatenate([v, far, fan]), np.concatenate([f, f + len(v), fan_faces])),
        "flipped": (v, f[:, ::-1]),
        "points": (v, np.zeros((0, 3), dtype=np.int64)),
    }
    for name, (verts, faces) in cases.items():
        rig = rig_geometric(verts, faces)
        assert validate_rig(rig) == [], name
    # Both copies get joints: every part is attached to the one tree.
    rig = rig_geometric(*cases["parts_and_fan"])
    x = rig.rest_joint_positions[:, 0]
    assert np.any(x < v[:, 0].max()) and np.any(x > far[:, 0].min())


def test_geometric_bad_input():
    with pytest.raises(InputError, match="non-finite"):
        rig_geometric(np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="out of range"):
        rig_geometric(np.eye(3), np.array([[0, 1, 3]]))
    with pytest.raises(InputError, match="coincide"):
        rig_geometric(np.zeros((4, 3)), np.array([[0, 1, 2]]))


# ----------------------------------------------------------------------------------------------
# fit errors (the numbers in the report come from the same calls on longer clips)


def test_fit_error_geometric_and_motion_on_zoo():
    _, seq = zoo_sequence("quadruped", "walk", vertices=1500, frames=12)
    config = RigConfig(target_joints=32, motion_clusters=32)  # fewer joints: a faster fit
    mse = {}
    for method in ("geometric", "motion"):
        rig = rig_mesh(seq.vertices[0], seq.faces, method, sequence=seq, config=config)
        assert validate_rig(rig) == [], method
        np.testing.assert_array_equal(rig.rest_vertices, seq.vertices[0])
        mse[method] = fit(FitProblem.from_sequence(seq, rig), FitConfig(solver="fast")).mse
    assert mse["geometric"] < 1e-3
    assert mse["motion"] < 1e-4
    assert mse["motion"] < mse["geometric"]


def test_motion_rig_structure():
    _, seq = zoo_sequence("snake", vertices=1200, frames=20)
    rig = rig_motion(seq, RigConfig(motion_clusters=24, influences=3))
    assert validate_rig(rig) == []
    assert rig.method == "motion" and rig.num_joints <= 24 and rig.weights.shape[1] == 3
    # Joints lie within the body's bounding box (rotation centres between neighbouring parts).
    lo, hi = seq.vertices[0].min(0), seq.vertices[0].max(0)
    pad = 0.1 * (hi - lo).max()
    assert np.all(rig.rest_joint_positions >= lo - pad) and np.all(rig.rest_joint_positions <= hi + pad)


def test_motion_needs_frames():
    _, seq = zoo_sequence("fish", vertices=800, frames=1)
    with pytest.raises(InputError, match="at least 2 frames"):
        rig_motion(seq)


# ----------------------------------------------------------------------------------------------
# real assets


def test_fox_rigs(shared_file):
    result = read_gltf(shared_file("gltf/Fox.glb"), SampleSpec(clip="Survey", frames=24))
    seq = result.sequence
    geometric = rig_mesh(seq.vertices[0], seq.faces, "geometric")
    motion = rig_mesh(seq.vertices[0], seq.faces, "motion", sequence=seq)
    assert validate_rig(geometric) == [] and validate_rig(motion) == []
    assert fit(FitProblem.from_sequence(seq, motion), FitConfig(solver="fast")).mse < 1e-4
    # The file's own skin: _rootJoint and b_Root_00 coincide and move no vertex, so validate_rig
    # names the raw skin's zero-length bone and the source rigger drops those two helpers.
    assert validate_rig(result.rig) == ["zero_length_bone"]
    source = rig_mesh(seq.vertices[0], seq.faces, "source", file_rig=result.rig)
    assert validate_rig(source) == [] and source.num_joints == 22
    assert fit(FitProblem.from_sequence(seq, source), FitConfig(solver="fast")).mse < 1e-12


def test_geometric_rig_of_a_low_poly_bird(shared_file):
    """A 497-vertex bird gets joints its vertices can pose (not 64 with a third unweighted), and
    the fit with them still explains the motion (the dataset's 10% criterion)."""
    from skelgen4d.tasks.rigging.source import joint_weights, unweighted_subtrees

    seq = read_gltf(shared_file("real/Parrot.glb"), SampleSpec(frames=24)).sequence
    rig = rig_geometric(seq.vertices[0], seq.faces)
    assert validate_rig(rig) == []
    work_vertices = int(rig.extra["work_vertices"])
    assert rig.num_joints <= max(8, work_vertices // RigConfig().vertices_per_joint) + 8  # forks may add a few
    assert not unweighted_subtrees(rig.parents, joint_weights(rig) > 0).any()
    assert rig.joint_names == [f"joint_{i:02d}" for i in range(rig.num_joints)]
    track = fit(FitProblem.from_sequence(seq, rig), FitConfig(solver="fast"))
    _, scale = seq.normalization()
    displacement = np.linalg.norm(seq.vertices - seq.vertices[:1], axis=-1).max() * scale
    assert track.max_vertex_error <= 0.1 * displacement


def test_rigged_figure_rigs(shared_file):
    result = read_gltf(shared_file("gltf/RiggedFigure.glb"), SampleSpec(frames=12))
    seq = result.sequence
    for method in ("geometric", "motion"):
        rig = rig_mesh(seq.vertices[0], seq.faces, method, sequence=seq)
        assert validate_rig(rig) == [], method


def test_file_rig_with_several_roots(shared_file):
    result = read_gltf(shared_file("gltf/RecursiveSkeletons.glb"), SampleSpec(frames=2))
    problems = validate_rig(result.rig)
    assert "multiple_roots" in problems and "disconnected" in problems
    assert validate_rig(source_rig(result)) == ["too_many_joints"]  # roots joined, 841 joints remain
    joined = join_roots(result.rig)
    assert "multiple_roots" not in validate_rig(joined, max_joints=10_000)
    assert joined.num_joints == result.rig.num_joints + 1


def test_source_without_skin():
    creature = make_creature("fish", seed=0, vertices=500)
    with pytest.raises(InputError, match="has no skin"):
        rig_mesh(creature.rig.rest_vertices, creature.faces, "source", file_rig=None)


def test_rig_mesh_dispatch_errors():
    creature = make_creature("fish", seed=0, vertices=500)
    v, f = creature.rig.rest_vertices, creature.faces
    with pytest.raises(InputError, match="unknown rig method"):
        rig_mesh(v, f, "magic")
    with pytest.raises(InputError, match="needs the training sequence"):
        rig_mesh(v, f, "motion")
    with pytest.raises(ValueError, match="unknown rig method"):
        RigConfig(method="magic")


# ----------------------------------------------------------------------------------------------
# unirig


BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # row vectors: (x, y, z) -> (x, -z, y)


def write_unirig_outputs(
    folder: Path, creature, samples: int = 600, with_skin: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Files in UniRig's format for the zoo creature's own skeleton, in UniRig's normalised frame
    as Blender imports a glTF (Z up); returns the sampled vertex indices and the joints (world)."""
    rig = creature.rig
    v = rig.rest_vertices.astype(np.float64)
    centre, scale = unirig_normalization(v)

    def to_unirig(p):
        return ((p - centre) / scale) @ BLENDER

    joints = rig.rest_joint_positions
    tails = joints + 0.01
    parents = np.array([None if p < 0 else int(p) for p in rig.parents], dtype=object)
    names = np.array(rig.joint_names, dtype=object)
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(
        folder / "predict_skeleton.npz",
        joints=to_unirig(joints),
        tails=to_unirig(tails),
        parents=parents,
        names=names,
        vertices=to_unirig(v),
        no_skin=None,
    )
    sampled = np.sort(np.random.default_rng(0).choice(len(v), samples, replace=False))
    if with_skin:
        skin = dense_weights(rig)[sampled]  # (Ns, J)
        np.savez(
            folder / "predict_skin.npz",
            skin=skin.astype(np.float32),
            vertices=to_unirig(v[sampled]).astype(np.float32),
            joints=to_unirig(joints),
        )
    return sampled, joints


def test_unirig_parse_undoes_normalisation_and_axes(tmp_path):
    creature = make_creature("quadruped", seed=0, vertices=1500)
    sampled, joints = write_unirig_outputs(tmp_path, creature)
    rig = parse_unirig(
        tmp_path / "predict_skeleton.npz", tmp_path / "predict_skin.npz", creature.rig.rest_vertices, creature.faces
    )
    assert validate_rig(rig) == []
    assert rig.method == "unirig" and rig.extra["axes"] == "x,z,-y"
    assert rig.joint_names == creature.rig.joint_names
    np.testing.assert_array_equal(rig.parents, creature.rig.parents)
    np.testing.assert_allclose(rig.rest_joint_positions, joints, atol=1e-6 * bbox_diagonal(joints))
    # Sampled vertices keep their own weights (nearest neighbour is themselves).
    np.testing.assert_allclose(dense_weights(rig)[sampled], dense_weights(creature.rig)[sampled], atol=1e-5)
    # The others take their nearest sample's weights (but for a few float32 near-ties).
    _, nearest = cKDTree(creature.rig.rest_vertices[sampled]).query(creature.rig.rest_vertices)
    same = np.abs(dense_weights(rig) - dense_weights(creature.rig)[sampled][nearest]).max(axis=1) < 1e-5
    assert same.mean() > 0.98


def test_unirig_parse_skeleton_only_uses_bone_heat(tmp_path):
    creature = make_creature("biped", seed=0, vertices=1200)
    write_unirig_outputs(tmp_path, creature, with_skin=False)
    rig = parse_unirig(tmp_path / "predict_skeleton.npz", None, creature.rig.rest_vertices, creature.faces)
    assert validate_rig(rig) == [] and rig.num_joints == creature.num_joints


def test_unirig_missing_install(tmp_path, monkeypatch):
    creature = make_creature("fish", seed=0, vertices=500)
    v, f = creature.rig.rest_vertices, creature.faces
    monkeypatch.delenv("SKELGEN4D_UNIRIG", raising=False)
    with pytest.raises(InputError, match=r"UniRig is not installed.*SKELGEN4D_UNIRIG"):
        rig_mesh(v, f, "unirig")
    monkeypatch.setenv("SKELGEN4D_UNIRIG", str(tmp_path / "nowhere"))
    with pytest.raises(InputError, match="no UniRig checkout"):
        rig_mesh(v, f, "unirig")
    with pytest.raises(InputError, match="not a UniRig checkout"):
        rig_unirig(v, f, RigConfig(unirig_path=str(tmp_path)))
    with pytest.raises(InputError, match="exit code 3"):
        rig_unirig(v, f, RigConfig(unirig_path=str(tmp_path), unirig_commands=("exit 3",)))


def test_unirig_adapter_runs_the_command(tmp_path):
    """A stand-in checkout whose command reads the exported GLB and writes UniRig's files."""
    creature = make_creature("bird", seed=0, vertices=1200)
    checkout = tmp_path / "UniRig"
    truth = tmp_path / "truth"
    write_unirig_outputs(truth, creature)
    checkout.mkdir()
    (checkout / "fake_unirig.py").write_text(
        textwrap.dedent(
            """
            import shutil, sys
            from pathlib import Path
            from skelgen4d.tasks.ingest.gltf import read_gltf
            glb, work, truth = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
            mesh = read_gltf(glb, require_animation=False).sequence.vertices[0]
            assert abs(abs(mesh).max() - 1.0) < 1e-5, "the exported mesh is normalised to [-1, 1]"
            out = work / "results" / "mesh"
            out.mkdir(parents=True)
            for name in ("predict_skeleton.npz", "predict_skin.npz"):
                shutil.copy(truth / name, out / name)
            """
        )
    )
    command = f"{sys.executable} fake_unirig.py {{input}} {{work}} {truth}"
    rig = rig_mesh(
        creature.rig.rest_vertices,
        creature.faces,
        "unirig",
        config=RigConfig(unirig_path=str(checkout), unirig_commands=(command,)),
    )
    assert validate_rig(rig) == []
    np.testing.assert_allclose(rig.rest_joint_positions, creature.rig.rest_joint_positions, atol=1e-5)


def test_static_glb_roundtrip(tmp_path):
    creature = make_creature("snake", seed=0, vertices=600)
    path = write_static_glb(tmp_path / "m.glb", creature.rig.rest_vertices, creature.faces)
    seq = read_gltf(path, require_animation=False).sequence
    np.testing.assert_allclose(seq.vertices[0], creature.rig.rest_vertices)
    np.testing.assert_array_equal(seq.faces, creature.faces)


# ----------------------------------------------------------------------------------------------
# validate_rig


def small_rig(joints: int = 3) -> Rig:
    positions = np.stack([np.zeros(joints), np.arange(joints, dtype=np.float64), np.zeros(joints)], 1)
    parents = np.arange(joints) - 1
    rest = np.array([[0.1, 0.2, 0.0], [0.0, 0.9, 0.1], [-0.1, 1.6, 0.0], [0.0, 1.9, -0.1]])
    idx = np.array([[0, 1], [0, 1], [1, 2 % joints], [1, 2 % joints]])
    w = np.array([[1.0, 0.0], [0.6, 0.4], [0.5, 0.5], [0.2, 0.8]])
    bind = compose_trs(positions, np.broadcast_to(np.eye(3), (joints, 3, 3)))
    return Rig([f"j{i}" for i in range(joints)], parents, bind, rest, idx, w, method="test")


def broken(**changes) -> Rig:
    rig = small_rig()
    for key, value in changes.items():
        setattr(rig, key, value)
    return rig


def test_validate_accepts_a_good_rig():
    assert validate_rig(small_rig()) == []


@pytest.mark.parametrize(
    "rig, expected",
    [
        (broken(parents=np.array([-1, -1, 1])), {"multiple_roots", "disconnected"}),
        (broken(parents=np.array([0, 0, 1])), {"no_root", "cycle", "parent_out_of_order"}),
        (broken(parents=np.array([-1, 2, 1])), {"cycle", "parent_out_of_order"}),
        (broken(parents=np.array([-1, 0, 7])), {"parent_out_of_range"}),
        (
            broken(weights=np.array([[1.0, 0.0], [0.5, 0.2], [0.5, 0.5], [0.2, 0.8]], dtype=np.float32)),
            {"weights_not_normalized"},
        ),
        (
            broken(weights=np.array([[0.0, 0.0], [0.6, 0.4], [0.5, 0.5], [0.2, 0.8]], dtype=np.float32)),
            {"vertex_without_influence", "weights_not_normalized"},
        ),
        (
            broken(weights=np.array([[1.2, -0.2], [0.6, 0.4], [0.5, 0.5], [0.2, 0.8]], dtype=np.float32)),
            {"negative_weight"},
        ),
        (
            broken(weight_indices=np.array([[0, 1], [0, 5], [1, 2], [1, 2]], dtype=np.int32)),
            {"weight_index_out_of_range"},
        ),
    ],
)
def test_validate_names_each_problem(rig, expected):
    assert set(validate_rig(rig)) == expected


def test_validate_nan_zero_length_and_too_many():
    rig = small_rig()
    rig.bind_matrices[1, 0, 3] = np.nan
    assert validate_rig(rig) == ["nan"]
    rig = small_rig()
    rig.bind_matrices[2, :3, 3] = rig.bind_matrices[1, :3, 3]
    assert validate_rig(rig) == ["zero_length_bone"]
    rig = small_rig()
    rig.weights[0, 0] = np.nan
    assert "nan" in validate_rig(rig)
    rig = small_rig(97)
    assert validate_rig(rig) == ["too_many_joints"]
    assert validate_rig(rig, max_joints=100) == []
    rig = small_rig()
    rig.bind_matrices[1, :3, :3] = 0.0
    assert validate_rig(rig) == ["degenerate_bind"]


def test_motion_rigger_adds_clusters_until_the_motion_is_explained():
    """Two clusters leave half of a walking quadruped's motion unexplained; doubling them until the
    blend misses by at most 10% of the largest displacement gives a rig whose fit explains it."""
    _, seq = zoo_sequence("quadruped", frames=24)
    normalized = seq.normalized_vertices()
    displacement = np.linalg.norm(normalized - normalized[:1], axis=-1).max()
    few = rig_motion(seq, RigConfig(method="motion", motion_clusters=2, motion_relative_error=1.0))
    grown = rig_motion(seq, RigConfig(method="motion", motion_clusters=2))
    assert few.num_joints == 2 and float(few.extra["relative_error"]) > 0.3
    assert grown.num_joints > 2 and int(grown.extra["cluster_rounds"]) > 1
    assert float(grown.extra["relative_error"]) <= 0.1 and validate_rig(grown) == []
    errors = [fit(FitProblem.from_sequence(seq, r), FitConfig()).max_vertex_error / displacement for r in (few, grown)]
    assert errors[1] < 0.15 < errors[0]
