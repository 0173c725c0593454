"""Motion-GRPO's numerics (models/grpo.py): the rewards on hand-made motions, the dynamics reward
capped at the data, group advantages and the loss's direction, the exact KL of Gaussian policies
with different stds, log-probs with a learned std."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skelgen4d.models.grpo import (
    RewardConfig,
    gaussian_kl,
    gaussian_log_prob,
    group_advantages,
    grpo_loss,
    motion_rewards,
)
from skelgen4d.models.kinematics import forward_kinematics, pose_to_local


def _walk(speed: float, frames: int = 12) -> torch.Tensor:
    """(1, frames, 2, 3): a rigid 2-joint bar sliding along +x at ``speed`` per frame."""
    t = torch.arange(frames, dtype=torch.float64)[:, None]
    x = torch.zeros(frames, 2, 3, dtype=torch.float64)
    x[..., 0] = speed * t
    x[:, 1, 1] = 1.0
    return x[None]


def test_dynamics_reward_pays_up_to_the_data_and_not_beyond() -> None:
    parents = np.array([-1, 0])
    config = RewardConfig(delta=0.01, gamma=0.5)
    slow, fast = _walk(0.02), _walk(0.2)
    target = float(motion_rewards(_walk(0.1), parents, config)["dyn_raw"])  # the data's r~_dyn
    capped = {n: motion_rewards(x, parents, config, dyn_target=target) for n, x in (("slow", slow), ("fast", fast))}
    assert float(capped["slow"]["dyn"]) == pytest.approx(float(capped["slow"]["dyn_raw"]))  # below: paid in full
    assert float(capped["fast"]["dyn"]) == pytest.approx(target)  # above: no more than the data's
    assert float(capped["fast"]["dyn_raw"]) > 1.5 * target
    uncapped = motion_rewards(fast, parents, RewardConfig(delta=0.01, gamma=0.5, dyn_to_data=False), dyn_target=target)
    assert float(uncapped["dyn"]) == pytest.approx(float(uncapped["dyn_raw"]))
    # The penalty below delta still applies under the cap.
    static = motion_rewards(_walk(0.0), parents, config, dyn_target=target)
    assert float(static["dyn"]) == pytest.approx(-0.5)


def test_kl_is_the_exact_gaussian_kl_and_reduces_to_the_shared_sigma_form() -> None:
    g = torch.Generator().manual_seed(0)
    mu, mu_ref = torch.randn(3, 5, 4, generator=g), torch.randn(3, 5, 4, generator=g)
    for sigma, sigma_ref in ((0.3, 0.3), (0.1, 0.4), (0.5, 0.2)):
        expected = torch.distributions.kl_divergence(
            torch.distributions.Normal(mu, sigma), torch.distributions.Normal(mu_ref, sigma_ref)
        ).sum((-1, -2))
        torch.testing.assert_close(gaussian_kl(mu, mu_ref, torch.tensor(sigma), sigma_ref), expected)
    torch.testing.assert_close(gaussian_kl(mu, mu_ref, 0.3), (mu - mu_ref).pow(2).sum((-1, -2)) / (2 * 0.09))
    assert float(gaussian_kl(mu_ref, mu_ref, torch.tensor(0.1), 0.4).min()) > 0  # a narrower policy costs KL


def test_log_prob_with_a_learned_sigma_matches_torch_and_has_its_gradient() -> None:
    g = torch.Generator().manual_seed(1)
    z, mu = torch.randn(2, 3, 4, generator=g), torch.randn(2, 3, 4, generator=g)
    log_sigma = torch.tensor(-1.0, requires_grad=True)
    got = gaussian_log_prob(z, mu, log_sigma.exp())
    torch.testing.assert_close(got, torch.distributions.Normal(mu, log_sigma.exp()).log_prob(z).sum(-1))
    got.sum().backward()
    n = z.numel()
    # d/dlog(sigma) of sum log N = sum ((z - mu)^2 / sigma^2) - n
    expected = float(((z - mu) ** 2).sum() / np.exp(-2.0) - n)
    assert float(log_sigma.grad) == pytest.approx(expected, rel=1e-5)
    torch.testing.assert_close(gaussian_log_prob(z, mu, 0.5), torch.distributions.Normal(mu, 0.5).log_prob(z).sum(-1))


def test_per_dimension_stds_match_torch_in_log_prob_and_kl() -> None:
    g = torch.Generator().manual_seed(2)
    z, mu, mu_ref = (torch.randn(2, 3, 4, generator=g) for _ in range(3))
    std = torch.tensor([0.05, 0.3, 1.0, 2.0])
    torch.testing.assert_close(gaussian_log_prob(z, mu, std), torch.distributions.Normal(mu, std).log_prob(z).sum(-1))
    for scale in (1.0, 0.5):  # the same shares, the shared part equal or halved
        expected = torch.distributions.kl_divergence(
            torch.distributions.Normal(mu, scale * std), torch.distributions.Normal(mu_ref, std)
        ).sum((-1, -2))
        torch.testing.assert_close(gaussian_kl(mu, mu_ref, scale * std, std), expected)


def test_per_step_stds_match_torch_in_log_prob_and_kl() -> None:
    """A std for every step and dimension (the spread head's) broadcasts like a per-dimension one."""
    g = torch.Generator().manual_seed(3)
    z, mu, mu_ref = (torch.randn(2, 3, 4, generator=g) for _ in range(3))
    std, std_ref = (0.05 + torch.rand(2, 3, 4, generator=g) for _ in range(2))
    torch.testing.assert_close(gaussian_log_prob(z, mu, std), torch.distributions.Normal(mu, std).log_prob(z).sum(-1))
    expected = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu, std), torch.distributions.Normal(mu_ref, std_ref)
    ).sum((-1, -2))
    torch.testing.assert_close(gaussian_kl(mu, mu_ref, std, std_ref), expected)


def _chain_motion(frames: int = 30, joints: int = 5, amplitude: float = 0.4) -> tuple[torch.Tensor, np.ndarray]:
    """A planar chain swinging sinusoidally: rigid by construction (FK of local rotations)."""
    parents = np.arange(joints) - 1
    t = torch.arange(frames, dtype=torch.float64)
    pose = torch.zeros(frames, joints, 6, dtype=torch.float64)
    pose[:, :, 0] = amplitude * torch.sin(2 * torch.pi * t / 30)[:, None]
    pose[:, 1:, 4] = 0.2  # bone offsets along +y
    pose[:, 0, 5] = 0.01 * t  # root walks forward
    x = forward_kinematics(pose_to_local(pose), parents)[..., :3, 3]
    return x, parents


def test_rewards_rank_hand_made_motions() -> None:
    config = RewardConfig(delta=0.05, gamma=0.5, tau=0.05, eps=1e-6, r_min=-1.0, l_smooth=1.0, l_dyn=1.0, l_bone=1.0)
    smooth, parents = _chain_motion()
    static = smooth[:1].expand_as(smooth).clone()
    jitter = smooth + 0.03 * torch.randn(smooth.shape, generator=torch.Generator().manual_seed(0), dtype=smooth.dtype)
    stretched = smooth.clone()
    grow = 1 + 0.5 * torch.linspace(0, 1, smooth.shape[0], dtype=smooth.dtype)[:, None, None]
    stretched[:, 1:] = smooth[:, :1] + (smooth[:, 1:] - smooth[:, :1]) * grow  # bones lengthen up to 1.5x
    r = {
        name: motion_rewards(x[None], parents, config)
        for name, x in [("smooth", smooth), ("static", static), ("jitter", jitter), ("stretched", stretched)]
    }

    # Static: no acceleration, no bone change, but below delta so the dynamics penalty applies.
    assert float(r["static"]["smooth"]) == 0.0 and float(r["static"]["bone"]) == 0.0
    assert float(r["static"]["dyn_raw"]) == 0.0 and float(r["static"]["dyn"]) == pytest.approx(-config.gamma)
    # Smooth rigid motion: above delta (no penalty), exact bone consistency.
    assert float(r["smooth"]["dyn"]) == float(r["smooth"]["dyn_raw"]) > config.delta
    assert float(r["smooth"]["bone"]) == 0.0
    # Jitter: far worse smoothness; stretched bones: a bone penalty, clipped at r_min at most.
    assert float(r["jitter"]["smooth"]) < 5 * float(r["smooth"]["smooth"]) < 0
    assert config.r_min <= float(r["stretched"]["bone"]) < -1e-3
    assert float(r["static"]["total"]) == pytest.approx(-config.gamma)
    assert float(r["static"]["total"]) < float(r["smooth"]["total"])

    # The formulas by hand on a 2-joint, 4-frame case.
    x = torch.tensor(
        [[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1.2, 0]], [[3, 0, 0], [3, 1, 0]], [[3, 0, 0], [3, 1, 0]]],
        dtype=torch.float64,
    )[None]
    c = RewardConfig(delta=10.0, gamma=0.25, tau=0.1, eps=0.0, r_min=-0.5, l_smooth=2.0, l_dyn=3.0, l_bone=5.0)
    got = motion_rewards(x, np.array([-1, 0]), c)
    v = x[0, 1:] - x[0, :-1]
    a = v[1:] - v[:-1]
    smooth_ref = -a.norm(dim=-1).mean()
    dyn_raw = v.reshape(3, -1).norm(dim=-1).mean()
    e = ((x[0, :, 1] - x[0, :, 0]).norm(dim=-1) - 1.0).abs() / 1.0
    bone_raw = -((e - 0.1).clamp(min=0) ** 2).mean()
    assert float(got["smooth"]) == pytest.approx(float(smooth_ref))
    assert float(got["dyn"]) == pytest.approx(float(dyn_raw) - 0.25)  # below delta = 10
    assert float(got["bone_raw"]) == pytest.approx(float(bone_raw)) and float(got["bone"]) == pytest.approx(
        max(float(bone_raw), -0.5)
    )
    assert float(got["total"]) == pytest.approx(
        2 * float(smooth_ref) + 3 * (float(dyn_raw) - 0.25) + 5 * float(got["bone"])
    )


def test_grpo_advantages_kl_and_loss_direction() -> None:
    r = torch.tensor([[1.0, 2.0, 3.0, 6.0]])
    a = group_advantages(r, eps=1e-4)
    assert float(a.mean()) == pytest.approx(0.0, abs=1e-6) and float(a.std(unbiased=False)) == pytest.approx(
        1.0, abs=1e-3
    )
    mu, mu_ref = torch.zeros(1, 3, 4), torch.ones(1, 3, 4)
    assert float(gaussian_kl(mu, mu_ref, 0.5)) == pytest.approx(3 * 4 / (2 * 0.25))
    # Log-probs sum over steps; the best sample's likelihood rises under gradient descent on the loss.
    z = torch.randn(1, 4, 3, 2)
    mean = torch.zeros(1, 4, 3, 2, requires_grad=True)
    logp = gaussian_log_prob(z.view(4, 3, 2), mean.view(4, 3, 2), 0.3).view(1, 4, 3)
    loss = grpo_loss(logp, a, torch.zeros(1, 4), beta=0.1)
    loss.backward()
    with torch.no_grad():
        stepped = mean - 0.01 * mean.grad
    before = gaussian_log_prob(z[0, 3], mean[0, 3].detach(), 0.3).sum()
    after = gaussian_log_prob(z[0, 3], stepped[0, 3], 0.3).sum()
    assert after > before
    # The clipped form has the same gradient at ratio 1.
    mean.grad = None
    logp = gaussian_log_prob(z.view(4, 3, 2), mean.view(4, 3, 2), 0.3).view(1, 4, 3)
    grpo_loss(logp, a, torch.zeros(1, 4), 0.1, logp.detach(), clip_eps=0.2).backward()
    torch.testing.assert_close(mean.grad, (stepped - mean).detach() / -0.01)
