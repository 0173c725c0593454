"""The paper's torch solvers of stage 1: ``adam-paper``, ``lstsq`` and ``anneal``.

They run through torch FK and LBS on ``FitConfig.device`` (CPU or CUDA). Kept apart from
:mod:`.fitting` so that the default ``fast`` solver, and every command that only uses it, never
imports torch (about 2.5 s of start-up here).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ..data_schemas.pose import PoseTrack
from .device import resolve_device
from .fitting import FitConfig, FitProblem, _rigid_inverse, _track, poses_to_world
from .kinematics import depth_levels, forward_kinematics, pose_to_local, skin
from .rotations import matrix_to_axis_angle


class _TorchProblem:
    def __init__(self, problem: FitProblem, device: torch.device, dtype=torch.float32):
        self.parents = problem.parents
        self.levels = depth_levels(problem.parents)
        self.rest = torch.as_tensor(problem.rest, dtype=dtype, device=device)
        self.bind_inv = torch.as_tensor(_rigid_inverse(problem.bind), dtype=dtype, device=device)
        self.idx = torch.as_tensor(problem.weight_indices, dtype=torch.long, device=device)
        self.w = torch.as_tensor(problem.weights, dtype=dtype, device=device)
        self.targets = torch.as_tensor(problem.targets, dtype=dtype, device=device)
        parent_bind = np.where(
            (problem.parents < 0)[:, None, None], np.eye(4), problem.bind[np.maximum(problem.parents, 0)]
        )
        rest_local = _rigid_inverse(parent_bind) @ problem.bind
        rest_pose = np.concatenate(
            [matrix_to_axis_angle(torch.from_numpy(rest_local[:, :3, :3])).numpy(), rest_local[:, :3, 3]], axis=-1
        )
        self.rest_pose = torch.as_tensor(rest_pose, dtype=dtype, device=device)

    def vertices(self, pose: torch.Tensor) -> torch.Tensor:
        """(..., J, 6) -> (..., N, 3)."""
        world = forward_kinematics(pose_to_local(pose), self.parents, self.levels)
        return skin(self.rest, world @ self.bind_inv, self.idx, self.w)

    def loss(self, pose: torch.Tensor, frame: int) -> torch.Tensor:
        return ((self.vertices(pose) - self.targets[frame]) ** 2).sum(-1).mean(-1)


def _poses_track(problem: FitProblem, poses: np.ndarray, solver: str, iterations: int, seconds: float) -> PoseTrack:
    world = poses_to_world(poses.astype(np.float64), problem.parents)
    return _track(problem, world, solver, iterations, seconds)


def solve_adam_paper(problem: FitProblem, config: FitConfig) -> PoseTrack:
    start = time.perf_counter()
    tp = _TorchProblem(problem, resolve_device(config.device))
    pose = tp.rest_pose.clone()
    out = []
    for t in range(problem.frames):
        pose = pose.detach().requires_grad_(True)  # warm start from the previous frame
        optim = torch.optim.Adam([pose], lr=config.adam_lr)
        for _ in range(config.adam_steps):
            optim.zero_grad(set_to_none=True)
            loss = tp.loss(pose, t)
            loss.backward()
            optim.step()
        out.append(pose.detach().cpu().numpy().copy())
    return _poses_track(
        problem, np.stack(out), "adam-paper", config.adam_steps * problem.frames, time.perf_counter() - start
    )


def solve_lstsq(problem: FitProblem, config: FitConfig) -> PoseTrack:
    """One Gauss-Newton (linearised least-squares) solve per frame around the rest pose."""
    start = time.perf_counter()
    tp = _TorchProblem(problem, resolve_device(config.device), dtype=torch.float64)
    x0 = tp.rest_pose
    jac = torch.func.jacrev(lambda p: tp.vertices(p).reshape(-1))(x0).reshape(-1, x0.numel())  # (3N, 6J)
    base = tp.vertices(x0).reshape(-1)
    rhs = (tp.targets.reshape(problem.frames, -1) - base).T  # (3N, T)
    delta = torch.linalg.lstsq(jac, rhs, driver="gelsd" if jac.device.type == "cpu" else None).solution.T  # (T, 6J)
    poses = (x0.reshape(1, -1) + delta).reshape(problem.frames, problem.joints, 6)
    return _poses_track(problem, poses.cpu().numpy(), "lstsq", problem.frames, time.perf_counter() - start)


def solve_anneal(problem: FitProblem, config: FitConfig) -> PoseTrack:
    """Simulated annealing per frame: one joint's 6 numbers perturbed per proposal (Metropolis)."""
    start = time.perf_counter()
    tp = _TorchProblem(problem, resolve_device(config.device))
    gen = torch.Generator(device="cpu").manual_seed(config.seed)
    pose = tp.rest_pose.clone()
    out = []
    with torch.no_grad():
        for t in range(problem.frames):
            energy = tp.loss(pose, t).item()
            best, best_energy = pose, energy
            temp0 = 0.01 * max(energy, 1e-10)
            for i in range(config.anneal_proposals):
                frac = 1 - i / config.anneal_proposals
                temperature = temp0 * frac**3 + 1e-15
                j = int(torch.randint(problem.joints, (1,), generator=gen))
                cand = pose.clone()
                cand[j] += torch.randn(6, generator=gen).to(pose) * config.anneal_step * max(frac, 0.05)
                e = tp.loss(cand, t).item()
                if e < energy or torch.rand(1, generator=gen).item() < math.exp(-(e - energy) / temperature):
                    pose, energy = cand, e
                    if e < best_energy:
                        best, best_energy = cand, e
            pose = best  # the next frame starts from this frame's best pose
            out.append(best.cpu().numpy().copy())
    return _poses_track(
        problem, np.stack(out), "anneal", config.anneal_proposals * problem.frames, time.perf_counter() - start
    )


SOLVERS = {"adam-paper": solve_adam_paper, "lstsq": solve_lstsq, "anneal": solve_anneal}
