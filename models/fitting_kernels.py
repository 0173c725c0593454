"""Compiled (numba) kernels of the ``fast`` solver: the one pass over the data that turns a
sequence into weighted moments, and block-coordinate Kabsch sweeps on those moments.

Per frame and bone the sweep is a handful of 3x3 products, so numpy's per-call overhead (one
call per bone and sweep) was most of a small solve; compiled, a sweep over 32 frames of a 30-bone
rig costs well under a millisecond. Frames are independent here (no smoothness term), so each
frame sweeps until its own error is below the target and starts from the previous frame's result.
All arithmetic is float64 and each call single-threaded (numba's parallel layers are not safe to
enter from several threads at once); callers spread chunks of frames over threads, as the
kernels release the GIL.

Notation as in :mod:`.fitting`: weights w_ia, rest vertices r_i, targets x_i, bone transforms
S_a = (R_a, t_a) acting on rest vertices; pairs p = (a, b) of bones sharing a vertex, sorted by
``a * joints + b``, with moments M0 = sum w_a w_b, M1 = sum w_a w_b r, M2 = sum w_a w_b r r^T.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True)


@numba.njit(**_JIT)
def rest_moments(weight_indices: np.ndarray, weights: np.ndarray, rest: np.ndarray, joints: int):
    """Moments of every ordered bone pair sharing a vertex with non-zero weights, and of each bone.

    Parameters
    ----------
    weight_indices : (N, K) int64 ; weights : (N, K) float64 ; rest : (N, 3) float64

    Returns
    -------
    pair_start : (J + 1,) CSR offsets of each first bone's pairs
    pair_b : (P,) second bones ; m0 : (P,) ; m1 : (P, 3) ; m2 : (P, 3, 3)
    own0 : (J,), own1 : (J, 3), own2 : (J, 3, 3) = sum_i w_ia [1, r_i, r_i r_i^T]
    """
    n, k = weight_indices.shape
    index = np.full((joints, joints), -1, dtype=np.int64)
    for i in range(n):
        for u in range(k):
            if weights[i, u] != 0:
                for v in range(k):
                    if weights[i, v] != 0:
                        index[weight_indices[i, u], weight_indices[i, v]] = 0
    pair_start = np.zeros(joints + 1, dtype=np.int64)
    count = 0
    for a in range(joints):
        for b in range(joints):
            if index[a, b] == 0:
                index[a, b] = count
                count += 1
        pair_start[a + 1] = count
    pair_b = np.empty(count, dtype=np.int64)
    for a in range(joints):
        for b in range(joints):
            if index[a, b] >= 0:
                pair_b[index[a, b]] = b
    m0 = np.zeros(count)
    m1 = np.zeros((count, 3))
    m2 = np.zeros((count, 3, 3))
    own0 = np.zeros(joints)
    own1 = np.zeros((joints, 3))
    own2 = np.zeros((joints, 3, 3))
    for i in range(n):
        for u in range(k):
            wu = weights[i, u]
            if wu == 0:
                continue
            a = weight_indices[i, u]
            own0[a] += wu
            for x in range(3):
                own1[a, x] += wu * rest[i, x]
                for y in range(3):
                    own2[a, x, y] += wu * rest[i, x] * rest[i, y]
            for v in range(k):
                wv = weights[i, v]
                if wv == 0:
                    continue
                p = index[weight_indices[i, u], weight_indices[i, v]]
                w = wu * wv
                m0[p] += w
                for x in range(3):
                    m1[p, x] += w * rest[i, x]
                    for y in range(3):
                        m2[p, x, y] += w * rest[i, x] * rest[i, y]
    return pair_start, pair_b, m0, m1, m2, own0, own1, own2


@numba.njit(**_JIT)
def target_moments(weight_indices: np.ndarray, weights: np.ndarray, rest: np.ndarray, targets: np.ndarray, joints: int):
    """The per-frame moments: one pass over (T, N, K).

    Returns
    -------
    c : (T, J, 3, 3) = sum_i w_ia x_i r_i^T ; c1 : (T, J, 3) = sum_i w_ia x_i ; target_sq : (T,)
    """
    frames, n = targets.shape[0], targets.shape[1]
    k = weight_indices.shape[1]
    c = np.zeros((frames, joints, 3, 3))
    c1 = np.zeros((frames, joints, 3))
    target_sq = np.zeros(frames)
    for t in range(frames):
        total = 0.0
        for i in range(n):
            x0, x1, x2 = targets[t, i, 0], targets[t, i, 1], targets[t, i, 2]
            total += x0 * x0 + x1 * x1 + x2 * x2
            r0, r1, r2 = rest[i, 0], rest[i, 1], rest[i, 2]
            for u in range(k):
                w = weights[i, u]
                if w == 0:
                    continue
                a = weight_indices[i, u]
                wx0, wx1, wx2 = w * x0, w * x1, w * x2
                c1[t, a, 0] += wx0
                c1[t, a, 1] += wx1
                c1[t, a, 2] += wx2
                c[t, a, 0, 0] += wx0 * r0
                c[t, a, 0, 1] += wx0 * r1
                c[t, a, 0, 2] += wx0 * r2
                c[t, a, 1, 0] += wx1 * r0
                c[t, a, 1, 1] += wx1 * r1
                c[t, a, 1, 2] += wx1 * r2
                c[t, a, 2, 0] += wx2 * r0
                c[t, a, 2, 1] += wx2 * r1
                c[t, a, 2, 2] += wx2 * r2
        target_sq[t] = total
    return c, c1, target_sq


@numba.njit(**_JIT)
def _rodrigues(k0: float, k1: float, k2: float, s: float, c: float, out: np.ndarray) -> None:
    """``out = I + s [k]x + c [k]x^2`` (3, 3): a rotation for s = sin(a)/|k|, c = (1 - cos a)/|k|^2."""
    out[0, 0] = 1.0 - c * (k1 * k1 + k2 * k2)
    out[1, 1] = 1.0 - c * (k0 * k0 + k2 * k2)
    out[2, 2] = 1.0 - c * (k0 * k0 + k1 * k1)
    out[0, 1] = -s * k2 + c * k0 * k1
    out[1, 0] = s * k2 + c * k0 * k1
    out[0, 2] = s * k1 + c * k0 * k2
    out[2, 0] = -s * k1 + c * k0 * k2
    out[1, 2] = -s * k0 + c * k1 * k2
    out[2, 1] = s * k0 + c * k1 * k2


@numba.njit(**_JIT)
def _minimal_turn(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b`` (3,), into ``out``."""
    k0, k1, k2 = a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
    sin = np.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
    cos = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if sin < 1e-12:
        if cos > 0:
            out[:] = np.eye(3)
            return
        # Opposite: a half turn about any axis perpendicular to a.
        k0, k1, k2 = (0.0, -a[2], a[1]) if abs(a[0]) < 0.9 else (-a[2], 0.0, a[0])
        sin, norm = 0.0, np.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
        k0, k1, k2 = k0 / norm, k1 / norm, k2 / norm
    else:
        k0, k1, k2 = k0 / sin, k1 / sin, k2 / sin
    _rodrigues(k0, k1, k2, sin, 1.0 - cos, out)


@numba.njit(**_JIT)
def _rotation_step(cross: np.ndarray, rot: np.ndarray, out: np.ndarray) -> None:
    """The rotation R maximising tr(R^T cross) (weighted Kabsch), by Newton steps from ``rot``.

    With B = cross R0^T and R = exp([w]) R0, tr(R^T cross) ~ tr B + w.v - w^T (tr(B) I - sym B) w / 2,
    v = vee(B - B^T): each step solves a 3x3 system. Converges quadratically from a warm start,
    and keeps the current rotation about directions the data leaves free (a tiny damping term),
    so a bone whose vertices are collinear does not spin about the line. Far from the optimum
    (the Hessian not positive definite) it takes the gradient step w = v / |tr B| instead; only a
    Newton step can end it (a vanishing gradient step may sit on a saddle, e.g. a start turned by
    180 degrees), and a start that has not converged after a few steps is solved by SVD. A
    vanishing ``cross`` (a bone whose data says nothing) keeps ``rot``. 3x3 products are written
    out: numba hands ``@`` to BLAS, whose call costs more than the product.
    """
    r = np.empty((3, 3))
    b = np.empty((3, 3))
    e = np.empty((3, 3))
    r[:] = rot
    scale = 0.0
    for x in range(3):
        for y in range(3):
            scale += abs(cross[x, y])
    if scale <= 1e-250:  # (NaN goes on, to the SVD, which raises)
        out[:] = rot
        return
    converged = False
    for _ in range(8):
        for x in range(3):
            for y in range(3):
                b[x, y] = cross[x, 0] * r[y, 0] + cross[x, 1] * r[y, 1] + cross[x, 2] * r[y, 2]
        v0, v1, v2 = b[2, 1] - b[1, 2], b[0, 2] - b[2, 0], b[1, 0] - b[0, 1]
        tr = b[0, 0] + b[1, 1] + b[2, 2]
        damp = 1e-9 * scale
        h00 = tr - b[0, 0] + damp
        h11 = tr - b[1, 1] + damp
        h22 = tr - b[2, 2] + damp
        h01 = -0.5 * (b[0, 1] + b[1, 0])
        h02 = -0.5 * (b[0, 2] + b[2, 0])
        h12 = -0.5 * (b[1, 2] + b[2, 1])
        # Sylvester's criterion for positive definiteness, then Cramer's rule.
        minor = h00 * h11 - h01 * h01
        det = h00 * (h11 * h22 - h12 * h12) - h01 * (h01 * h22 - h12 * h02) + h02 * (h01 * h12 - h11 * h02)
        newton = h00 > 0 and minor > 0 and det > 0
        if newton:
            w0 = (v0 * (h11 * h22 - h12 * h12) - h01 * (v1 * h22 - h12 * v2) + h02 * (v1 * h12 - h11 * v2)) / det
            w1 = (h00 * (v1 * h22 - h12 * v2) - v0 * (h01 * h22 - h12 * h02) + h02 * (h01 * v2 - v1 * h02)) / det
            w2 = (h00 * (h11 * v2 - v1 * h12) - h01 * (h01 * v2 - v1 * h02) + v0 * (h01 * h12 - h11 * h02)) / det
        else:
            g = 1.0 / (abs(tr) + damp)
            w0, w1, w2 = v0 * g, v1 * g, v2 * g
        angle = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if angle < 1e-300:
            converged = newton
            break
        # exp([w]) = I + sin(a)/a [w] + (1 - cos a)/a^2 [w]^2
        if angle < 1e-8:
            sa, ca = 1.0 - angle * angle / 6.0, 0.5 - angle * angle / 24.0
        else:
            sa, ca = np.sin(angle) / angle, (1.0 - np.cos(angle)) / (angle * angle)
        _rodrigues(w0, w1, w2, sa, ca, e)
        for x in range(3):
            for y in range(3):
                b[x, y] = e[x, 0] * r[0, y] + e[x, 1] * r[1, y] + e[x, 2] * r[2, y]
        r[:] = b
        if angle < 1e-12:
            converged = newton
            break
    if not converged:
        u, sigma, vt = np.linalg.svd(cross)
        if sigma[1] <= 1e-9 * sigma[0]:
            # Collinear vertices: the data fixes only where R sends v1 (to u1). Turn ``rot``
            # minimally to do so, instead of the arbitrary spin about the line the SVD picks.
            _minimal_turn(rot @ np.ascontiguousarray(vt[0]), u[:, 0], b)
            r[:] = b @ rot
        else:
            r[:] = u @ vt
            if np.linalg.det(r) < 0:
                u[:, 2] = -u[:, 2]
                r[:] = u @ vt
    # Re-orthonormalise (Gram-Schmidt on the rows) against the drift of repeated products.
    for row in range(3):
        for prev in range(row):
            d = r[row, 0] * r[prev, 0] + r[row, 1] * r[prev, 1] + r[row, 2] * r[prev, 2]
            for x in range(3):
                r[row, x] -= d * r[prev, x]
        norm = np.sqrt(r[row, 0] ** 2 + r[row, 1] ** 2 + r[row, 2] ** 2)
        for x in range(3):
            out[row, x] = r[row, x] / norm


@numba.njit(**_JIT)
def frame_energy(pair_start, pair_b, m0, m1, m2, c, c1, target_sq, rot, trans, t: int) -> float:
    """sum_i |pred_i - x_i|^2 of frame ``t`` from the moments (cancellation-limited near 1e-16
    of sum |x|^2)."""
    joints = len(pair_start) - 1
    pred_sq = 0.0
    cross = 0.0
    for a in range(joints):
        ra, ta = rot[t, a], trans[t, a]
        for x in range(3):
            cross += ta[x] * c1[t, a, x]
            for y in range(3):
                cross += ra[x, y] * c[t, a, x, y]
        for p in range(pair_start[a], pair_start[a + 1]):
            b = pair_b[p]
            rb, tb = rot[t, b], trans[t, b]
            # sum w_a w_b (R_a r + t_a) . (R_b r + t_b)
            for x in range(3):
                ra_m1 = ra[x, 0] * m1[p, 0] + ra[x, 1] * m1[p, 1] + ra[x, 2] * m1[p, 2]
                rb_m1 = rb[x, 0] * m1[p, 0] + rb[x, 1] * m1[p, 1] + rb[x, 2] * m1[p, 2]
                pred_sq += ra_m1 * tb[x] + rb_m1 * ta[x] + m0[p] * ta[x] * tb[x]
                for y in range(3):
                    rb_m2 = rb[x, 0] * m2[p, 0, y] + rb[x, 1] * m2[p, 1, y] + rb[x, 2] * m2[p, 2, y]
                    pred_sq += rb_m2 * ra[x, y]
    return target_sq[t] - 2.0 * cross + pred_sq


@numba.njit(**_JIT)
def _over_relax(
    old_rot: np.ndarray,
    old_trans: np.ndarray,
    new_rot: np.ndarray,
    q1: np.ndarray,
    m1: np.ndarray,
    inv: float,
    omega: float,
    turn: np.ndarray,
) -> None:
    """Stretch a bone's Gauss-Seidel step by ``omega``, in place on ``new_rot`` and ``q1``.

    The step turns the bone by D = R* R0^T about its weighted centroid and moves the centroid
    from c0 = R0 mu + t0 to c* = q1 / m0 (mu = m1 / m0). Over-relaxed: the turn exp(omega log D),
    the centroid c0 + omega (c* - c0); the caller's t = (q1 - R m1) / m0 then puts it there.
    Turns beyond a radian (far from the optimum, near the branch cut of the logarithm) are kept
    as they are.
    """
    tr = 0.0
    for x in range(3):  # D = new_rot old_rot^T: its trace and vee(D - D^T)
        for y in range(3):
            turn[x, y] = new_rot[x, 0] * old_rot[y, 0] + new_rot[x, 1] * old_rot[y, 1] + new_rot[x, 2] * old_rot[y, 2]
        tr += turn[x, x]
    v0, v1, v2 = turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0], turn[1, 0] - turn[0, 1]
    sin2 = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)  # 2 sin(angle)
    angle = np.arctan2(0.5 * sin2, 0.5 * (tr - 1.0))
    if angle > 1.0:
        return
    if sin2 > 1e-300:
        # Rotation vector omega * angle * axis, axis = v / |v|.
        k = omega * angle / sin2
        w0, w1, w2 = v0 * k, v1 * k, v2 * k
        a = omega * angle
        if a < 1e-8:
            sa, ca = 1.0 - a * a / 6.0, 0.5 - a * a / 24.0
        else:
            sa, ca = np.sin(a) / a, (1.0 - np.cos(a)) / (a * a)
        _rodrigues(w0, w1, w2, sa, ca, turn)
        for x in range(3):
            for y in range(3):
                new_rot[x, y] = turn[x, 0] * old_rot[0, y] + turn[x, 1] * old_rot[1, y] + turn[x, 2] * old_rot[2, y]
    for x in range(3):
        # centroid c0 (times m0) and the relaxed centroid, as q1 = m0 c + R m1 (m0 = 1 / inv).
        c0 = (old_rot[x, 0] * m1[0] + old_rot[x, 1] * m1[1] + old_rot[x, 2] * m1[2]) + old_trans[x] / inv
        q1[x] = c0 + omega * (q1[x] - c0)


@numba.njit(**_JIT)
def _bone_energy(
    rot: np.ndarray, trans: np.ndarray, qr: np.ndarray, q1: np.ndarray, m1: np.ndarray, m0: float
) -> float:
    """The part of a frame's error that bone a's transform (R, t) changes, the others held fixed:
    sum_i |w_ia (R r_i + t) - q_i|^2 up to a constant, = 2 t.(R m1) + m0 |t|^2 - 2 (tr(R^T qr) + t.q1)
    with the bone's own moments m0, m1 (|R r| = |r|: the M2 term is constant) and qr, q1 its
    weighted sums of q_i r_i^T and q_i. A sweep's gain is the sum of its bones' changes: no pass
    over every bone pair to measure the error after each sweep (the pass cost as much as the sweep).
    """
    out = 0.0
    for x in range(3):
        r_m1 = rot[x, 0] * m1[0] + rot[x, 1] * m1[1] + rot[x, 2] * m1[2]
        out += trans[x] * (2.0 * r_m1 + m0 * trans[x] - 2.0 * q1[x])
        for y in range(3):
            out -= 2.0 * rot[x, y] * qr[x, y]
    return out


@numba.njit(**_JIT)
def kabsch_sweeps(
    pair_start,
    pair_b,
    m0,
    m1,
    m2,
    c,
    c1,
    target_sq,
    rot,
    trans,
    max_sweeps: int,
    stop_energy: float,
    min_gain: float,
    warm_start: bool,
    relaxation: float,
):
    """Gauss-Seidel sweeps of per-bone weighted Kabsch over each frame, in place, over-relaxed.

    Bone a's best rigid transform with the others held fixed matches its weighted vertices to
    q_i = x_i - sum_{b != a} w_b S_b r_i; its moments come from the pair moments alone. A frame
    stops once its squared error is below ``stop_energy``, when a sweep lowers it by less than
    the fraction ``min_gain`` (converged), or after ``max_sweeps``. With ``warm_start`` each frame
    after the first starts from the previous frame's result.

    With ``relaxation`` w > 1 (successive over-relaxation) each bone moves w times its Gauss-Seidel
    step: its rotation about its weighted centroid by w times the turn, the centroid w times as
    far. Bones that share vertices with many others (small meshes, dense joints) then converge in
    a fraction of the sweeps. A sweep that raises the frame's error is undone and the frame goes
    on with plain steps (w = 1), so the error never rises.

    Returns
    -------
    sweeps : (T,) sweeps done per frame ; energy : (T,) squared error per frame
    """
    frames, joints = c.shape[0], c.shape[1]
    sweeps = np.zeros(frames, dtype=np.int64)
    energy = np.zeros(frames)
    qr = np.empty((3, 3))
    q1 = np.empty(3)
    target1 = np.empty(3)
    cross = np.empty((3, 3))
    new_rot = np.empty((3, 3))
    turn = np.empty((3, 3))
    saved_rot = np.empty((joints, 3, 3))
    saved_trans = np.empty((joints, 3))
    for t in range(frames):
        if warm_start and t > 0:
            rot[t] = rot[t - 1]
            trans[t] = trans[t - 1]
        previous = frame_energy(pair_start, pair_b, m0, m1, m2, c, c1, target_sq, rot, trans, t)
        if warm_start and t > 1:
            # Constant velocity: S_t = S_t-1 S_t-2^-1 S_t-1 per bone, kept where it starts lower.
            saved_rot[:] = rot[t]
            saved_trans[:] = trans[t]
            for a in range(joints):
                for x in range(3):
                    for y in range(3):
                        turn[x, y] = (
                            rot[t - 1, a, x, 0] * rot[t - 2, a, y, 0]
                            + rot[t - 1, a, x, 1] * rot[t - 2, a, y, 1]
                            + rot[t - 1, a, x, 2] * rot[t - 2, a, y, 2]
                        )
                for x in range(3):
                    shift = 0.0
                    for y in range(3):
                        rot[t, a, x, y] = (
                            turn[x, 0] * rot[t - 1, a, 0, y]
                            + turn[x, 1] * rot[t - 1, a, 1, y]
                            + turn[x, 2] * rot[t - 1, a, 2, y]
                        )
                        shift += turn[x, y] * (trans[t - 1, a, y] - trans[t - 2, a, y])
                    trans[t, a, x] = trans[t - 1, a, x] + shift
            guess = frame_energy(pair_start, pair_b, m0, m1, m2, c, c1, target_sq, rot, trans, t)
            if guess < previous:
                previous = guess
            else:
                rot[t] = saved_rot
                trans[t] = saved_trans
        omega = relaxation
        for sweep in range(max_sweeps):
            if previous < stop_energy:
                break
            if omega != 1.0:
                saved_rot[:] = rot[t]
                saved_trans[:] = trans[t]
            change = 0.0  # the sweep's change of the frame's error, bone by bone
            for a in range(joints):
                own = -1
                for x in range(3):
                    q1[x] = c1[t, a, x]
                    for y in range(3):
                        qr[x, y] = c[t, a, x, y]
                for p in range(pair_start[a], pair_start[a + 1]):
                    b = pair_b[p]
                    if b == a:
                        own = p
                        continue
                    for x in range(3):
                        rb_m1 = rot[t, b, x, 0] * m1[p, 0] + rot[t, b, x, 1] * m1[p, 1] + rot[t, b, x, 2] * m1[p, 2]
                        q1[x] -= rb_m1 + m0[p] * trans[t, b, x]
                        for y in range(3):
                            qr[x, y] -= (
                                rot[t, b, x, 0] * m2[p, 0, y]
                                + rot[t, b, x, 1] * m2[p, 1, y]
                                + rot[t, b, x, 2] * m2[p, 2, y]
                                + trans[t, b, x] * m1[p, y]
                            )
                if own < 0 or m0[own] <= 0:
                    continue  # a bone that moves no vertex keeps its transform
                inv = 1.0 / m0[own]
                for x in range(3):
                    for y in range(3):
                        cross[x, y] = qr[x, y] - q1[x] * m1[own, y] * inv
                change -= _bone_energy(rot[t, a], trans[t, a], qr, q1, m1[own], m0[own])
                _rotation_step(cross, rot[t, a], new_rot)
                for x in range(3):
                    target1[x] = q1[x]
                if omega != 1.0:
                    _over_relax(rot[t, a], trans[t, a], new_rot, target1, m1[own], inv, omega, turn)
                for x in range(3):
                    for y in range(3):
                        rot[t, a, x, y] = new_rot[x, y]
                for x in range(3):
                    trans[t, a, x] = (
                        target1[x] * inv
                        - (new_rot[x, 0] * m1[own, 0] + new_rot[x, 1] * m1[own, 1] + new_rot[x, 2] * m1[own, 2]) * inv
                    )
                change += _bone_energy(rot[t, a], trans[t, a], qr, q1, m1[own], m0[own])
            sweeps[t] = sweep + 1
            if omega != 1.0 and change > 0:
                # Overshot: undo the sweep and go on with plain Gauss-Seidel steps.
                rot[t] = saved_rot
                trans[t] = saved_trans
                omega = 1.0
                continue
            current = previous + change
            if current < stop_energy:  # the stop is decided on the error itself, not the running sum
                current = frame_energy(pair_start, pair_b, m0, m1, m2, c, c1, target_sq, rot, trans, t)
            stalled = -change <= min_gain * abs(previous)
            previous = current
            if stalled:
                break
        energy[t] = frame_energy(pair_start, pair_b, m0, m1, m2, c, c1, target_sq, rot, trans, t)
    return sweeps, energy


@numba.njit(**_JIT)
def skin_errors(
    weight_indices: np.ndarray, weights: np.ndarray, rest: np.ndarray, targets: np.ndarray, skin_mats: np.ndarray
):
    """Per-frame mean squared and largest vertex distance between the LBS of ``rest`` under
    ``skin_mats`` (T, J, 4, 4) and ``targets`` (T, N, 3), without materialising the skin.

    Returns
    -------
    mse : (T,) ; max_error : (T,)
    """
    frames, n = targets.shape[0], targets.shape[1]
    k = weight_indices.shape[1]
    mse = np.zeros(frames)
    max_error = np.zeros(frames)
    blended = np.empty((3, 4))
    for t in range(frames):
        total, worst = 0.0, 0.0
        for i in range(n):
            blended[:] = 0.0
            for u in range(k):
                w = weights[i, u]
                if w == 0:
                    continue
                m = skin_mats[t, weight_indices[i, u]]
                for x in range(3):
                    for y in range(4):
                        blended[x, y] += w * m[x, y]
            d2 = 0.0
            for x in range(3):
                d = (
                    blended[x, 0] * rest[i, 0]
                    + blended[x, 1] * rest[i, 1]
                    + blended[x, 2] * rest[i, 2]
                    + blended[x, 3]
                    - targets[t, i, x]
                )
                d2 += d * d
            total += d2
            if d2 > worst or d2 != d2:  # a NaN stays the worst
                worst = d2
        mse[t] = total / max(n, 1)
        max_error[t] = np.sqrt(worst)
    return mse, max_error
