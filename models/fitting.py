"""Stage-1 fitting: per-frame skeleton poses that make LBS of the rest mesh match each frame.

The unknowns per frame and joint are the paper's 6 numbers (local axis-angle rotation, local
translation); the loss is the mean squared vertex distance in the frame-0 unit-cube frame.

Solvers (one interface: ``fit(problem, config) -> PoseTrack``):

- ``adam-paper``: the paper's method. Frame by frame, warm-started from the previous frame, Adam
  through FK and LBS for a fixed number of steps. The reference the others are measured against.
- ``fast`` (default): weighted Procrustes (Kabsch) per bone in block-coordinate (Gauss-Seidel)
  sweeps, as Dem Bones / SSDR do, compiled (:mod:`.fitting_kernels`), each frame warm-started from
  the previous one and sweeping until its error is below the tolerance; frames where sweeps
  converge slowly finish with Levenberg-Marquardt on per-bone rigid transforms (a sparse solve by
  overlapping bone pairs, so a step costs about what a few sweeps do). Both have a budget (``sweeps``,
  ``max_lm_steps``); frames that end on it are reported (``extra["capped"]``, ``"capped_frames"``),
  so the cost of a sequence is bounded by its frames and joints, whatever its vertices. An optional
  temporal smoothness term (``temporal_weight``) couples the frames in LM. With free local
  translations, per-bone world transforms and hierarchical local poses describe the same set of
  skins, so the result converts exactly to local poses.
- ``lstsq``: the paper's least-squares ablation: per frame, one linearised least-squares solve
  around the rest pose.
- ``anneal``: the paper's simulated-annealing ablation: per frame, random pose proposals with a
  decreasing temperature, warm-started from the previous frame.

The problem, its settings and the helpers every solver shares are in :mod:`.fitting_problem`; the
``fast`` solver is in :mod:`.fitting_fast`, the torch solvers in :mod:`.fitting_torch`. Every name
is re-exported here: ``from skelgen4d.models.fitting import ...`` is the interface.
"""

from __future__ import annotations

from ..data_schemas.pose import PoseTrack
from .fitting_fast import (
    SPLU_SYMMETRIC,
    BlockSystem,
    BoneMoments,
    _skew_np,
    _vee,
    apply_twist,
    normal_blocks,
    normal_equations,
    solve_fast,
    temporal_energy,
    temporal_terms,
)
from .fitting_problem import (
    FRAME_CHUNK,
    FitConfig,
    FitProblem,
    _rigid_inverse,
    _track,
    axis_angle_to_matrix_np,
    compute_threads,
    frame_errors,
    matrix_to_axis_angle,
    nearest_rotation,
    over_frame_chunks,
    poses_to_world,
    skin_problem,
    world_to_poses,
)

__all__ = [
    "FRAME_CHUNK",
    "SOLVERS",
    "SPLU_SYMMETRIC",
    "BlockSystem",
    "BoneMoments",
    "FitConfig",
    "FitProblem",
    "_rigid_inverse",
    "_skew_np",
    "_track",
    "_vee",
    "apply_twist",
    "axis_angle_to_matrix_np",
    "compute_threads",
    "fit",
    "frame_errors",
    "matrix_to_axis_angle",
    "nearest_rotation",
    "normal_blocks",
    "normal_equations",
    "over_frame_chunks",
    "poses_to_world",
    "skin_problem",
    "solve_fast",
    "solver_device",
    "temporal_energy",
    "temporal_terms",
    "world_to_poses",
]

SOLVERS = ("fast", "adam-paper", "lstsq", "anneal")


def solver_device(config: FitConfig) -> str:
    """Where the configured solver runs: ``fast`` on the CPU whatever ``device`` asks (its
    compiled kernels are CPU code), the torch solvers on ``device``."""
    if config.solver == "fast":
        return "cpu"
    from .device import resolve_device  # torch: only for the torch solvers

    return str(resolve_device(config.device))


def fit(problem: FitProblem, config: FitConfig = FitConfig()) -> PoseTrack:
    """Fit per-frame poses with the configured solver."""
    if config.solver not in SOLVERS:
        raise ValueError(f"unknown solver {config.solver!r} (choose from {', '.join(SOLVERS)})")
    if config.solver == "fast":
        return solve_fast(problem, config)
    from . import fitting_torch  # torch is imported only when a torch solver is asked for

    return fitting_torch.SOLVERS[config.solver](problem, config)
