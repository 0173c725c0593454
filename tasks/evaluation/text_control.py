"""Text control: does the prompt choose the action? Motions are classified by the nearest
ground-truth sequence of the same character, by a skeleton-independent motion-feature distance.

References are each ground-truth sequence's first ``frames`` frames: the window a generated motion
of ``frames`` frames from a first pose covers (the features depend on the window's length: with
whole sequences as references, 60-frame windows of the data itself were classified right only 17
times out of 22 on the demo's data, against 22 with equal windows). The window must be long enough
for a clip's action to show: a transition such as 'idle to walk' that has not left the idle by the
window's end has the idle's reference. The ceiling a generator can reach is the accuracy of the data
itself (:func:`ground_truth_control`): each sequence's last ``frames`` frames are classified against
every reference of its character. Those frames are disjoint from the sequence's own reference only
when the clip is at least twice the window; for shorter clips they overlap it (wholly when the clip
is no longer than the window), and the ceiling then says that the references tell the actions apart.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import torch

from .normalise import bone_lengths

FEATURE = (
    "root speed and height std, quartiles and maximum of the joints' root-relative swing and speed, in mean "
    "bone lengths; nearest ground-truth sequence of the same character (Euclidean), references the sequences' "
    "first frames of the generated length"
)

FEATURE_NAMES = (
    "root speed",
    "height std",
    "swing q25",
    "swing q50",
    "swing q75",
    "swing max",
    "pace q25",
    "pace q50",
    "pace q75",
    "pace max",
)
# Added to both sides of a feature ratio (mean bone lengths): a thousandth of a bone is below what a
# viewer sees, and a still reference (an idle's root speed, 0.001-0.003) keeps the ratio finite.
RATIO_FLOOR = 1e-3

Row = tuple[str, str, str, np.ndarray, np.ndarray, tuple[int, ...], str]  # successful_rows' entries


def motion_features(positions: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """The motion-feature vector that text control classifies by, comparable across skeletons.

    positions (T, J, 3) global joint positions -> (10,) in units of the skeleton's mean bone length
    (frame 1): the root's mean horizontal speed per frame and the std of its height, then the
    quartiles and maximum over joints of each joint's swing (std over time of its root-relative
    position) and of its pace (mean root-relative speed per frame), named by :data:`FEATURE_NAMES`.
    Distances are Euclidean.
    """
    x = np.asarray(positions, dtype=np.float64)
    parents = np.asarray(parents)
    scale = max(float(np.mean(bone_lengths(x[0], parents))) if len(parents) > 1 else 1.0, 1e-6)
    root = x[:, 0]
    rel = x - root[:, None]
    moving = len(x) > 1
    speed = np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=-1).mean() if moving else 0.0
    swing = np.sqrt(((rel - rel.mean(0)) ** 2).sum(-1).mean(0))  # (J,)
    pace = np.linalg.norm(np.diff(rel, axis=0), axis=-1).mean(0) if moving else np.zeros(x.shape[1])
    q = (25, 50, 75, 100)
    return np.concatenate([[speed, root[:, 1].std()], np.percentile(swing, q), np.percentile(pace, q)]) / scale


def _characters(rows: list[Row]) -> dict[str, list[Row]]:
    """Character -> its rows in id order, for characters with at least two actions (distinct prompts)."""
    out = {}
    for name in sorted({r[0] for r in rows}):
        mine = sorted((r for r in rows if r[0] == name), key=lambda r: r[1])
        if len({r[2] for r in mine}) >= 2:
            out[name] = mine
    return out


def _references(mine: list[Row], frames: int) -> np.ndarray:
    """(S, 10) features of each sequence's first ``frames`` frames."""
    return np.stack([motion_features(r[3][:frames], np.asarray(r[5])) for r in mine])


def _nearest_action(refs: np.ndarray, mine: list[Row], features: np.ndarray) -> str:
    return mine[int(np.argmin(np.linalg.norm(refs - features, axis=1)))][2]


def _entry(actions: int, correct: int, total: int) -> dict:
    return {
        "actions": actions,
        "correct": correct,
        "total": total,
        "accuracy": correct / max(total, 1),
        "chance": 1.0 / actions,
    }


def ground_truth_control(rows: list[Row], frames: int) -> dict[str, dict]:
    """The data's own text-control accuracy, the ceiling of a generator's.

    rows : :func:`~skelgen4d.tasks.evaluation.successful_rows`; frames : the generated length. Each
    sequence's last ``frames`` frames are classified against the first ``frames`` frames of every
    sequence of its character. Returns character -> {actions, correct, total, accuracy, chance,
    correct_per_prompt, total_per_prompt}.
    """
    out: dict[str, dict] = {}
    for name, mine in _characters(rows).items():
        refs = _references(mine, frames)
        hits = [_nearest_action(refs, mine, motion_features(r[3][-frames:], np.asarray(r[5]))) == r[2] for r in mine]
        counts = Counter(r[2] for r in mine)
        per_prompt = Counter(r[2] for r, hit in zip(mine, hits) if hit)
        out[name] = _entry(len(counts), int(sum(hits)), len(hits)) | {
            "correct_per_prompt": {p: per_prompt[p] for p in sorted(counts)},
            "total_per_prompt": dict(sorted(counts.items())),
        }
    return out


def text_control(generator, rows: list[Row], frames: int, samples: int, temperature: float, seed: int) -> dict:
    """For each character and each of its actions (distinct prompts), generate ``samples`` motions of
    ``frames`` frames from one common first pose and skeleton (the character's first sequence's, so
    only the prompt differs; one batch per character) and classify each by the nearest reference of
    that character.

    generator : a :class:`~skelgen4d.tasks.training.MotionGenerator`; rows :
    :func:`~skelgen4d.tasks.evaluation.successful_rows`. Returns character -> {actions, correct,
    total, accuracy, chance, correct_per_prompt, total_per_prompt, feature_log_ratio_per_prompt};
    the last is each prompt's mean over its motions of ``log((f + floor) / (r + floor))`` per feature,
    ``r`` the features of the prompt's own reference (its first sequence), ``floor``
    :data:`RATIO_FLOOR`: which features a generated action gets wrong, and by how much. Characters
    with one action are skipped (nothing to tell apart).
    """
    from ..training import positions_from_poses

    out: dict[str, dict] = {}
    for name, mine in _characters(rows).items():
        actions = sorted({r[2] for r in mine})
        refs = _references(mine, frames)
        parents, first = np.asarray(mine[0][5]), mine[0][4]
        asked = [prompt for prompt in actions for _ in range(samples)]  # every action's samples in one batch
        poses = generator.generate_batch(
            np.repeat(np.asarray(first)[None], len(asked), axis=0), parents, asked, frames, temperature, seed + 1000
        )
        motions = positions_from_poses(torch.as_tensor(poses), parents).numpy()
        own = {prompt: refs[[r[2] for r in mine].index(prompt)] for prompt in actions}  # (10,) each
        per_prompt = dict.fromkeys(actions, 0)
        log_ratios: dict[str, list[np.ndarray]] = {prompt: [] for prompt in actions}
        for prompt, motion in zip(asked, motions):
            features = motion_features(motion, parents)
            per_prompt[prompt] += int(_nearest_action(refs, mine, features) == prompt)
            log_ratios[prompt].append(np.log((features + RATIO_FLOOR) / (own[prompt] + RATIO_FLOOR)))
        correct = int(sum(per_prompt.values()))
        out[name] = _entry(len(actions), correct, samples * len(actions)) | {
            "correct_per_prompt": per_prompt,
            "total_per_prompt": dict.fromkeys(actions, samples),
            "feature_log_ratio_per_prompt": {p: np.mean(v, axis=0).tolist() for p, v in log_ratios.items()},
        }
    return out


def pair_accuracy(per_character: dict[str, dict], pairs: set[tuple[str, str]]) -> float | None:
    """Correct over total pooled over the (character, prompt) ``pairs`` of :func:`text_control`'s
    result (None when none was classified), e.g. the pairs training saw apart from the held-out ones."""
    correct = total = 0
    for name, entry in per_character.items():
        samples = entry["total"] // max(entry["actions"], 1)
        for prompt, hits in entry.get("correct_per_prompt", {}).items():
            if (name, prompt) in pairs:
                correct, total = correct + hits, total + samples
    return correct / total if total else None


def _actions_of_prompts(rows: list[Row]) -> dict[tuple[str, str], str]:
    """(character, prompt) -> the rows' ``action`` (the prompt itself where a row names none)."""
    return {(r[0], r[2]): r[6] or r[2] for r in rows}


def action_accuracy(per_character: dict[str, dict], rows: list[Row], names: set[str]) -> dict[str, dict]:
    """Correct over total per action (the rows' ``action``; the prompt itself where a row names none),
    pooled over the characters in ``names``: which actions the prompt chooses and which it does not.

    per_character : :func:`text_control`'s or :func:`ground_truth_control`'s result. Returns action ->
    {correct, total, accuracy}, actions sorted.
    """
    action_of = _actions_of_prompts(rows)
    correct: Counter = Counter()
    total: Counter = Counter()
    for name, entry in per_character.items():
        if name not in names:
            continue
        for prompt, n in entry.get("total_per_prompt", {}).items():
            action = action_of.get((name, prompt), prompt)
            correct[action] += entry["correct_per_prompt"].get(prompt, 0)
            total[action] += n
    return {a: {"correct": correct[a], "total": total[a], "accuracy": correct[a] / total[a]} for a in sorted(total)}


def feature_ratios(per_character: dict[str, dict], rows: list[Row], names: set[str]) -> dict[str, dict[str, float]]:
    """Generated over reference features per action (the rows' ``action``, as :func:`action_accuracy`),
    pooled over the characters in ``names``: the geometric mean over their prompts of that action of
    :func:`text_control`'s ``feature_log_ratio_per_prompt``. Returns action -> {feature name: ratio}
    (1: the generated motions have the data's value), actions sorted; characters without the entry
    (a :func:`ground_truth_control` result) add nothing.
    """
    action_of = _actions_of_prompts(rows)
    pooled: dict[str, list[np.ndarray]] = {}
    for name, entry in per_character.items():
        if name not in names:
            continue
        for prompt, logs in entry.get("feature_log_ratio_per_prompt", {}).items():
            pooled.setdefault(action_of.get((name, prompt), prompt), []).append(np.asarray(logs))
    return {a: dict(zip(FEATURE_NAMES, np.exp(np.mean(v, axis=0)).tolist())) for a, v in sorted(pooled.items())}


def pooled_accuracy(per_character: dict[str, dict], names: set[str]) -> float | None:
    """Correct over total, pooled over the characters in ``names`` (None when none was classified)."""
    rows = [v for k, v in per_character.items() if k in names]
    total = sum(r["total"] for r in rows)
    return sum(r["correct"] for r in rows) / total if total else None
