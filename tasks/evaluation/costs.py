"""AnyTop's distances, window and segment costs (``distances.py``, ``perwindow_nn.py``, ``patched_nn.py``
and the ganimator-eval-kernel), summed in the kernel's order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

WINDOW = 15  # AnyTop's tmin for local diversity, coverage and intra diversity
SEGMENT_MIN = 30  # patched_nn_main's default tmin, used for global diversity
COVERAGE_THRESHOLD: float = math.radians(20)  # 0.3490658503988659, applied to positions as AnyTop does


def frame_costs(src: np.ndarray, tgt: np.ndarray, chunk_elements: int = 1 << 23) -> np.ndarray:
    """``pos_avg_l2``: per-frame cost matrix, mean over joints of the L2 distance.

    Parameters
    ----------
    src : (Fa, K, 3) features.
    tgt : (Fb, K, 3) features (same K).

    Returns
    -------
    (Fa, Fb) float64 costs. Rows are computed in chunks to bound memory (K x rows x Fb).
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if src.shape[1:] != tgt.shape[1:]:
        raise ValueError(f"feature shapes differ: {src.shape[1:]} vs {tgt.shape[1:]}")
    a = torch.from_numpy(np.ascontiguousarray(src.transpose(1, 0, 2)))  # (K, Fa, 3)
    b = torch.from_numpy(np.ascontiguousarray(tgt.transpose(1, 0, 2)))  # (K, Fb, 3)
    out = np.empty((src.shape[0], tgt.shape[0]))
    rows = max(1, chunk_elements // max(1, tgt.shape[0] * src.shape[1]))
    for s in range(0, src.shape[0], rows):
        # Differences, not |a|^2 + |b|^2 - 2ab: that expansion rounds, and coverage's threshold is strict.
        dist = torch.cdist(a[:, s : s + rows], b, compute_mode="donot_use_mm_for_euclid_dist")  # (K, r, Fb)
        out[s : s + rows] = dist.mean(0).numpy()
    return out


def avg_per_frame_dist(motion1: np.ndarray, motion2: np.ndarray) -> float:
    """``avg_per_frame_dist(norm='loc')``: mean over the first ``min_len`` frames and joints of L2.

    Parameters
    ----------
    motion1, motion2 : (F1, K, 3), (F2, K, 3) features.
    """
    n = min(motion1.shape[0], motion2.shape[0])
    return float(np.linalg.norm(motion2[:n] - motion1[:n], axis=-1).mean())


def nearest_window_costs(cost: np.ndarray, tmin: int = WINDOW) -> np.ndarray:
    """For each source window, the mean cost of its nearest target window (diagonal windows).

    Equals ``np.min(group_cost[i, i + tmin]) / tmin`` for ``i in range(L - tmin)`` with
    ``group_cost`` from ``prepare_group_cost``: the sums run in the kernel's order, and, as in
    ``calc_perwindow_cost`` / ``coverage``, the last source window (start ``L - tmin``) is skipped.

    Parameters
    ----------
    cost : (L, L2) per-frame costs, source frames by target frames.
    tmin : window length.

    Returns
    -------
    (max(L - tmin, 0),) float64; ``inf`` where the target has no full window.
    """
    n_src = cost.shape[0] - tmin
    n_tgt = cost.shape[1] - tmin + 1
    if n_src <= 0:
        return np.zeros(0)
    if n_tgt <= 0:
        return np.full(n_src, np.inf)
    acc = cost[:n_src, :n_tgt].copy()  # gc[i, i+1, k] = 0 + c[i, k]
    for t in range(1, tmin):
        acc += cost[t : t + n_src, t : t + n_tgt]  # gc[i, i+t+1, k] = gc[i, i+t, k] + c[i+t, k+t]
    return acc.min(axis=1) / tmin


def perwindow_nn(cost: np.ndarray, tmin: int = WINDOW) -> float:
    """``calc_perwindow_cost``: mean over source windows of the nearest target window cost.

    Parameters
    ----------
    cost : (L, L2) per-frame costs (source = one generated motion, target = all GT concatenated).
    """
    costs = nearest_window_costs(cost, tmin)
    # AnyTop accumulates ``res += cost`` in a Python loop; cumsum keeps that sequential order
    return float(np.cumsum(costs)[-1] / costs.shape[0]) if costs.size else float("nan")


def covered_windows(cost: np.ndarray, threshold: float = COVERAGE_THRESHOLD, tmin: int = WINDOW) -> np.ndarray:
    """``coverage``'s inner loop for one GT motion: 1.0 where the nearest generated window is closer
    than ``threshold`` (strict ``<``), else 0.0.

    Parameters
    ----------
    cost : (L_gt, L_gen) per-frame costs (source = one GT motion, target = generations concatenated).

    Returns
    -------
    (L_gt - tmin,) float64 of 0/1.
    """
    return np.where(nearest_window_costs(cost, tmin) < threshold, 1.0, 0.0)


def patched_nn(
    cost: np.ndarray, bounds: Sequence[tuple[int, int]] | None = None, tmin: int = SEGMENT_MIN
) -> np.ndarray:
    """``patched_nn_main``: segment DP cost per frame of a source against each target motion.

    Segments of the source of at least ``tmin`` frames are matched to diagonal runs of one target;
    ``G[i] = min_{l <= i - tmin, k} G[l] + group_cost[l, i, k]`` (ganimator-eval-kernel ``nn_dp``),
    value ``G[L] / L``. Several targets share one cost matrix: ``bounds`` are their column ranges,
    and runs never cross a range's end (each is a separate ``patched_nn_main`` call in AnyTop).

    Parameters
    ----------
    cost : (L, Nt) per-frame costs, source frames by (concatenated) target frames.
    bounds : (start, end) column range per target; default the whole matrix as one target.
    tmin : minimum segment length.

    Returns
    -------
    (n_targets,) float64 ``G[L] / L``; ``inf`` when no segmentation fits.
    """
    L, nt = cost.shape
    bounds = [(0, nt)] if bounds is None else list(bounds)
    n_seg = len(bounds)
    if tmin > L:
        return np.full(n_seg, np.inf)
    # best[l, d - tmin, j]: min over runs in target j of the source segment [l, l + d)
    best = np.full((L, L - tmin + 1, n_seg), np.inf)
    acc = np.zeros((L, nt))
    for d in range(1, L + 1):
        if nt - d + 1 <= 0:
            break
        acc[: L - d + 1, : nt - d + 1] += cost[d - 1 :, d - 1 :]  # the kernel's sequential sum
        if d < tmin:
            continue
        for j, (s, e) in enumerate(bounds):
            if e - d >= s:
                best[: L - d + 1, d - tmin, j] = acc[: L - d + 1, s : e - d + 1].min(axis=1)
    g = np.full((L + 1, n_seg), np.inf)
    g[0] = 0.0
    for i in range(tmin, L + 1):
        ls = np.arange(i - tmin + 1)
        # fl(G + min_k c) == min_k fl(G + c): rounding is monotone, so this equals the kernel's loop
        g[i] = (g[ls] + best[ls, i - ls - tmin]).min(axis=0)
    return g[L] / L
