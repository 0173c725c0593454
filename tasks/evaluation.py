"""AnyTop's motion metrics (coverage, local/global/inter/intra diversity), ported to numpy.

The SkelGen4D paper reports its Table 1 numbers with AnyTop's evaluation code. This module is a
faithful numpy port of that code, its quirks included, so our numbers are comparable with theirs.

Sources (read through the code index; the upstream ``Anytop/AnyTop`` repository itself is not in
the index, so the fork ``vtan05/Anytop_fork``, which carries AnyTop's ``eval/`` folder unchanged,
is the reference; ``marklalon/Anytop`` has the same ``eval/eval_truebones.py`` byte for byte except
for the BVH import line):

- ``vtan05/Anytop_fork`` ``eval/eval_truebones.py`` @ 9fb5f5d28b05a882285d3244dfd1c64f1b615543
  (also ``marklalon/Anytop`` @ 82ae3de99396d79f51719dd96765c98660421cd0):
  ``npy2data`` (mode ``loc``: drop the root joint, subtract the root height from every joint's y),
  ``character2data`` (motions of 20 frames or fewer dropped; character = ``name.split('_')[0]``),
  ``evaluate_character`` (tmin 15, 10 repetitions, ``sample_size = n_gt_frames // 120 + 1``,
  threshold ``math.radians(20)``, inter diversity against ``gen[i - 1]`` so the first sample pairs
  with the last, GT intra-diversity from ``randint(n - tmin, size=(reps, 2))`` offsets per GT
  motion, one offset pair per generated motion, ``|intra_i - mean(gt_intra)|`` averaged, global
  diversity = min over GT motions, coverage on ``random.sample(gen, sample_size)`` concatenated)
  and ``eval_full_benchmark`` (final = mean and ``np.std`` over characters of the per-character
  means).
- same repo and commit, ``eval/metrics/perwindow_nn.py``: ``calc_perwindow_cost`` (source windows
  ``range(L - tmin)``, i.e. the last window is never used; ``min`` over target windows of the
  summed cost, divided by tmin) and ``coverage`` (per GT motion against the concatenated
  generations, strict ``cost < threshold``, mean over all GT windows pooled).
- same, ``eval/metrics/patched_nn.py``: ``group_cost_from_file`` / ``nn_dp_fast`` /
  ``patched_nn_main`` (tmin 30, value ``G[L] / L``), with the kernel from
  ``PeizhuoLi/ganimator-eval-kernel`` ``src/main.cpp`` @ 4b34d0919614851b20ef0e9f56f4e7e022a9495f
  (``prepare_group_cost``: sequential diagonal sums ``gc[i,j,k] = gc[i,j-1,k] + c[j-1,k+j-i-1]``;
  ``nn_dp``: ``G[i] = min_{l <= i - tmin, k} G[l] + gc[l,i,k]``).
- same, ``eval/metrics/distances.py``: ``pos_avg_l2`` (per-frame cost = mean over joints of the L2
  distance) and ``avg_per_frame_dist`` with norm ``loc`` (over the first ``min_len`` frames).
- ``vtan05/Anytop_fork`` ``data_loaders/truebones/truebones_utils/motion_process.py``
  @ 08339800ed7dfa2aab78c59a014b1100ae6463d0: ``get_root_quat`` (across = (r_hip - l_hip) +
  (r_shoulder - l_shoulder), forward = cross(+Y, across), rotate forward onto +Z),
  ``rotate_to_hml_orientation`` (frame 0's facing to +Z, about the world origin),
  ``move_xz_to_origin``, ``scale`` (mean bone length to ``HML_AVG_BONELEN``), ``put_on_ground``
  (lowest joint over all frames to y = 0), ``process_anim`` (that order), and ``get_rifke``
  (root-invariant positions: subtract the root's x and z per frame, then rotate each frame by
  that frame's facing rotation, which is what AnyTop's ``.npy`` position features hold).
- ``vtan05/Anytop_fork`` ``.../param_utils.py`` @ b8c2e55e2016b9ce3c01c6779f2d362152d48381:
  ``HML_AVG_BONELEN = statistics.mean(norm(SMPL_OFFSETS[1:]))`` = 0.2092142857142857.
- ``offset_lengths`` from the Motion library's ``Animation.py`` that AnyTop imports
  (``np.sum(anim.offsets[1:] ** 2, axis=1) ** 0.5``: bone lengths, the root excluded).

Not found, or not portable, and what is done instead:

- ``utils/fixseed.py`` is not in the stored fork. AnyTop is built on MDM, whose ``fixseed`` calls
  ``random.seed``, ``np.random.seed`` and ``torch.manual_seed``; we use ``random.Random(seed)``
  and ``np.random.RandomState(seed)``, created once per call and drawn in AnyTop's order
  (characters in sorted order), which reproduces AnyTop's draws for the same seed and file order.
  AnyTop's CLI default seed is 10; ours is ``seed=0``.
- File order: AnyTop lists files with ``os.listdir`` (file-system order, unspecified); we use
  sorted name order so results are reproducible.
- AnyTop asserts 120-frame generations and ``2 * n_gt_frames <= n_gen_frames``; we record a
  warning instead, and clip the coverage sample size to the number of generated motions (AnyTop's
  assertion makes that clip a no-op on its benchmark; without it ``random.sample`` would fail).
- Skeleton normalisation: AnyTop works on BVH with a per-character T-pose file and named face
  joints. Here the input is joint positions only, so (1) the scale factor comes from the bone
  lengths (``parents``) of the first frame of the character's first GT motion (sorted order), the
  T-pose stand-in, and is shared by GT and generations of that character as in AnyTop; (2) xz
  centring and grounding use each motion's own first root position and lowest joint (AnyTop's
  behaviour for the T-pose itself); (3) AnyTop re-expresses every motion on the T-pose offsets
  (``get_hml_aligned_anim``), which needs rotations and is not done; (4) facing: with
  ``face_joints`` (AnyTop's ``[r_hip, l_hip, r_shoulder, l_shoulder]`` indices) the facing is
  AnyTop's ``get_root_quat``; without them frame 0 faces along the root's horizontal travel (if
  it travels more than one mean bone length, else it is left as is), and the per-frame facing
  used by ``get_rifke`` is the yaw that best aligns (2D Kabsch about +Y) each frame's
  root-relative pose with the character's reference pose. The metrics are invariant to the global
  yaw, so only the per-frame part matters for them. AnyTop's Anaconda special case is dropped.
- ``raw=True`` skips all of the normalisation above: the positions are taken to be in AnyTop's
  space already (e.g. the first 3 channels of AnyTop's ``(F, J, 13)`` feature files) and only
  ``npy2data``'s step is applied (root dropped, root height subtracted).

Window and segment sums are added in ``prepare_group_cost``'s order (float64), so given the same
per-frame costs the window costs, and the coverage decisions at the threshold, are bit-for-bit
AnyTop's (tests/test_evaluation.py checks this against a transliteration of the loops). Per-frame
costs use numpy where AnyTop uses torch (differences at the 1e-16 level).
"""

from __future__ import annotations

import logging
import math
import os
import random
import statistics
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data_schemas.errors import InputError
from ..data_schemas.shards import read_shard, row_arrays, shard_files

log = logging.getLogger(__name__)

# SMPL's joint offsets from AnyTop's param_utils.py; their mean length is AnyTop's target bone length.
SMPL_OFFSETS = np.array(
    [
        [0.0000, 0.0000, 0.0000],
        [0.1031, 0.0000, 0.0000],
        [-0.1099, 0.0000, 0.0000],
        [0.0000, 0.1316, 0.0000],
        [0.0000, -0.3936, 0.0000],
        [0.0000, -0.3902, 0.0000],
        [0.0000, 0.1432, 0.0000],
        [0.0000, -0.4324, 0.0000],
        [0.0000, -0.4256, 0.0000],
        [0.0000, 0.0574, 0.0000],
        [0.0000, 0.0000, 0.1434],
        [0.0000, 0.0000, 0.1494],
        [0.0000, 0.2194, 0.0000],
        [0.1375, 0.0000, 0.0000],
        [-0.1434, 0.0000, 0.0000],
        [0.0000, 0.0000, 0.1030],
        [0.0000, -0.1316, 0.0000],
        [0.0000, -0.1230, 0.0000],
        [0.0000, -0.2568, 0.0000],
        [0.0000, -0.2631, 0.0000],
        [0.0000, -0.2660, 0.0000],
        [0.0000, -0.2699, 0.0000],
    ]
)
HML_AVG_BONELEN: float = float(statistics.mean(np.linalg.norm(SMPL_OFFSETS[1:], axis=1)))  # 0.2092142857142857

WINDOW = 15  # AnyTop's tmin for local diversity, coverage and intra diversity
SEGMENT_MIN = 30  # patched_nn_main's default tmin, used for global diversity
COVERAGE_THRESHOLD: float = math.radians(20)  # 0.3490658503988659, applied to positions as AnyTop does
MIN_FRAMES_EXCLUSIVE = 20  # character2data keeps motions with more than 20 frames
N_SINGLE_GEN_FRAMES = 120  # hard-coded in evaluate_character (sample_size = n_gt_frames // 120 + 1)
METRICS = (
    "coverage",
    "local_diversity",
    "global_diversity",
    "inter_diversity",
    "intra_diversity_diff",
    "intra_diversity",
    "gt_intra_diversity",
)


# --------------------------------------------------------------------------------------------
# Skeleton normalisation (motion_process.py)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NormParams:
    """What :func:`anytop_normalise` applied, in order: yaw, xz shift, scale, ground shift."""

    yaw: float  # radians about +Y, applied first about the world origin
    root_xz: tuple[float, float]  # subtracted from x and z after the rotation
    scale_factor: float  # applied about the origin after centring
    ground_height: float  # subtracted from y last (in scaled units)


def bone_lengths(pose: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Bone lengths of one pose, root excluded (AnyTop's ``offset_lengths``).

    Parameters
    ----------
    pose : (J, 3) joint positions, root first.
    parents : (J,) parent index per joint, ``parents[0] < 0``.

    Returns
    -------
    (J - 1,) float64 lengths ``|x_j - x_parent(j)|`` for j >= 1.
    """
    pose = np.asarray(pose, dtype=np.float64)
    parents = np.asarray(parents)
    return np.linalg.norm(pose[1:] - pose[parents[1:]], axis=-1)


def _yaw_matrix(theta: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about +Y: x' = cos x + sin z, z' = -sin x + cos z."""
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros(np.shape(theta) + (3, 3))
    out[..., 0, 0], out[..., 0, 2] = c, s
    out[..., 1, 1] = 1.0
    out[..., 2, 0], out[..., 2, 2] = -s, c
    return out


def facing_yaw(positions: np.ndarray, face_joints: Sequence[int]) -> np.ndarray:
    """Per-frame yaw that turns each frame's facing onto +Z (AnyTop's ``get_root_quat``).

    Parameters
    ----------
    positions : (F, J, 3) global joint positions.
    face_joints : ``[r_hip, l_hip, r_shoulder, l_shoulder]`` joint indices.

    Returns
    -------
    (F,) radians about +Y; 0 where the facing is undefined (across parallel to +Y).
    """
    r_hip, l_hip, sdr_r, sdr_l = (int(i) for i in face_joints)
    across = (positions[:, r_hip] - positions[:, l_hip]) + (positions[:, sdr_r] - positions[:, sdr_l])
    forward = np.cross(np.array([0.0, 1.0, 0.0]), across)  # horizontal by construction
    # Quaternions.between(forward, +Z) is a rotation about +Y by -atan2(f_x, f_z)
    return np.where(np.hypot(forward[:, 0], forward[:, 2]) > 1e-12, -np.arctan2(forward[:, 0], forward[:, 2]), 0.0)


def kabsch_yaw(positions: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-frame yaw that best aligns root-relative poses with a reference (no face joints).

    Maximises ``sum_j (R(theta) p_j) . q_j`` over rotations about +Y, in closed form.

    Parameters
    ----------
    positions : (F, J, 3) root-relative poses (root at x = z = 0).
    reference : (J, 3) root-relative reference pose.

    Returns
    -------
    (F,) radians about +Y (0 where the horizontal poses are degenerate).
    """
    px, pz = positions[..., 0], positions[..., 2]
    qx, qz = reference[None, :, 0], reference[None, :, 2]
    a = (px * qx + pz * qz).sum(-1)
    b = (pz * qx - px * qz).sum(-1)
    return np.arctan2(b, a)  # atan2(0, 0) = 0: no rotation


def anytop_normalise(
    positions: np.ndarray,
    parents: np.ndarray,
    face_joints: Sequence[int] | None = None,
    scale_factor: float | None = None,
    ground_height: float | None = None,
) -> tuple[np.ndarray, NormParams]:
    """AnyTop's ``process_anim`` on joint positions: face +Z, centre xz, scale, put on the ground.

    Parameters
    ----------
    positions : (F, J, 3) global joint positions, root first, y up.
    parents : (J,) parent indices (for the bone lengths of frame 0).
    face_joints : optional ``[r_hip, l_hip, r_shoulder, l_shoulder]``; without them frame 0 faces
        along the root's horizontal travel when that exceeds one mean bone length, else the yaw is 0.
    scale_factor : shared per-character factor; default ``HML_AVG_BONELEN / mean bone length`` of
        frame 0 (AnyTop uses the character's T-pose).
    ground_height : height (after scaling) moved to y = 0; default the lowest joint over all frames.

    Returns
    -------
    normalised : (F, J, 3) float64.
    params : :class:`NormParams` that were applied.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if face_joints is not None:
        yaw = float(facing_yaw(pos[:1], face_joints)[0])
    else:
        travel = (pos[-1, 0] - pos[0, 0])[[0, 2]]
        mean_bone = float(bone_lengths(pos[0], parents).mean())
        yaw = float(-np.arctan2(travel[0], travel[1])) if np.hypot(*travel) > mean_bone else 0.0
    pos = pos @ _yaw_matrix(np.float64(yaw)).T  # rotate_to_hml_orientation: about the world origin
    root_xz = pos[0, 0, [0, 2]].copy()
    pos[..., 0] -= root_xz[0]
    pos[..., 2] -= root_xz[1]
    if scale_factor is None:
        scale_factor = HML_AVG_BONELEN / float(bone_lengths(pos[0], parents).mean())
    pos = pos * scale_factor
    if ground_height is None:
        ground_height = float(pos[..., 1].min())
    pos[..., 1] -= ground_height
    return pos, NormParams(yaw, (float(root_xz[0]), float(root_xz[1])), float(scale_factor), float(ground_height))


def root_invariant_positions(
    positions: np.ndarray, face_joints: Sequence[int] | None = None, reference: np.ndarray | None = None
) -> np.ndarray:
    """AnyTop's ``get_rifke``: root xz removed per frame, each frame turned to face +Z.

    Parameters
    ----------
    positions : (F, J, 3) normalised global positions.
    face_joints : per-frame facing from these joints (AnyTop); otherwise :func:`kabsch_yaw`.
    reference : (J, 3) pose to align to without face joints (root xz removed inside); default
        this motion's first frame.

    Returns
    -------
    (F, J, 3) float64; the root sits at (0, root height, 0).
    """
    pos = np.array(positions, dtype=np.float64)
    pos[..., 0] -= pos[:, :1, 0]
    pos[..., 2] -= pos[:, :1, 2]
    if face_joints is not None:
        yaw = facing_yaw(np.asarray(positions, dtype=np.float64), face_joints)
    else:
        ref = np.array(pos[0] if reference is None else reference, dtype=np.float64)
        ref[:, [0, 2]] -= ref[:1, [0, 2]]
        yaw = kabsch_yaw(pos, ref)
    return np.einsum("fab,fjb->fja", _yaw_matrix(yaw), pos)


def anytop_features(positions: np.ndarray) -> np.ndarray:
    """``npy2data`` in ``loc`` mode: drop the root, subtract the root height from every y.

    Parameters
    ----------
    positions : (F, J, 3) positions in AnyTop's root-invariant space, root first.

    Returns
    -------
    (F, J - 1, 3) float64 features.
    """
    pos = np.asarray(positions, dtype=np.float64)
    feats = pos[:, 1:, :].copy()
    feats[..., 1] -= pos[:, :1, 1]
    return feats


# --------------------------------------------------------------------------------------------
# Distances, window and segment costs (distances.py, perwindow_nn.py, patched_nn.py + kernel)
# --------------------------------------------------------------------------------------------


def frame_costs(src: np.ndarray, tgt: np.ndarray, chunk_elements: int = 1 << 23) -> np.ndarray:
    """``pos_avg_l2``: per-frame cost matrix, mean over joints of the L2 distance.

    Parameters
    ----------
    src : (Fa, K, 3) features.
    tgt : (Fb, K, 3) features (same K).

    Returns
    -------
    (Fa, Fb) float64 costs. Rows are computed in chunks to bound memory (Fa x Fb x K x 3).
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if src.shape[1:] != tgt.shape[1:]:
        raise ValueError(f"feature shapes differ: {src.shape[1:]} vs {tgt.shape[1:]}")
    out = np.empty((src.shape[0], tgt.shape[0]))
    rows = max(1, chunk_elements // max(1, tgt.shape[0] * src.shape[1] * 3))
    for s in range(0, src.shape[0], rows):
        diff = tgt[None] - src[s : s + rows, None]  # (r, Fb, K, 3), tgt - src as in AnyTop
        out[s : s + rows] = np.sqrt(np.einsum("abkc,abkc->abk", diff, diff)).mean(-1)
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


# --------------------------------------------------------------------------------------------
# One character (evaluate_character)
# --------------------------------------------------------------------------------------------


def _bounds(motions: Sequence[np.ndarray]) -> list[tuple[int, int]]:
    ends = np.cumsum([m.shape[0] for m in motions])
    return [(int(e - m.shape[0]), int(e)) for m, e in zip(motions, ends)]


def character_metrics(
    gt: Sequence[np.ndarray],
    gen: Sequence[np.ndarray],
    np_rng: np.random.RandomState,
    py_rng: random.Random,
    repetitions: int = 10,
    threshold: float = COVERAGE_THRESHOLD,
) -> dict:
    """AnyTop's ``evaluate_character`` on feature arrays (motions already filtered to > 20 frames).

    Random draws happen in AnyTop's order: GT intra offsets, then one offset pair per generated
    motion, then one ``sample`` per coverage repetition.

    Parameters
    ----------
    gt, gen : lists of (F, K, 3) features (:func:`anytop_features`), same K.
    np_rng, py_rng : the run's generators (AnyTop's global ``np.random`` and ``random``).
    repetitions : AnyTop's ``n_repetitions``.
    threshold : coverage threshold (strict ``<``).

    Returns
    -------
    dict with each of :data:`METRICS` (mean) and ``<metric>_std`` (AnyTop's within-character std),
    plus counts and ``warnings``.
    """
    tmin = WINDOW
    n_gt_frames = sum(m.shape[0] for m in gt)
    n_gen_frames = sum(m.shape[0] for m in gen)
    warnings: list[str] = []
    if any(m.shape[0] != N_SINGLE_GEN_FRAMES for m in gen):
        warnings.append(f"AnyTop asserts {N_SINGLE_GEN_FRAMES}-frame generations")
    if n_gt_frames * 2 > n_gen_frames:
        warnings.append("AnyTop asserts n_gt_frames * 2 <= n_gen_frames")
    sample_size = n_gt_frames // N_SINGLE_GEN_FRAMES + 1
    if sample_size > len(gen):
        warnings.append(f"coverage sample size {sample_size} clipped to the {len(gen)} generated motions")
        sample_size = len(gen)

    gt_bounds, gen_bounds = _bounds(gt), _bounds(gen)
    # one cost matrix for everything: rows generated frames, columns GT frames (the cost is symmetric)
    costs = frame_costs(np.concatenate(list(gen)), np.concatenate(list(gt)))

    gt_intra = []
    for m in gt:
        offs = np_rng.randint(m.shape[0] - tmin, size=(repetitions, 2))
        gt_intra += [avg_per_frame_dist(m[a : a + tmin], m[b : b + tmin]) for a, b in offs]
    gt_intra_mean = np.mean(gt_intra)

    local, inter, intra, intra_diff, global_ = [], [], [], [], []
    for i, m in enumerate(gen):
        a, b = np_rng.randint(m.shape[0] - tmin, size=2)
        rows = costs[gen_bounds[i][0] : gen_bounds[i][1]]
        local.append(perwindow_nn(rows, tmin))  # against all GT concatenated
        inter.append(avg_per_frame_dist(m, gen[i - 1]))  # i = 0 pairs with the last sample
        intra.append(avg_per_frame_dist(m[a : a + tmin], m[b : b + tmin]))
        intra_diff.append(abs(intra[-1] - gt_intra_mean))
        global_.append(min(patched_nn(rows, gt_bounds, SEGMENT_MIN).tolist()))  # min over GT motions

    coverages = []
    for _ in range(repetitions):
        picks = py_rng.sample(range(len(gen)), sample_size)  # same draws as random.sample(gen, k)
        cols = np.concatenate([np.arange(*gen_bounds[p]) for p in picks])
        sub = costs[cols].T  # GT frames by the sampled generations, concatenated
        hits = [covered_windows(sub[s:e], threshold, tmin) for s, e in gt_bounds]
        coverages.append(np.mean(np.concatenate(hits)))

    values = {
        "coverage": np.asarray(coverages) * 100,
        "local_diversity": np.asarray(local),
        "global_diversity": np.asarray(global_),
        "inter_diversity": np.asarray(inter),
        "intra_diversity_diff": np.asarray(intra_diff),
        "intra_diversity": np.asarray(intra),
        "gt_intra_diversity": np.asarray(gt_intra),
    }
    out: dict = {}
    for name in METRICS:
        out[name] = float(np.mean(values[name]))
        out[f"{name}_std"] = float(np.std(values[name]))
    out.update(
        n_gt=len(gt),
        n_gen=len(gen),
        n_gt_frames=n_gt_frames,
        n_gen_frames=n_gen_frames,
        coverage_sample_size=sample_size,
        warnings=warnings,
    )
    return out


# --------------------------------------------------------------------------------------------
# The benchmark (eval_full_benchmark)
# --------------------------------------------------------------------------------------------


def _check_motions(name: str, motions: Sequence[np.ndarray]) -> list[np.ndarray]:
    out = []
    for m in motions:
        arr = np.asarray(m)
        if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[1] < 2:
            raise InputError(name, f"motions must be (F, J, 3) with J >= 2 (root first), got {arr.shape}")
        out.append(arr)
    return out


def prepare_character(
    gt: Sequence[np.ndarray],
    gen: Sequence[np.ndarray],
    parents: np.ndarray | None,
    raw: bool = False,
    face_joints: Sequence[int] | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Motions of one character to AnyTop's position features.

    Parameters
    ----------
    gt, gen : lists of (F, J, 3) positions (already filtered to > 20 frames; ``gt`` non-empty).
    parents : (J,) parents; required unless ``raw``.
    raw : positions are already AnyTop's root-invariant positions: only :func:`anytop_features`.
    face_joints : AnyTop's four facing joints, optional.

    Returns
    -------
    gt_features, gen_features : lists of (F, J - 1, 3) float64.
    """
    if raw:
        return [anytop_features(m) for m in gt], [anytop_features(m) for m in gen]
    ref = np.asarray(gt[0], dtype=np.float64)
    scale = HML_AVG_BONELEN / float(bone_lengths(ref[0], parents).mean())  # shared, as AnyTop's T-pose
    ref_pose = anytop_normalise(ref, parents, face_joints, scale_factor=scale)[0][0]

    def one(m: np.ndarray) -> np.ndarray:
        norm = anytop_normalise(m, parents, face_joints, scale_factor=scale)[0]
        return anytop_features(root_invariant_positions(norm, face_joints, reference=ref_pose))

    return [one(m) for m in gt], [one(m) for m in gen]


def anytop_metrics(
    gt: Mapping[str, Sequence[np.ndarray]],
    gen: Mapping[str, Sequence[np.ndarray]],
    parents: Mapping[str, np.ndarray] | None = None,
    raw: bool = False,
    repetitions: int = 10,
    seed: int = 0,
    *,
    face_joints: Mapping[str, Sequence[int]] | None = None,
    threshold: float = COVERAGE_THRESHOLD,
) -> dict:
    """AnyTop's benchmark: per-character metrics, then mean and std over characters.

    Characters are taken in sorted order; those with no GT or no generated motion longer than 20
    frames are skipped (AnyTop skips characters without generations). Within a character the
    motion lists keep their given order (:func:`load_motion_dir` gives sorted name order).

    Parameters
    ----------
    gt, gen : character -> list of (F, J, 3) joint positions, root first, y up.
    parents : character -> (J,) parent indices; required unless ``raw``.
    raw : skip AnyTop's normalisation (positions already in AnyTop's space).
    repetitions : AnyTop's ``n_repetitions`` (coverage subsets, GT intra offsets per motion).
    seed : seeds ``random.Random`` and ``np.random.RandomState`` once for the whole run.
    face_joints : character -> ``[r_hip, l_hip, r_shoulder, l_shoulder]`` (optional).
    threshold : coverage threshold, strict ``<`` (default ``radians(20)``).

    Returns
    -------
    dict: ``coverage`` (%), ``local_diversity``, ``global_diversity``, ``inter_diversity``,
    ``intra_diversity_diff`` (plus ``intra_diversity``, ``gt_intra_diversity``), each the mean over
    characters with ``<metric>_std`` the std over characters; ``per_character`` (name -> that
    character's values, where ``<metric>_std`` is AnyTop's std within the character),
    ``characters`` (evaluated, in order), ``skipped`` (name -> reason) and ``protocol``.
    """
    if repetitions < 1:
        raise ValueError("repetitions must be >= 1")
    np_rng = np.random.RandomState(seed)
    py_rng = random.Random(seed)
    per_character: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    for name in sorted(set(gen) - set(gt)):
        skipped[name] = "no ground-truth motions"
    for name in sorted(gt):
        gt_all = _check_motions(name, gt[name])
        gen_all = _check_motions(name, gen.get(name, []))
        gt_kept = [m for m in gt_all if m.shape[0] > MIN_FRAMES_EXCLUSIVE]
        gen_kept = [m for m in gen_all if m.shape[0] > MIN_FRAMES_EXCLUSIVE]
        if not gen_kept or not gt_kept:
            side = "generated" if not gen_kept else "ground-truth"
            skipped[name] = f"no {side} motions longer than {MIN_FRAMES_EXCLUSIVE} frames"
            continue
        joints = {m.shape[1] for m in gt_kept + gen_kept}
        if len(joints) != 1:
            raise InputError(name, f"motions of one character must share a skeleton, got joint counts {sorted(joints)}")
        n_joints = joints.pop()
        char_parents = None
        if not raw:
            if parents is None or name not in parents:
                raise InputError(name, "parents are needed for AnyTop's normalisation (or pass raw=True)")
            char_parents = np.asarray(parents[name])
            if char_parents.shape != (n_joints,) or char_parents[0] >= 0:
                raise InputError(
                    name, f"parents must be (J,) with the root first (parent < 0), got {char_parents.tolist()[:8]}"
                )
        fj = None if face_joints is None else face_joints.get(name)
        if fj is not None and (len(fj) != 4 or not all(0 <= int(i) < n_joints for i in fj)):
            raise InputError(
                name, f"face_joints must be 4 joint indices [r_hip, l_hip, r_shoulder, l_shoulder], got {list(fj)}"
            )
        gt_f, gen_f = prepare_character(gt_kept, gen_kept, char_parents, raw=raw, face_joints=fj)
        result = character_metrics(gt_f, gen_f, np_rng, py_rng, repetitions, threshold)
        result.update(n_gt_dropped=len(gt_all) - len(gt_kept), n_gen_dropped=len(gen_all) - len(gen_kept))
        per_character[name] = result
    if not per_character:
        raise InputError("anytop_metrics", f"no character could be evaluated ({skipped or 'no input'})")
    out: dict = {}
    for metric in METRICS:
        vals = [per_character[c][metric] for c in per_character]
        out[metric] = float(np.mean(vals))
        out[f"{metric}_std"] = float(np.std(vals))
    out.update(
        per_character=per_character,
        characters=list(per_character),
        skipped=skipped,
        protocol={
            "window": WINDOW,
            "segment_min": SEGMENT_MIN,
            "threshold": threshold,
            "repetitions": repetitions,
            "seed": seed,
            "raw": raw,
            "min_frames_exclusive": MIN_FRAMES_EXCLUSIVE,
            "bone_length": HML_AVG_BONELEN,
        },
    )
    return out


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def character_of(relative: str | os.PathLike[str]) -> str:
    """Character of a motion file, from its path relative to the motion folder.

    A file in a subfolder belongs to the first subfolder's name. A top-level file belongs to its
    name's prefix before the first ``__`` when the name has one, else before the first ``_``
    (AnyTop uses ``name.split('_')[0]``; the ``__`` rule keeps names such as ``Mousey_m__Walk``
    whole), else to the whole stem.
    """
    rel = Path(relative)
    if len(rel.parts) > 1:
        return rel.parts[0]
    stem = rel.stem
    prefix = stem.split("__")[0] if "__" in stem else stem.split("_")[0]
    return prefix or stem


def load_motion_dir(path: str | os.PathLike[str]) -> dict[str, list[np.ndarray]]:
    """Read a folder of ``.npy`` motions, grouped by character (:func:`character_of`).

    Files are read in sorted relative-path order (recursively). Each file holds (F, J, 3) joint
    positions, or (N, F, J, 3) for N motions (AnyTop splits batched files too); an (F, J, 13)
    AnyTop feature file gives its first 3 channels, AnyTop's root-invariant positions (evaluate
    those with ``raw=True``).

    Returns
    -------
    character -> list of (F, J, 3) float64 arrays, characters in sorted order.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, "not a folder")
    out: dict[str, list[np.ndarray]] = {}
    for file in sorted(root.rglob("*.npy"), key=lambda p: p.relative_to(root).as_posix()):
        arr = np.load(file)
        if arr.ndim >= 3 and arr.shape[-1] == 13:
            arr = arr[..., :3]
        if arr.ndim == 3 and arr.shape[-1] == 3:
            motions = [arr]
        elif arr.ndim == 4 and arr.shape[-1] == 3:
            motions = list(arr)
        else:
            raise InputError(file, f"expected (F, J, 3) or (N, F, J, 3) joint positions, got {arr.shape}")
        out.setdefault(character_of(file.relative_to(root)), []).extend(m.astype(np.float64) for m in motions)
    return dict(sorted(out.items()))


@dataclass
class ShardCharacter:
    """The successful shard rows of one character (``category``) on its most common skeleton.

    Attributes
    ----------
    parents : (J,) int32
    ids, prompts : per row, sorted by id
    positions : per row (T, J, 3) float32 global joint positions (frame-0 unit cube)
    first_poses : per row (J, 6) float32 local axis-angle + translation of frame 0 (P_1)
    """

    parents: np.ndarray
    ids: list[str]
    prompts: list[str]
    positions: list[np.ndarray]
    first_poses: list[np.ndarray]


def successful_rows(
    shards_dir: str | os.PathLike[str],
) -> list[tuple[str, str, str, np.ndarray, np.ndarray, tuple[int, ...]]]:
    """Every successful shard row as (category, id, prompt, positions (T, J, 3), first pose (J, 6), parents).

    Rows come through the checked shard reader (:func:`~skelgen4d.data_schemas.shards.read_shard`), so a
    damaged shard is an InputError naming it; a row whose ``success`` is not true (null included) is left out.
    """
    rows: list[tuple[str, str, str, np.ndarray, np.ndarray, tuple[int, ...]]] = []
    for file in shard_files(shards_dir):
        for rec in read_shard(file):
            if rec["success"] is not True:
                continue
            arrays = row_arrays(rec)
            rows.append(
                (
                    rec["category"] or "",
                    rec["id"],
                    rec["prompt"] or "",
                    arrays["global_positions"],
                    arrays["poses"][0],
                    tuple(int(p) for p in arrays["parents"]),
                )
            )
    return rows


def characters_from_shards(shards_dir: str | os.PathLike[str]) -> dict[str, ShardCharacter]:
    """Successful rows of pseudo-skeleton shards, one character per ``category``.

    Reads the files named by ``_index.json`` (else every ``*.parquet``, sorted); a data root with a
    ``shards/`` folder or a single file also works. Rows are taken in sorted ``id`` order within a
    category. Our rigs are per sequence, so one category may hold several skeletons: the most
    common ``parents`` array (ties: the first in id order) is the category's skeleton and rows on
    other skeletons are left out, with a warning.

    Returns
    -------
    category -> :class:`ShardCharacter`, categories in sorted order.
    """
    rows = successful_rows(shards_dir)
    rows.sort(key=lambda r: (r[0], r[1]))
    characters: dict[str, ShardCharacter] = {}
    for category in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == category]
        counts = Counter(r[5] for r in mine)
        top = max(counts.values())
        skeleton = next(r[5] for r in mine if counts[r[5]] == top)
        kept = [r for r in mine if r[5] == skeleton]
        if len(kept) < len(mine):
            log.warning(
                "category %r: %d of %d rows are on other skeletons and are left out",
                category,
                len(mine) - len(kept),
                len(mine),
            )
        characters[category] = ShardCharacter(
            parents=np.asarray(skeleton, dtype=np.int32),
            ids=[r[1] for r in kept],
            prompts=[r[2] for r in kept],
            positions=[r[3] for r in kept],
            first_poses=[r[4] for r in kept],
        )
    return characters


def motions_from_shards(
    shards_dir: str | os.PathLike[str],
) -> tuple[dict[str, list[np.ndarray]], dict[str, np.ndarray]]:
    """:func:`characters_from_shards` as AnyTop's inputs.

    Returns
    -------
    motions : category -> list of (T, J, 3) float32.
    parents : category -> (J,) int32.
    """
    characters = characters_from_shards(shards_dir)
    return {c: ch.positions for c, ch in characters.items()}, {c: ch.parents for c, ch in characters.items()}


__all__ = [
    "COVERAGE_THRESHOLD",
    "HML_AVG_BONELEN",
    "METRICS",
    "SEGMENT_MIN",
    "WINDOW",
    "NormParams",
    "ShardCharacter",
    "anytop_features",
    "anytop_metrics",
    "anytop_normalise",
    "avg_per_frame_dist",
    "bone_lengths",
    "character_metrics",
    "character_of",
    "characters_from_shards",
    "covered_windows",
    "facing_yaw",
    "frame_costs",
    "kabsch_yaw",
    "load_motion_dir",
    "motions_from_shards",
    "nearest_window_costs",
    "patched_nn",
    "perwindow_nn",
    "prepare_character",
    "root_invariant_positions",
    "successful_rows",
]
