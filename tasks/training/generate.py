"""Generation from a transformer or GRPO checkpoint: ``P_1`` + prompt -> ``P_2 .. P_T``."""

from __future__ import annotations

import os

import numpy as np
import torch

from ...models.device import resolve_device
from ...models.skeleton_ae import joint_depths
from ...models.text_encoders import make_text_encoder
from .codec import MotionCodec
from .grpo import transformer_from_state
from .loop import load_checkpoint


class MotionGenerator:
    """Generation from a transformer or GRPO checkpoint (both hold the AE, statistics and sigma)."""

    def __init__(self, checkpoint: str | os.PathLike[str], device: str = "auto"):
        state = load_checkpoint(checkpoint)
        self.device = resolve_device(device)
        self.model = transformer_from_state(state).to(self.device).eval()
        self.codec = MotionCodec.from_state(state, self.device)
        self.sigma = float(state["sigma"])
        self.text_encoder = make_text_encoder(state["config"]["text_encoder"])

    def generate(
        self,
        first_pose: np.ndarray,
        parents: np.ndarray,
        prompt: str,
        frames: int,
        temperature: float = 0.0,
        seed: int = 0,
        samples: int = 1,
    ) -> np.ndarray:
        """(J, 6) raw ``P_1`` + prompt -> (samples, frames, J, 6) raw poses; frame 1 is ``P_1`` itself.

        Sampling: ``z_t ~ N(mu_theta, (temperature * sigma)^2)`` in the standardised token space,
        seeded; temperature 0 is greedy. Any ``frames``: the context window slides past
        ``block_size``. Every frame is decoded relative to ``P_1`` and the root's steps are
        integrated from ``P_1``'s root, so the motion starts where the skeleton stands.
        """
        first = np.repeat(np.asarray(first_pose)[None], samples, axis=0)
        return self.generate_batch(first, parents, [prompt] * samples, frames, temperature, seed)

    @torch.no_grad()
    def generate_batch(
        self,
        first_poses: np.ndarray,
        parents: np.ndarray,
        prompts: list[str],
        frames: int,
        temperature: float = 0.0,
        seed: int = 0,
    ) -> np.ndarray:
        """N conditions of one skeleton in one rollout: (N, J, 6) raw first poses + N prompts ->
        (N, frames, J, 6) raw poses, as :meth:`generate` makes each (one seeded noise stream for the
        batch: N copies of one condition are exactly ``generate(..., samples=N)``)."""
        dev, codec = self.device, self.codec
        if len(prompts) != len(first_poses):
            raise ValueError(f"{len(prompts)} prompts for {len(first_poses)} first poses")
        parents = np.asarray(parents, dtype=np.int64)
        anchor = torch.as_tensor(np.asarray(first_poses), dtype=torch.float32, device=dev)  # (N, J, 6)
        N, J = anchor.shape[:2]
        mask = torch.ones(N, J, dtype=torch.bool, device=dev)
        par = torch.as_tensor(parents, device=dev)[None].expand(N, -1)
        depth = torch.as_tensor(joint_depths(parents), device=dev)[None].expand(N, -1)
        code = codec.code(par, depth, mask, anchor)  # (N, J, E)
        z1 = codec.standardise(codec.raw_tokens(anchor[:, None], code, mask[:, None], anchor))  # (N, 1, K)
        text = self.text_encoder.encode(list(prompts)).to(dev)  # (N, C)
        gen = torch.Generator(device=dev).manual_seed(int(seed))
        z, _ = self.model.rollout(
            text, z1, frames - 1, sigma=temperature * self.sigma, generator=gen, guidance=self.model.config.guidance
        )
        poses = codec.decode(z, code, mask, anchor)  # (N, frames, J, 6)
        poses[:, 0] = anchor
        return poses.cpu().numpy()
