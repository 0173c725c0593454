"""Motion-GRPO (SkelGen4D stage 2, DESIGN.md section 1): rewards, group advantages, Gaussian policy loss.

Rewards act on global joint positions ``x (K, T, J, 3)`` with ``v_t = x_{t+1} - x_t`` and
``a_t = v_{t+1} - v_t``:

- smoothness ``r_smooth = -mean_{t,j} ||a_{t,j}||``
- dynamics ``s_t = ||vec(v_t)||``, ``r~_dyn = mean_t s_t``, ``r_dyn = r~_dyn - gamma`` if ``r~_dyn < delta``
- bones ``l_ref = ||x_{1,j} - x_{1,pi(j)}|| + eps``, ``e = |l_{t,j} - l_ref| / l_ref``,
  ``e^ = max(e - tau, 0)``, ``r~_bone = -mean(e^^2)``, ``r_bone = clip(r~_bone, r_min, 0)``
- ``r = l_smooth r_smooth + l_dyn r_dyn + l_bone r_bone``

The policy is Gaussian over standardised latents, ``z_t ~ N(mu_theta, sigma^2 I)`` with one shared
sigma, so ``log p(P | c) = sum_t log N(z_t; mu_t, sigma^2 I)`` and, against a frozen reference,
``KL = sum_t ||mu_theta,t - mu_ref,t||^2 / (2 sigma^2)`` (exact for equal-covariance Gaussians).

The paper gives no values for the constants; the defaults below are ours, chosen for geometry in
the frame-0 unit cube at 30 fps (a zoo walk has r~_dyn around 0.05 to 0.3; its idle around 0.01).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class RewardConfig:
    delta: float = 0.02  # minimum motion magnitude r~_dyn (unit-cube units per frame, all joints)
    gamma: float = 0.1  # penalty below delta
    tau: float = 0.05  # tolerated relative bone-length change
    eps: float = 1e-4  # bone-length floor (unit-cube units)
    r_min: float = -1.0  # clip of the bone term
    l_smooth: float = 20.0
    l_dyn: float = 1.0
    l_bone: float = 10.0


@dataclass
class GRPOConfig:
    group_size: int = 8  # K samples per condition
    beta: float = 0.1  # KL weight
    temperature: float = 1.0  # policy std = temperature * sigma (sigma from the transformer stage)
    adv_eps: float = 1e-4  # eps in A = (r - mean) / (std + eps)
    clip_eps: float | None = None  # PPO-style per-step ratio clipping (None: plain policy gradient)
    ppo_epochs: int = 1  # optimisation passes per sampled group (>1 only makes sense with clip_eps)


def motion_rewards(
    x: torch.Tensor, parents: np.ndarray | torch.Tensor, config: RewardConfig, joint_mask: torch.Tensor | None = None
) -> dict[str, torch.Tensor]:
    """Sequence rewards of each sample.

    x : (K, T, J, 3) global joint positions, T >= 3; parents : (J,) with -1 for roots
    joint_mask : (J,) bool, valid joints (default all)
    returns dict of (K,) tensors: smooth, dyn_raw (r~_dyn), dyn, bone_raw (r~_bone), bone, total
    """
    K, T, J, _ = x.shape
    parents_t = torch.as_tensor(np.asarray(parents), dtype=torch.long, device=x.device)
    mask = torch.ones(J, dtype=torch.bool, device=x.device) if joint_mask is None else joint_mask.to(x.device)
    m = mask.to(x.dtype)

    v = x[:, 1:] - x[:, :-1]  # (K, T-1, J, 3)
    a = v[:, 1:] - v[:, :-1]  # (K, T-2, J, 3)
    smooth = -(a.norm(dim=-1) * m).sum((1, 2)) / ((T - 2) * m.sum())

    s = ((v.pow(2).sum(-1)) * m).sum(-1).sqrt()  # (K, T-1): ||vec(v_t)|| over valid joints
    dyn_raw = s.mean(-1)
    dyn = torch.where(dyn_raw < config.delta, dyn_raw - config.gamma, dyn_raw)

    bones = mask & (parents_t >= 0) & mask[parents_t.clamp(min=0)]  # (J,) valid bones
    if bones.any():
        child = torch.nonzero(bones).squeeze(-1)
        seg = x[:, :, child] - x[:, :, parents_t[child]]  # (K, T, B, 3)
        length = seg.norm(dim=-1)
        ref = length[:, :1] + config.eps  # frame 1 is the reference
        e = (length - ref).abs() / ref
        e_hat = (e - config.tau).clamp(min=0)
        bone_raw = -e_hat.pow(2).mean((1, 2))
    else:
        bone_raw = torch.zeros(K, dtype=x.dtype, device=x.device)
    bone = bone_raw.clamp(config.r_min, 0.0)

    total = config.l_smooth * smooth + config.l_dyn * dyn + config.l_bone * bone
    return {"smooth": smooth, "dyn_raw": dyn_raw, "dyn": dyn, "bone_raw": bone_raw, "bone": bone, "total": total}


def group_advantages(rewards: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """(..., K) rewards -> (..., K) ``(r - mean) / (std + eps)`` within each group (population std)."""
    mean = rewards.mean(-1, keepdim=True)
    std = rewards.std(-1, keepdim=True, unbiased=False)
    return (rewards - mean) / (std + eps)


def gaussian_log_prob(z: torch.Tensor, mu: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, T, D) samples and means -> (N, T) per-step ``log N(z; mu, sigma^2 I)``."""
    D = z.shape[-1]
    return -(z - mu).pow(2).sum(-1) / (2 * sigma**2) - D * (math.log(sigma) + 0.5 * math.log(2 * math.pi))


def gaussian_kl(mu: torch.Tensor, mu_ref: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, T, D) -> (N,) ``sum_t ||mu - mu_ref||^2 / (2 sigma^2)`` (KL of equal-sigma Gaussians, summed over steps)."""
    return (mu - mu_ref).pow(2).sum((-1, -2)) / (2 * sigma**2)


def grpo_loss(
    logp: torch.Tensor,
    advantages: torch.Tensor,
    kl: torch.Tensor,
    beta: float,
    logp_old: torch.Tensor | None = None,
    clip_eps: float | None = None,
) -> torch.Tensor:
    """Motion-GRPO objective for G groups of K samples.

    logp : (G, K, T) per-step log-probs under the current policy (with grad)
    advantages : (G, K); kl : (G, K) per-sample KL to the reference, summed over steps
    Plain form: ``-(1/K) sum_i A_i log p(P_i | c) + beta KL``, averaged over groups. With
    ``clip_eps`` the per-step ratio ``rho = p / p_old`` enters PPO's clipped surrogate instead of
    ``log p`` (same gradient at ``rho = 1``).
    """
    if clip_eps is None:
        pg = -(advantages * logp.sum(-1)).mean(-1)  # (G,)
    else:
        assert logp_old is not None, "clipping needs the sampling policy's log-probs"
        ratio = torch.exp(logp - logp_old)  # (G, K, T)
        adv = advantages.unsqueeze(-1)
        surrogate = torch.minimum(ratio * adv, ratio.clamp(1 - clip_eps, 1 + clip_eps) * adv)
        pg = -surrogate.sum(-1).mean(-1)
    return (pg + beta * kl.mean(-1)).mean()
