"""Stage-1 fitting: exact recovery on synthetic rigs, the moment algebra against a dense twin,
gradients, and clear errors for degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skelgen4d.data_schemas.errors import InputError
from skelgen4d.data_schemas.rig import Rig
from skelgen4d.data_schemas.sequence import MeshSequence
from skelgen4d.models import fitting
from skelgen4d.models import fitting_kernels as kernels
from skelgen4d.models.kinematics import forward_kinematics, pose_to_local, skin
from skelgen4d.tasks.export.gltf_writer import write_skinned_glb
from skelgen4d.tasks.zoo import make_creature


def synthetic(frames: int = 6, joints: int = 5, per_bone: int = 40, amplitude: float = 0.4, seed: int = 0):
    """A branching chain with vertices scattered around each bone, smooth 2-bone weights, and
    random local poses; returns (sequence, rig, true poses)."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1] + [max(0, j - 1 - (j % 2)) for j in range(1, joints)])
    offsets = np.zeros((joints, 3))
    offsets[1:] = rng.normal(size=(joints - 1, 3)) * 0.3 + [0, 0.5, 0]
    bind_pose = np.concatenate([np.zeros((joints, 3)), offsets], axis=1)
    bind = fitting.poses_to_world(bind_pose[None], parents)[0]
    heads = bind[:, :3, 3]
    tails = heads + np.concatenate([offsets[1:], [[0, 0.4, 0]]])[np.arange(joints)]
    u = rng.uniform(size=(joints, per_bone, 1))
    rest = (heads[:, None] + u * (tails - heads)[:, None] + rng.normal(size=(joints, per_bone, 3)) * 0.05).reshape(
        -1, 3
    )
    own = np.repeat(np.arange(joints), per_bone)
    other = np.where(parents[own] >= 0, parents[own], own)
    w_own = 0.5 + 0.5 * u.reshape(-1)
    idx = np.stack([own, other], 1)
    w = np.stack([w_own, 1 - w_own], 1)
    w[idx[:, 0] == idx[:, 1]] = [1.0, 0.0]
    rig = Rig([f"j{j}" for j in range(joints)], parents, bind, rest, idx, w)
    poses = np.repeat(bind_pose[None], frames, axis=0)
    poses[..., :3] += rng.normal(size=(frames, joints, 3)) * amplitude
    poses[..., 3:] += rng.normal(size=(frames, joints, 3)) * 0.05
    world = fitting.poses_to_world(poses, parents)
    problem_like = fitting.FitProblem(np.zeros((frames, len(rest), 3)), rest, parents, bind, idx, w)
    targets = fitting.skin_problem(problem_like, world @ np.linalg.inv(bind))
    return MeshSequence(targets, np.zeros((0, 3)), np.arange(frames) / 30), rig, poses


def random_bone_transforms(frames: int, joints: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotations near the identity (T, J, 3, 3) and small translations (T, J, 3)."""
    rng = np.random.default_rng(seed)
    rot = fitting.nearest_rotation(np.eye(3) + 0.3 * rng.normal(size=(frames, joints, 3, 3)))
    return rot, rng.normal(size=(frames, joints, 3)) * 0.1


def dense_weights(problem) -> np.ndarray:
    """(N, J) weights from the top-k columns."""
    weight = np.zeros((problem.rest.shape[0], problem.joints))
    np.add.at(weight, (np.arange(problem.rest.shape[0])[:, None], problem.weight_indices), problem.weights)
    return weight


@pytest.mark.parametrize("sweeps", [500, 2])
def test_fast_recovers_exact_lbs(sweeps):
    """With the default sweep budget the sweeps alone converge; with 2, LM finishes every frame."""
    sequence, rig, _ = synthetic()
    track = fitting.fit(
        fitting.FitProblem.from_sequence(sequence, rig), fitting.FitConfig(solver="fast", sweeps=sweeps)
    )
    # The moment energy cancels near 1e-16 of sum |x|^2, which bounds how far either can see.
    assert track.mse < 1e-14 and track.max_vertex_error < 1e-6
    assert track.poses.shape == (6, 5, 6) and track.global_positions.shape == (6, 5, 3)
    assert (track.extra["lm_frames"] == 6) if sweeps == 2 else (track.extra["lm_steps"] == 0)


def test_fast_poses_reproduce_the_skin_through_torch_fk():
    """The returned local poses, pushed through the torch FK + LBS, give back the targets."""
    sequence, rig, _ = synthetic(amplitude=1.0)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    track = fitting.fit(problem, fitting.FitConfig(solver="fast"))
    world = forward_kinematics(pose_to_local(torch.tensor(track.poses, dtype=torch.float64)), problem.parents)
    verts = skin(
        torch.tensor(problem.rest),
        world @ torch.tensor(np.linalg.inv(problem.bind)),
        torch.tensor(problem.weight_indices),
        torch.tensor(problem.weights),
    )
    assert np.abs(verts.numpy() - problem.targets).max() < 1e-5  # poses are stored as float32


@pytest.mark.parametrize("solver, bound", [("adam-paper", 1e-4), ("lstsq", 1e-2), ("anneal", 1e-2)])
def test_other_solvers_reach_their_expected_error(solver, bound):
    sequence, rig, _ = synthetic(frames=3, amplitude=0.15)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    start = fitting.frame_errors(
        problem,
        fitting.poses_to_world(
            np.repeat(fitting.world_to_poses(problem.bind[None], problem.parents), 3, 0), problem.parents
        ),
    )[0].mean()
    config = fitting.FitConfig(solver=solver, adam_steps=150, anneal_proposals=600)
    track = fitting.fit(problem, config)
    assert track.mse < bound and track.mse < start / 5, (track.mse, start)


def test_moment_normal_equations_match_a_dense_jacobian():
    """The moment-based A and g equal J^T J and J^T e from an explicit per-vertex Jacobian."""
    sequence, rig, _ = synthetic(frames=2, joints=4, per_bone=10)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    rot, trans = random_bone_transforms(2, 4, seed=3)
    moments = fitting.BoneMoments(problem)
    a, g, energy = fitting.normal_equations(moments, rot, trans)
    n = problem.rest.shape[0]
    for t in range(2):
        jac = np.zeros((n, 3, 4, 6))
        pred = np.zeros((n, 3))
        for k in range(2):
            bone = problem.weight_indices[:, k]
            wk = problem.weights[:, k]
            p = np.einsum("nij,nj->ni", rot[t, bone], problem.rest) + trans[t, bone]
            pred += wk[:, None] * p
            skew = fitting._skew_np(p)
            np.add.at(
                jac,
                (np.arange(n), slice(None), bone),
                np.concatenate([-skew, np.broadcast_to(np.eye(3), (n, 3, 3))], -1) * wk[:, None, None],
            )
        jac = jac.reshape(3 * n, 24)
        e = (pred - problem.targets[t]).reshape(-1)
        np.testing.assert_allclose(a[t], jac.T @ jac, atol=1e-10)
        np.testing.assert_allclose(g[t], jac.T @ e, atol=1e-10)
        assert energy[t] == pytest.approx(e @ e, rel=1e-9, abs=1e-12)


def test_compiled_moments_match_dense_sums():
    sequence, rig, _ = synthetic(frames=3, joints=4, per_bone=10)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    moments = fitting.BoneMoments(problem)
    w, r, x = dense_weights(problem), problem.rest, problem.targets
    for p, (a, b) in enumerate(zip(moments.pair_a, moments.pair_b)):
        ww = w[:, a] * w[:, b]
        assert moments.m0[p] == pytest.approx(ww.sum()) and ww.sum() > 0
        np.testing.assert_allclose(moments.m1[p], ww @ r, atol=1e-12)
        np.testing.assert_allclose(moments.m2[p], np.einsum("n,ni,nj->ij", ww, r, r), atol=1e-12)
    assert len(moments.pair_a) == np.count_nonzero(w.T @ w > 0)  # every overlapping pair, once
    np.testing.assert_allclose(moments.c, np.einsum("na,tni,nj->taij", w, x, r), atol=1e-12)
    np.testing.assert_allclose(moments.c1, np.einsum("na,tni->tai", w, x), atol=1e-12)
    np.testing.assert_allclose(moments.own2, np.einsum("na,ni,nj->aij", w, r, r), atol=1e-12)
    rot, trans = random_bone_transforms(3, 4, seed=2)
    pred = np.einsum("na,taij,nj->tni", w, rot, r) + np.einsum("na,tai->tni", w, trans)
    for t in range(3):
        energy = kernels.frame_energy(
            moments.pair_start,
            moments.pair_b,
            moments.m0,
            moments.m1,
            moments.m2,
            moments.c,
            moments.c1,
            moments.target_sq,
            rot,
            trans,
            t,
        )
        assert energy == pytest.approx(np.sum((pred[t] - x[t]) ** 2), rel=1e-9)
    skin = np.zeros((3, 4, 4, 4))
    skin[..., :3, :3], skin[..., :3, 3], skin[..., 3, 3] = rot, trans, 1
    mse, worst = fitting.frame_errors(problem, skin @ problem.bind)
    dist = np.linalg.norm(pred - x, axis=-1)
    np.testing.assert_allclose(mse, (dist**2).mean(axis=1), rtol=1e-9)
    np.testing.assert_allclose(worst, dist.max(axis=1), rtol=1e-9)


@pytest.mark.parametrize("spread", [0.05, 1.0, 3.0])
def test_rotation_step_finds_the_kabsch_rotation(spread):
    """Newton steps from a start near (0.05 rad) or far from (1, 3 rad) the optimum give the SVD
    Kabsch rotation; rank-deficient covariances still give a rotation at the optimum."""
    rng = np.random.default_rng(int(spread * 10))
    out = np.empty((3, 3))
    for trial in range(50):
        cross = rng.normal(size=(3, 3))
        if trial % 10 == 0:  # collinear (rank 1) and planar (rank 2) bones
            cross = (
                np.outer(rng.normal(size=3), rng.normal(size=3))
                if trial % 20 == 0
                else cross @ np.diag([1.0, 1.0, 0.0])
            )
        u, _, vt = np.linalg.svd(cross)
        best = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
        start = fitting.axis_angle_to_matrix_np(rng.normal(size=3) * spread / np.sqrt(3)) @ best
        kernels._rotation_step(np.ascontiguousarray(cross), start, out)
        np.testing.assert_allclose(out @ out.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(out) == pytest.approx(1.0)
        assert np.trace(out.T @ cross) == pytest.approx(np.trace(best.T @ cross), rel=1e-10, abs=1e-12)
        if trial % 10:
            np.testing.assert_allclose(out, best, atol=1e-7)


def reference_sweep(problem, rot, trans):
    """One Gauss-Seidel sweep straight from the vertices: bone a minimises
    sum_i |w_ia S_a r_i - q_i|^2 with q_i = x_i - sum_{b != a} w_ib S_b r_i, i.e. textbook weighted
    Kabsch with weights w_ia^2 from r_i onto q_i / w_ia."""
    w, r = dense_weights(problem), problem.rest
    for t in range(problem.frames):
        for a in range(problem.joints):
            q = problem.targets[t] - sum(
                w[:, [b]] * (r @ rot[t, b].T + trans[t, b]) for b in range(problem.joints) if b != a
            )
            used = w[:, a] > 0
            if not used.any():
                continue
            omega, source, target = w[used, a] ** 2, r[used], q[used] / w[used, a][:, None]
            source_bar, target_bar = omega @ source / omega.sum(), omega @ target / omega.sum()
            u, _, vt = np.linalg.svd(np.einsum("n,ni,nj->ij", omega, target - target_bar, source - source_bar))
            rot[t, a] = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
            trans[t, a] = target_bar - rot[t, a] @ source_bar


def test_kabsch_sweeps_match_the_per_vertex_twin():
    sequence, rig, _ = synthetic(frames=3, joints=5, per_bone=20, amplitude=0.3)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    moments = fitting.BoneMoments(problem)
    rot, trans = np.broadcast_to(np.eye(3), (3, 5, 3, 3)).copy(), np.zeros((3, 5, 3))
    twin_rot, twin_trans = rot.copy(), trans.copy()
    for _ in range(2):
        kernels.kabsch_sweeps(
            moments.pair_start,
            moments.pair_b,
            moments.m0,
            moments.m1,
            moments.m2,
            moments.c,
            moments.c1,
            moments.target_sq,
            rot,
            trans,
            1,
            0.0,
            0.0,
            False,
            1.0,
        )
        reference_sweep(problem, twin_rot, twin_trans)
        np.testing.assert_allclose(rot, twin_rot, atol=1e-9)
        np.testing.assert_allclose(trans, twin_trans, atol=1e-9)


def test_over_relaxed_sweeps_reach_the_exact_pose_in_fewer_sweeps():
    """Successive over-relaxation of the Kabsch sweeps (the default) reaches the same exact fit as
    plain Gauss-Seidel sweeps on a rig whose bones share vertices, in well under the sweeps."""
    sequence, rig, _ = synthetic(frames=8, joints=9, per_bone=30, amplitude=0.3, seed=1)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    tracks = {
        w: fitting.fit(problem, fitting.FitConfig(sweep_relaxation=w, sweeps=3000, sweep_min_gain=0.0))
        for w in (1.0, fitting.FitConfig().sweep_relaxation)
    }
    plain, relaxed = tracks.values()
    assert fitting.FitConfig().sweep_relaxation > 1
    for track in (plain, relaxed):
        assert track.extra["lm_frames"] == 0  # the sweeps alone converged
        assert track.mse < 1e-14
    assert relaxed.extra["sweeps"] < 0.6 * plain.extra["sweeps"]


def test_sweeps_start_each_frame_at_constant_velocity():
    """Bones that keep turning and moving at a constant rate (S_t = G^t) are where the sweeps start
    a frame from its two predecessors: once the first two frames are solved, the rest need next
    to no sweeps."""
    _, rig, _ = synthetic(frames=2, joints=5, per_bone=30)
    rng = np.random.default_rng(4)
    step = np.tile(np.eye(4), (5, 1, 1))
    step[:, :3, :3] = fitting.axis_angle_to_matrix_np(rng.normal(size=(5, 3)) * 0.1)
    step[:, :3, 3] = rng.normal(size=(5, 3)) * 0.02
    skin_mats = np.stack([np.linalg.matrix_power(step, t) for t in range(8)])  # (T, J, 4, 4)
    empty = fitting.FitProblem(
        np.zeros((8,) + rig.rest_vertices.shape),
        rig.rest_vertices,
        rig.parents,
        rig.bind_matrices,
        rig.weight_indices,
        rig.weights,
    )
    problem = fitting.FitProblem(
        fitting.skin_problem(empty, skin_mats),
        empty.rest,
        empty.parents,
        empty.bind,
        empty.weight_indices,
        empty.weights,
    )
    moments = fitting.BoneMoments(problem)
    rot, trans = np.broadcast_to(np.eye(3), (8, 5, 3, 3)).copy(), np.zeros((8, 5, 3))
    sweeps, energy = kernels.kabsch_sweeps(
        moments.pair_start,
        moments.pair_b,
        moments.m0,
        moments.m1,
        moments.m2,
        moments.c,
        moments.c1,
        moments.target_sq,
        rot,
        trans,
        1000,
        1e-14 * len(empty.rest),
        0.0,
        True,
        1.0,
    )
    assert (energy < 1e-13 * len(empty.rest)).all()
    assert sweeps[1] > 5 and sweeps[2:].max() <= 2, sweeps


def test_light_bones_follow_rigidly_instead_of_spinning():
    """A bone that weights fewer than three vertices is left free by the data: it follows its parent
    rigidly, and such a root its heaviest child (so the root still carries the motion)."""
    _, rig, poses = synthetic(frames=8, joints=5)  # parents -1, 0, 1, 1, 3
    idx, w = rig.weight_indices.copy(), rig.weights.copy()
    idx[idx == 0] = 1  # the root's and joint 2's weight goes to joint 1 ...
    idx[idx == 2] = 1
    idx[0], w[0] = [0, 1], [0.1, 0.9]  # ... but for one vertex each
    idx[1], w[1] = [2, 1], [0.2, 0.8]
    light = Rig(rig.joint_names, rig.parents, rig.bind_matrices, rig.rest_vertices, idx, w)
    world = fitting.poses_to_world(poses, rig.parents)
    shell = fitting.FitProblem(np.zeros((8, len(idx), 3)), rig.rest_vertices, rig.parents, rig.bind_matrices, idx, w)
    targets = fitting.skin_problem(shell, world @ np.linalg.inv(rig.bind_matrices))
    problem = fitting.FitProblem.from_sequence(MeshSequence(targets, np.zeros((0, 3)), np.arange(8) / 30), light)
    track = fitting.fit(problem, fitting.FitConfig())
    fitted = fitting.poses_to_world(track.poses.astype(np.float64), rig.parents)
    skin = fitted @ np.linalg.inv(problem.bind)  # (T, J, 4, 4) each bone's skinning transform (unit cube)
    np.testing.assert_allclose(skin[:, 0], skin[:, 1], atol=1e-5)  # the light root follows joint 1
    np.testing.assert_allclose(skin[:, 2], skin[:, 1], atol=1e-5)  # light joint 2 follows its parent
    # Only the two vertices with a share on a light bone miss (by that share of its true motion).
    error = np.linalg.norm(fitting.skin_problem(problem, skin) - problem.targets, axis=-1)  # (T, N)
    assert error[:, 2:].max() < 1e-4 and error[:, :2].max() < 0.2 * np.abs(problem.targets).max()


def test_fast_does_not_depend_on_the_thread_count():
    sequence, rig, _ = synthetic(frames=40, amplitude=0.5)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = fitting.fit(problem, fitting.FitConfig(solver="fast"))
        torch.set_num_threads(2)
        two = fitting.fit(problem, fitting.FitConfig(solver="fast"))
    finally:
        torch.set_num_threads(previous)
    np.testing.assert_array_equal(one.poses, two.poses)
    np.testing.assert_array_equal(one.frame_mse, two.frame_mse)


def test_temporal_terms_match_a_dense_twin():
    """The smoothness Hessian, gradient and energy from moments equal the per-vertex sums."""
    sequence, rig, _ = synthetic(frames=3, joints=4, per_bone=10)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    rot, trans = random_bone_transforms(3, 4, seed=5)
    moments = fitting.BoneMoments(problem)
    hess, grad, energy = fitting.temporal_terms(moments, rot, trans, np.array([1]))
    weight = dense_weights(problem)
    p = np.einsum("jik,nk->jni", rot[1], problem.rest) + trans[1][:, None]  # (J, N, 3)
    e_total, g_total, h_total = 0.0, np.zeros((4, 6)), np.zeros((4, 6, 6))
    for neighbour in (0, 2):
        q = np.einsum("jik,nk->jni", rot[neighbour], problem.rest) + trans[neighbour][:, None]
        d = p - q
        e_total += np.einsum("nj,jni,jni->", weight, d, d)
        g_total += np.concatenate(
            [np.einsum("nj,jni->ji", weight, np.cross(p, d)), np.einsum("nj,jni->ji", weight, d)], -1
        )
        jac = np.concatenate([-fitting._skew_np(p), np.broadcast_to(np.eye(3), p.shape + (3,))], -1)  # (J, N, 3, 6)
        h_total += np.einsum("nj,jnki,jnkl->jil", weight, jac, jac)
    np.testing.assert_allclose(hess[0], h_total, atol=1e-10)
    np.testing.assert_allclose(grad[0], g_total, atol=1e-10)
    assert energy[0] == pytest.approx(e_total, rel=1e-9)


def test_temporal_weight_trades_error_for_smoothness():
    sequence, rig, _ = synthetic(frames=12, amplitude=0.3, seed=2)
    noisy = MeshSequence(
        sequence.vertices + np.random.default_rng(1).normal(size=sequence.vertices.shape) * 0.02,
        sequence.faces,
        sequence.times,
    )
    problem = fitting.FitProblem.from_sequence(noisy, rig)
    plain = fitting.fit(problem, fitting.FitConfig(solver="fast"))
    weight = 0.1
    smooth = fitting.fit(problem, fitting.FitConfig(solver="fast", temporal_weight=weight))
    assert plain.extra["temporal_weight"] == 0.0 and smooth.extra["temporal_weight"] == weight
    # Smoother bone motion at a higher reconstruction error: the trade the weight asks for, and
    # the weighted objective is lower than at the unsmoothed solution (the solver optimises it).
    assert smooth.extra["temporal_energy_per_vertex"] < 0.8 * plain.extra["temporal_energy_per_vertex"]
    assert smooth.mse > plain.mse
    objective = lambda t: t.mse + weight * t.extra["temporal_energy_per_vertex"]  # noqa: E731
    assert objective(smooth) < 0.8 * objective(plain)


def test_linear_blend_skinning_matches_a_per_vertex_twin():
    """The sparse-product LBS against the textbook sum over each vertex's influences, with a
    repeated joint index, zero weights, per-frame positions (morph targets) and float32."""
    from skelgen4d.models.transforms import linear_blend_skinning

    rng = np.random.default_rng(3)
    frames, n, joints = 3, 50, 6
    mats = rng.normal(size=(frames, joints, 4, 4))
    idx = rng.integers(0, joints, (n, 4))
    idx[0] = [2, 2, 5, 0]
    w = rng.random((n, 4))
    w[:, 3] = 0
    positions = rng.normal(size=(frames, n, 3))
    twin = np.zeros((frames, n, 3))
    for t in range(frames):
        for v in range(n):
            for k in range(4):
                twin[t, v] += w[v, k] * (mats[t, idx[v, k], :3, :3] @ positions[t, v] + mats[t, idx[v, k], :3, 3])
    assert np.allclose(linear_blend_skinning(positions, mats, idx, w, dtype=np.float64), twin, atol=1e-12)
    assert np.allclose(linear_blend_skinning(positions[0], mats[:1], idx, w, dtype=np.float64), twin[:1], atol=1e-12)
    single = linear_blend_skinning(positions, mats, idx, w)
    assert single.dtype == np.float32 and np.allclose(single, twin, atol=1e-4)
    padded = np.where(w == 0, -1, idx)  # zero-weight slots may hold any index
    assert np.allclose(linear_blend_skinning(positions, mats, padded, w, dtype=np.float64), twin, atol=1e-12)


def test_fk_and_skinning_gradcheck():
    sequence, rig, poses = synthetic(frames=1, joints=3, per_bone=4)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    rest = torch.tensor(problem.rest)
    bind_inv = torch.tensor(np.linalg.inv(problem.bind))
    idx, w = torch.tensor(problem.weight_indices), torch.tensor(problem.weights)

    def vertices(pose):
        return skin(rest, forward_kinematics(pose_to_local(pose), problem.parents) @ bind_inv, idx, w)

    assert torch.autograd.gradcheck(vertices, (torch.tensor(poses[0]).requires_grad_(),))


def test_bad_inputs_give_clear_errors():
    sequence, rig, _ = synthetic(frames=2)
    bad = MeshSequence(sequence.vertices.copy(), sequence.faces, sequence.times)
    bad.vertices[1, 3, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        fitting.FitProblem.from_sequence(bad, rig, "seq.npz")
    degenerate = Rig(
        rig.joint_names,
        rig.parents,
        np.zeros_like(rig.bind_matrices),
        rig.rest_vertices,
        rig.weight_indices,
        rig.weights,
    )
    with pytest.raises(InputError, match="degenerate"):
        fitting.FitProblem.from_sequence(sequence, degenerate, "seq.npz")
    short = Rig(
        rig.joint_names, rig.parents, rig.bind_matrices, rig.rest_vertices[:5], rig.weight_indices[:5], rig.weights[:5]
    )
    with pytest.raises(InputError, match="rig has 5 vertices"):
        fitting.FitProblem.from_sequence(sequence, short, "seq.npz")
    with pytest.raises(ValueError, match="unknown solver"):
        fitting.fit(fitting.FitProblem.from_sequence(sequence, rig), fitting.FitConfig(solver="magic"))


def test_fox_source_rig_reaches_1e_10(shared_file):
    from skelgen4d.tasks.ingest.base import SampleSpec
    from skelgen4d.tasks.ingest.gltf import read_gltf

    for clip in ("Survey", "Walk", "Run"):
        result = read_gltf(shared_file("gltf/Fox.glb"), SampleSpec(clip=clip, frames=None))
        track = fitting.fit(fitting.FitProblem.from_sequence(result.sequence, result.rig))
        assert track.mse <= 1e-10, (clip, track.mse)


def test_bench_fit_rows_for_every_solver_and_input(tmp_path):
    """The bench's rows (figures are printed, never asserted): every solver on every input, with
    speed-ups against adam-paper, and Dem Bones' row when its optional package is installed."""
    from skelgen4d.tasks.bench import bench_fit

    source = tmp_path / "dog.glb"
    creature = make_creature("quadruped", seed=1, vertices=400, joints=12)
    write_skinned_glb(source, creature.rig, creature.faces, creature.motions["walk"])
    result = bench_fit([str(source)], ["fast", "lstsq"], max_frames=3)
    rows = {row["solver"]: row for row in result["results"]}
    assert {"fast", "lstsq"} <= set(rows) and all(row["frames"] == 3 for row in rows.values())
    assert rows["fast"]["mse"] < 1e-10 and rows["fast"]["speedup_vs_adam_paper"] is None  # float32 file data
    try:
        import py_dem_bones  # noqa: F401
    except ImportError:
        return
    dem = next(row for name, row in rows.items() if name.startswith("dem-bones("))
    assert dem["mse"] <= 1e-10 and rows["fast(to 1e-10)"]["mse"] <= 1e-10


def test_rotation_step_leaves_saddles_and_keeps_silent_bones():
    """From the identity, diag(3, -2, -1) is a saddle of tr(R^T C) (zero gradient): the optimum
    (tr 6) is still found. A bone whose covariance vanishes keeps its rotation."""
    out = np.empty((3, 3))
    for diagonal in ([3.0, -2.0, -1.0], [-3.0, -2.0, 1.0]):
        kernels._rotation_step(np.diag(diagonal), np.eye(3), out)
        assert np.trace(out.T @ np.diag(diagonal)) == pytest.approx(6.0)
    turned = fitting.axis_angle_to_matrix_np(np.array([0.0, 0.0, np.pi / 2]))
    kernels._rotation_step(np.zeros((3, 3)), turned, out)
    np.testing.assert_array_equal(out, turned)


def test_fast_fits_a_half_turn_and_stops_at_zero_error():
    """A rigid box turned by exactly 180 degrees (a saddle for a start at the rest pose), then
    a fit asked for zero error: sweeps stop when they stop gaining, well inside their budget."""
    grid = np.stack(np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], indexing="ij"), -1).reshape(-1, 3)
    rest = grid * [1.0, 0.5, 0.25]  # axis-aligned and symmetric: the covariance is diagonal
    half_turn = fitting.axis_angle_to_matrix_np(np.array([np.pi, 0.0, 0.0]))
    targets = np.stack(
        [rest, rest @ half_turn.T, rest @ fitting.axis_angle_to_matrix_np(np.array([0.0, np.pi, 0.0])).T]
    )
    rig = Rig(
        ["root"],
        np.array([-1]),
        np.eye(4)[None],
        rest,
        np.zeros((len(rest), 1), dtype=np.int64),
        np.ones((len(rest), 1)),
    )
    problem = fitting.FitProblem.from_sequence(MeshSequence(targets, np.zeros((0, 3)), np.arange(3) / 30), rig)
    track = fitting.fit(problem, fitting.FitConfig(tolerance=0.0))
    assert track.mse < 1e-20 and track.extra["sweeps"] < 20 and track.extra["lm_frames"] == 0


def test_frame_chunks_nest_and_report_nan():
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        inner = lambda chunk: (np.arange(40)[chunk],)  # noqa: E731
        outer = fitting.over_frame_chunks(
            lambda chunk: (fitting.over_frame_chunks(inner, 40)[0][chunk],), 40
        )  # a nested call runs serially
        np.testing.assert_array_equal(outer[0], np.arange(40))
    finally:
        torch.set_num_threads(previous)
    sequence, rig, _ = synthetic(frames=2)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    problem.targets[1, 3] = np.nan
    mse, worst = fitting.frame_errors(problem, np.repeat(problem.bind[None], 2, axis=0))
    assert np.isfinite(mse[0]) and np.isfinite(worst[0]) and np.isnan(mse[1]) and np.isnan(worst[1])


def test_fit_cli_prints_the_issue_fields(tmp_path):
    """`skelgen4d fit --json` prints the documented fields; fast says it ran on the CPU even
    when CUDA is asked for, and the PoseTrack it writes loads back."""
    import json

    from click.testing import CliRunner

    from skelgen4d.data_schemas.pose import PoseTrack
    from skelgen4d.flows.cli import main

    source = tmp_path / "dog.glb"
    creature = make_creature("quadruped", seed=1, vertices=400, joints=12)
    write_skinned_glb(source, creature.rig, creature.faces, creature.motions["walk"])
    result = CliRunner().invoke(
        main,
        ["fit", str(source), "--device", "cuda", "--frames", "all", "--out", str(tmp_path / "track.npz"), "--json"],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert {
        "solver",
        "rig",
        "frames",
        "joints",
        "vertices",
        "mse",
        "max_vertex_error",
        "seconds",
        "frames_per_second",
    } <= set(summary)
    assert summary["device"] == "cpu" and summary["solver"] == "fast" and summary["mse"] < 1e-10
    assert PoseTrack.load(tmp_path / "track.npz").frames == summary["frames"]


def test_rotation_step_keeps_the_spin_of_a_collinear_bone():
    """Collinear vertices leave the spin about their line free: from a far start (the SVD path)
    the step maps the line as the data asks and is the optimal rotation nearest the start."""
    rng = np.random.default_rng(8)
    out = np.empty((3, 3))
    for _ in range(20):
        u1, v1 = (x / np.linalg.norm(x) for x in rng.normal(size=(2, 3)))
        cross = 2.0 * np.outer(u1, v1)
        start = fitting.axis_angle_to_matrix_np(rng.normal(size=3) * 1.5)
        kernels._rotation_step(cross, start, out)
        np.testing.assert_allclose(out @ v1, u1, atol=1e-9)
        closeness = np.trace(out @ start.T)
        for angle in np.linspace(-np.pi, np.pi, 13):
            other = fitting.axis_angle_to_matrix_np(u1 * angle) @ out  # also optimal: spun about the line
            assert closeness >= np.trace(other @ start.T) - 1e-9


def test_block_system_solves_the_dense_system():
    """The sparse LM solve equals a dense solve of the same damped system; a bone that moves no
    vertex gets no row and a zero step."""
    sequence, rig, _ = synthetic(frames=3, joints=6, per_bone=12)
    weights = rig.weights.copy()
    weights[rig.weight_indices == 5] = 0.0  # joint 5 moves nothing
    weights /= weights.sum(axis=1, keepdims=True)
    rig = Rig(rig.joint_names, rig.parents, rig.bind_matrices, rig.rest_vertices, rig.weight_indices, weights)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    moments = fitting.BoneMoments(problem)
    rot, trans = random_bone_transforms(3, 6, seed=4)
    blocks, g, _ = fitting.normal_blocks(moments, rot, trans)
    system = fitting.BlockSystem(moments)
    assert list(system.bones) == [0, 1, 2, 3, 4]
    six = np.arange(6)
    blocks[:, system.self_pair[:, None], six, six] += 1e-3
    step = system.solve(blocks, g)
    a = np.zeros((3, 6, 6, 6, 6))
    a[:, moments.pair_a, moments.pair_b] = blocks
    a = a.transpose(0, 1, 3, 2, 4).reshape(3, 36, 36)[:, :30, :30]
    dense = np.linalg.solve(a, g.reshape(3, 36)[:, :30, None])[..., 0].reshape(3, 5, 6)
    np.testing.assert_allclose(step[:, :5], dense, rtol=1e-8, atol=1e-12)
    assert np.all(step[:, 5] == 0)


def test_fit_budget_is_capped_and_reported():
    """Too small a budget ends frames at the cap, says so in ``extra``, and still lowers the error;
    the work is bounded by sweeps + LM steps whatever the mesh."""
    sequence, rig, _ = synthetic(frames=6, joints=7, per_bone=4, amplitude=0.8)
    problem = fitting.FitProblem.from_sequence(sequence, rig)
    capped = fitting.fit(problem, fitting.FitConfig(sweeps=1, max_lm_steps=1))
    assert capped.extra["capped"] == 1.0 and capped.extra["capped_frames"] >= 1
    assert capped.iterations <= 2
    full = fitting.fit(problem, fitting.FitConfig())
    assert full.extra["capped"] == 0.0 and full.mse < 1e-12 < capped.mse


def test_flamingo_and_parrot_geometric_fits_are_bounded(shared_file):
    """Morph-animated birds of a few hundred vertices on 64 geometric joints: with a budget that
    leaves most frames to LM (the pathological case of a 338-vertex Flamingo: LM on 22 of 24
    frames, 7-38 s), the sparse LM ends at its cap with the error of the full budget."""
    from skelgen4d.tasks.ingest.base import SampleSpec
    from skelgen4d.tasks.ingest.gltf import read_gltf
    from skelgen4d.tasks.rigging import RigConfig, rig_mesh

    dense = RigConfig(vertices_per_joint=1)  # the 64-joint rig of the pathological case (the default gives ~40)
    for name in ("real/Flamingo.glb", "real/Parrot.glb"):
        sequence = read_gltf(shared_file(name), SampleSpec(frames=24)).sequence
        rig = rig_mesh(sequence.vertices[0], sequence.faces, "geometric", config=dense)
        problem = fitting.FitProblem.from_sequence(sequence, rig)
        full = fitting.fit(problem, fitting.FitConfig())
        # A gain threshold of 1e-5 keeps the sweeps going to their cap, so LM gets most frames.
        short = fitting.fit(problem, fitting.FitConfig(sweeps=20, sweep_min_gain=1e-5))
        assert short.extra["lm_frames"] >= 12, name
        assert short.iterations <= 20 + fitting.FitConfig().max_lm_steps
        assert short.mse <= 1.01 * full.mse, name
