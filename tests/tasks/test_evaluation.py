"""AnyTop's motion metrics (tasks/evaluation/) on hand-built motions, and against a literal
transliteration of AnyTop's loops (eval_truebones.py, perwindow_nn.py, patched_nn.py and the
ganimator-eval-kernel) kept here as the reference."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from skelgen4d.data_schemas.shards import SHARD_SCHEMA, rows_to_table
from skelgen4d.tasks.evaluation import (
    COVERAGE_THRESHOLD,
    HML_AVG_BONELEN,
    anytop_features,
    anytop_metrics,
    anytop_normalise,
    bone_lengths,
    character_of,
    facing_yaw,
    frame_costs,
    load_motion_dir,
    motions_from_shards,
    nearest_window_costs,
    patched_nn,
    prepare_character,
)

# ------------------------------------------------------------------------------------------
# A hand-built quadruped: root, chest, hips and shoulders (the face joints), four 2-joint legs
# ------------------------------------------------------------------------------------------

PARENTS = np.array([-1, 0, 0, 0, 1, 1, 2, 6, 3, 8, 4, 10, 5, 12])
FACE_JOINTS = [2, 3, 4, 5]  # r_hip, l_hip, r_shoulder, l_shoulder; right is -X so forward is +Z
_REST = np.array(
    [[0, 1, 0], [0, 0, 1], [-0.3, 0, 0], [0.3, 0, 0], [-0.3, 0, 0], [0.3, 0, 0]] + [[0, -0.5, 0]] * 8,
    dtype=np.float64,
)  # offsets from the parent (row 0: the root's position)


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    m[..., 0, 0] = 1
    m[..., 1, 1], m[..., 1, 2], m[..., 2, 1], m[..., 2, 2] = c, -s, s, c
    return m


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(np.shape(a) + (3, 3))
    m[..., 1, 1] = 1
    m[..., 0, 0], m[..., 0, 2], m[..., 2, 0], m[..., 2, 2] = c, s, -s, c
    return m


def creature(
    frames: int = 120,
    phase: float = 0.0,
    amp: float = 0.6,
    period: float = 24.0,
    speed: float = 0.02,
    yaw: float = 0.0,
    offset=(0.0, 0.0, 0.0),
    scale: float = 1.0,
) -> np.ndarray:
    """(F, 14, 3) global positions: legs swing fore-aft (about X) while the body walks along +Z,
    then the whole motion is turned by ``yaw``, scaled and moved."""
    t = np.arange(frames, dtype=np.float64)
    swing = amp * np.sin(2 * np.pi * t / period + phase)
    pos = np.zeros((frames, len(PARENTS), 3))
    pos[:, 0] = _REST[0] + np.stack([0 * t, 0.05 * np.sin(4 * np.pi * t / period), speed * t], -1)
    for j in range(1, len(PARENTS)):
        p = PARENTS[j]
        if j in (6, 8, 10, 12):  # upper leg joints swing; diagonal pairs in anti-phase
            sign = 1.0 if j in (6, 12) else -1.0
            pos[:, j] = pos[:, p] + _rot_x(sign * swing) @ _REST[j]
        elif j in (7, 9, 11, 13):
            sign = 1.0 if j in (7, 13) else -1.0
            pos[:, j] = pos[:, p] + _rot_x(sign * swing * 1.5) @ _REST[j]
        else:
            pos[:, j] = pos[:, p] + _REST[j]
    pos = pos @ _rot_y(np.float64(yaw)).T
    return pos * scale + np.asarray(offset)


# ------------------------------------------------------------------------------------------
# Reference: AnyTop's code transliterated (numpy in place of torch, same loops)
# ------------------------------------------------------------------------------------------


def ref_prepare_group_cost(cost: np.ndarray) -> np.ndarray:
    L, L2 = cost.shape
    gc = np.full((L, L + 1, L2), np.inf)
    for i in range(L):
        gc[i, i] = 0
    for i in range(L):
        for j in range(i + 1, L + 1):
            n = L2 - (j - i - 1)  # the kernel's k loop, elementwise the same additions
            if n > 0:
                gc[i, j, :n] = gc[i, j - 1, :n] + cost[j - 1, j - i - 1 : j - i - 1 + n]
    return gc


def ref_nn_dp(gc: np.ndarray, tmin: int) -> float:
    L, nt = gc.shape[0], gc.shape[-1]
    G = np.full(L + 5, np.inf)
    G[0] = 0
    for i in range(tmin, L + 1):
        for k in range(nt):
            for start in range(i - tmin + 1):
                v = G[start] + gc[start, i, k]
                if v < G[i]:
                    G[i] = v
    return G[L] / L


def ref_cost(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:  # pos_avg_l2
    return np.linalg.norm(tgt[None] - src[:, None], axis=-1).mean(-1)


def ref_avg(m1: np.ndarray, m2: np.ndarray) -> float:  # avg_per_frame_dist(norm='loc')
    n = min(m1.shape[0], m2.shape[0])
    return np.linalg.norm(m2[:n] - m1[:n], axis=-1).mean()


def ref_perwindow(src, tgt, tmin):
    gc = ref_prepare_group_cost(ref_cost(src, tgt))
    res = 0.0
    for i in range(gc.shape[0] - tmin):
        res += np.min(gc[i, i + tmin]) / tmin
    return res / (gc.shape[0] - tmin)


def ref_coverage(src, tgt_files, tmin, threshold):
    res = []
    for tgt in tgt_files:
        gc = ref_prepare_group_cost(ref_cost(tgt, src))
        for i in range(gc.shape[0] - tmin):
            res.append(1.0 if np.min(gc[i, i + tmin]) / tmin < threshold else 0.0)
    return np.mean(np.array(res))


def ref_evaluate_character(gt, gen, reps):
    tmin = 15
    n_gt_frames = sum(e.shape[0] for e in gt)
    sample_size = n_gt_frames // 120 + 1
    gt_intra = []
    for i in range(len(gt)):
        offs = np.random.randint(gt[i].shape[0] - tmin, size=(reps, 2))
        for j in range(reps):
            gt_intra.append(ref_avg(gt[i][offs[j, 0] : offs[j, 0] + tmin], gt[i][offs[j, 1] : offs[j, 1] + tmin]))
    gt_mean = np.mean(gt_intra)
    local, inter, intra, diff, glob, cov = [], [], [], [], [], []
    for i in range(len(gen)):
        o = np.random.randint(gen[i].shape[0] - tmin, size=(2))
        local.append(ref_perwindow(gen[i], np.concatenate(gt), tmin))
        inter.append(ref_avg(gen[i], gen[i - 1]))
        intra.append(ref_avg(gen[i][o[0] : o[0] + tmin], gen[i][o[1] : o[1] + tmin]))
        diff.append(abs(intra[-1] - gt_mean))
        glob.append(min(ref_nn_dp(ref_prepare_group_cost(ref_cost(gen[i], g)), 30) for g in gt))
    for _ in range(reps):
        subset = random.sample(gen, sample_size)
        cov.append(ref_coverage(np.concatenate(subset), gt, tmin, math.radians(20)))
    return {
        "coverage": np.mean(cov) * 100,
        "local_diversity": np.mean(local),
        "global_diversity": np.mean(glob),
        "inter_diversity": np.mean(inter),
        "intra_diversity_diff": np.mean(diff),
        "intra_diversity": np.mean(intra),
        "gt_intra_diversity": np.mean(gt_intra),
    }


# ------------------------------------------------------------------------------------------
# Kernels: bit-for-bit against the transliteration
# ------------------------------------------------------------------------------------------


def test_window_costs_match_prepare_group_cost_exactly():
    rng = np.random.default_rng(1)
    cost = rng.random((27, 40))
    gc = ref_prepare_group_cost(cost)
    expected = np.array([np.min(gc[i, i + 15]) / 15 for i in range(27 - 15)])
    assert np.array_equal(nearest_window_costs(cost, 15), expected)
    assert np.all(np.isinf(nearest_window_costs(rng.random((20, 10)), 15)))  # no full target window


def test_patched_nn_matches_nn_dp_exactly_per_target():
    rng = np.random.default_rng(2)
    lengths = [12, 25, 9, 4]  # the last is shorter than tmin: no segmentation fits it
    cost = rng.random((20, sum(lengths)))
    ends = np.cumsum(lengths)
    bounds = [(int(e - n), int(e)) for n, e in zip(lengths, ends)]
    got = patched_nn(cost, bounds, tmin=5)
    want = [ref_nn_dp(ref_prepare_group_cost(cost[:, s:e]), 5) for s, e in bounds]
    assert np.array_equal(got, np.array(want))
    assert np.isinf(got[-1])
    assert np.array_equal(patched_nn(cost[:, :12], tmin=5), np.array(want[:1]))


def test_metrics_match_anytop_loops_including_random_draws():
    rng = np.random.default_rng(3)

    def smooth(n: int) -> np.ndarray:
        t = np.arange(n)[:, None, None]
        return 0.6 * np.sin(rng.uniform(0.1, 0.4, (1, 3, 3)) * t + rng.uniform(0, 6, (1, 3, 3)))

    # generations are noisy slices of the GT, so coverage is partial and depends on the sampled subsets
    gt = {c: [smooth(n) for n in (40, 45, 50)] for c in ("Bat", "Ant")}
    noise = [(0, 0.05), (5, 0.15), (10, 0.3), (3, 0.05)]
    gen = {
        c: [gt[c][i % 3][s : s + 32] + rng.normal(scale=sig, size=(32, 3, 3)) for i, (s, sig) in enumerate(noise)]
        for c in ("Bat", "Ant")
    }
    ours = anytop_metrics(gt, gen, raw=True, repetitions=3, seed=7)
    np_state, py_state = np.random.get_state(), random.getstate()
    try:
        np.random.seed(7)  # AnyTop's fixseed, then characters one after the other
        random.seed(7)
        ref = {
            c: ref_evaluate_character([anytop_features(m) for m in gt[c]], [anytop_features(m) for m in gen[c]], 3)
            for c in ("Ant", "Bat")
        }
    finally:
        np.random.set_state(np_state)
        random.setstate(py_state)
    for c in ("Ant", "Bat"):
        for k, v in ref[c].items():
            assert ours["per_character"][c][k] == pytest.approx(v, rel=1e-12, abs=1e-12), (c, k)
    assert ours["characters"] == ["Ant", "Bat"]
    assert 0 < ours["per_character"]["Ant"]["coverage"] < 100 and ours["per_character"]["Bat"]["coverage_std"] > 0
    assert ours["coverage"] == pytest.approx((ref["Ant"]["coverage"] + ref["Bat"]["coverage"]) / 2)
    assert ours["coverage_std"] == pytest.approx(np.std([ref["Ant"]["coverage"], ref["Bat"]["coverage"]]))


# ------------------------------------------------------------------------------------------
# Hand-built cases
# ------------------------------------------------------------------------------------------


def test_identical_motions_full_coverage_zero_local_diversity():
    motions = [creature(phase=0.7 * i, amp=0.3 + 0.1 * i, yaw=0.4 * i, offset=(i, 0, -i)) for i in range(5)]
    res = anytop_metrics({"Dog": motions}, {"Dog": list(motions)}, {"Dog": PARENTS})
    assert res["coverage"] == 100.0
    assert res["local_diversity"] == pytest.approx(0.0, abs=1e-9)
    assert res["global_diversity"] == pytest.approx(0.0, abs=1e-9)
    assert res["inter_diversity"] > 0
    assert res["coverage_std"] == 0.0  # one character
    ch = res["per_character"]["Dog"]
    assert ch["n_gt"] == ch["n_gen"] == 5
    assert any("clipped" in w for w in ch["warnings"])  # 600 GT frames ask for 6 of the 5 generations


def test_static_generation_against_moving_gt_has_no_coverage():
    t = np.arange(90, dtype=np.float64)
    ang = 2 * np.pi * t / 8  # a full turn every 8 frames: every 15-frame window sweeps the circle
    moving = np.zeros((90, 3, 3))
    moving[:, 1] = np.stack([np.cos(ang), np.sin(ang), 0 * t], -1)
    moving[:, 2] = 2 * moving[:, 1]
    static = np.repeat(moving[:1], 120, axis=0)
    res = anytop_metrics({"Orb": [moving, moving[::-1].copy()]}, {"Orb": [static] * 3}, raw=True)
    assert res["coverage"] < 5.0
    assert res["local_diversity"] > COVERAGE_THRESHOLD
    assert res["inter_diversity"] == 0.0  # identical samples


def test_inter_diversity_zero_for_identical_samples_positive_otherwise():
    gt = [creature(phase=p) for p in (0.0, 1.0, 2.0)]
    same = anytop_metrics({"Dog": gt}, {"Dog": [creature(phase=0.3)] * 4}, {"Dog": PARENTS})
    diff = anytop_metrics({"Dog": gt}, {"Dog": [creature(phase=0.3 + i) for i in range(4)]}, {"Dog": PARENTS})
    assert same["inter_diversity"] == 0.0
    assert diff["inter_diversity"] > 0.01


def _rod(frames: int, spike: float = 0.0) -> np.ndarray:
    """Root at the origin, one joint at (0, 1, 0); every 15th frame the joint moves by ``spike`` in x."""
    m = np.zeros((frames, 2, 3))
    m[:, 1] = [0.0, 1.0, 0.0]
    m[::15, 1, 0] = spike
    return m


def test_coverage_threshold_is_strict_at_exactly_radians_20():
    # Each 15-frame window holds one spiked frame (cost S) and 14 frames of cost 0, so its summed
    # cost is exactly S and its mean exactly fl(S / 15): with S = fl(15 * T) that is T itself.
    spike = 15 * COVERAGE_THRESHOLD
    assert spike / 15 == COVERAGE_THRESHOLD == math.radians(20)
    below = np.nextafter(spike, 0.0)
    assert below / 15 < COVERAGE_THRESHOLD
    gt = {"Rod": [_rod(40)]}
    at = anytop_metrics(gt, {"Rod": [_rod(120, spike)] * 2}, raw=True)
    under = anytop_metrics(gt, {"Rod": [_rod(120, below)] * 2}, raw=True)
    nearest = nearest_window_costs(frame_costs(anytop_features(_rod(40)), anytop_features(_rod(120, spike))))
    assert np.all(nearest == COVERAGE_THRESHOLD)  # every GT window's nearest generated window costs exactly T
    assert at["local_diversity"] == pytest.approx(COVERAGE_THRESHOLD, rel=1e-14)
    assert at["coverage"] == 0.0  # cost == threshold is not covered: strict <
    assert under["coverage"] == 100.0


def test_motions_of_20_frames_or_fewer_are_dropped():
    gt = {"Dog": [creature(20), creature(21, phase=1.0), creature(60, phase=2.0)], "Cat": [creature(60)]}
    gen = {
        "Dog": [creature(120, phase=0.5), creature(20, phase=0.2)],
        "Cat": [creature(20), creature(15)],
        "Eel": [creature(120)],
    }
    res = anytop_metrics(gt, gen, {"Dog": PARENTS, "Cat": PARENTS, "Eel": PARENTS})
    ch = res["per_character"]["Dog"]
    assert (ch["n_gt"], ch["n_gt_dropped"], ch["n_gen"], ch["n_gen_dropped"]) == (2, 1, 1, 1)
    assert res["characters"] == ["Dog"]
    assert set(res["skipped"]) == {"Cat", "Eel"}
    only_short = {"Dog": [creature(20)]}
    with pytest.raises(ValueError, match="no character"):
        anytop_metrics(only_short, only_short, {"Dog": PARENTS})


def test_seeded_runs_are_deterministic_and_order_free(tmp_path):
    gt = {c: [creature(60 + 10 * i, phase=i + k) for i in range(3)] for k, c in enumerate(("Dog", "Cat"))}
    gen = {c: [creature(120, phase=0.4 * i + k, amp=0.5) for i in range(5)] for k, c in enumerate(("Dog", "Cat"))}
    parents = {"Dog": PARENTS, "Cat": PARENTS}
    a = anytop_metrics(gt, gen, parents, repetitions=4, seed=3)
    b = anytop_metrics(dict(reversed(gt.items())), dict(reversed(gen.items())), parents, repetitions=4, seed=3)
    c = anytop_metrics(gt, gen, parents, repetitions=4, seed=4)
    assert a == b
    assert a["characters"] == ["Cat", "Dog"]
    assert a["intra_diversity"] != c["intra_diversity"]  # offsets are drawn from the seed
    # files come back in sorted name order whatever order they were written in
    for name, frames in [("Dog__walk_3", 33), ("Dog__walk_1", 31), ("Dog__walk_2", 32)]:
        np.save(tmp_path / f"{name}.npy", creature(frames))
    assert [m.shape[0] for m in load_motion_dir(tmp_path)["Dog"]] == [31, 32, 33]


def test_normalisation_bone_length_ground_and_facing():
    m = creature(60, yaw=1.1, offset=(5.0, 2.0, -3.0), scale=3.7)
    out, params = anytop_normalise(m, PARENTS, face_joints=FACE_JOINTS)
    assert bone_lengths(out[0], PARENTS).mean() == pytest.approx(HML_AVG_BONELEN, rel=1e-12)
    assert pytest.approx(0.2092, abs=1e-4) == HML_AVG_BONELEN
    assert out[..., 1].min() == pytest.approx(0.0, abs=1e-12)  # lowest joint on the ground
    assert np.allclose(out[0, 0, [0, 2]], 0.0)  # root at the origin on frame 0
    assert facing_yaw(out[:1], FACE_JOINTS)[0] == pytest.approx(0.0, abs=1e-12)  # faces +Z
    assert params.scale_factor == pytest.approx(HML_AVG_BONELEN / (bone_lengths(m[0], PARENTS).mean()))
    travel = out[-1, 0] - out[0, 0]
    assert travel[2] > 0 and abs(travel[0]) < 1e-9  # it walks along +Z now
    # without face joints frame 0 faces along the root's travel: the same result here
    out2, _ = anytop_normalise(m, PARENTS)
    assert np.allclose(out2, out, atol=1e-9)


def test_features_ignore_per_frame_heading_and_position():
    m = creature(60, amp=0.5)
    turned = np.einsum("fab,fjb->fja", _rot_y(np.linspace(0, 3.0, 60)), m) + np.array([4.0, 0.0, -2.0])
    for fj in (None, FACE_JOINTS):
        (f_gt,), (f_gen,) = prepare_character([m], [turned], PARENTS, face_joints=fj)
        assert f_gt.shape == (60, 13, 3)
        assert np.allclose(f_gt, f_gen, atol=1e-9)


def test_parents_required_unless_raw():
    with pytest.raises(ValueError, match="parents"):
        anytop_metrics({"Dog": [creature()]}, {"Dog": [creature()]})


# ------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------


def test_character_rule_and_folder_loading(tmp_path):
    assert character_of("Hound___Attack_470.npy") == "Hound"
    assert character_of("Mousey_m__Walk_1.npy") == "Mousey_m"
    assert character_of("Bat_fly_2.npy") == "Bat"
    assert character_of("Crab.npy") == "Crab"
    assert character_of("Horse/Walk_1.npy") == "Horse"
    (tmp_path / "Horse").mkdir()
    np.save(tmp_path / "Horse" / "b.npy", np.zeros((30, 4, 3)))
    np.save(tmp_path / "Horse" / "a.npy", np.ones((25, 4, 3)))
    np.save(tmp_path / "Bat_fly_1.npy", np.zeros((2, 40, 5, 3)))  # a batch of two motions
    np.save(tmp_path / "Ant_x.npy", np.zeros((40, 5, 13)))  # AnyTop feature file: first 3 channels
    data = load_motion_dir(tmp_path)
    assert list(data) == ["Ant", "Bat", "Horse"]
    assert [m.shape for m in data["Horse"]] == [(25, 4, 3), (30, 4, 3)]
    assert len(data["Bat"]) == 2 and data["Ant"][0].shape == (40, 5, 3)
    np.save(tmp_path / "Bad_1.npy", np.zeros((40, 5)))
    with pytest.raises(ValueError, match="expected"):
        load_motion_dir(tmp_path)


def _row(seq_id: str, category: str, parents: list[int], frames: int, success: bool = True) -> dict:
    j = len(parents)
    pos = np.arange(frames * j * 3, dtype=np.float32).reshape(frames, j, 3) + float(ord(seq_id[0]))
    row = {f.name: None for f in SHARD_SCHEMA}
    row.update(
        id=seq_id,
        dataset="zoo",
        category=category,
        action="walk",
        prompt="",
        fps=30.0,
        frames=frames,
        joints=j,
        joint_names=[f"j{i}" for i in range(j)],
        parents=parents,
        rest_joint_positions=pos[0].tolist(),
        poses=np.zeros((frames, j, 6)).tolist(),
        global_positions=pos.tolist(),
        frame_mse=[0.0] * frames,
        frame_max_error=[0.0] * frames,
        mse=0.0,
        max_error=0.0,
        success=success,
        failure_reason="",
        rig_problems=[],
        rig_method="geometric",
        solver="gd",
        source_sha256="",
        code_version="",
        schema_version=1,
    )
    return row


def test_motions_from_shards(tmp_path):
    import pyarrow.parquet as pq

    chain = [-1, 0, 1]
    rows = [
        _row("b", "dog", chain, 30),
        _row("a", "dog", chain, 25),
        _row("c", "dog", chain, 40, success=False),
        _row("d", "dog", [-1, 0], 22),
        _row("e", "cat", [-1, 0, 0, 1], 21),
    ]
    pq.write_table(rows_to_table(rows[:3]), tmp_path / "part-0.parquet")
    pq.write_table(rows_to_table(rows[3:]), tmp_path / "part-1.parquet")
    motions, parents = motions_from_shards(tmp_path)
    assert list(motions) == ["cat", "dog"]
    assert [m.shape for m in motions["dog"]] == [(25, 3, 3), (30, 3, 3)]  # sorted ids, failed and odd skeleton out
    assert motions["dog"][0][0, 0, 0] == float(ord("a"))
    assert parents["dog"].tolist() == chain and parents["cat"].tolist() == [-1, 0, 0, 1]


# ------------------------------------------------------------------------------------------
# Text control's classifier and AnyTop's reference answers (tasks/evaluation/text_control.py,
# tasks/evaluation_report.py)
# ------------------------------------------------------------------------------------------


def _control_row(category: str, ident: str, action: str, positions: np.ndarray) -> tuple:
    prompt = f"... the action {action}."
    return (category, ident, prompt, positions, np.zeros((len(PARENTS), 6)), tuple(PARENTS), action)


def test_ground_truth_control_tells_distinct_actions_apart_and_not_identical_ones():
    from skelgen4d.tasks.evaluation.text_control import ground_truth_control, pooled_accuracy

    walk = creature(speed=0.02, amp=0.6)
    rows = [
        _control_row("Dog", "a", "walk", walk),
        _control_row("Dog", "b", "idle", creature(speed=0.0, amp=0.05)),
        _control_row("Dog", "c", "run", creature(speed=0.06, amp=0.9, period=12.0)),
        _control_row("Cat", "a", "walk", walk),  # two prompts over one motion: nothing to tell them apart by
        _control_row("Cat", "b", "trot", walk.copy()),
        _control_row("Eel", "a", "swim", walk),  # one action: skipped
    ]
    truth = ground_truth_control(rows, 60)
    assert set(truth) == {"Cat", "Dog"}
    assert truth["Dog"] == {
        "actions": 3,
        "correct": 3,
        "total": 3,
        "accuracy": 1.0,
        "chance": pytest.approx(1 / 3),
        "correct_per_prompt": {"... the action idle.": 1, "... the action run.": 1, "... the action walk.": 1},
        "total_per_prompt": {"... the action idle.": 1, "... the action run.": 1, "... the action walk.": 1},
    }
    assert truth["Cat"]["correct"] == 1 and truth["Cat"]["accuracy"] == 0.5  # the tie goes to the first id
    assert pooled_accuracy(truth, {"Cat", "Dog"}) == pytest.approx(4 / 5)
    assert pooled_accuracy(truth, {"Eel"}) is None


def test_action_accuracy_pools_each_action_over_the_named_characters():
    """Per action: the hits of that action's prompts over their motions, pooled over the named characters
    (each character's prompt names the action through its rows); unnamed characters count nothing."""
    from skelgen4d.tasks.evaluation.text_control import action_accuracy

    still = creature(speed=0.0, amp=0.05)
    rows = [_control_row(c, i, a, still) for c in ("Dog", "Cat", "Eel") for i, a in (("a", "walk"), ("b", "idle"))]
    control = {  # text_control's shape: 2 samples per prompt
        "Dog": {"correct_per_prompt": {"... the action walk.": 2, "... the action idle.": 0}},
        "Cat": {"correct_per_prompt": {"... the action walk.": 1, "... the action idle.": 1}},
        "Eel": {"correct_per_prompt": {"... the action walk.": 2, "... the action idle.": 2}},
    }
    for entry in control.values():
        entry["total_per_prompt"] = dict.fromkeys(entry["correct_per_prompt"], 2)
    per_action = action_accuracy(control, rows, {"Dog", "Cat"})
    assert per_action == {
        "idle": {"correct": 1, "total": 4, "accuracy": 0.25},
        "walk": {"correct": 3, "total": 4, "accuracy": 0.75},
    }
    assert action_accuracy(control, rows, set()) == {}


def test_text_control_reports_each_prompts_feature_log_ratios_to_its_own_reference():
    """A generator that holds the first pose still: every feature of its motions is 0, so each prompt's
    log ratio is ``log(floor / (r + floor))`` against that prompt's own reference ``r``, and the pooled
    ratio per action is its exponential."""
    from skelgen4d.tasks.evaluation.text_control import (
        RATIO_FLOOR,
        feature_ratios,
        motion_features,
        text_control,
    )

    class StandStill:
        def generate_batch(self, first_poses, parents, prompts, frames, temperature, seed):
            return np.repeat(np.asarray(first_poses)[:, None], frames, axis=1)

    walk, idle = creature(speed=0.02, amp=0.6), creature(speed=0.0, amp=0.05)
    rows = [_control_row("Dog", "a", "walk", walk), _control_row("Dog", "b", "idle", idle)]
    control = text_control(StandStill(), rows, 60, samples=2, temperature=0.0, seed=0)
    logs = control["Dog"]["feature_log_ratio_per_prompt"]
    for prompt, motion in (("... the action walk.", walk), ("... the action idle.", idle)):
        reference = motion_features(motion[:60], np.asarray(PARENTS))
        np.testing.assert_allclose(logs[prompt], np.log(RATIO_FLOOR / (reference + RATIO_FLOOR)), rtol=1e-9)
    ratios = feature_ratios(control, rows, {"Dog"})
    assert list(ratios) == ["idle", "walk"] and ratios["walk"]["root speed"] < 0.1  # standing is far below a walk
    np.testing.assert_allclose(list(ratios["walk"].values()), np.exp(logs["... the action walk."]), rtol=1e-5)
    assert feature_ratios(control, rows, set()) == {}


def test_feature_ratios_pool_each_action_geometrically_over_the_named_characters():
    from skelgen4d.tasks.evaluation.text_control import FEATURE_NAMES, feature_ratios

    still = creature(speed=0.0, amp=0.05)
    rows = [_control_row(c, i, a, still) for c in ("Dog", "Cat", "Eel") for i, a in (("a", "walk"), ("b", "idle"))]
    control = {
        "Dog": {"feature_log_ratio_per_prompt": {"... the action walk.": [np.log(4.0)] * 10}},
        "Cat": {
            "feature_log_ratio_per_prompt": {"... the action walk.": [0.0] * 10, "... the action idle.": [1.0] * 10}
        },
        "Eel": {"feature_log_ratio_per_prompt": {"... the action walk.": [9.0] * 10}},
        "Ant": {"correct_per_prompt": {}},  # a ground-truth entry: no ratios
    }
    ratios = feature_ratios(control, rows, {"Dog", "Cat", "Ant"})
    assert list(ratios) == ["idle", "walk"] and list(ratios["walk"]) == list(FEATURE_NAMES)
    assert ratios["walk"]["root speed"] == pytest.approx(2.0)  # sqrt(4 * 1)
    assert ratios["idle"]["pace max"] == pytest.approx(np.e)


def test_pair_accuracy_pools_the_named_character_prompt_pairs_only():
    from skelgen4d.tasks.evaluation.text_control import pair_accuracy, pooled_accuracy

    control = {  # text_control's shape: 2 samples per prompt
        "Dog": {"actions": 2, "correct": 3, "total": 4, "correct_per_prompt": {"walk": 2, "run": 1}},
        "Cat": {"actions": 2, "correct": 0, "total": 4, "correct_per_prompt": {"walk": 0, "idle": 0}},
    }
    assert pair_accuracy(control, {("Dog", "walk"), ("Cat", "walk")}) == pytest.approx(2 / 4)
    assert pair_accuracy(control, {("Dog", "run")}) == pytest.approx(1 / 2)
    assert pair_accuracy(control, {("Dog", "swim"), ("Eel", "walk")}) is None
    every = {(c, p) for c, e in control.items() for p in e["correct_per_prompt"]}
    assert pair_accuracy(control, every) == pooled_accuracy(control, {"Dog", "Cat"}) == pytest.approx(3 / 8)


def test_anytop_reference_answers_ground_truth_is_the_ceiling_and_holding_still_covers_less():
    from skelgen4d.tasks.evaluation import ShardCharacter
    from skelgen4d.tasks.evaluation_report import EvaluationConfig, hold_first_pose, reference_figures

    def character(motions, parents=PARENTS):
        n = len(motions)
        joints = len(parents)
        return ShardCharacter(parents, [str(i) for i in range(n)], [""] * n, motions, [np.zeros((joints, 6))] * n)

    t = np.arange(90, dtype=np.float64)
    ang = 2 * np.pi * t / 8  # a chain spinning a full turn every 8 frames: far from any still pose
    spin = np.zeros((90, 3, 3))
    spin[:, 1] = np.stack([np.cos(ang), np.sin(ang), 0 * t], -1)
    spin[:, 2] = 2 * spin[:, 1]
    characters = {
        "Dog": character([creature(phase=0.5 * i, amp=0.5) for i in range(2)]),  # legs swing: a still pose covers
        "Orb": character([spin], parents=np.array([-1, 0, 1])),
    }
    config = EvaluationConfig(samples=4, frames=60, repetitions=2, raw=True)  # positions in AnyTop's units
    held = hold_first_pose(characters, config)
    assert [m.shape for m in held["Dog"]] == [(60, 14, 3)] * 4
    assert np.array_equal(held["Dog"][1][-1], characters["Dog"].positions[1][0].astype(np.float32))
    figures = reference_figures(characters, config, {"all": {"Dog", "Orb"}, "seen": {"Dog"}, "unseen": {"Orb"}})
    assert all(figures[s]["ground_truth_coverage"] == 100.0 for s in figures)
    assert figures["all"]["ground_truth_local_diversity"] == pytest.approx(0.0, abs=1e-9)
    assert figures["seen"]["hold_first_pose_local_diversity"] > 0.0
    # Holding still does not cover a spinning chain; the split figures are the means of their characters'
    assert figures["unseen"]["hold_first_pose_coverage"] < 5.0
    assert figures["all"]["hold_first_pose_coverage"] == pytest.approx(
        (figures["seen"]["hold_first_pose_coverage"] + figures["unseen"]["hold_first_pose_coverage"]) / 2
    )


def test_text_control_window_covers_the_zoos_walk_off():
    """Every demo-zoo 'idle to walk' clip has left its idle inside text control's default window (with a
    second to spare), so its reference differs from the idle's: at 60 frames some had not, and the data
    itself was then classified right 0 times out of 7 on that action."""
    from skelgen4d.tasks.evaluation_report import EvaluationConfig
    from skelgen4d.tasks.zoo import make_zoo

    window = EvaluationConfig().control_frames
    walk_offs = []
    for seed in range(3):
        for creature in make_zoo(seed=seed, count=10, vertices=200, seconds=4.0):
            clip = creature.motions.get("idle_to_walk")
            if clip is None:
                continue
            root = clip.local_translations[:, 0, [0, 2]]
            moving = np.linalg.norm(root - root[0], axis=-1) > 1e-3 * np.ptp(creature.rig.rest_vertices, axis=0).max()
            walk_offs.append(int(np.argmax(moving)) if moving.any() else len(root))
    assert len(walk_offs) >= 9
    assert max(walk_offs) + 30 <= window, walk_offs
    assert max(walk_offs) > 60  # the old 60-frame window ended before some walk-offs
