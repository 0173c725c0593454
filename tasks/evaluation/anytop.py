"""AnyTop's ``evaluate_character`` and ``eval_full_benchmark``: per-character metrics, then the mean
and std over characters.
"""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence

import numpy as np

from ...data_schemas.errors import InputError
from .costs import (
    COVERAGE_THRESHOLD,
    SEGMENT_MIN,
    WINDOW,
    avg_per_frame_dist,
    covered_windows,
    frame_costs,
    patched_nn,
    perwindow_nn,
)
from .normalise import HML_AVG_BONELEN, anytop_features, anytop_normalise, bone_lengths, root_invariant_positions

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
