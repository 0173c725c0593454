"""The ``fast`` stage-1 solver: compiled Kabsch sweeps, then Levenberg-Marquardt on per-bone rigid
transforms, both from weighted moments of the rest vertices (see :mod:`.fitting` for the overview).
"""

from __future__ import annotations

import functools
import time
from typing import TYPE_CHECKING

import numpy as np

from ..data_schemas.pose import PoseTrack
from . import fitting_kernels as kernels
from .fitting_problem import FitConfig, FitProblem, _track, over_frame_chunks
from .transforms import axis_angle_to_matrix as axis_angle_to_matrix_np
from .transforms import nearest_rotation

if TYPE_CHECKING:
    import scipy.sparse

# scipy's sparse modules (a few tenths of a second of start-up) are imported where the sparse LM
# needs them: a fit whose frames all converge in the sweeps never loads them.

MIN_BONE_VERTICES = 3  # a bone that weights fewer vertices is not fitted: it follows rigidly

# ----------------------------------------------------------------------------------------------
# fast: Kabsch sweeps (compiled) + Levenberg-Marquardt on per-bone rigid transforms, from moments
#
# With weights W (N x J) and bone transforms S_a = (R_a, t_a), every quantity both steps need is a
# polynomial in (R, t) whose coefficients are weighted moments of the rest vertices, either per
# bone pair (frame-independent: M0 = sum w_a w_b, M1 = sum w_a w_b r, M2 = sum w_a w_b r r^T) or
# per bone and frame (C = sum w_a x r^T, c = sum w_a x with targets x). After one O(T N K) pass
# over the data, a Kabsch sweep or an LM step costs O(T P) for P overlapping bone pairs,
# independent of the vertex count.


def _vee(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) antisymmetric -> (..., 3) with ``[vee(m)]x = m``."""
    return np.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], axis=-1)


def _skew_np(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


class BoneMoments:
    """Weighted moments of a fitting problem (see the section comment).

    Attributes
    ----------
    pair_a, pair_b : (P,) bone indices of every ordered pair sharing a vertex (a == b included)
    m0 : (P,), m1 : (P, 3), m2 : (P, 3, 3)
    c : (T, J, 3, 3) = sum_i w_ia x_i r_i^T ; c1 : (T, J, 3) = sum_i w_ia x_i
    target_sq : (T,) = sum_i |x_i|^2
    own0 : (J,), own1 : (J, 3), own2 : (J, 3, 3) = sum_i w_ia [1, r_i, r_i r_i^T]
    """

    def __init__(self, problem: FitProblem):
        self.joints = j = problem.joints
        indices, weights, rest = problem.weight_indices, problem.weights, problem.rest
        self.pair_start, self.pair_b, self.m0, self.m1, self.m2, self.own0, self.own1, self.own2 = kernels.rest_moments(
            indices, weights, rest, j
        )
        self.pair_a = np.repeat(np.arange(j), np.diff(self.pair_start))
        self.c, self.c1, self.target_sq = over_frame_chunks(
            lambda chunk: kernels.target_moments(indices, weights, rest, problem.targets[chunk], j), problem.frames
        )

    @functools.cached_property
    def to_first(self) -> scipy.sparse.csr_matrix:
        """Sums over pairs into their first bone, as one sparse product."""
        import scipy.sparse

        p = len(self.pair_a)
        return scipy.sparse.csr_matrix((np.ones(p), (self.pair_a, np.arange(p))), shape=(self.joints, p))

    @functools.cached_property
    def self_pair(self) -> np.ndarray:
        """Index of each bone's (a, a) pair; bones without vertices point at pair 0 (m0 = 0 guarded)."""
        out = np.zeros(self.joints, dtype=np.int64)
        diagonal = np.flatnonzero(self.pair_a == self.pair_b)
        out[self.pair_a[diagonal]] = diagonal
        return out

    def pair_terms(self, rot: np.ndarray, trans: np.ndarray, pairs: np.ndarray | slice = slice(None)):
        """For pairs p = (a, b): O_p = sum w_a w_b p_b p_a^T, s_a = sum w_a w_b p_a, s_b likewise.

        rot (T, J, 3, 3), trans (T, J, 3) -> O (T, P, 3, 3), s_a (T, P, 3), s_b (T, P, 3)
        """
        a, b = self.pair_a[pairs], self.pair_b[pairs]
        m0, m1, m2 = self.m0[pairs], self.m1[pairs], self.m2[pairs]
        ra, rb, ta, tb = rot[:, a], rot[:, b], trans[:, a], trans[:, b]
        rb_m1 = np.einsum("tpij,pj->tpi", rb, m1)
        ra_m1 = np.einsum("tpij,pj->tpi", ra, m1)
        o = (
            rb @ m2 @ np.swapaxes(ra, -1, -2)
            + rb_m1[..., :, None] * ta[..., None, :]
            + tb[..., :, None] * ra_m1[..., None, :]
            + m0[None, :, None, None] * tb[..., :, None] * ta[..., None, :]
        )
        return o, ra_m1 + m0[None, :, None] * ta, rb_m1 + m0[None, :, None] * tb

    def sum_by_first(self, values: np.ndarray) -> np.ndarray:
        """(T, P, ...) -> (T, J, ...) summed over pairs sharing their first bone."""
        t, p = values.shape[:2]
        flat = values.transpose(1, 0, *range(2, values.ndim)).reshape(p, -1)
        return (self.to_first @ flat).reshape((self.joints, t) + values.shape[2:]).swapaxes(0, 1)

    def energy(self, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """(T,) sum_i |pred_i - x_i|^2 (cancellation-limited near 1e-16 of sum |x|^2)."""
        o, _, _ = self.pair_terms(rot, trans)
        pred_sq = np.trace(o, axis1=-2, axis2=-1).sum(1)
        cross = np.einsum("tjik,tjik->t", rot, self.c) + np.einsum("tji,tji->t", trans, self.c1)
        return self.target_sq - 2 * cross + pred_sq


def normal_blocks(
    moments: BoneMoments, rot: np.ndarray, trans: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton system over per-bone world twists (omega, u), ``p -> p + omega x p + u``, by blocks.

    Returns the (T, P, 6, 6) block of every bone pair (row bone ``pair_a``, column bone ``pair_b``),
    g (T, J, 6) (gradient of half the squared error) and the energy (T,).
    """
    o, s_a, s_b = moments.pair_terms(rot, trans)
    eye = np.eye(3)
    blocks = np.zeros(o.shape[:2] + (6, 6))
    blocks[..., :3, :3] = np.trace(o, axis1=-2, axis2=-1)[..., None, None] * eye - o
    blocks[..., :3, 3:] = _skew_np(s_a)
    blocks[..., 3:, :3] = -_skew_np(s_b)
    blocks[..., 3:, 3:] = moments.m0[None, :, None, None] * eye
    # g_a = sum_i w_a [p_a x e_i ; e_i], e = pred - x
    pred_cross = moments.sum_by_first(_vee(o - np.swapaxes(o, -1, -2)))
    pred_sum = moments.sum_by_first(s_b)
    target_cross = _vee(moments.c @ np.swapaxes(rot, -1, -2) - rot @ np.swapaxes(moments.c, -1, -2)) + np.cross(
        trans, moments.c1
    )
    g = np.concatenate([pred_cross - target_cross, pred_sum - moments.c1], axis=-1)
    cross = np.einsum("tjik,tjik->t", rot, moments.c) + np.einsum("tji,tji->t", trans, moments.c1)
    energy = moments.target_sq - 2 * cross + np.trace(o, axis1=-2, axis2=-1).sum(1)
    return blocks, g, energy


def normal_equations(
    moments: BoneMoments, rot: np.ndarray, trans: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The system of :func:`normal_blocks` as dense matrices (the reference the tests check it by).

    Returns A (T, 6J, 6J), g (T, 6J) (gradient of half the squared error) and the energy (T,).
    """
    t, j = rot.shape[:2]
    blocks, g, energy = normal_blocks(moments, rot, trans)
    a = np.zeros((t, j, j, 6, 6))
    a[:, moments.pair_a, moments.pair_b] = blocks
    return a.transpose(0, 1, 3, 2, 4).reshape(t, 6 * j, 6 * j), g.reshape(t, 6 * j), energy


# The damped system is symmetric positive definite: a symmetric fill-reducing ordering and no
# pivoting: on Parrot's 43-bone system (258 rows, 13k non-zeros) 14k factor entries in 0.6 ms instead
# of 36k in 1.1 ms with SuperLU's default column ordering.
SPLU_SYMMETRIC = {"permc_spec": "MMD_AT_PLUS_A", "diag_pivot_thresh": 0.0, "options": {"SymmetricMode": True}}


class BlockSystem:
    """The sparsity of the LM system: a 6x6 block per bone pair that shares a vertex, over the bones
    that move vertices (a bone without vertices has no row: its step is zero).

    A dense (6J)^3 Cholesky per frame and step made one LM step cost as much as ~600 Kabsch sweeps on
    a 64-joint rig; a tree's bones overlap only their neighbours, and the sparse LU is cheap.
    """

    def __init__(self, moments: BoneMoments):
        import scipy.sparse

        self.bones = np.flatnonzero(np.diff(moments.pair_start) > 0)
        slot = np.full(moments.joints, -1, dtype=np.int64)
        slot[self.bones] = np.arange(len(self.bones))
        self.size = 6 * len(self.bones)
        six = np.arange(6)
        rows = (6 * slot[moments.pair_a])[:, None, None] + six[None, :, None]
        cols = (6 * slot[moments.pair_b])[:, None, None] + six[None, None, :]
        rows, cols = np.broadcast_arrays(rows, cols)
        pattern = scipy.sparse.csc_matrix(
            (np.arange(1, rows.size + 1, dtype=np.float64), (rows.ravel(), cols.ravel())), shape=(self.size,) * 2
        )
        self.order = pattern.data.astype(np.int64) - 1  # block entries in CSC order (pairs are unique)
        self.indices, self.indptr = pattern.indices, pattern.indptr
        self.self_pair = moments.self_pair[self.bones]

    def solve(self, blocks: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Solve the (T, P, 6, 6) block systems for right-hand sides g (T, J, 6); returns (T, J, 6)."""
        import scipy.sparse
        import scipy.sparse.linalg

        out = np.zeros(g.shape)
        rhs = g[:, self.bones].reshape(len(g), -1)
        for t in range(len(g)):
            matrix = scipy.sparse.csc_matrix(
                (blocks[t].ravel()[self.order], self.indices, self.indptr), shape=(self.size,) * 2
            )
            try:
                x = scipy.sparse.linalg.splu(matrix, **SPLU_SYMMETRIC).solve(rhs[t])
            except RuntimeError:  # exactly singular: least squares
                x = np.linalg.lstsq(matrix.toarray(), rhs[t], rcond=None)[0]
            out[t, self.bones] = x.reshape(-1, 6)
        return out


def apply_twist(
    moments: BoneMoments, rot: np.ndarray, trans: np.ndarray, step: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Apply world twists (T, J, 6) = (omega, u) to the bones, rotating about each bone's centroid.

    To first order ``p -> p + omega x p + u`` whatever the pivot; rotating about the bone's own
    (moved) vertex centroid ``c`` rather than the world origin keeps the second-order drift of a
    far-away bone small, which is what makes large Gauss-Newton steps land.
    """
    own = moments.self_pair
    centroid = (
        np.einsum("tjik,jk->tji", rot, moments.m1[own] / np.maximum(moments.m0[own], 1e-300)[:, None]) + trans
    )  # (T, J, 3)
    rot_step = axis_angle_to_matrix_np(step[..., :3])
    omega, u = step[..., :3], step[..., 3:]
    new_rot = nearest_rotation(rot_step @ rot)
    new_trans = np.einsum("tjik,tjk->tji", rot_step, trans - centroid) + centroid + u + np.cross(omega, centroid)
    return new_rot, new_trans


def temporal_terms(
    moments: BoneMoments, rot: np.ndarray, trans: np.ndarray, frames: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The smoothness term of ``frames`` against their neighbours' current transforms.

    For bone a, frame t and each neighbour t' = t +- 1, with p_i = S_a,t r_i and q_i = S_a,t' r_i:
    energy sum_i w_ia |p_i - q_i|^2, and the Gauss-Newton Hessian and gradient of half of it over
    the frame's world twists (the same parametrisation as :func:`normal_equations`).

    Returns H (F, J, 6, 6), g (F, J, 6) and the energy (F,), unweighted.
    """
    w0, w1, w2 = moments.own0, moments.own1, moments.own2
    n_frames = rot.shape[0]
    hess = np.zeros((len(frames), moments.joints, 6, 6))
    grad = np.zeros((len(frames), moments.joints, 6))
    energy = np.zeros(len(frames))
    eye = np.eye(3)

    def outer(ra, ta, rb, tb):  # sum_i w_i (R_a r_i + t_a)(R_b r_i + t_b)^T  (F, J, 3, 3)
        ra_w1, rb_w1 = np.einsum("fjik,jk->fji", ra, w1), np.einsum("fjik,jk->fji", rb, w1)
        return (
            ra @ w2 @ np.swapaxes(rb, -1, -2)
            + ra_w1[..., :, None] * tb[..., None, :]
            + ta[..., :, None] * rb_w1[..., None, :]
            + w0[:, None, None] * ta[..., :, None] * tb[..., None, :]
        )

    for shift in (-1, 1):
        neighbour = frames + shift
        ok = (neighbour >= 0) & (neighbour < n_frames)
        f, nb = frames[ok], neighbour[ok]
        r, t, rq, tq = rot[f], trans[f], rot[nb], trans[nb]
        o_pp, o_pq, o_qq = outer(r, t, r, t), outer(r, t, rq, tq), outer(rq, tq, rq, tq)
        s_p = np.einsum("fjik,jk->fji", r, w1) + w0[:, None] * t
        s_q = np.einsum("fjik,jk->fji", rq, w1) + w0[:, None] * tq
        block = np.zeros(o_pp.shape[:2] + (6, 6))
        block[..., :3, :3] = np.trace(o_pp, axis1=-2, axis2=-1)[..., None, None] * eye - o_pp
        block[..., :3, 3:] = _skew_np(s_p)
        block[..., 3:, :3] = -_skew_np(s_p)
        block[..., 3:, 3:] = w0[:, None, None] * eye
        hess[ok] += block
        grad[ok] += np.concatenate([_vee(o_pq - np.swapaxes(o_pq, -1, -2)), s_p - s_q], axis=-1)
        energy[ok] += (
            np.trace(o_pp, axis1=-2, axis2=-1)
            - 2 * np.trace(o_pq, axis1=-2, axis2=-1)
            + np.trace(o_qq, axis1=-2, axis2=-1)
        ).sum(1)
    return hess, grad, energy


def temporal_energy(moments: BoneMoments, rot: np.ndarray, trans: np.ndarray) -> float:
    """sum_t sum_a sum_i w_ia |S_a,t r_i - S_a,t-1 r_i|^2 of a whole track (each pair once)."""
    if rot.shape[0] < 2:
        return 0.0
    # |p - q|^2 = |(R - R') r + (t - t')|^2, summed with the bone's plain weighted moments.
    d_rot, d_trans = rot[1:] - rot[:-1], trans[1:] - trans[:-1]  # (T-1, J, 3, 3), (T-1, J, 3)
    quadratic = np.einsum("tjik,jkl,tjil->", d_rot, moments.own2, d_rot)
    cross = 2 * np.einsum("tjik,jk,tji->", d_rot, moments.own1, d_trans)
    return float(quadratic + cross + np.einsum("j,tji,tji->", moments.own0, d_trans, d_trans))


def _levenberg_marquardt(
    moments: BoneMoments, rot: np.ndarray, trans: np.ndarray, config: FitConfig, n_vertices: int, active: np.ndarray
) -> tuple[int, np.ndarray]:
    """LM on per-bone world twists of the ``active`` frames (in place). Without smoothness every
    frame is its own system; with it, even and odd frames take turns (each half-step holds the
    other frames fixed, so every accepted step lowers the whole objective).

    Returns the steps taken and the (T,) mask of frames still unconverged when the steps ran out.
    """
    frames = rot.shape[0]
    weight = config.temporal_weight
    lam = np.full(frames, 1e-8)
    active = active.copy()
    groups = [np.arange(frames)] if weight == 0 else [np.arange(0, frames, 2), np.arange(1, frames, 2)]
    system = BlockSystem(moments)
    six = np.arange(6)
    steps = 0
    for steps in range(1, config.max_lm_steps + 1):
        if not active.any():
            steps -= 1
            break
        for group in groups:
            idx = group[active[group]]
            if len(idx) == 0:
                continue
            sub = _subset(moments, idx)
            blocks, g, energy = normal_blocks(sub, rot[idx], trans[idx])
            if weight:
                hess, grad, smooth = temporal_terms(moments, rot, trans, idx)
                blocks[:, system.self_pair] += weight * hess[:, system.bones]
                g = g + weight * grad
                energy = energy + weight * smooth
            diag = blocks[:, system.self_pair][..., six, six]  # (F, B, 6)
            # A direction that moves no vertex (an empty diagonal entry) is pinned with a unit
            # diagonal, so the system stays non-singular and the step along it is zero.
            unsupported = diag <= 1e-12 * diag.reshape(len(idx), -1).max(axis=1)[:, None, None]
            blocks[:, system.self_pair[:, None], six, six] += lam[idx, None, None] * diag + unsupported
            step = -system.solve(blocks, g)
            new_rot, new_trans = apply_twist(moments, rot[idx], trans[idx], step)
            new_energy = sub.energy(new_rot, new_trans)
            if weight:
                trial_rot, trial_trans = rot.copy(), trans.copy()
                trial_rot[idx], trial_trans[idx] = new_rot, new_trans
                new_energy = new_energy + weight * temporal_terms(moments, trial_rot, trial_trans, idx)[2]
            better = new_energy < energy
            take = idx[better]
            rot[take], trans[take] = new_rot[better], new_trans[better]
            lam[take] = np.maximum(lam[take] / 10, 1e-12)
            lam[idx[~better]] *= 10
            gain = (energy - new_energy) / np.maximum(energy, 1e-300)
            converged = (
                (better & (gain < 1e-6))
                | (~better & (lam[idx] > 1e4))
                | (np.minimum(new_energy, energy) / n_vertices < config.tolerance)
            )
            active[idx[converged]] = False
    return steps, active


def _subset(moments: BoneMoments, frames: np.ndarray) -> BoneMoments:
    """The same moments restricted to some frames (shares the pair data)."""
    sub = object.__new__(BoneMoments)
    sub.__dict__.update(moments.__dict__)
    sub.c, sub.c1, sub.target_sq = moments.c[frames], moments.c1[frames], moments.target_sq[frames]
    return sub


def solve_fast(problem: FitProblem, config: FitConfig) -> PoseTrack:
    start = time.perf_counter()
    moments = BoneMoments(problem)
    t, j, n = problem.frames, problem.joints, problem.rest.shape[0]
    rot = np.broadcast_to(np.eye(3), (t, j, 3, 3)).copy()
    trans = np.zeros((t, j, 3))
    stop_energy = config.tolerance * n
    # Sweeps take each frame from the rest pose (frame 0) or the previous frame to its optimum;
    # LM finishes frames where they converge too slowly (strongly coupled bones) to end within the
    # sweep budget. Where the rig cannot reproduce a frame exactly, sweeps stall at its optimum and
    # LM gained 1e-4 of the error at 10x the time on geometric rigs: those frames stop there.
    # The smoothness term couples frames, so with it every frame goes through LM.
    pairs = (moments.pair_start, moments.pair_b, moments.m0, moments.m1, moments.m2)

    def sweep(chunk: slice):
        return kernels.kabsch_sweeps(
            *pairs,
            moments.c[chunk],
            moments.c1[chunk],
            moments.target_sq[chunk],
            rot[chunk],
            trans[chunk],
            config.sweeps,
            stop_energy,
            config.sweep_min_gain,
            True,
            config.sweep_relaxation,
        )

    sweeps, energy = over_frame_chunks(sweep, t)
    active = np.ones(t, dtype=bool) if config.temporal_weight else (energy >= stop_energy) & (sweeps >= config.sweeps)
    lm_steps, capped = (
        _levenberg_marquardt(moments, rot, trans, config, n, active) if active.any() else (0, np.zeros(t, dtype=bool))
    )
    skin_mats = np.zeros((t, j, 4, 4))
    skin_mats[..., :3, :3], skin_mats[..., :3, 3], skin_mats[..., 3, 3] = rot, trans, 1
    # A rigid transform needs three points: a bone that weights fewer vertices is left free by the
    # data, and its fitted turns are noise that flips its own and its only child's local poses
    # (geometric rigs of the demo zoo: 1-4 % of some creatures' joint-frames turned > 1 rad between
    # frames). Such bones follow rigidly (their bind-relative pose is kept): a bone its parent, a
    # root its heaviest child, so that the root still carries the body's motion.
    live = problem.weights > 0
    counts = np.bincount(problem.weight_indices[live], minlength=j)[:j] * (np.diff(moments.pair_start) > 0)
    weight = np.bincount(problem.weight_indices[live], weights=problem.weights[live], minlength=j)[:j]
    for bone in np.flatnonzero(counts < MIN_BONE_VERTICES):  # parents first
        parent = problem.parents[bone]
        children = np.flatnonzero(problem.parents == bone)
        if parent >= 0:
            skin_mats[:, bone] = skin_mats[:, parent]
        elif len(children):
            skin_mats[:, bone] = skin_mats[:, children[np.argmax(weight[children])]]
        else:
            skin_mats[:, bone] = np.eye(4)
    world = skin_mats @ problem.bind  # rigid to rounding: sweeps and LM keep rotations orthonormal
    smoothness = temporal_energy(moments, rot, trans) / n
    return _track(
        problem,
        world,
        "fast",
        int(sweeps.max(initial=0)) + lm_steps,
        time.perf_counter() - start,
        sweeps=float(sweeps.mean()) if t else 0.0,
        lm_steps=float(lm_steps),
        lm_frames=float(active.sum()),
        # Frames whose sweeps and LM steps both ran out before converging: they end at the budget.
        capped=float(capped.any()),
        capped_frames=float(capped.sum()),
        temporal_weight=float(config.temporal_weight),
        temporal_energy_per_vertex=smoothness,
    )
