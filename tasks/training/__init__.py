"""Stage-2 training: data from pseudo-skeleton shards, one training loop, and the three stages.

- :mod:`.data`: shard rows as sequences, the seen/unseen split, padded batches, pose statistics
- :mod:`.loop`: the one training loop (:func:`run_stage`), checkpoints, schedules, metrics files
- :mod:`.codec`: the frozen AE as a codec between raw poses and the transformer's tokens
- :mod:`.ae`, :mod:`.transformer`, :mod:`.grpo`: the three stages
- :mod:`.generate`: generation from a checkpoint; :mod:`.bench`: training speed

Plain functions, testable without Prefect (``flows/train.py`` wraps them in cached tasks).
"""

from .ae import AETrainConfig, build_ae, evaluate_ae, train_ae
from .bench import bench_training
from .codec import MotionCodec, positions_from_poses
from .data import (
    Batch,
    PoseStats,
    SeqRecord,
    ShardStream,
    Splits,
    batch_stream,
    collate,
    compute_pose_stats,
    shard_files,
    shards_fingerprint,
    split_of,
    split_streams,
    unseen_categories,
    write_zoo_shards,
    zoo_rows,
)
from .generate import MotionGenerator
from .grpo import GRPOTrainConfig, train_grpo
from .loop import (
    CODE_VERSION,
    STAGE_CHECKPOINTS,
    NonFiniteLossError,
    finished_result,
    load_checkpoint,
    save_checkpoint,
    stage_key,
    with_steps,
)
from .transformer import (
    TransformerTrainConfig,
    evaluate_transformer,
    policy_noise,
    prompt_reliance,
    token_autocorrelation,
    train_transformer,
)

__all__ = [
    "CODE_VERSION",
    "STAGE_CHECKPOINTS",
    "AETrainConfig",
    "Batch",
    "GRPOTrainConfig",
    "MotionCodec",
    "MotionGenerator",
    "NonFiniteLossError",
    "PoseStats",
    "SeqRecord",
    "ShardStream",
    "Splits",
    "TransformerTrainConfig",
    "batch_stream",
    "bench_training",
    "build_ae",
    "collate",
    "compute_pose_stats",
    "evaluate_ae",
    "evaluate_transformer",
    "finished_result",
    "load_checkpoint",
    "policy_noise",
    "positions_from_poses",
    "prompt_reliance",
    "save_checkpoint",
    "shard_files",
    "shards_fingerprint",
    "split_of",
    "split_streams",
    "stage_key",
    "token_autocorrelation",
    "train_ae",
    "train_grpo",
    "train_transformer",
    "unseen_categories",
    "with_steps",
    "write_zoo_shards",
    "zoo_rows",
]
