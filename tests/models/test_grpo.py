"""Motion-GRPO's numerics (models/grpo.py): the dynamics reward capped at the data, the exact KL of
Gaussian policies with different stds, log-probs with a learned std."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skelgen4d.models.grpo import RewardConfig, gaussian_kl, gaussian_log_prob, motion_rewards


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
