"""The evaluation report: stage-1 figures, stage-2 figures with the Motion-GRPO reward terms, and
AnyTop's metrics of motions the trained generator makes for the dataset's characters.

Protocol for the AnyTop part (as in the paper, which generates for the test characters): for each
character (shard ``category``, on its most common skeleton) the generator is conditioned on the
first pose ``P_1`` and the prompt of that character's sequences in turn and draws ``samples``
motions of ``frames`` frames; the character's fitted pseudo-skeletons are the ground truth. Both
sides are global joint positions in the frame-0 unit cube, then go through AnyTop's own
normalisation in :func:`~skelgen4d.tasks.evaluation.anytop_metrics`.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel

from ..data_schemas.atomic import write_text_atomic
from ..data_schemas.errors import InputError
from .animate import find_generator
from .evaluation import METRICS, ShardCharacter, anytop_metrics, bone_lengths, characters_from_shards, successful_rows
from .training import (
    STAGE_CHECKPOINTS,
    MotionGenerator,
    finished_result,
    load_checkpoint,
    positions_from_poses,
    unseen_categories,
)

# Motion-GRPO reward terms (DESIGN.md: smoothness, dynamics, bone-length consistency, their sum) and
# the KL to the reference policy, each before and after fine-tuning where the stage records both.
GRPO_TERMS = ("reward", "greedy_reward", "smooth", "dyn", "bone")
GRPO_GROUND_TRUTH = {
    "reward": "gt_reward",
    "smooth": "gt_reward_smooth",
    "dyn": "gt_reward_dyn",
    "bone": "gt_reward_bone",
}  # the fitted data's own rewards


# The stage-2 figures the report's table shows, each for seen and unseen creatures.
STAGE2_ROWS = {
    "ae": (
        "ae_floor_pose_error",
        "repeat_last_pose_error",
        "const_velocity_pose_error",
        "mean_pose_pose_error",
        "floor_over_repeat_last",
    ),
    "transformer": (
        "next_frame_pose_error",
        "next_frame_repeat_last_pose_error",
        "next_frame_const_velocity_pose_error",
        "next_frame_over_best_baseline",
        "rollout_pose_error",
        "rollout_repeat_last_pose_error",
        "rollout_const_velocity_pose_error",
        "rollout_mean_pose_pose_error",
        "rollout_over_best_baseline",
        "next_frame_position_error",
        "rollout_position_error",
    ),
}


class EvaluationConfig(BaseModel, frozen=True):
    """How many motions to generate per character and how to score them (AnyTop's defaults)."""

    samples: int = 20
    frames: int = 120
    temperature: float = 1.0
    repetitions: int = 10
    seed: int = 0
    raw: bool = False
    control_samples: int = 2  # generated motions per (character, action) for text control
    control_frames: int = 60


def generate_for_characters(
    generator: MotionGenerator, characters: dict[str, ShardCharacter], config: EvaluationConfig
) -> dict[str, list[np.ndarray]]:
    """``config.samples`` generated motions per character, conditioned on its sequences in turn.

    Returns
    -------
    character -> list of (frames, J, 3) float32 global joint positions.
    """
    out: dict[str, list[np.ndarray]] = {}
    for name, character in characters.items():
        n = len(character.ids)
        per_condition = [len(range(i, config.samples, n)) for i in range(n)]
        motions: list[np.ndarray] = []
        for i, count in enumerate(per_condition):
            if count == 0:
                continue
            poses = generator.generate(
                character.first_poses[i],
                character.parents,
                character.prompts[i],
                config.frames,
                temperature=config.temperature,
                seed=config.seed + i,
                samples=count,
            )  # (count, frames, J, 6)
            positions = positions_from_poses(torch.as_tensor(poses), character.parents).numpy()  # (count, frames, J, 3)
            motions.extend(np.asarray(p, dtype=np.float32) for p in positions)
        out[name] = motions
    return out


def motion_features(positions: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """The motion-feature vector that text control classifies by, comparable across skeletons.

    positions (T, J, 3) global joint positions -> (10,) in units of the skeleton's mean bone length
    (frame 1): the root's mean horizontal speed per frame and the std of its height, then the
    quartiles and maximum over joints of each joint's swing (std over time of its root-relative
    position) and of its pace (mean root-relative speed per frame). Distances are Euclidean.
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


def text_control(generator: MotionGenerator, rows: list, config: EvaluationConfig) -> dict[str, dict]:
    """For each character and each of its actions (distinct prompts), generate motions from one common
    first pose and skeleton (the character's first sequence's, so only the prompt differs) and
    classify each by the nearest ground-truth sequence of that character, on whatever skeleton that
    sequence was fitted with (:func:`motion_features`, Euclidean).

    rows : :func:`~skelgen4d.tasks.evaluation.successful_rows`. Returns character -> {actions,
    correct, total, accuracy, chance}; characters with one action are skipped (nothing to tell apart).
    """
    out: dict[str, dict] = {}
    for name in sorted({r[0] for r in rows}):
        mine = sorted((r for r in rows if r[0] == name), key=lambda r: r[1])
        actions = sorted({r[2] for r in mine})
        if len(actions) < 2:
            continue
        feats = np.stack([motion_features(r[3], np.asarray(r[5])) for r in mine])
        parents, first = np.asarray(mine[0][5]), mine[0][4]
        correct = total = 0
        for k, prompt in enumerate(actions):
            poses = generator.generate(
                first,
                parents,
                prompt,
                config.control_frames,
                temperature=config.temperature,
                seed=config.seed + 1000 + k,
                samples=config.control_samples,
            )
            positions = positions_from_poses(torch.as_tensor(poses), parents).numpy()
            for motion in positions:
                nearest = int(np.argmin(np.linalg.norm(feats - motion_features(motion, parents), axis=1)))
                correct += int(mine[nearest][2] == prompt)
                total += 1
        out[name] = {
            "actions": len(actions),
            "correct": correct,
            "total": total,
            "accuracy": correct / max(total, 1),
            "chance": 1.0 / len(actions),
        }
    return out


def _pooled_accuracy(per_character: dict[str, dict], names: set[str]) -> float | None:
    rows = [v for k, v in per_character.items() if k in names]
    total = sum(r["total"] for r in rows)
    return sum(r["correct"] for r in rows) / total if total else None


def held_out_creatures(checkpoints: str | os.PathLike[str], categories: list[str]) -> set[str]:
    """The categories the training run held out whole (its transformer config's ``unseen_creatures``)."""
    path = Path(checkpoints) / STAGE_CHECKPOINTS["transformer"]
    count = int(load_checkpoint(path)["config"].get("unseen_creatures", 0)) if path.exists() else 0
    return unseen_categories(categories, count)


def stage1_figures(data_root: str | os.PathLike[str]) -> dict:
    """The last dataset run's success rates and reconstruction errors (``reports/report.json``)."""
    path = Path(data_root) / "reports" / "report.json"
    if not path.exists():
        raise InputError(data_root, "no dataset report (reports/report.json): run 'skelgen4d dataset run' first")
    report = json.loads(path.read_text())
    return {
        k: report[k]
        for k in ("run_id", "config", "overall", "per_dataset", "per_category", "failure_reasons", "mse_quantiles")
    }


def stage2_figures(checkpoints: str | os.PathLike[str]) -> dict:
    """Validation figures of each finished training stage, and the GRPO reward terms."""
    root = Path(checkpoints)
    stages = {stage: finished_result(root / rel) for stage, rel in STAGE_CHECKPOINTS.items()}
    stages = {stage: result["metrics"] for stage, result in stages.items() if result is not None}
    if "transformer" not in stages:
        raise InputError(root, "no finished transformer stage here: run 'skelgen4d train' first")
    figures: dict = {"stages": stages}
    grpo = stages.get("grpo")
    if grpo is not None:
        terms = {
            t: {
                "before": grpo.get(f"{t}_before"),
                "after": grpo.get(f"{t}_after"),
                "ground_truth": grpo.get(GRPO_GROUND_TRUTH[t]) if t in GRPO_GROUND_TRUTH else None,
            }
            for t in GRPO_TERMS
        }
        figures["grpo_rewards"] = terms
        figures["grpo_kl"] = grpo.get("kl")
    return figures


def evaluation_report(
    data_root: str | os.PathLike[str],
    checkpoints: str | os.PathLike[str],
    config: EvaluationConfig = EvaluationConfig(),
    device: str = "auto",
) -> dict:
    """Stage-1 figures, stage-2 figures and AnyTop's metrics in one JSON-ready dict."""
    start = time.perf_counter()
    report: dict = {"data_root": str(data_root), "checkpoints": str(checkpoints), "config": config.model_dump()}
    report["stage1"] = stage1_figures(data_root)
    report["stage2"] = stage2_figures(checkpoints)
    generator_path = find_generator(checkpoints)
    characters = characters_from_shards(data_root)
    if not characters:
        raise InputError(data_root, "the shards hold no successful sequence to evaluate against")
    generator = MotionGenerator(generator_path, device=device)
    unseen = held_out_creatures(checkpoints, list(characters))
    generated = generate_for_characters(generator, characters, config)
    splits = {"all": set(characters)}
    if unseen:
        splits.update(seen=set(characters) - unseen, unseen=unseen)
    anytop: dict = {"generator": str(generator_path)}
    for split, names in splits.items():
        if not names:
            continue
        metrics = anytop_metrics(
            {c: characters[c].positions for c in sorted(names)},
            {c: generated[c] for c in sorted(names)},
            {c: characters[c].parents for c in sorted(names)},
            raw=config.raw,
            repetitions=config.repetitions,
            seed=config.seed,
        )
        for name, values in metrics["per_character"].items():
            values["gt_motions"] = len(characters[name].ids)
            values["generated_motions"] = len(generated[name])
        if split == "all":
            anytop.update(metrics)  # every character: the top-level figures
        else:
            anytop[split] = {m: metrics[m] for m in METRICS} | {f"{m}_std": metrics[f"{m}_std"] for m in METRICS}
    report["anytop"] = anytop
    control = text_control(generator, successful_rows(data_root), config)
    chance = [v["chance"] for v in control.values()]
    report["text_control"] = {
        "action_accuracy": _pooled_accuracy(control, set(characters) - unseen),
        "unseen_action_accuracy": _pooled_accuracy(control, unseen),
        "chance": float(np.mean(chance)) if chance else None,
        "unseen_creatures": sorted(unseen),
        "per_character": control,
        "feature": "root speed and height std, quartiles and maximum of the joints' root-relative swing and "
        "speed, in mean bone lengths; nearest ground-truth sequence of the same character (Euclidean)",
    }
    report["seconds"] = time.perf_counter() - start
    return report


def summary(report: dict) -> dict:
    """The headline figures of a report: stage-1 success rate and MSE, GRPO reward, AnyTop means."""
    grpo = report["stage2"].get("grpo_rewards", {}).get("reward", {})
    return {
        "success_rate": report["stage1"]["overall"]["success_rate"],
        "mse_p50": report["stage1"]["mse_quantiles"].get("p50"),
        "grpo_reward_before": grpo.get("before"),
        "grpo_reward_after": grpo.get("after"),
        "anytop": {m: report["anytop"][m] for m in METRICS},
        "text_control": {k: report["text_control"][k] for k in ("action_accuracy", "unseen_action_accuracy", "chance")},
    }


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value)


def report_markdown(report: dict) -> str:
    """The report as markdown: stage 1, the stage-2 table (seen/unseen), GRPO terms, AnyTop, text control."""
    s1, s2, at = report["stage1"], report["stage2"], report["anytop"]
    o = s1["overall"]
    lines = [
        "# skelgen4d evaluation",
        "",
        "## Stage 1: pseudo-skeleton fitting",
        "",
        f"Dataset run `{s1['run_id']}` (rig {s1['config']['rig']}, solver {s1['config']['solver']}): "
        f"**{o['succeeded']} / {o['total']} succeeded ({100 * o['success_rate']:.1f}%)**; "
        f"valid rig {100 * o['valid_rig_rate']:.1f}% (criterion i), "
        f"MSE below {s1['config']['success_mse']:g}: {100 * o['error_below_threshold_rate']:.1f}% (criterion ii).",
        "",
        "| scope | total | succeeded | success rate | valid rig | error below threshold |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for scope, r in [("overall", o)] + list(s1["per_dataset"].items()) + list(s1["per_category"].items()):
        lines.append(
            f"| {scope} | {r['total']} | {r['succeeded']} | {100 * r['success_rate']:.1f}% "
            f"| {100 * r['valid_rig_rate']:.1f}% | {100 * r['error_below_threshold_rate']:.1f}% |"
        )
    if s1["mse_quantiles"]:
        q = s1["mse_quantiles"]
        lines += [
            "",
            "Reconstruction MSE (frame-0 unit cube): " + ", ".join(f"{k} {v:.3g}" for k, v in q.items()) + ".",
        ]
    if s1["failure_reasons"]:
        lines += ["", "| failure reason | count |", "|---|---:|"] + [
            f"| {k} | {v} |" for k, v in s1["failure_reasons"].items()
        ]
    lines += [
        "",
        "## Stage 2: models against the trivial answers",
        "",
        "Pose error: MSE in per-channel normalised pose units; seen = held-out sequences of training "
        "creatures, unseen = creatures held out whole.",
        "",
        "| figure | seen | unseen |",
        "|---|---:|---:|",
    ]
    for stage, names in STAGE2_ROWS.items():
        metrics = s2["stages"].get(stage, {})
        for name in names:
            seen, unseen = metrics.get(f"val_{name}"), metrics.get(f"unseen_{name}")
            if seen is not None or unseen is not None:
                lines.append(f"| {stage}: {name} | {_fmt(seen)} | {_fmt(unseen)} |")
    if "grpo_rewards" in s2:
        lines += [
            "",
            "### Motion-GRPO reward terms",
            "",
            "| term | before | after | ground truth |",
            "|---|---:|---:|---:|",
        ]
        lines += [
            f"| {t} | {_fmt(v['before'])} | {_fmt(v['after'])} | {_fmt(v['ground_truth'])} |"
            for t, v in s2["grpo_rewards"].items()
        ]
        lines += ["", f"KL to the reference policy after fine-tuning: {_fmt(s2['grpo_kl'])}."]
    c = report["config"]
    lines += [
        "",
        "## AnyTop metrics of generated motions",
        "",
        f"{c['samples']} samples of {c['frames']} frames per character (temperature {c['temperature']:g}), "
        f"{c['repetitions']} repetitions, "
        f"generator `{Path(at['generator']).name}`; ground truth: the character's fitted pseudo-skeletons.",
        "",
        "| character | GT motions | " + " | ".join(METRICS) + " |",
        "|---|---:|" + "---:|" * len(METRICS),
    ]
    for name, v in at["per_character"].items():
        lines.append(f"| {name} | {v['gt_motions']} | " + " | ".join(_fmt(v[m]) for m in METRICS) + " |")
    lines.append("| **mean ± std** | | " + " | ".join(f"{at[m]:.4g} ± {at[m + '_std']:.3g}" for m in METRICS) + " |")
    for split in ("seen", "unseen"):
        if split in at:
            lines.append(
                f"| **{split} creatures** | | "
                + " | ".join(f"{at[split][m]:.4g} ± {at[split][m + '_std']:.3g}" for m in METRICS)
                + " |"
            )
    if at["skipped"]:
        lines += ["", "Skipped: " + "; ".join(f"{k} ({v})" for k, v in at["skipped"].items()) + "."]
    tc = report.get("text_control")
    if tc:
        lines += [
            "",
            "## Text control",
            "",
            f"Each character's actions generated from one common first pose and classified by the nearest ground-truth "
            f"sequence of that character ({tc['feature']}): "
            f"action accuracy {_fmt(tc['action_accuracy'])} on seen creatures, "
            f"{_fmt(tc['unseen_action_accuracy'])} on unseen ones (chance {_fmt(tc['chance'])}).",
            "",
            "| character | actions | correct / total | accuracy |",
            "|---|---:|---:|---:|",
        ]
        lines += [
            f"| {name}{' (unseen)' if name in tc['unseen_creatures'] else ''} | {v['actions']} "
            f"| {v['correct']} / {v['total']} | {_fmt(v['accuracy'])} |"
            for name, v in tc["per_character"].items()
        ]
    return "\n".join(lines) + "\n"


def write_evaluation_report(out_dir: str | os.PathLike[str], report: dict) -> tuple[Path, Path]:
    """``evaluation.json`` and ``evaluation.md`` under ``out_dir``, written atomically."""
    out = Path(out_dir)
    write_text_atomic(out / "evaluation.json", json.dumps(report, indent=1))
    write_text_atomic(out / "evaluation.md", report_markdown(report))
    return out / "evaluation.json", out / "evaluation.md"
