"""Motion-GRPO (SkelGen4D stage 2, DESIGN.md section 1): rewards, group advantages, Gaussian policy loss.

Rewards act on global joint positions ``x (K, T, J, 3)`` with ``v_t = x_{t+1} - x_t`` and
``a_t = v_{t+1} - v_t``:

- smoothness ``r_smooth = -mean_{t,j} ||a_{t,j}||``
- dynamics ``s_t = ||vec(v_t)||``, ``r~_dyn = mean_t s_t``, ``r_dyn = r~_dyn - gamma`` if ``r~_dyn < delta``
- bones ``l_ref = ||x_{1,j} - x_{1,pi(j)}|| + eps``, ``e = |l_{t,j} - l_ref| / l_ref``,
  ``e^ = max(e - tau, 0)``, ``r~_bone = -mean(e^^2)``, ``r_bone = clip(r~_bone, r_min, 0)``
- ``r = l_smooth r_smooth + l_dyn r_dyn + l_bone r_bone``

Our one departure from the formulas: with a ``dyn_target`` (the data's own ``r~_dyn`` of the
condition, given by the trainer) the dynamics reward is ``min(r~_dyn, target)``, so motion is
rewarded up to the data's amount and not beyond it (uncapped, the term pays for any extra motion,
sampling jitter included, which works against smoothness).

The policy is Gaussian over standardised latents, ``z_t ~ N(mu_theta, diag(sigma_d)^2)`` (one shared
sigma times fixed per-dimension shares; with equal shares DESIGN.md's shared-sigma form), so
``log p(P | c) = sum_t log N(z_t; mu_t, diag(sigma_d)^2)``. The fine-tuned policy may learn its
own sigma; against the frozen reference ``N(mu_ref, diag(sigma_ref,d)^2)`` the KL per step is then
``sum_d log(sigma_ref,d / sigma_d) + sigma_d^2 / (2 sigma_ref,d^2) - 1/2 + (mu_d - mu_ref,d)^2 / (2 sigma_ref,d^2)``,
which for ``sigma = sigma_ref`` is ``sum_d (mu_d - mu_ref,d)^2 / (2 sigma_d^2)`` (with equal shares,
DESIGN.md's shared-sigma form).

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
    dyn_to_data: bool = True  # cap r~_dyn at the condition's data value (reward matching, not exceeding)


@dataclass
class GRPOConfig:
    group_size: int = 8  # K samples per condition
    beta: float = 0.001  # KL weight (the KL sums over horizon x D token dimensions: ~10^4 at the demo's sizes)
    temperature: float = 1.0  # reference std = temperature * sigma (sigma from the transformer stage)
    learn_sigma: bool = True  # the fine-tuned policy learns its std (sampling noise is what roughens motion)
    sigma_gain: float = 5000.0  # log(sigma / sigma_ref) = sigma_gain * p: Adam moves p by ~lr a step
    adv_eps: float = 1e-4  # eps in A = (r - mean) / (std + eps)
    clip_eps: float | None = None  # PPO-style per-step ratio clipping (None: plain policy gradient)
    ppo_epochs: int = 1  # optimisation passes per sampled group (>1 only makes sense with clip_eps)


def motion_rewards(
    x: torch.Tensor,
    parents: np.ndarray | torch.Tensor,
    config: RewardConfig,
    joint_mask: torch.Tensor | None = None,
    dyn_target: float | torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Sequence rewards of each sample.

    x : (K, T, J, 3) global joint positions, T >= 3; parents : (J,) with -1 for roots
    joint_mask : (J,) bool, valid joints (default all)
    dyn_target : the data's ``r~_dyn`` for this condition; with ``config.dyn_to_data`` the dynamics
        reward is capped there (``min(r~_dyn, target)``, the ``delta`` penalty unchanged)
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
    paid = dyn_raw.clamp(max=float(dyn_target)) if config.dyn_to_data and dyn_target is not None else dyn_raw
    dyn = torch.where(dyn_raw < config.delta, paid - config.gamma, paid)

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


def gaussian_log_prob(z: torch.Tensor, mu: torch.Tensor, sigma: float | torch.Tensor) -> torch.Tensor:
    """(N, T, D) samples and means -> (N, T) per-step ``log N(z; mu, diag(sigma)^2)``; ``sigma`` a float,
    a 0-d tensor, a (D,) tensor of per-dimension stds or one std per step and dimension (N, T, D)
    (a learned std gets its gradient)."""
    D = z.shape[-1]
    sigma = torch.as_tensor(sigma, dtype=z.dtype, device=z.device).expand(z.shape)  # (N, T, D)
    return -((z - mu) / sigma).pow(2).sum(-1) / 2 - (torch.log(sigma).sum(-1) + D * 0.5 * math.log(2 * math.pi))


def gaussian_kl(
    mu: torch.Tensor, mu_ref: torch.Tensor, sigma: float | torch.Tensor, sigma_ref: float | torch.Tensor | None = None
) -> torch.Tensor:
    """(N, T, D) -> (N,) ``KL(N(mu, diag(sigma)^2) || N(mu_ref, diag(sigma_ref)^2))`` summed over steps.

    ``sigma``, ``sigma_ref``: floats, 0-d, (D,) or per-step (N, T, D) tensors. ``sigma_ref`` defaults
    to ``sigma``: then ``sum_t sum_d (mu - mu_ref)^2 / (2 sigma_d^2)``.
    """
    sigma_ref = sigma if sigma_ref is None else sigma_ref
    sigma = torch.as_tensor(sigma, dtype=mu.dtype, device=mu.device).expand(mu.shape)
    sigma_ref = torch.as_tensor(sigma_ref, dtype=mu.dtype, device=mu.device).expand(mu.shape)
    ratio = sigma / sigma_ref
    spread = (ratio.pow(2) / 2 - torch.log(ratio) - 0.5).sum((-1, -2))  # 0 when sigma = sigma_ref
    return ((mu - mu_ref) / sigma_ref).pow(2).sum((-1, -2)) / 2 + spread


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
