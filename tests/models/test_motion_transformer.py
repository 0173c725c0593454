"""The motion transformer itself (models/motion_transformer.py): the state past the sliding window,
the prompt at every position, guidance, incremental rollouts against their recomputing twin,
parallel scheduled sampling, prompt whitening, the free rollout's amplitude loss and the multi-step
heads. Tiny random models, no data."""

from __future__ import annotations

from dataclasses import replace
from itertools import pairwise

import pytest
import torch

from skelgen4d.models.motion_transformer import (
    MotionTransformer,
    MotionTransformerConfig,
    amplitude_loss,
    free_rollout_losses,
    latent_losses,
    own_history,
    spread_nll,
)
from skelgen4d.models.text_encoders import HashingTextEncoder, prompt_whitening

TINY = MotionTransformerConfig(block_size=32, n_layer=1, n_head=2, n_embd=32, latent_dim=10, text_dim=16)


def test_the_state_reaches_past_the_sliding_window() -> None:
    """With the state input, two histories that share their last window but not what came before
    it predict differently (the summed tokens differ); without it (``state_dims`` 0) identically.
    The state sums only its first ``state_dims`` dimensions."""
    torch.manual_seed(0)
    text = torch.randn(1, 16)
    window = TINY.block_size - 1
    recent = torch.randn(1, window, 10)
    early = torch.randn(2, 5, 10)
    histories = torch.cat([early, recent.expand(2, -1, -1)], dim=1)  # (2, 5 + window, 10)
    same_state = histories.clone()
    same_state[1, :5, :6] = histories[0, :5, :6]  # the dims the state leaves out differ only
    for dims, expect_same in ((6, False), (0, True)):
        tf = MotionTransformer(replace(TINY, state_dims=dims)).eval()
        torch.nn.init.normal_(tf.head.weight, std=0.1)
        mu = tf.next_mean(text.expand(2, -1), histories)
        assert torch.allclose(mu[0], mu[1]) == expect_same, dims
        if dims:
            mu = tf.next_mean(text.expand(2, -1), same_state)
            assert torch.allclose(mu[0], mu[1], atol=1e-6)


def _reference_rollout(tf: MotionTransformer, text, context, steps, sigma, seed, guidance) -> torch.Tensor:
    """The rollout's simple twin: every step recomputes the whole window through ``next_mean``."""
    gen, z = torch.Generator().manual_seed(seed), context
    for _ in range(steps):
        mu, log_spread = tf.next_distribution(text, z, guidance)
        noise = torch.randn(mu.shape, generator=gen) if sigma > 0 else 0.0
        z = torch.cat([z, (mu + sigma * tf.noise_scale * log_spread.exp() * noise).unsqueeze(1)], dim=1)
    return z


def test_the_window_slides_by_whole_chunks_and_never_overflows() -> None:
    """The window holds every frame while they fit, then ``block_size - slide`` to ``block_size - 1``
    of the latest ones; ``slide`` 1 keeps exactly the last ``block_size - 1``."""
    keep = TINY.block_size - 1
    for slide in (1, 8):
        tf = MotionTransformer(replace(TINY, slide=slide))
        held = [n - tf.window_start(n) for n in range(1, 4 * TINY.block_size)]
        assert held[:keep] == list(range(1, keep + 1))
        assert min(held[keep:]) == keep - slide + 1 and max(held[keep:]) == keep
        starts = [tf.window_start(n) for n in range(1, 4 * TINY.block_size)]
        assert all(b - a in (0, slide) for a, b in pairwise(starts))
    wide = MotionTransformer(replace(TINY, slide=2 * TINY.block_size))  # wider than the window: newest frame kept
    assert [n - wide.window_start(n) for n in range(keep, keep + 4)] == [keep, 1, 2, 3]
    with pytest.raises(ValueError, match="slide"):
        MotionTransformer(replace(TINY, slide=0))


def test_the_cached_rollout_equals_recomputing_every_window() -> None:
    """Incremental decoding (keys and values of the window's slots kept until it slides, then
    recomputed once) gives the twin's rollout: greedy and sampled, with and without guidance, with
    the state input, the copy gate and the spread head, across several slides and frame by frame."""
    torch.manual_seed(0)
    cases = ((6, 1.0, 0.0, 8, False), (6, 3.0, 0.5, 8, False), (0, 2.0, 0.0, 8, False), (6, 1.0, 0.0, 1, False))
    for dims, guidance, sigma, slide, spread in (*cases, (6, 3.0, 0.5, 8, True), (6, 1.0, 0.5, 1, True)):
        tf = MotionTransformer(replace(TINY, state_dims=dims, slide=slide, learned_spread=spread)).eval()
        torch.nn.init.normal_(tf.head.weight, std=0.1)
        if spread:
            torch.nn.init.normal_(tf.spread_head.weight, std=0.3)
        text, context = torch.randn(3, 16), torch.randn(3, 2, 10)
        steps = TINY.block_size + 2 * slide + 5  # through two slides of the window
        fast, means = tf.rollout(text, context, steps, sigma, torch.Generator().manual_seed(7), guidance)
        twin = _reference_rollout(tf, text, context, steps, sigma, 7, guidance)
        torch.testing.assert_close(fast, twin, atol=1e-5, rtol=1e-5)
        assert means.shape == (3, steps, 10)


def test_the_prompt_reaches_every_prediction() -> None:
    """With text at every position, two prompts give different predictions at every frame; without it
    (the ablation) the prompt reaches later frames only through attention to the prefix token."""
    torch.manual_seed(0)
    z = torch.randn(1, 12, 10)
    text = torch.randn(2, 16)
    for every in (True, False):
        tf = MotionTransformer(replace(TINY, text_every=every)).eval()
        torch.nn.init.normal_(tf.head.weight, std=0.1)
        out = tf(text, z.expand(2, -1, -1))
        gap = (out[0] - out[1]).norm(dim=-1)  # (T,)
        assert torch.all(gap > 0)
        if every:
            with_every = gap[1:].mean()
        else:
            assert with_every > 2 * gap[1:].mean()  # the prefix alone is a much weaker signal later on


def test_classifier_free_guidance_extrapolates_from_the_unconditional_prediction() -> None:
    torch.manual_seed(0)
    tf = MotionTransformer(TINY).eval()
    torch.nn.init.normal_(tf.head.weight, std=0.1)
    history, text = torch.randn(2, 7, 10), torch.randn(2, 16)
    cond, uncond = tf.next_mean(text, history), tf.next_mean(torch.zeros_like(text), history)
    assert not torch.allclose(cond, uncond)
    torch.testing.assert_close(tf.next_mean(text, history, guidance=0.0), uncond)
    torch.testing.assert_close(tf.next_mean(text, history, guidance=3.0), uncond + 3 * (cond - uncond))
    _, means = tf.rollout(text, history[:, :2], 4, guidance=3.0)
    torch.testing.assert_close(means[:, 0], tf.next_mean(text, history[:, :2], guidance=3.0))


def test_own_history_passes_compound_into_the_free_rollout() -> None:
    """Parallel scheduled sampling: with every token after the anchor swapped, pass k makes the
    first k tokens those of the model's greedy rollout from the anchor (T - 1 passes: the whole
    rollout); one pass is the one-step prediction from the true history; unswapped tokens stay."""
    torch.manual_seed(0)
    tf = MotionTransformer(replace(TINY, state_dims=4)).eval()
    torch.nn.init.normal_(tf.head.weight, std=0.3)
    z, text = torch.randn(2, 9, 10), torch.randn(2, 16)
    swap = torch.ones(2, 9, dtype=torch.bool)
    swap[:, 0] = False
    rolled, _ = tf.rollout(text, z[:, :1], 8)  # (2, 9, 10)
    torch.testing.assert_close(own_history(tf, text, z, swap, 1)[:, 1:], tf(text, z)[:, 1:])
    three = own_history(tf, text, z, swap, 3)
    torch.testing.assert_close(three[:, :4], rolled[:, :4])
    assert not torch.allclose(three[:, 5:], rolled[:, 5:])  # four steps on: not yet the rollout
    torch.testing.assert_close(own_history(tf, text, z, swap, 8), rolled)
    some = swap & (torch.rand(2, 9) < 0.5)
    assert torch.equal(own_history(tf, text, z, some, 3)[~some], z[~some])


def test_whitened_prompts_weigh_every_direction_alike_and_the_empty_prompt_stays_empty() -> None:
    """Whitening against a twin from the SVD ``X = U S V^T`` of the centred training embeddings:
    ``X @ whiten = U diag(S / sqrt(S^2 / N + ridge * max(S^2) / N)) V^T``. A direction the prompts do
    not span (an unseen creature's name) is dropped; the empty prompt stays zero."""
    prompts = [f"a {c}, action {a}." for c in ("dog", "horse", "cat") for a in ("walk", "idle", "idle to walk")]
    emb = HashingTextEncoder(dim=64).encode(prompts)  # (9, 64)
    mean, whiten = prompt_whitening(emb, ridge=1e-2)
    n = len(prompts)
    centred = emb.double() - emb.double().mean(0)
    u, s, vt = torch.linalg.svd(centred, full_matrices=False)
    keep = s > 1e-6 * s.max()
    lam = s[keep] ** 2 / n
    twin = (u[:, keep] * (s[keep] / (lam + 1e-2 * lam.max()).sqrt())) @ vt[keep]
    w = centred @ whiten.double()  # (9, 64)
    torch.testing.assert_close(w, twin, atol=1e-4, rtol=1e-4)
    # dog walk vs horse walk: whitened, the shared action counts as much as the differing creature
    cos = torch.nn.functional.cosine_similarity
    assert cos(w[0], w[3], dim=0) > cos(centred[0], centred[3], dim=0) + 0.1
    r = torch.randn(64, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    outside = r - vt[keep].T @ (vt[keep] @ r)  # orthogonal to every training prompt
    assert float((outside @ whiten.double()).norm()) < 1e-4 * float(outside.norm())
    tf = MotionTransformer(replace(TINY, text_dim=64)).eval()
    tf.text_mean.copy_(mean)
    tf.text_whiten.copy_(whiten)
    assert torch.equal(tf.text_features(torch.zeros(2, 64)), torch.zeros(2, 64))
    torch.testing.assert_close(tf.text_features(emb), (emb - mean) @ whiten)
    single_mean, single = prompt_whitening(emb[:1])  # one prompt spans nothing: the raw embedding
    assert torch.equal(single, torch.eye(64)) and torch.equal(single_mean, torch.zeros(64))


def test_own_history_backpropagates_unless_detached() -> None:
    """A loss on predictions from the model's own history also trains the tokens that history holds:
    its gradient differs from the detached history's (``torch.no_grad``), same values otherwise."""
    torch.manual_seed(0)
    tf = MotionTransformer(TINY)
    torch.nn.init.normal_(tf.head.weight, std=0.3)
    z, text = torch.randn(2, 6, 10), torch.randn(2, 16)
    swap = torch.ones(2, 6, dtype=torch.bool)
    swap[:, 0] = False

    def head_gradient(history: torch.Tensor) -> torch.Tensor:
        tf.zero_grad()
        (tf(text, history) - z).pow(2).mean().backward()
        return tf.head.weight.grad.clone()

    with torch.no_grad():
        detached = own_history(tf, text, z, swap, 2)
    through = own_history(tf, text, z, swap, 2)
    assert through.requires_grad and not detached.requires_grad
    torch.testing.assert_close(through.detach(), detached)
    assert not torch.allclose(head_gradient(through), head_gradient(detached))


def test_amplitude_loss_ignores_phase_and_charges_lost_motion() -> None:
    """A sinusoid shifted in phase costs nothing, a damped copy costs its lost amplitude, and
    masked frames are left out (a sequence that ends early is measured on its own frames)."""
    t = torch.arange(40, dtype=torch.float32)
    truth = torch.stack([torch.sin(t / 3), 2 * torch.cos(t / 5)], -1)[None]  # (1, 40, 2)
    shifted = torch.stack([torch.sin(t / 3 + 1.3), 2 * torch.cos(t / 5 - 2.0)], -1)[None]
    mask = torch.ones(1, 40, dtype=torch.bool)
    assert float(amplitude_loss(shifted, truth, mask)) < 0.02
    damped = truth * torch.exp(-t / 10)[None, :, None]
    assert float(amplitude_loss(damped, truth, mask)) > 0.2
    early = mask.clone()
    early[:, 20:] = False
    garbage = truth.clone()
    garbage[:, 20:] = 100.0
    torch.testing.assert_close(amplitude_loss(garbage, truth, early), amplitude_loss(truth, truth, early))


def test_the_rollout_with_gradients_is_the_generation_rollout() -> None:
    """Same latents as the generation rollout (which runs under no_grad), and a loss on them reaches
    the weights: what free-rollout training backpropagates through is what generation computes."""
    torch.manual_seed(0)
    tf = MotionTransformer(TINY)
    torch.nn.init.normal_(tf.head.weight, std=0.3)
    text, context = torch.randn(2, 16), torch.randn(2, 3, 10)
    plain, _ = tf.rollout(text, context, 5)
    free, _ = tf.rollout(text, context, 5, grad=True)
    assert not plain.requires_grad and free.requires_grad
    torch.testing.assert_close(free.detach(), plain)
    free[:, 3:].pow(2).mean().backward()
    assert tf.head.weight.grad is not None and float(tf.head.weight.grad.abs().sum()) > 0


def test_free_rollout_losses_score_the_generation_rollout_against_the_data() -> None:
    """The two free-rollout losses are the amplitude loss and the masked MSE of exactly what the
    generation rollout produces from the given frames, and both train the model."""
    torch.manual_seed(0)
    tf = MotionTransformer(TINY)
    torch.nn.init.normal_(tf.head.weight, std=0.3)
    text, z = torch.randn(2, 16), torch.randn(2, 9, 10)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 6:] = False  # the second sequence ends after 6 frames
    amp, track = free_rollout_losses(tf, text, z, mask, 2, 6)
    rolled, _ = tf.rollout(text, z[:, :2], 6)
    w = mask[:, 2:8].float().unsqueeze(-1)
    expected = ((rolled[:, 2:] - z[:, 2:8]).pow(2) * w).sum() / (w.sum() * 10)
    torch.testing.assert_close(track.detach(), expected)
    torch.testing.assert_close(amp.detach(), amplitude_loss(rolled[:, 2:], z[:, 2:8], mask[:, 2:8]))
    (amp + track).backward()
    assert float(tf.head.weight.grad.abs().sum()) > 0


def test_future_heads_score_each_offset_and_leave_generation_alone() -> None:
    """Head k at slot t is scored against z_{t+k-1} on valid frames only (a per-slot loop twin), its
    gradient reaches the shared blocks, and generation ignores the heads: same next-frame means and
    rollouts as the same weights without them."""
    torch.manual_seed(0)
    config = replace(TINY, future_offsets=(2, 4))
    tf = MotionTransformer(config)
    torch.nn.init.normal_(tf.head.weight, std=0.3)
    text, z = torch.randn(2, 16), torch.randn(2, 9, 10)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 6:] = False
    z_hat, _, l_future, _ = latent_losses(tf, text, z, mask)
    _, futures = tf(text, z, futures=True)
    per_offset = []
    for k, pred in zip((2, 4), futures):
        terms = [
            (pred[b, t] - z[b, t + k - 1]).pow(2).mean()
            for b in range(2)
            for t in range(9 - k + 1)
            if mask[b, t + k - 1]
        ]
        per_offset.append(torch.stack(terms).mean())
    torch.testing.assert_close(l_future, torch.stack(per_offset).mean())
    l_future.backward()
    assert float(tf.blocks[0].attn.qkv.weight.grad.abs().sum()) > 0
    assert tf.head.weight.grad is None or float(tf.head.weight.grad.abs().sum()) == 0
    plain = MotionTransformer(replace(TINY, future_offsets=()))
    plain.load_state_dict({k: v for k, v in tf.state_dict().items() if not k.startswith("future_heads")})
    torch.testing.assert_close(plain(text, z), z_hat.detach())
    torch.testing.assert_close(plain.rollout(text, z[:, :2], 5)[0], tf.rollout(text, z[:, :2], 5)[0])
    assert float(latent_losses(plain, text, z, mask)[2]) == 0.0


def test_the_copy_gate_caps_the_dimensions_past_copy_dims() -> None:
    """With ``copy_dims`` k the prediction is ``a_d z_t-1,d + head`` on the first k dimensions and
    ``min(a_d, copy_rest_max) z_t-1,d + head`` on the rest (the root's steps); None: the full gate on all."""
    torch.manual_seed(0)
    text, z = torch.randn(2, 16), torch.randn(2, 7, 10)
    prev = torch.cat([torch.zeros_like(z[:, :1]), z[:, :-1]], dim=1)
    for dims, cap in ((None, 0.0), (6, 0.0), (6, 0.7)):
        tf = MotionTransformer(replace(TINY, copy_dims=dims, copy_rest_max=cap)).eval()
        torch.nn.init.uniform_(tf.copy, 0.5, 1.0)  # the head starts at zero: the prediction is the gate's part
        with torch.no_grad():
            pred = tf(text, z)
        gate = tf.copy.detach().clone()
        if dims is not None:
            gate[dims:] = gate[dims:].clamp(max=cap)
        assert torch.allclose(pred, gate * prev, atol=1e-6), (dims, cap)


def test_the_spread_head_starts_at_the_pooled_std_and_sets_each_steps_noise() -> None:
    """Zero-initialised, the spread head samples exactly as a model without it; with its log-ratio
    at log 0.25 every sampled step lies a quarter as far from its mean. Its features are detached:
    the spread's loss leaves the rest of the model alone."""
    torch.manual_seed(0)
    plain = MotionTransformer(replace(TINY, learned_spread=False)).eval()
    torch.nn.init.normal_(plain.head.weight, std=0.1)
    spread = MotionTransformer(replace(TINY, learned_spread=True)).eval()
    spread.load_state_dict(plain.state_dict(), strict=False)
    text, context = torch.randn(3, 16), torch.randn(3, 2, 10)
    sample = lambda tf: tf.rollout(text, context, 12, 0.5, torch.Generator().manual_seed(3))  # noqa: E731
    torch.testing.assert_close(sample(spread)[0], sample(plain)[0])
    torch.nn.init.constant_(spread.spread_head.bias, torch.log(torch.tensor(0.25)).item())
    (z_plain, mu_plain), (z_narrow, mu_narrow) = sample(plain), sample(spread)
    torch.testing.assert_close(mu_narrow[:, 0], mu_plain[:, 0])  # the first step's mean is the same
    torch.testing.assert_close(z_narrow[:, 2] - mu_narrow[:, 0], 0.25 * (z_plain[:, 2] - mu_plain[:, 0]))
    out = spread.train().outputs(text, torch.randn(3, 8, 10))
    spread_nll(out.log_spread, out.mean, torch.randn(3, 8, 10), torch.ones(3, 8, dtype=torch.bool)).backward()
    assert spread.spread_head.weight.grad is not None
    assert all(p.grad is None for n, p in spread.named_parameters() if not n.startswith("spread_head"))


def test_the_spread_loss_is_least_at_each_residuals_own_size() -> None:
    """spread_nll is a Gaussian likelihood in the log-ratio to the batch's RMS residual per dimension:
    its gradient vanishes at log(|r| / rms) element by element, and any other spread costs more."""
    g = torch.Generator().manual_seed(4)
    pred, truth = torch.randn(2, 6, 3, generator=g), torch.randn(2, 6, 3, generator=g)
    mask = torch.ones(2, 6, dtype=torch.bool)
    r = truth - pred
    rms = r.pow(2).mean((0, 1)).sqrt()
    best = torch.log(r.abs() / rms).requires_grad_(True)
    value = spread_nll(best, pred, truth, mask)
    value.backward()
    assert float(best.grad.abs().max()) < 1e-6
    for shift in (-0.3, 0.3):
        assert float(spread_nll(best.detach() + shift, pred, truth, mask)) > float(value.detach())
