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

    @torch.no_grad()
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
        dev, codec = self.device, self.codec
        parents = np.asarray(parents, dtype=np.int64)
        anchor = torch.as_tensor(first_pose, dtype=torch.float32, device=dev)[None]  # (1, J, 6)
        mask = torch.ones(1, anchor.shape[1], dtype=torch.bool, device=dev)
        par = torch.as_tensor(parents, device=dev)[None]
        depth = torch.as_tensor(joint_depths(parents), device=dev)[None]
        code = codec.code(par, depth, mask, anchor)  # (1, J, E)
        z1 = codec.standardise(codec.raw_tokens(anchor[:, None], code, mask[:, None], anchor))  # (1, 1, K)
        text = self.text_encoder.encode([prompt]).to(dev).expand(samples, -1)
        gen = torch.Generator(device=dev).manual_seed(int(seed))
        z, _ = self.model.rollout(
            text,
            z1.expand(samples, -1, -1),
            frames - 1,
            sigma=temperature * self.sigma,
            generator=gen,
            guidance=self.model.config.guidance,
        )
        poses = codec.decode(z, code.expand(samples, -1, -1), mask.expand(samples, -1), anchor.expand(samples, -1, -1))
        poses[:, 0] = anchor[0]
        return poses.cpu().numpy()
