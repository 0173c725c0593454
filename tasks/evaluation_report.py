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
from .evaluation import METRICS, ShardCharacter, anytop_metrics, characters_from_shards
from .training import STAGE_CHECKPOINTS, MotionGenerator, finished_result, positions_from_poses

# Motion-GRPO reward terms (DESIGN.md: smoothness, dynamics, bone-length consistency, their sum) and
# the KL to the reference policy, each before and after fine-tuning where the stage records both.
GRPO_TERMS = ("reward", "greedy_reward", "smooth", "dyn", "bone")
GRPO_GROUND_TRUTH = {
    "reward": "gt_reward",
    "smooth": "gt_reward_smooth",
    "dyn": "gt_reward_dyn",
    "bone": "gt_reward_bone",
}  # the fitted data's own rewards


class EvaluationConfig(BaseModel, frozen=True):
    """How many motions to generate per character and how to score them (AnyTop's defaults)."""

    samples: int = 20
    frames: int = 120
    temperature: float = 1.0
    repetitions: int = 10
    seed: int = 0
    raw: bool = False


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
    generated = generate_for_characters(MotionGenerator(generator_path, device=device), characters, config)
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
    report["anytop"] = {"generator": str(generator_path), **metrics}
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
    }


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value)


def report_markdown(report: dict) -> str:
    s1, s2, at = report["stage1"], report["stage2"], report["anytop"]
    o = s1["overall"]
    lines = [
        "# skelgen4d evaluation",
        "",
        "## Stage 1: pseudo-skeleton fitting",
        "",
        f"Dataset run `{s1['run_id']}` (rig {s1['config']['rig']}, solver {s1['config']['solver']}): "
        f"**{o['succeeded']} / {o['total']} succeeded ({100 * o['success_rate']:.1f}%)**; valid rig {100 * o['valid_rig_rate']:.1f}% (criterion i), "
        f"MSE below {s1['config']['success_mse']:g}: {100 * o['error_below_threshold_rate']:.1f}% (criterion ii).",
        "",
        "| scope | total | succeeded | success rate | valid rig | error below threshold |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for scope, r in [("overall", o)] + list(s1["per_dataset"].items()) + list(s1["per_category"].items()):
        lines.append(
            f"| {scope} | {r['total']} | {r['succeeded']} | {100 * r['success_rate']:.1f}% | {100 * r['valid_rig_rate']:.1f}% | {100 * r['error_below_threshold_rate']:.1f}% |"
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
    lines += ["", "## Stage 2: training (held-out sequences)", ""]
    for stage, metrics in s2["stages"].items():
        shown = {
            k: v for k, v in metrics.items() if k.startswith(("val_", "reward_", "kl")) or k in ("steps", "train_loss")
        }
        lines.append(f"- **{stage}**: " + ", ".join(f"{k} {_fmt(v)}" for k, v in shown.items()))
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
        f"{c['samples']} samples of {c['frames']} frames per character (temperature {c['temperature']:g}), {c['repetitions']} repetitions, "
        f"generator `{Path(at['generator']).name}`; ground truth: the character's fitted pseudo-skeletons.",
        "",
        "| character | GT motions | " + " | ".join(METRICS) + " |",
        "|---|---:|" + "---:|" * len(METRICS),
    ]
    for name, v in at["per_character"].items():
        lines.append(f"| {name} | {v['gt_motions']} | " + " | ".join(_fmt(v[m]) for m in METRICS) + " |")
    lines.append("| **mean ± std** | | " + " | ".join(f"{at[m]:.4g} ± {at[m + '_std']:.3g}" for m in METRICS) + " |")
    if at["skipped"]:
        lines += ["", "Skipped: " + "; ".join(f"{k} ({v})" for k, v in at["skipped"].items()) + "."]
    return "\n".join(lines) + "\n"


def write_evaluation_report(out_dir: str | os.PathLike[str], report: dict) -> tuple[Path, Path]:
    """``evaluation.json`` and ``evaluation.md`` under ``out_dir``, written atomically."""
    out = Path(out_dir)
    write_text_atomic(out / "evaluation.json", json.dumps(report, indent=1))
    write_text_atomic(out / "evaluation.md", report_markdown(report))
    return out / "evaluation.json", out / "evaluation.md"
