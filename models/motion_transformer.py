"""Autoregressive latent motion transformer (SkelGen4D stage 2, DESIGN.md section 1).

Tokens ``[c_text, z_1, ..., z_{T-1}]`` (``c_text = psi(text embedding)``) pass through pre-LN blocks
with a causal mask,

    f  = SelfAttn(LN(z)) + z
    z' = FFN(LN(f)) + f

and the output at position ``t`` predicts ``z_{t+1}`` (position 0, the text token, predicts
``z_1``). The text embedding is also added to every later position's input (``text_every``), so
the prompt acts on each prediction directly instead of only through attention to one prefix token.
The head predicts the next token itself (``residual=False``, the default) or a change
``z^_{t+1} = z_t + head(h_t)`` (``residual=True``; the head starts at zero). With the AE's
frame-change tokens decoded relative to the previous frame's reconstruction
(:meth:`~skelgen4d.tasks.training.codec.MotionCodec.decode_next`) an untrained residual model is
exactly constant velocity under teacher forcing, but its rollouts random-walk in token space and
diverge (measured on the demo's data: rollout / best trivial 675 against 4.7 for ``residual=False``
after 250 steps), so the ablation stays off.

Latents are the frozen AE's ``z_t`` standardised with the training set's mean/std (stored with
the checkpoint), so one shared ``sigma`` is meaningful across dimensions: the Gaussian policy of
Motion-GRPO and the sampling temperature both act in this space. Its std per dimension is
``sigma * noise_scale``: ``noise_scale`` (a buffer of RMS 1, set by the trainer from each
dimension's own one-step residual) keeps the noise off dimensions the model predicts well. With one
std for all, the root's step dimensions (residual 0.06 and 0.17 on the demo's data against a shared
0.46) were sampled with 3 to 8 times their own error, and the creature drifted at random.
With ``learned_spread`` a second head also scales each step's std by its own predicted ratio
(:func:`spread_nll`), so a standing creature is sampled with a standing creature's noise.

Optional training-only heads (``future_offsets``) also predict ``z_{t+k}`` from slot t's output
(multi-step targets, :func:`latent_losses`); generation reads only the one-step head.

Positions are learned and relative to the window's first frame; training uses random windows, so
generation beyond ``block_size`` simply slides the window (text token + the last frames).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class MotionTransformerConfig:
    latent_dim: int = 128  # D, the AE's latent size
    text_dim: int = 384  # C, the text encoder's embedding size
    block_size: int = 64  # tokens: text + up to block_size - 1 latents
    n_layer: int = 3
    n_head: int = 4
    n_embd: int = 128
    dropout: float = 0.0
    residual: bool = False  # True: predict z_{t+1} - z_t (zero-initialised: an untrained model repeats the last token)
    copy_gate: bool = True  # predict a_d z_t,d + head(h_t): a learned per-dimension share of the last token
    # The copy gate acts fully on the first ``copy_dims`` dimensions (None: all) and at most
    # ``copy_rest_max`` on the rest. The trainer uses this for the root's steps: their gate learns
    # ~0.95-1, so a rollout amplifies any bias of their head by 1 / (1 - a_d) and a creature told to
    # stand still accelerates (TransformerTrainConfig.step_copy_max).
    copy_dims: int | None = None
    copy_rest_max: float = 0.0
    # Each position also reads the state: the sum of all history tokens' first ``state_dims``
    # dimensions (0: no state; the trainer leaves out the root's steps, i.e. where it stands).
    state_dims: int = 0
    text_every: bool = True  # add c_text to every position's input too, not only as the prefix token
    guidance: float = 3.0  # classifier-free guidance weight of generation (1: none; needs text dropout in training)
    # Training-only heads: slot t also predicts z_{t+k-1} for each k here (multi-step targets make the
    # hidden state carry where the motion is going, not only its next frame); generation never reads
    # them. Off by default: measured (2, 4, 8, 16) helps the 60-creature zoo, hurts the demo (README).
    future_offsets: tuple[int, ...] = ()
    # Past ``block_size`` a rollout's window drops this many of its oldest frames at once, then
    # grows again with cached keys and values: one full recompute every ``slide`` steps instead of
    # every step (1: the window slides frame by frame). Training sees every window length, so a
    # window of ``block_size - slide`` to ``block_size - 1`` frames is as familiar as a full one.
    slide: int = 8
    # A second head predicts each step's std per dimension, as a log-ratio to sigma * noise_scale
    # (trained by the Gaussian likelihood of the residuals, on detached features: the means train as
    # without it). Sampling noise then follows the model's own uncertainty: an idle is sampled with
    # the small noise of a standing creature, not the pooled noise of every action.
    learned_spread: bool = True


LOG_SPREAD_RANGE = (-4.0, 1.5)  # the spread head's log-ratios are clamped here: stds within e^-4 .. e^1.5 of the pooled


class MotionOutputs(NamedTuple):
    """Teacher-forced outputs of :meth:`MotionTransformer.outputs`."""

    mean: torch.Tensor  # (B, T, D) z_hat: mean of each next token
    futures: list[torch.Tensor]  # each (B, T, D): the training-only heads of config.future_offsets
    log_spread: torch.Tensor  # (B, T, D) log of each step's std over sigma * noise_scale (0 without the head)


class CausalSelfAttention(nn.Module):
    def __init__(self, c: MotionTransformerConfig):
        super().__init__()
        assert c.n_embd % c.n_head == 0
        self.qkv = nn.Linear(c.n_embd, 3 * c.n_embd)
        self.proj = nn.Linear(c.n_embd, c.n_embd)
        self.n_head, self.dropout = c.n_head, c.dropout

    def forward(self, x: torch.Tensor, cache: dict | None = None) -> torch.Tensor:
        """x (B, T, C) -> (B, T, C). ``cache`` (a dict, filled in place): the keys and values of the
        slots before ``x``, so only new slots are computed (incremental decoding)."""
        B, T, C = x.shape
        q, k, v = self.qkv(x).split(C, dim=2)
        q, k, v = (t.view(B, T, self.n_head, C // self.n_head).transpose(1, 2) for t in (q, k, v))  # (B, nh, T, hs)
        if cache is not None:
            if "k" in cache:
                k, v = torch.cat([cache["k"], k], dim=2), torch.cat([cache["v"], v], dim=2)  # (B, nh, L, hs)
            cache["k"], cache["v"] = k, v
        L = k.shape[2]
        dropout = self.dropout if self.training else 0.0
        if L == T:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=dropout)
        else:  # new slots see every cached one and the new ones up to themselves
            mask = torch.ones(T, L, dtype=torch.bool, device=x.device).tril(diagonal=L - T)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)
        return self.proj(y.transpose(1, 2).contiguous().view(B, T, C))


class Block(nn.Module):
    def __init__(self, c: MotionTransformerConfig):
        super().__init__()
        self.ln_1, self.attn = nn.LayerNorm(c.n_embd), CausalSelfAttention(c)
        self.ln_2 = nn.LayerNorm(c.n_embd)
        self.ffn = nn.Sequential(
            nn.Linear(c.n_embd, 4 * c.n_embd), nn.GELU(), nn.Linear(4 * c.n_embd, c.n_embd), nn.Dropout(c.dropout)
        )

    def forward(self, z: torch.Tensor, cache: dict | None = None) -> torch.Tensor:
        f = self.attn(self.ln_1(z), cache) + z
        return self.ffn(self.ln_2(f)) + f


class MotionTransformer(nn.Module):
    def __init__(self, config: MotionTransformerConfig):
        super().__init__()
        self.config = c = config
        if c.slide < 1:
            raise ValueError(f"slide must be at least 1 frame, got {c.slide}")
        self.psi = nn.Linear(c.text_dim, c.n_embd)  # c_text = psi(CLIP(c))
        self.z_in = nn.Linear(c.latent_dim, c.n_embd)
        self.wpe = nn.Embedding(c.block_size, c.n_embd)
        self.blocks = nn.ModuleList([Block(c) for _ in range(c.n_layer)])
        self.ln_f = nn.LayerNorm(c.n_embd)
        self.head = nn.Linear(c.n_embd, c.latent_dim)
        self.future_heads = nn.ModuleList([nn.Linear(c.n_embd, c.latent_dim) for _ in c.future_offsets])
        self.spread_head = nn.Linear(c.n_embd, c.latent_dim) if c.learned_spread else None
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2 scaled init of residual projections
            if name.endswith("attn.proj.weight") or name.endswith("ffn.2.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * c.n_layer))
        nn.init.zeros_(self.head.weight)  # start at the mean token (or, residual, at repeating the last one)
        nn.init.zeros_(self.head.bias)
        if self.spread_head is not None:  # starts at the pooled std of every dimension
            nn.init.zeros_(self.spread_head.weight)
            nn.init.zeros_(self.spread_head.bias)
        # (D,) the copy gate starts closed (the mean token); the data opens it toward each
        # dimension's lag-1 autocorrelation, the AR(1) predictor, which decays in a rollout.
        self.copy = nn.Parameter(torch.zeros(c.latent_dim)) if c.copy_gate and not c.residual else None
        self.register_buffer("noise_scale", torch.ones(c.latent_dim))  # (D,) per-dimension share of sigma
        # Prompt whitening (set by the trainer from the training prompts; identity = raw embeddings).
        self.register_buffer("text_mean", torch.zeros(c.text_dim))  # (C,)
        self.register_buffer("text_whiten", torch.eye(c.text_dim))  # (C, C)
        self.state_in = nn.Linear(c.state_dims, c.n_embd) if c.state_dims else None
        if self.state_in is not None:
            nn.init.normal_(self.state_in.weight, mean=0.0, std=0.02)
            nn.init.zeros_(self.state_in.bias)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)

    def text_features(self, text: torch.Tensor) -> torch.Tensor:
        """(B, C) prompt embeddings -> (B, C) whitened: ``(e - text_mean) @ text_whiten``.

        A zero embedding is the empty prompt (text dropout, guidance's unconditional branch) and
        stays zero.
        """
        given = text.abs().sum(-1, keepdim=True) > 0
        return torch.where(given, (text - self.text_mean) @ self.text_whiten, torch.zeros_like(text))

    def forward(
        self, text: torch.Tensor, z: torch.Tensor, state_offset: torch.Tensor | None = None, futures: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
        """Teacher-forced means z_hat (B, T, D) (with ``futures``: and the future heads' predictions),
        see :meth:`outputs`."""
        out = self.outputs(text, z, state_offset)
        return (out.mean, out.futures) if futures else out.mean

    def outputs(self, text: torch.Tensor, z: torch.Tensor, state_offset: torch.Tensor | None = None) -> MotionOutputs:
        """Teacher-forced predictions.

        text : (B, C) text embeddings; z : (B, T, D) standardised latents of frames 1..T;
        state_offset : (B, state_dims) the summed tokens before ``z[:, 0]`` (a window that slid)
        returns :class:`MotionOutputs`; ``mean[:, t]`` predicts z[:, t] from text and z[:, :t]

        The tokens are frame changes, so their running sum tells how far the motion has got from
        its anchor (for an AE trained to be linear in changes, the latent of ``P_t - P_1``): the
        history alone says how it moves, the state also where it is, so a rollout can notice drift.
        """
        T = z.shape[1]
        if self.config.block_size < T:
            raise ValueError(f"sequence of {T} frames exceeds block_size {self.config.block_size}")
        c_text = self.psi(self.text_features(text)).unsqueeze(1)  # (B, 1, n_embd)
        x = self._slot_inputs(c_text, z, 0, T, state_offset)
        for block in self.blocks:
            x = block(x)
        h = self.ln_f(x)
        prev = torch.cat([torch.zeros_like(z[:, :1]), z[:, :-1]], dim=1)  # z_0 := 0 for the text slot
        return MotionOutputs(self._predict(h, prev), [head(h) for head in self.future_heads], self._log_spread(h))

    def _log_spread(self, h: torch.Tensor) -> torch.Tensor:
        """Final hidden states (B, T, n_embd) -> (B, T, D) log std ratios (zeros without the head)."""
        if self.spread_head is None:
            return h.new_zeros(h.shape[:-1] + (self.config.latent_dim,))
        return self.spread_head(h.detach()).clamp(*LOG_SPREAD_RANGE)

    def _slot_inputs(
        self,
        c_text: torch.Tensor,
        history: torch.Tensor,
        start: int,
        stop: int,
        state_offset: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The blocks' inputs (B, stop - start, n_embd) of slots ``start .. stop - 1`` of the sequence
        ``[c_text, history[:, 0], history[:, 1], ...]`` (slot k >= 1 holds ``history[:, k - 1]``).

        c_text (B, 1, n_embd); history (B, >= stop - 1, D); state_offset (B, state_dims) or None.
        A slot's input depends only on the slots up to it, so computing new slots alone is exact.
        """
        first = max(start, 1)  # the first latent slot among the computed ones
        x = self.z_in(history[:, first - 1 : stop - 1])  # (B, stop - first, n_embd)
        if start == 0:
            x = torch.cat([c_text, x], dim=1)
        x = x + self.wpe(torch.arange(start, stop, device=history.device))
        if self.config.text_every:
            every = c_text.expand(-1, stop - first, -1)
            x = x + (torch.cat([torch.zeros_like(c_text), every], dim=1) if start == 0 else every)
        if self.state_in is not None:
            S = self.config.state_dims
            before = torch.cat([torch.zeros_like(history[:, :1, :S]), history[:, : stop - 1, :S]], dim=1)
            state = torch.cumsum(before, dim=1)[:, start:stop]  # (B, stop - start, S): slot k sums history[:, :k]
            if state_offset is not None:
                state = state + state_offset.unsqueeze(1)
            x = x + self.state_in(state)
        return x

    def _predict(self, h: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
        """Final hidden states (B, T, n_embd) and each slot's last token ``prev`` (B, T, D) -> (B, T, D)."""
        delta = self.head(h)  # (B, T, D)
        if not self.config.residual and self.copy is None:
            return delta
        if self.config.residual:
            return prev + delta
        gate, k = self.copy, self.config.copy_dims
        if k is not None:
            gate = torch.cat([gate[:k], gate[k:].clamp(max=self.config.copy_rest_max)])
        return gate * prev + delta

    def window_start(self, frames: int) -> int:
        """The first of ``frames`` history frames that a rollout's window holds: 0 while they fit in
        ``block_size - 1``, then it moves ``config.slide`` frames at a time so the window holds
        ``block_size - slide`` to ``block_size - 1`` frames."""
        keep = self.config.block_size - 1
        over, slide = frames - keep, min(self.config.slide, keep)  # a window keeps at least its newest frame
        return 0 if over <= 0 else slide * math.ceil(over / slide)

    def next_mean(self, text: torch.Tensor, history: torch.Tensor, guidance: float = 1.0) -> torch.Tensor:
        """Mean of the next latent given ``history`` (B, t, D) -> (B, D): :meth:`next_distribution`'s."""
        return self.next_distribution(text, history, guidance)[0]

    def next_distribution(
        self, text: torch.Tensor, history: torch.Tensor, guidance: float = 1.0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log spread (each (B, D)) of the next latent given ``history`` (B, t, D), read
        through the window a rollout holds (:meth:`window_start`); the frames before it enter as the
        summed state.

        One full forward pass per call: the simple twin of :meth:`rollout`'s cached steps (tests
        compare them), and the one-off query for a given history.

        ``guidance`` w != 1: classifier-free guidance of the mean ``mu_0 + w (mu_text - mu_0)``,
        ``mu_0`` the prediction for a zero text embedding (what training with text dropout sees);
        the spread is the prompted branch's.
        """
        B = history.shape[0]
        start = self.window_start(history.shape[1])
        window = history[:, start:]
        offset = history[:, :start, : self.config.state_dims].sum(1) if start else None
        # Append a dummy slot: outputs() predicts frame k from frames < k, so the last output is the next frame.
        padded = torch.cat([window, torch.zeros_like(window[:, :1])], dim=1)
        if guidance == 1.0:
            out = self.outputs(text, padded, offset)
            return out.mean[:, -1], out.log_spread[:, -1]
        out = self.outputs(
            torch.cat([text, torch.zeros_like(text)]),
            padded.repeat(2, 1, 1),
            None if offset is None else offset.repeat(2, 1),
        )
        return _guided(out.mean[:, -1], guidance), out.log_spread[:B, -1]

    def rollout(
        self,
        text: torch.Tensor,
        context: torch.Tensor,
        steps: int,
        sigma: float = 0.0,
        generator: torch.Generator | None = None,
        guidance: float = 1.0,
        grad: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample ``steps`` latents after ``context`` (B, t0, D): ``z ~ N(mu, diag(sigma * noise_scale * spread)^2)``,
        sigma 0 = greedy; ``spread`` the spread head's std ratio of each step (1 without it; with
        guidance the prompted branch's).

        ``guidance``: see :meth:`next_mean` (1, the default, is the plain policy GRPO trains).
        ``grad``: leave autograd as it is (training backpropagates through free rollouts); else no_grad.
        returns (latents (B, t0 + steps, D), means (B, steps, D)); the window slides past block_size.
        """
        with contextlib.nullcontext() if grad else torch.no_grad():
            return self._rollout(text, context, steps, sigma, generator, guidance)

    def _rollout(self, text, context, steps, sigma, generator, guidance) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`rollout`'s steps (same arguments), under the autograd mode the caller chose."""
        z, means = context, []
        S = self.config.state_dims
        both = text if guidance == 1.0 else torch.cat([text, torch.zeros_like(text)])  # guidance: + unconditional
        c_text = self.psi(self.text_features(both)).unsqueeze(1)  # (B or 2B, 1, n_embd)
        start, offset = 0, None  # the window's first frame in z; the state of the frames before it
        caches: list[dict] = [{} for _ in self.blocks]
        cached = 0  # slots of the window whose keys and values the caches hold
        for _ in range(steps):
            first = self.window_start(z.shape[1])
            if first != start:  # the window slides: its slots' positions change
                start, cached = first, 0
                caches = [{} for _ in self.blocks]
                offset = z[:, :start, :S].sum(1) if S else None
                if offset is not None and guidance != 1.0:
                    offset = offset.repeat(2, 1)
            window = z[:, start:]
            history = window if guidance == 1.0 else window.repeat(2, 1, 1)
            x = self._slot_inputs(c_text, history, cached, window.shape[1] + 1, offset)
            for block, cache in zip(self.blocks, caches):
                x = block(x, cache)
            cached = window.shape[1] + 1
            h = self.ln_f(x[:, -1:])
            mu = self._predict(h, history[:, -1:])[:, 0]
            if guidance != 1.0:
                mu = _guided(mu, guidance)
            z_next = mu
            if sigma > 0:
                std = sigma * self.noise_scale * self._log_spread(h)[: mu.shape[0], 0].exp()  # (B, D)
                z_next = mu + std * torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            z = torch.cat([z, z_next.unsqueeze(1)], dim=1)
            means.append(mu)
        return z, torch.stack(means, dim=1) if means else context[:, :0]


def _guided(both: torch.Tensor, guidance: float) -> torch.Tensor:
    """Classifier-free guidance: ``both`` (2B, D) stacks the prompted means over the unprompted ones
    -> (B, D) ``mu_0 + w (mu_text - mu_0)``."""
    cond, uncond = both.chunk(2)
    return uncond + guidance * (cond - uncond)


def masked_latent_mse(pred: torch.Tensor, truth: torch.Tensor, time_mask: torch.Tensor) -> torch.Tensor:
    """pred, truth (B, T, D); time_mask (B, T) valid frames -> scalar MSE over valid frames, mean over D."""
    w = time_mask.float().unsqueeze(-1)  # (B, T, 1)
    return ((pred.float() - truth.float()).pow(2) * w).sum() / (w.sum().clamp(min=1) * truth.shape[-1])


def spread_nll(
    log_spread: torch.Tensor, pred: torch.Tensor, truth: torch.Tensor, time_mask: torch.Tensor
) -> torch.Tensor:
    """Gaussian negative log-likelihood (less its constant) of the residuals ``truth - pred`` under stds
    ``exp(log_spread)`` times the batch's own RMS residual per dimension.

    log_spread, pred, truth : (B, T, D); time_mask : (B, T) valid frames. ``pred`` is detached: the
    loss trains the spread alone, whose minimiser is each step's residual std over the pooled one.
    returns a scalar: mean over valid frames and D.
    """
    w = time_mask.float().unsqueeze(-1)  # (B, T, 1)
    r = truth.float() - pred.detach().float()
    rms = ((r.pow(2) * w).sum((0, 1)) / w.sum().clamp(min=1)).sqrt().clamp(min=1e-6)  # (D,)
    s = log_spread.float()
    nll = s + 0.5 * (r / rms).pow(2) * torch.exp(-2.0 * s)
    return (nll * w).sum() / (w.sum().clamp(min=1) * truth.shape[-1])


def latent_losses(
    model: MotionTransformer,
    text: torch.Tensor,
    z: torch.Tensor,
    time_mask: torch.Tensor,
    z_in: torch.Tensor | None = None,
    state_offset: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (z_hat (B, T, D), L_feat, L_future, L_spread): MSE to the frozen encoder's latents over valid
    frames (mean over D), the mean over ``future_offsets`` of head k's MSE (slot t -> z_{t+k-1}; 0
    without heads), and the spread head's :func:`spread_nll` (0 without it).

    ``z_in`` (default ``z``) is what the model reads as history, e.g. a noised copy: predicting the
    clean next latent from a perturbed past teaches the rollout to pull back instead of drifting.
    ``state_offset``: as :meth:`MotionTransformer.outputs` (a window that starts past its anchor).
    """
    z_hat, futures, log_spread = model.outputs(text, z if z_in is None else z_in, state_offset)
    T = z.shape[1]
    future = [
        masked_latent_mse(pred[:, : T - k + 1], z[:, k - 1 :], time_mask[:, k - 1 :])
        for k, pred in zip(model.config.future_offsets, futures)
        if k <= T
    ]
    l_future = torch.stack(future).mean() if future else z_hat.new_zeros(())
    l_spread = spread_nll(log_spread, z_hat, z, time_mask) if model.spread_head is not None else z_hat.new_zeros(())
    return z_hat, masked_latent_mse(z_hat, z, time_mask), l_future, l_spread


def amplitude_loss(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Phase-free motion-amplitude loss: squared difference of each dimension's std over time.

    pred, truth : (B, T, D) latents of a free rollout and of the data; mask : (B, T) valid frames.
    A rollout that keeps moving but drifts out of phase pays nothing here, one that settles into
    the mean token (the fixed point MSE pulls uncertain predictions to) pays the motion it lost.
    returns a scalar: mean over sequences with two or more valid frames and over D.
    """
    w = mask.float().unsqueeze(-1)  # (B, T, 1)
    n = w.sum(1)  # (B, 1)

    def std(x: torch.Tensor) -> torch.Tensor:  # (B, D)
        mean = (x * w).sum(1) / n.clamp(min=1)
        return (((x - mean.unsqueeze(1)) ** 2 * w).sum(1) / n.clamp(min=1) + 1e-6).sqrt()

    keep = (n[:, 0] >= 2).float()  # (B,)
    per_seq = (std(pred.float()) - std(truth.float())).pow(2).mean(-1)  # (B,)
    return (per_seq * keep).sum() / keep.sum().clamp(min=1)


def free_rollout_losses(
    model: MotionTransformer, text: torch.Tensor, z: torch.Tensor, time_mask: torch.Tensor, start: int, frames: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll the model out freely (greedy, with gradients) from the first ``start`` true latents for
    ``frames`` steps and score what it generates against the data's next ``frames`` latents.

    text : (B, C); z : (B, T, D) true latents, T >= start + frames; time_mask : (B, T) valid frames.
    returns (:func:`amplitude_loss`, MSE over valid frames and D): the motion the rollout loses, and
    how far it leaves the data's path (``start`` 1: from the anchor and the prompt alone, as generation).
    """
    free, _ = model.rollout(text, z[:, :start], frames, grad=True)  # (B, start + frames, D)
    pred, truth, mask = free[:, start:], z[:, start : start + frames], time_mask[:, start : start + frames]
    return amplitude_loss(pred, truth, mask), masked_latent_mse(pred, truth, mask)


def own_history(
    model: MotionTransformer,
    text: torch.Tensor,
    z: torch.Tensor,
    swap: torch.Tensor,
    passes: int = 1,
    state_offset: torch.Tensor | None = None,
) -> torch.Tensor:
    """The history a rollout-trained step reads: ``z`` with the ``swap``ped tokens replaced by the
    model's own predictions, made ``passes`` times (parallel scheduled sampling).

    text : (B, C); z : (B, T, D) true latents; swap : (B, T) bool, True where the model's token is
    used (position 0, the anchor, should stay False). Pass k predicts from pass k-1's mixed history,
    so a swapped token carries up to k steps of compounding error; with every later token swapped
    and ``passes >= T - 1`` the history is the model's greedy rollout from the anchor.
    ``state_offset`` (B, state_dims): the summed tokens before ``z[:, 0]``, as :meth:`MotionTransformer.outputs`.
    Gradients flow through the model's own tokens (a loss on predictions from this history also
    trains the predictions it is made of) unless the caller runs it under ``torch.no_grad()``.
    returns (B, T, D)
    """
    mixed = z
    for _ in range(max(1, passes)):
        mixed = torch.where(swap.unsqueeze(-1), model(text, mixed, state_offset), z)
    return mixed


@torch.no_grad()
def generate_motion(
    model: MotionTransformer,
    ae,
    text: torch.Tensor,
    first_pose: torch.Tensor,
    parents: torch.Tensor,
    depth: torch.Tensor,
    frames: int,
    pose_mean: torch.Tensor,
    pose_std: torch.Tensor,
    latent_mean: torch.Tensor,
    latent_std: torch.Tensor,
    temperature: float = 0.0,
    sigma: float = 1.0,
    seed: int = 0,
    samples: int = 1,
    keep_first: bool = True,
) -> torch.Tensor:
    """Roll out ``P_2..P_T`` from ``P_1`` and a prompt embedding.

    text (C,); first_pose (J, 6) raw (un-normalised); parents, depth (J,) long; pose_mean/std (6,);
    latent_mean/std (D,). Sampling: ``z_t ~ N(mu_theta, diag(temperature * sigma * noise_scale)^2)``
    in the standardised latent space (``sigma``: the policy's shared std), seeded; temperature 0 = greedy.
    Any ``frames``: the context window slides beyond ``block_size``.

    returns (samples, frames, J, 6) raw poses; frame 1 is ``first_pose`` itself when ``keep_first``
    (else its auto-encoded reconstruction).
    """
    device = next(model.parameters()).device
    mask = torch.ones(first_pose.shape[0], dtype=torch.bool, device=device)
    code = ae.code(parents.to(device), depth.to(device), mask)  # (J, E)
    p1 = (first_pose.to(device) - pose_mean) / pose_std
    z1 = (ae.encode(p1, code, mask) - latent_mean) / latent_std  # (D,)
    gen = torch.Generator(device=device).manual_seed(int(seed))
    ctx = z1.expand(samples, 1, -1)
    z, _ = model.rollout(text.to(device).expand(samples, -1), ctx, frames - 1, sigma=temperature * sigma, generator=gen)
    poses = ae.decode(z * latent_std + latent_mean, code, mask) * pose_std + pose_mean  # (S, T, J, 6)
    if keep_first:
        poses[:, 0] = first_pose.to(device)
    return poses
