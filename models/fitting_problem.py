"""The stage-1 fitting problem and what every solver shares.

:class:`FitConfig` (solver settings), :class:`FitProblem` (a sequence and a rig in the frame-0
unit-cube frame), the conversions between joint world transforms and the paper's local poses, the
per-frame errors and the :class:`PoseTrack` a solver returns, and the threads the compiled kernels
run frame chunks on. The solvers are in :mod:`.fitting_fast` and :mod:`.fitting_torch`;
:func:`skelgen4d.models.fitting.fit` picks one.
"""

from __future__ import annotations

import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..data_schemas.errors import InputError
from ..data_schemas.pose import PoseTrack
from ..data_schemas.rig import Rig
from ..data_schemas.sequence import MeshSequence
from . import fitting_kernels as kernels
from .transforms import axis_angle_to_matrix as axis_angle_to_matrix_np
from .transforms import chain_world_transforms, linear_blend_skinning, matrix_to_axis_angle, nearest_rotation


@dataclass(frozen=True)
class FitConfig:
    """Solver settings. Budgets are per frame for the per-frame solvers."""

    solver: str = "fast"
    device: str = "cpu"  # "cpu", "cuda" or "auto" (torch solvers)
    # fast
    sweeps: int = 500  # at most, per frame; frames still above the tolerance then go to LM
    sweep_min_gain: float = 1e-3  # a frame is converged when a sweep lowers its error by a smaller fraction
    # Over-relaxation of each bone's sweep step (1: plain Gauss-Seidel; see kernels.kabsch_sweeps).
    sweep_relaxation: float = 1.4
    max_lm_steps: int = 20
    tolerance: float = 1e-14  # stop when the MSE is below this or stops improving relatively by 1e-6
    # Temporal smoothness (fast): weight of sum_t sum_a sum_i w_ia |S_a,t r_i - S_a,t-1 r_i|^2, each
    # bone's frame-to-frame motion measured on its own weighted rest vertices, against the data
    # term sum_i |pred_i - x_i|^2 (both in the frame-0 unit cube). 0 (default): frames independent.
    temporal_weight: float = 0.0
    # adam-paper
    adam_steps: int = 200
    adam_lr: float = 1e-2
    # anneal
    anneal_proposals: int = 1500
    anneal_step: float = 0.05  # proposal std (radians and unit-cube units) at full temperature
    seed: int = 0


@dataclass
class FitProblem:
    """A sequence and a rig in the frame-0 unit-cube frame.

    Attributes
    ----------
    targets : (T, N, 3) float64 target vertices
    rest : (N, 3) float64 rest vertices
    parents : (J,) parent indices
    bind : (J, 4, 4) float64 rigid bind transforms
    weight_indices, weights : (N, K)
    """

    targets: np.ndarray
    rest: np.ndarray
    parents: np.ndarray
    bind: np.ndarray
    weight_indices: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        # The compiled kernels take C-contiguous float64 / int64 arrays.
        for name in ("targets", "rest", "bind", "weights"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.float64))
        self.weight_indices = np.ascontiguousarray(self.weight_indices, dtype=np.int64)
        self.parents = np.asarray(self.parents, dtype=np.int64)

    @classmethod
    def from_sequence(cls, sequence: MeshSequence, rig: Rig, source: str = "sequence") -> FitProblem:
        """Normalise both into the sequence's frame-0 unit cube; raises InputError when they disagree."""
        if rig.rest_vertices.shape[0] != sequence.num_vertices:
            raise InputError(
                source, f"rig has {rig.rest_vertices.shape[0]} vertices, sequence has {sequence.num_vertices}"
            )
        if rig.num_joints == 0:
            raise InputError(source, "rig has no joints")
        if not np.isfinite(sequence.vertices).all():
            raise InputError(source, "sequence has non-finite vertices")
        if not (
            np.isfinite(rig.bind_matrices).all()
            and np.isfinite(rig.rest_vertices).all()
            and np.isfinite(rig.weights).all()
        ):
            raise InputError(source, "rig has non-finite values")
        if rig.weight_indices.min() < 0 or rig.weight_indices.max() >= rig.num_joints:
            raise InputError(source, "rig weight indices out of range")
        linear = rig.bind_matrices[:, :3, :3]
        if np.any(np.abs(np.linalg.det(linear)) < 1e-12):
            raise InputError(source, "rig has a degenerate (non-invertible) bind matrix")
        offset, scale = sequence.normalization()
        bind = np.zeros_like(rig.bind_matrices)
        bind[:, :3, :3] = nearest_rotation(linear)
        bind[:, :3, 3] = (rig.bind_matrices[:, :3, 3] + offset) * scale
        bind[:, 3, 3] = 1
        return cls(
            targets=(sequence.vertices.astype(np.float64) + offset) * scale,
            rest=(rig.rest_vertices.astype(np.float64) + offset) * scale,
            parents=rig.parents,
            bind=bind,
            weight_indices=rig.weight_indices,
            weights=rig.weights,
        )

    @property
    def frames(self) -> int:
        return self.targets.shape[0]

    @property
    def joints(self) -> int:
        return len(self.parents)


def _rigid_inverse(m: np.ndarray) -> np.ndarray:
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ m[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1
    return out


# Frames go to the compiled kernels in chunks of a fixed size, on up to torch's thread count
# (one per worker in dataset runs): the kernels release the GIL, and with fixed chunks the result
# does not depend on how many threads ran them. Each chunk's first frame starts from the rest
# pose, as frame 0 does, instead of from the frame before it.
FRAME_CHUNK = 16
_POOL_PREFIX = "skelgen4d-fit"
_pool: tuple[ThreadPoolExecutor, int] | None = None  # (pool, its thread count), grown on demand
_pool_lock = threading.Lock()


def _forget_pool() -> None:
    global _pool
    _pool = None  # a forked child has none of its parent's threads


os.register_at_fork(after_in_child=_forget_pool)


def compute_threads() -> int:
    """Threads the solver may use: torch's intra-op count once torch is loaded (the dataset flow sets it
    to one per worker thread), else the CPUs this process may run on, as torch would start with."""
    torch = sys.modules.get("torch")
    return torch.get_num_threads() if torch is not None else len(os.sched_getaffinity(0))


def over_frame_chunks(fn, frames: int) -> tuple[np.ndarray, ...]:
    """Run ``fn(chunk)`` (a tuple of per-frame arrays) on slices of at most FRAME_CHUNK frames, in
    threads, and concatenate each array of the results along frames."""
    global _pool
    chunks = [slice(first, min(first + FRAME_CHUNK, frames)) for first in range(0, frames, FRAME_CHUNK)] or [
        slice(0, 0)
    ]
    threads = min(compute_threads(), len(chunks))
    if threads <= 1 or threading.current_thread().name.startswith(_POOL_PREFIX):  # nested: no new threads
        parts = [fn(chunk) for chunk in chunks]
    else:
        with _pool_lock:
            if _pool is None or _pool[1] < threads:
                if _pool is not None:
                    _pool[0].shutdown(wait=False)
                _pool = (ThreadPoolExecutor(threads, thread_name_prefix=_POOL_PREFIX), threads)
            pool = _pool[0]
        # ``threads`` tasks, task i running chunks i, i + threads, ...: never more threads busy than asked.
        groups = list(pool.map(lambda first: [fn(chunk) for chunk in chunks[first::threads]], range(threads)))
        parts = [groups[index % threads][index // threads] for index in range(len(chunks))]
    return tuple(np.concatenate(column) for column in zip(*parts))


# ----------------------------------------------------------------------------------------------
# Turning joint world transforms into the PoseTrack


def world_to_poses(world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(T, J, 4, 4) rigid world transforms -> (T, J, 6) local (axis-angle, translation)."""
    parent_world = np.where((parents < 0)[None, :, None, None], np.eye(4), world[:, np.maximum(parents, 0)])
    local = _rigid_inverse(parent_world) @ world
    rotvec = matrix_to_axis_angle(nearest_rotation(local[..., :3, :3]))
    return np.concatenate([rotvec, local[..., :3, 3]], axis=-1)


def poses_to_world(poses: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(T, J, 6) local poses -> (T, J, 4, 4) world transforms (numpy twin of the torch FK)."""
    local = np.zeros(poses.shape[:-1] + (4, 4))
    local[..., :3, :3] = axis_angle_to_matrix_np(poses[..., :3])
    local[..., :3, 3] = poses[..., 3:]
    local[..., 3, 3] = 1
    return chain_world_transforms(local, parents)


def frame_errors(problem: FitProblem, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame MSE and max vertex distance of the skin that ``world`` (T, J, 4, 4) gives."""
    skin_mats = np.ascontiguousarray(world @ _rigid_inverse(problem.bind))

    def errors(chunk: slice):
        return kernels.skin_errors(
            problem.weight_indices, problem.weights, problem.rest, problem.targets[chunk], skin_mats[chunk]
        )

    return over_frame_chunks(errors, problem.frames)


def skin_problem(problem: FitProblem, skin_mats: np.ndarray) -> np.ndarray:
    """float64 sparse LBS of the problem's rest mesh: (T, J, 4, 4) skin matrices -> (T, N, 3)."""
    return linear_blend_skinning(problem.rest, skin_mats, problem.weight_indices, problem.weights, dtype=np.float64)


def _track(
    problem: FitProblem, world: np.ndarray, solver: str, iterations: int, seconds: float, **extra: float
) -> PoseTrack:
    mse, max_err = frame_errors(problem, world)
    return PoseTrack(
        poses=world_to_poses(world, problem.parents).astype(np.float32),
        global_positions=world[..., :3, 3].astype(np.float32),
        frame_mse=mse,
        frame_max_error=max_err,
        solver=solver,
        iterations=iterations,
        seconds=seconds,
        extra=dict(extra),
    )
