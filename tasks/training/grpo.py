"""Stage C: Motion-GRPO fine-tuning of the transformer against a frozen copy of itself.

For each condition (a training sequence's first frame, prompt and skeleton) ``group_size`` motions
are sampled from the Gaussian policy over tokens, scored by the motion rewards on FK joint
positions, and the policy gradient with group-normalised advantages plus ``beta * KL`` to the
reference is taken. Before/after figures (each reward term) on held-out conditions sit beside the
same terms of the data itself, so one sees whether fine-tuning moves each term toward the data.

The policy (:class:`GaussianPolicy`) is the transformer's mean and one learned std (times the
transformer's per-dimension shares and, with a spread head, its ratio for each step). With the std
fixed at the transformer's, fine-tuning cannot change what roughens sampled motion: a frame token
is a change, so the sampling noise is velocity noise, and the reference's greedy rollout is about
as smooth as the data while its samples are five times rougher. The dynamics reward is capped at
the condition's own data value (``RewardConfig.dyn_to_data``), so it does not pay for that jitter.
The fine-tuned std is stored as the checkpoint's ``sigma``: generation samples with it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ...data_schemas.errors import InputError
from ...data_schemas.hashing import plain
from ...models.device import resolve_device
from ...models.grpo import (
    GRPOConfig,
    RewardConfig,
    gaussian_kl,
    gaussian_log_prob,
    group_advantages,
    grpo_loss,
    motion_rewards,
)
from ...models.kinematics import depth_levels, forward_kinematics, pose_to_local
from ...models.motion_transformer import MotionTransformer, MotionTransformerConfig
from ...models.text_encoders import make_text_encoder
from .codec import MotionCodec
from .data import SeqRecord, batch_stream, shard_files, shards_fingerprint, split_streams
from .loop import STAGE_CHECKPOINTS, Log, StageRun, autocast, finished_state, look_for, run_stage, seed_all, stage_key
from .transformer import SequenceCondition

REWARD_TERMS = ("smooth", "dyn", "dyn_raw", "bone", "bone_raw")


@dataclass
class GRPOTrainConfig:
    """Motion-GRPO: policy/KL settings, reward weights, conditions per step, horizon, schedule."""

    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    steps: int = 120
    conditions: int = 4  # conditions (sequences: P_1 + prompt + skeleton) per step
    horizon: int = 24  # generated frames after P_1
    lr: float = 1e-5  # the means' policy gradient is noisy at these group sizes: move them little
    min_lr_ratio: float = 0.5
    warmup: int = 5
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    unseen_creatures: int = 0
    eval_samples: int = 8  # samples per validation condition
    eval_every: int = 10**9  # validation is the before/after pair; the loop logs training rewards
    ckpt_every: int = 20
    log_every: int = 5


class GaussianPolicy(torch.nn.Module):
    """``z_t ~ N(mu_theta(c, z_<t), diag(sigma * noise_scale)^2)``: the transformer's means, one shared
    std ``sigma`` and the transformer's fixed per-dimension shares of it (``noise_scale``).

    ``sigma = sigma_ref * exp(sigma_gain * log_scale)`` when learned (``log_scale`` starts at 0, so
    the policy starts as the reference); the gain gives the std a learning rate of its own under the
    stage's one optimiser (Adam moves a parameter by about ``lr`` a step whatever its scale).
    """

    def __init__(self, transformer: MotionTransformer, sigma_ref: float, config: GRPOConfig):
        super().__init__()
        self.transformer, self.sigma_ref = transformer, float(sigma_ref)
        self.gain = float(config.sigma_gain)
        self.log_scale = torch.nn.Parameter(torch.zeros(()), requires_grad=config.learn_sigma)

    @property
    def sigma(self) -> torch.Tensor:
        """The policy's std (0-d tensor, with gradient when learned)."""
        return self.sigma_ref * torch.exp(self.gain * self.log_scale)

    def std(self, sigma: float | torch.Tensor | None = None) -> torch.Tensor:
        """(D,) the per-dimension std for the shared ``sigma`` (default: the policy's own)."""
        return (self.sigma if sigma is None else sigma) * self.transformer.noise_scale

    def forward(self, text: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Teacher-forced means, as :meth:`MotionTransformer.forward`."""
        return self.transformer(text, z)

    def distribution(
        self, text: torch.Tensor, z: torch.Tensor, sigma: float | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Teacher-forced (means (N, T, D), stds (N, T, D)) along ``z``: :meth:`std` times the
        transformer's spread ratio of each step (1 without a spread head). The ratio is detached:
        fine-tuning moves the means and the shared sigma, the spread head stays the transformer's."""
        out = self.transformer.outputs(text, z)
        return out.mean, self.std(sigma) * out.log_spread.detach().exp()


def transformer_from_state(state: dict) -> MotionTransformer:
    """The transformer stored in a transformer or GRPO checkpoint's payload (a GRPO checkpoint holds
    the whole :class:`GaussianPolicy`; its std is the checkpoint's ``sigma``)."""
    # A checkpoint from before the spread head has none (its config does not name it).
    tf = MotionTransformer(MotionTransformerConfig(**{"learned_spread": False, **state["config"]["model"]}))
    weights = state["model"]
    if "log_scale" in weights:
        weights = {k.removeprefix("transformer."): v for k, v in weights.items() if k.startswith("transformer.")}
    # A checkpoint from before the per-dimension std samples as it did then: one std for all; one
    # from before prompt whitening reads the raw embeddings.
    defaults = {name: getattr(tf, name).clone() for name in ("noise_scale", "text_mean", "text_whiten")}
    weights = {**defaults, **weights}
    tf.load_state_dict(weights)
    return tf


def _rewards_of(codec: MotionCodec, cond: SequenceCondition, z: torch.Tensor, config: RewardConfig) -> dict:
    """Standardised tokens (K, T, D) of one condition -> reward terms (each (K,)) on FK positions.

    The dynamics reward is capped at the condition's own data value (``config.dyn_to_data``).
    """
    K = z.shape[0]
    poses = codec.decode(
        z, cond.code.expand(K, -1, -1), cond.joint_mask.expand(K, -1), cond.anchor.expand(K, -1, -1)
    )  # (K, T, J, 6)
    levels = depth_levels(cond.rec.parents)
    x = forward_kinematics(pose_to_local(poses.float()), cond.rec.parents, levels)[..., :3, 3]
    return motion_rewards(x, cond.rec.parents, config, dyn_target=_data_dynamics(cond, z.shape[1]))


def _data_dynamics(cond: SequenceCondition, frames: int) -> float:
    """The data's ``r~_dyn`` over the condition's first ``frames`` true frames."""
    x = torch.as_tensor(cond.rec.positions[:frames], dtype=torch.float64)
    return float(torch.linalg.norm((x[1:] - x[:-1]).flatten(1), dim=-1).mean())


def _sample_groups(policy, conds: list[SequenceCondition], k: int, horizon: int, sigma: float, gen):
    """-> text (G*K, C), tokens (G*K, 1 + horizon, D), sampling means (G*K, horizon, D)."""
    text = torch.stack([c.text for c in conds]).repeat_interleave(k, 0)
    z1 = torch.cat([c.tokens[:, :1] for c in conds]).repeat_interleave(k, 0)  # (G*K, 1, D)
    z, means = policy.rollout(text, z1, horizon, sigma=sigma, generator=gen)
    return text, z, means


@torch.no_grad()
def evaluate_policy(
    policy: GaussianPolicy,
    ref: GaussianPolicy | None,
    codec: MotionCodec,
    conds: list[SequenceCondition],
    config: GRPOTrainConfig,
    seed: int,
) -> dict:
    """Mean rewards (total and each term) over ``eval_samples`` seeded samples per condition at the
    policy's own std (the same noise for every policy evaluated), the greedy rollout's total reward,
    and the KL to ``ref`` along the policy's own samples (per sequence, summed over steps)."""
    policy.eval()
    sigma = float(policy.sigma.detach())
    acc: dict[str, float] = {}
    kl_sum, greedy = 0.0, 0.0
    for i, cond in enumerate(conds):
        gen = torch.Generator(device=codec.device).manual_seed(seed * 7919 + i)
        text, z, _ = _sample_groups(policy.transformer, [cond], config.eval_samples, config.horizon, sigma, gen)
        for name, v in _rewards_of(codec, cond, z, config.rewards).items():
            acc[name] = acc.get(name, 0.0) + float(v.mean())
        if ref is not None:
            (mu, std), (mu_ref, std_ref) = policy.distribution(text, z), ref.distribution(text, z)
            kl_sum += float(gaussian_kl(mu[:, 1:], mu_ref[:, 1:], std[:, 1:], std_ref[:, 1:]).mean())
        zg, _ = policy.transformer.rollout(text[:1], z[:1, :1], config.horizon)
        greedy += float(_rewards_of(codec, cond, zg, config.rewards)["total"][0])
    n = max(len(conds), 1)
    out = {f"reward_{k}" if k != "total" else "reward": v / n for k, v in acc.items()}
    out.update(greedy_reward=greedy / n, kl=kl_sum / n, kl_per_step=kl_sum / n / config.horizon, sigma=sigma)
    return out


def ground_truth_rewards(conds: list[SequenceCondition], config: GRPOTrainConfig) -> dict:
    """The reward terms of the data itself (the conditions' true first ``horizon + 1`` frames)."""
    acc: dict[str, float] = {}
    for cond in conds:
        x = torch.as_tensor(cond.rec.positions[: config.horizon + 1])[None].double()
        target = _data_dynamics(cond, config.horizon + 1)
        for name, v in motion_rewards(x, cond.rec.parents, config.rewards, dyn_target=target).items():
            acc[name] = acc.get(name, 0.0) + float(v[0])
    return {f"gt_reward_{k}" if k != "total" else "gt_reward": v / max(len(conds), 1) for k, v in acc.items()}


class _GRPOTrainer:
    """The GRPO stage for :func:`~skelgen4d.tasks.training.loop.run_stage`."""

    def __init__(self, config: GRPOTrainConfig, tf_state: dict, codec: MotionCodec, splits, text_encoder, device):
        self.config, self.tf_state, self.codec, self.splits = config, tf_state, codec, splits
        self.text_encoder, self.device = text_encoder, device
        sigma_ref = config.grpo.temperature * float(tf_state["sigma"])
        frozen = GRPOConfig(learn_sigma=False)
        self.ref = GaussianPolicy(transformer_from_state(tf_state), sigma_ref, frozen).to(device).eval()
        for p in self.ref.parameters():
            p.requires_grad_(False)
        self.model = GaussianPolicy(transformer_from_state(tf_state), sigma_ref, config.grpo).to(device)
        self.val_conds = self.conditions(list(splits.val.sequences()))
        self.before: dict | None = None

    def conditions(self, recs: list[SeqRecord]) -> list[SequenceCondition]:
        text = self.text_encoder.encode([r.prompt for r in recs]).to(self.device)
        return [SequenceCondition(r, self.codec, text[i], self.config.horizon + 1) for i, r in enumerate(recs)]

    def batches(self, start: int):
        return batch_stream(self.splits.train, self.config.conditions, self.config.seed, start)

    def losses(self, step: int, batch):
        c, dev = self.config, self.device
        conds = self.conditions(batch.records)
        G, K = len(conds), c.grpo.group_size
        gen = torch.Generator(device=dev).manual_seed(c.seed * 1_000_003 + step)
        self.model.eval()
        sigma_old = float(self.model.sigma.detach())
        text, z, means = _sample_groups(self.model.transformer, conds, K, c.horizon, sigma_old, gen)
        spread = torch.ones_like(means)  # (G*K, horizon, D): each sampled step's std ratio
        if self.model.transformer.spread_head is not None:
            with torch.no_grad():
                spread = self.model.transformer.outputs(text, z).log_spread[:, 1:].exp()
        std_old = self.model.std(sigma_old) * spread
        noise = (z[:, 1:] - means) / std_old if sigma_old > 0 else torch.zeros_like(means)
        self.model.train()
        # The std's gradient is the reparameterised one of the same group-normalised reward (the
        # samples rebuilt as means + sigma * noise, means fixed): the score-function estimate of one
        # scalar over horizon x D noise dimensions is far too noisy to move it in a short run.
        learn = self.model.log_scale.requires_grad
        with torch.set_grad_enabled(learn):
            z_sigma = torch.cat([z[:, :1], means + self.model.std().float() * spread * noise], dim=1) if learn else z
            rewards = [
                _rewards_of(self.codec, cd, z_sigma[g * K : (g + 1) * K], c.rewards) for g, cd in enumerate(conds)
            ]
            total = torch.stack([r["total"] for r in rewards]).float()  # (G, K)
        with torch.no_grad():
            adv = group_advantages(total.detach(), c.grpo.adv_eps)
            logp_old = gaussian_log_prob(z[:, 1:], means, std_old).view(G, K, -1)
            mu_ref, std_ref = (t[:, 1:] for t in self.ref.distribution(text, z))
        spread = total.detach().std(-1, unbiased=False, keepdim=True) + c.grpo.adv_eps
        sigma_loss = -(total / spread).mean() if learn else None
        logged = {"reward": float(total.detach().mean()), "sigma": sigma_old}
        for name in ("smooth", "dyn", "bone"):
            logged[f"reward_{name}"] = float(torch.stack([r[name].detach() for r in rewards]).mean())
        for epoch in range(c.grpo.ppo_epochs):
            with autocast(dev):
                mu, std = (t[:, 1:] for t in self.model.distribution(text, z))  # along the sampled tokens
                logp = gaussian_log_prob(z[:, 1:].float(), mu.float(), std.detach().float()).view(G, K, -1)
                kl = gaussian_kl(mu.float(), mu_ref.float(), std.float(), std_ref.float()).view(G, K)
                loss = grpo_loss(logp, adv, kl, c.grpo.beta, logp_old, c.grpo.clip_eps)
            if sigma_loss is not None and epoch == 0:
                loss = loss + sigma_loss
            yield loss, {**logged, "kl": float(kl.detach().mean())}

    def validate(self) -> dict:
        return {
            "val_reward": evaluate_policy(
                self.model, self.ref, self.codec, self.val_conds, self.config, self.config.seed + 1
            )["reward"]
        }

    def final(self) -> dict:
        after = evaluate_policy(self.model, self.ref, self.codec, self.val_conds, self.config, self.config.seed + 1)
        before = self.before
        figures = {
            "reward_before": before["reward"],
            "reward_after": after["reward"],
            "kl": after["kl"],
            "kl_per_step": after["kl_per_step"],
        }
        for name in REWARD_TERMS:
            figures[f"{name}_before"], figures[f"{name}_after"] = before[f"reward_{name}"], after[f"reward_{name}"]
        figures.update(
            greedy_reward_before=before["greedy_reward"],
            greedy_reward_after=after["greedy_reward"],
            **ground_truth_rewards(self.val_conds, self.config),
            policy_sigma=after["sigma"],
            reference_sigma=self.ref.sigma_ref,
            val_conditions=len(self.val_conds),
            val_reward=after["reward"],
        )
        return figures

    def state(self) -> dict:
        s = self.tf_state
        return {
            "config": {
                **plain(self.config),
                "model": s["config"]["model"],
                "text_encoder": s["config"]["text_encoder"],
            },
            "grpo_config": plain(self.config),
            "before": self.before,
            **{k: s[k] for k in ("stats", "token_mean", "token_std", "ae_model", "ae_config", "text_encoder_id")},
            "step_power": float(s.get("step_power", 1.0)),
            "sigma": float(self.model.sigma.detach()) / self.config.grpo.temperature,  # what generation samples with
            "reference_sigma": float(s["sigma"]),
        }


def train_grpo(
    shards,
    transformer_ckpt: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: GRPOTrainConfig = GRPOTrainConfig(),
    device: str = "auto",
    resume: bool = True,
    stop_after: int | None = None,
    log: Log = print,
) -> dict:
    """Fine-tune the transformer of ``transformer_ckpt`` with Motion-GRPO; returns the stage result.

    Metrics: each reward term before and after on held-out conditions, the data's own value
    (``gt_reward_*``), the KL to the reference policy.
    """
    files = shard_files(shards) if not isinstance(shards, list) else shards
    fingerprint = shards_fingerprint(files)
    tf_state = finished_state(transformer_ckpt, "transformer")
    if config.horizon + 1 > tf_state["config"]["model"]["block_size"]:
        raise InputError(
            transformer_ckpt,
            "GRPO horizon + 1 must fit the transformer's block_size (log-probs use one teacher-forced pass)",
        )
    if config.grpo.ppo_epochs > 1 and config.grpo.clip_eps is None:
        raise ValueError("ppo_epochs > 1 reuses samples off-policy: set clip_eps")
    run = StageRun(
        "grpo",
        Path(out_dir) / STAGE_CHECKPOINTS["grpo"],
        stage_key("grpo", fingerprint, config, tf_state["key"]),
        fingerprint,
        config,
        "Motion-GRPO (reward, kl: training batches; val_*: held-out)",
        ("reward", "val_reward", "kl"),
    )
    prior, finished = look_for(run, resume, log)
    if finished is not None:
        return {**finished, "trained": False}
    dev = resolve_device(device)
    seed_all(config.seed)
    text_encoder = make_text_encoder(tf_state["config"]["text_encoder"], Path(out_dir) / "text_embeddings.npz")
    if text_encoder.name != tf_state["text_encoder_id"]:
        raise InputError(
            transformer_ckpt,
            f"text encoder {text_encoder.name} differs from the one the transformer was trained with "
            f"({tf_state['text_encoder_id']})",
        )
    codec = MotionCodec.from_state(tf_state, dev)
    splits = split_streams(files, config.val_fraction, config.unseen_creatures, need_validation=True)
    trainer = _GRPOTrainer(config, tf_state, codec, splits, text_encoder, dev)
    if prior:
        trainer.before = prior["before"]
    else:
        trainer.before = evaluate_policy(trainer.ref, None, codec, trainer.val_conds, config, config.seed + 1)
    result = run_stage(run, trainer, prior, dev, log, stop_after)
    if "metrics" in result:
        m = result["metrics"]
        log(
            f"grpo done: val reward {m['reward_before']:.5f} -> {m['reward_after']:.5f} "
            f"(data {m['gt_reward']:.5f}), kl {m['kl']:.3f}"
        )
    return result
