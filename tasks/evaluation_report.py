"""The evaluation report: stage-1 figures, stage-2 figures with the Motion-GRPO reward terms, and
AnyTop's metrics of motions the trained generator makes for the dataset's characters.

Protocol for the AnyTop part (as in the paper, which generates for the test characters): for each
character (shard ``category``, on its most common skeleton) the generator is conditioned on the
first pose ``P_1`` and the prompt of that character's sequences in turn and draws ``samples``
motions of ``frames`` frames; the character's fitted pseudo-skeletons are the ground truth. Both
sides are global joint positions in the frame-0 unit cube, then go through AnyTop's own
normalisation in :func:`~skelgen4d.tasks.evaluation.anytop_metrics`. Beside them, per split, the
same metrics of the ground truth against itself (the sanity ceiling: coverage 100, local diversity 0)
and of the trivial answer that holds each sequence's first pose for ``frames`` frames.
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
from ..data_schemas.hashing import digest
from ..models.device import resolve_device
from .animate import find_generator
from .evaluation import (
    METRICS,
    ShardCharacter,
    anytop_metrics,
    characters_from_rows,
    successful_rows,
)
from .evaluation.text_control import (
    FEATURE,
    RATIO_FLOOR,
    action_accuracy,
    feature_ratios,
    ground_truth_control,
    pair_accuracy,
    pooled_accuracy,
    text_control,
)
from .training import (
    CODE_VERSION,
    STAGE_CHECKPOINTS,
    MotionGenerator,
    finished_result,
    load_checkpoint,
    positions_from_poses,
    shard_files,
    shards_fingerprint,
    split_of,
    unseen_categories,
)

# What generation and scoring compute, beyond the training code's version: a change here refreshes the
# cached model figures of unchanged checkpoints (eval-2: rollout windows slide 8 frames at a time;
# eval-3: text control records its window, samples and temperature).
EVALUATION_VERSION = "eval-3"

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
        "prompt_reliance_early",
        "prompt_reliance",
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
    # Text control: motions per (character, action), and their length. 4 s, as the rollouts and the
    # held-out animation: in 60 frames half the zoo's 'idle to walk' clips have not left the idle yet,
    # so their reference equals the idle's and the data itself scored 0 of 7 there. 8 samples: at 2
    # the seen accuracy's standard error is about 0.06, the size of most differences measured.
    control_samples: int = 8
    control_frames: int = 120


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
        conditions = sorted(i % len(character.ids) for i in range(config.samples))  # its sequences in turn
        poses = generator.generate_batch(
            np.stack([character.first_poses[i] for i in conditions]),
            character.parents,
            [character.prompts[i] for i in conditions],
            config.frames,
            temperature=config.temperature,
            seed=config.seed,
        )  # (samples, frames, J, 6), one batch per character
        positions = positions_from_poses(torch.as_tensor(poses), character.parents).numpy()  # (samples, frames, J, 3)
        out[name] = [np.asarray(p, dtype=np.float32) for p in positions]
    return out


def hold_first_pose(characters: dict[str, ShardCharacter], config: EvaluationConfig) -> dict[str, list[np.ndarray]]:
    """The trivial generator for AnyTop's metrics: ``config.samples`` motions per character, each the
    first frame of the character's sequences in turn, held for ``config.frames`` frames.

    Returns character -> list of (frames, J, 3) float32.
    """
    return {
        name: [
            np.repeat(ch.positions[i % len(ch.ids)][:1], config.frames, axis=0).astype(np.float32)
            for i in range(config.samples)
        ]
        for name, ch in characters.items()
    }


def split_means(run: dict, names: set[str]) -> dict:
    """Mean and std over the characters in ``names`` of one :func:`anytop_metrics` run's per-character
    values (a split's figures: its characters' values are those of the run over all characters)."""
    per = [run["per_character"][c] for c in sorted(names) if c in run["per_character"]]
    out: dict = {}
    for metric in METRICS:
        values = [v[metric] for v in per]
        out[metric] = float(np.mean(values)) if values else None
        out[f"{metric}_std"] = float(np.std(values)) if values else None
    return out


def reference_figures(
    characters: dict[str, ShardCharacter], config: EvaluationConfig, splits: dict[str, set[str]]
) -> dict[str, dict]:
    """Coverage and local diversity of the ground truth itself and of holding the first pose, per split
    (means over the split's characters of the per-character values of one run over all characters)."""
    gt = {c: ch.positions for c, ch in characters.items()}
    parents = {c: ch.parents for c, ch in characters.items()}
    runs = {
        "ground_truth": anytop_metrics(
            gt, gt, parents, raw=config.raw, repetitions=config.repetitions, seed=config.seed
        ),
        "hold_first_pose": anytop_metrics(
            gt,
            hold_first_pose(characters, config),
            parents,
            raw=config.raw,
            repetitions=config.repetitions,
            seed=config.seed,
        ),
    }
    out: dict[str, dict] = {}
    for split, names in splits.items():
        for answer, run in runs.items():
            means = split_means(run, names)
            for metric in ("coverage", "local_diversity"):
                out.setdefault(split, {})[f"{answer}_{metric}"] = means[metric]
    return out


def transformer_training_config(checkpoints: str | os.PathLike[str]) -> dict:
    """The transformer stage's training config (``{}`` when the stage has no checkpoint)."""
    path = Path(checkpoints) / STAGE_CHECKPOINTS["transformer"]
    return dict(load_checkpoint(path)["config"]) if path.exists() else {}


def held_out_creatures(tf_config: dict, categories: list[str]) -> set[str]:
    """The categories the training run held out whole (its transformer config's ``unseen_creatures``)."""
    return unseen_categories(categories, int(tf_config.get("unseen_creatures", 0)))


def trained_pairs(tf_config: dict, rows: list, unseen: set[str]) -> set[tuple[str, str]]:
    """The (character, prompt) pairs of seen creatures with a sequence in the transformer's training
    split (its config's ``val_fraction``): text control on them asks for a motion training showed."""
    fraction = float(tf_config.get("val_fraction", 0.0))
    return {(c, prompt) for c, seq_id, prompt, *_ in rows if c not in unseen and split_of(seq_id, fraction) == "train"}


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


def model_figures_key(
    data_root: str | os.PathLike[str],
    checkpoints: str | os.PathLike[str],
    config: EvaluationConfig = EvaluationConfig(),
    device: str = "auto",
) -> str:
    """Identity of :func:`model_figures`' result: the shards' and the stage checkpoints' names, sizes
    and mtimes, the settings, the device it runs on and the code version (any retraining, refit or
    code change gives a new key; a dataset re-run served from its cache does not)."""
    found = [(rel, Path(checkpoints) / rel) for rel in STAGE_CHECKPOINTS.values()]
    stages = sorted((rel, path.stat().st_size, path.stat().st_mtime_ns) for rel, path in found if path.exists())
    blob = {
        "shards": shards_fingerprint(shard_files(data_root)),
        "checkpoints": stages,
        "config": config.model_dump(),
        "device": str(resolve_device(device)),
        "code": [CODE_VERSION, EVALUATION_VERSION],
    }
    return digest(blob, length=None)


def model_figures(
    data_root: str | os.PathLike[str],
    checkpoints: str | os.PathLike[str],
    config: EvaluationConfig = EvaluationConfig(),
    device: str = "auto",
) -> dict:
    """The report's figures of the trained models: the stage-2 validation figures, AnyTop's metrics
    and text control (everything that generates motions: the report's cost). JSON-ready dict with
    keys stage2, anytop, text_control, seconds."""
    start = time.perf_counter()
    report: dict = {"stage2": stage2_figures(checkpoints)}
    generator_path = find_generator(checkpoints)
    rows = successful_rows(data_root)
    characters = characters_from_rows(rows)
    if not characters:
        raise InputError(data_root, "the shards hold no successful sequence to evaluate against")
    generator = MotionGenerator(generator_path, device=device)
    tf_config = transformer_training_config(checkpoints)
    unseen = held_out_creatures(tf_config, list(characters))
    generated = generate_for_characters(generator, characters, config)
    splits = {"all": set(characters)}
    if unseen:
        splits.update(seen=set(characters) - unseen, unseen=unseen)
    anytop: dict = {"generator": str(generator_path)}
    metrics = anytop_metrics(
        {c: ch.positions for c, ch in characters.items()},
        generated,
        {c: ch.parents for c, ch in characters.items()},
        raw=config.raw,
        repetitions=config.repetitions,
        seed=config.seed,
    )
    for name, values in metrics["per_character"].items():
        values["gt_motions"] = len(characters[name].ids)
        values["generated_motions"] = len(generated[name])
    anytop.update(metrics)  # every character: the top-level figures
    for split, names in splits.items():
        if split != "all" and names:
            anytop[split] = split_means(metrics, names)
    for split, figures in reference_figures(characters, config, splits).items():
        (anytop if split == "all" else anytop[split]).update(figures)
    report["anytop"] = anytop
    frames = config.control_frames
    control = text_control(generator, rows, frames, config.control_samples, config.temperature, config.seed)
    truth = ground_truth_control(rows, frames)
    chance = [v["chance"] for v in control.values()]
    seen = set(characters) - unseen
    trained = trained_pairs(tf_config, rows, unseen)
    held_out = {(c, prompt) for c, _, prompt, *_ in rows if c in seen} - trained
    report["text_control"] = {
        "action_accuracy": pooled_accuracy(control, seen),
        "unseen_action_accuracy": pooled_accuracy(control, unseen),
        "trained_pair_accuracy": pair_accuracy(control, trained),
        "held_out_pair_accuracy": pair_accuracy(control, held_out),
        "gt_action_accuracy": pooled_accuracy(truth, seen),
        "gt_unseen_action_accuracy": pooled_accuracy(truth, unseen),
        "chance": float(np.mean(chance)) if chance else None,
        "unseen_creatures": sorted(unseen),
        "per_action": action_accuracy(control, rows, seen),
        "ground_truth_per_action": action_accuracy(truth, rows, seen),
        "feature_ratio_per_action": feature_ratios(control, rows, seen),
        "per_character": control,
        "ground_truth_per_character": truth,
        "feature": FEATURE,
        "frames": frames,
        "samples": config.control_samples,
        "temperature": config.temperature,
    }
    report["seconds"] = time.perf_counter() - start
    return report


def evaluation_report(
    data_root: str | os.PathLike[str],
    checkpoints: str | os.PathLike[str],
    config: EvaluationConfig = EvaluationConfig(),
    device: str = "auto",
    figures: dict | None = None,
) -> dict:
    """Stage-1 figures, stage-2 figures and AnyTop's metrics in one JSON-ready dict.

    ``figures``: :func:`model_figures` of the same inputs when already computed (a cached run), else
    they are computed here. Stage 1 is always read afresh: it names the last dataset run.
    """
    report: dict = {"data_root": str(data_root), "checkpoints": str(checkpoints), "config": config.model_dump()}
    report["stage1"] = stage1_figures(data_root)
    return report | (figures if figures is not None else model_figures(data_root, checkpoints, config, device))


def summary(report: dict) -> dict:
    """The headline figures of a report: stage-1 success rate and MSE, GRPO reward, AnyTop means."""
    grpo = report["stage2"].get("grpo_rewards", {}).get("reward", {})
    return {
        "success_rate": report["stage1"]["overall"]["success_rate"],
        "mse_p50": report["stage1"]["mse_quantiles"].get("p50"),
        "grpo_reward_before": grpo.get("before"),
        "grpo_reward_after": grpo.get("after"),
        "anytop": {m: report["anytop"][m] for m in METRICS},
        "text_control": {
            k: report["text_control"][k]
            for k in (
                "action_accuracy",
                "unseen_action_accuracy",
                "trained_pair_accuracy",
                "held_out_pair_accuracy",
                "gt_action_accuracy",
                "gt_unseen_action_accuracy",
                "chance",
                "frames",
                "samples",
            )
        },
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
        f"MSE below {s1['config']['success_mse']:g}: {100 * o['error_below_threshold_rate']:.1f}% (criterion ii), "
        f"RMS error at most {s1['config']['success_ratio']:g} of the motion's RMS displacement: "
        f"{100 * o['explains_motion_rate']:.1f}% (criterion iii).",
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
    lines += [
        "",
        "Coverage and local diversity of the ground truth against itself (the sanity ceiling) and of holding "
        "each sequence's first pose (the trivial answer):",
        "",
        "| split | generated coverage | ground truth | hold first pose | generated local div. | ground truth "
        "| hold first pose |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for split, figures in [("all", at)] + [(s, at[s]) for s in ("seen", "unseen") if s in at]:
        lines.append(
            f"| {split} | {_fmt(figures['coverage'])} | {_fmt(figures.get('ground_truth_coverage'))} "
            f"| {_fmt(figures.get('hold_first_pose_coverage'))} | {_fmt(figures['local_diversity'])} "
            f"| {_fmt(figures.get('ground_truth_local_diversity'))} "
            f"| {_fmt(figures.get('hold_first_pose_local_diversity'))} |"
        )
    if at["skipped"]:
        lines += ["", "Skipped: " + "; ".join(f"{k} ({v})" for k, v in at["skipped"].items()) + "."]
    tc = report.get("text_control")
    if tc:
        lines += [
            "",
            "## Text control",
            "",
            f"Each character's actions generated from one common first pose ({tc['samples']} motions of "
            f"{tc['frames']} frames per action, temperature {tc['temperature']:g}) and classified by "
            f"the nearest ground-truth sequence of that character ({tc['feature']}): "
            f"action accuracy {_fmt(tc['action_accuracy'])} on seen creatures, "
            f"{_fmt(tc['unseen_action_accuracy'])} on unseen ones (chance {_fmt(tc['chance'])}). "
            f"Seen creatures' (character, action) pairs that training showed: {_fmt(tc.get('trained_pair_accuracy'))}; "
            f"pairs held out with their sequences: {_fmt(tc.get('held_out_pair_accuracy'))}. "
            f"The ceiling, the data's own accuracy (each sequence's last frames classified the same way): "
            f"{_fmt(tc.get('gt_action_accuracy'))} seen, {_fmt(tc.get('gt_unseen_action_accuracy'))} unseen.",
            "",
            "| character | actions | correct / total | accuracy | ground truth |",
            "|---|---:|---:|---:|---:|",
        ]
        truth = tc.get("ground_truth_per_character", {})
        lines += [
            f"| {name}{' (unseen)' if name in tc['unseen_creatures'] else ''} | {v['actions']} "
            f"| {v['correct']} / {v['total']} | {_fmt(v['accuracy'])} | {_fmt(truth.get(name, {}).get('accuracy'))} |"
            for name, v in tc["per_character"].items()
        ]
        if tc.get("per_action"):
            truth_per_action = tc.get("ground_truth_per_action", {})
            lines += [
                "",
                "Per action, seen creatures. Ground truth: each sequence's last frames, classified the same way "
                "(they overlap the sequence's own reference where the clip is shorter than twice the window).",
                "",
                "| action | correct / total | accuracy | ground truth |",
                "|---|---:|---:|---:|",
            ]
            lines += [
                f"| {action} | {v['correct']} / {v['total']} | {_fmt(v['accuracy'])} "
                f"| {_fmt(truth_per_action.get(action, {}).get('accuracy'))} |"
                for action, v in tc["per_action"].items()
            ]
        ratios = tc.get("feature_ratio_per_action")
        if ratios:
            names = list(next(iter(ratios.values())))
            lines += [
                "",
                "What each generated action gets wrong, seen creatures: generated over reference motion features "
                "(geometric mean over the action's motions; each against its prompt's own reference; 1 = the data's "
                f"value; {RATIO_FLOOR} mean bone lengths added to both sides).",
                "",
                "| action | " + " | ".join(names) + " |",
                "|---|" + "---:|" * len(names),
            ]
            lines += [f"| {action} | " + " | ".join(_fmt(v[n]) for n in names) + " |" for action, v in ratios.items()]
    return "\n".join(lines) + "\n"


def write_evaluation_report(out_dir: str | os.PathLike[str], report: dict) -> tuple[Path, Path]:
    """``evaluation.json`` and ``evaluation.md`` under ``out_dir``, written atomically."""
    out = Path(out_dir)
    write_text_atomic(out / "evaluation.json", json.dumps(report, indent=1))
    write_text_atomic(out / "evaluation.md", report_markdown(report))
    return out / "evaluation.json", out / "evaluation.md"
