"""Evaluation of generated motions: AnyTop's metrics (coverage, local/global/inter/intra diversity),
ported to numpy, and the motions they compare (folders of ``.npy`` files, dataset shards).

Modules: :mod:`.normalise` (AnyTop's skeleton normalisation and features), :mod:`.costs` (per-frame,
window and segment costs), :mod:`.anytop` (one character, the benchmark), :mod:`.motions` (loading).

The SkelGen4D paper reports its Table 1 numbers with AnyTop's evaluation code. This package is a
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
AnyTop's (tests/tasks/test_evaluation.py checks this against a transliteration of the loops). Per-frame
costs use numpy where AnyTop uses torch (differences at the 1e-16 level).
"""

from __future__ import annotations

from .anytop import (
    METRICS,
    MIN_FRAMES_EXCLUSIVE,
    N_SINGLE_GEN_FRAMES,
    anytop_metrics,
    character_metrics,
    prepare_character,
)
from .costs import (
    COVERAGE_THRESHOLD,
    SEGMENT_MIN,
    WINDOW,
    avg_per_frame_dist,
    covered_windows,
    frame_costs,
    nearest_window_costs,
    patched_nn,
    perwindow_nn,
)
from .motions import (
    ShardCharacter,
    character_of,
    characters_from_rows,
    characters_from_shards,
    load_motion_dir,
    motions_from_shards,
    successful_rows,
)
from .normalise import (
    HML_AVG_BONELEN,
    SMPL_OFFSETS,
    NormParams,
    anytop_features,
    anytop_normalise,
    bone_lengths,
    facing_yaw,
    kabsch_yaw,
    root_invariant_positions,
)

__all__ = [
    "COVERAGE_THRESHOLD",
    "HML_AVG_BONELEN",
    "METRICS",
    "MIN_FRAMES_EXCLUSIVE",
    "N_SINGLE_GEN_FRAMES",
    "SEGMENT_MIN",
    "SMPL_OFFSETS",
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
    "characters_from_rows",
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
