"""memnav_rl.trainers: asynchronous DAgger (paper §V, Algorithm 1) and checkpoints."""

from memnav_rl.trainers.async_dagger import (
    AsyncDAgger,
    ExpertMixing,
    GreedyValidation,
    LinearBeta,
    TrainingInterrupted,
    WorkerError,
)
from memnav_rl.trainers.checkpoint import (
    ensure_writable_dir,
    load_checkpoint,
    load_policy,
    remove_stale_temps,
    restore_checkpoint,
    save_checkpoint,
)

__all__ = [
    "AsyncDAgger",
    "ExpertMixing",
    "GreedyValidation",
    "LinearBeta",
    "TrainingInterrupted",
    "WorkerError",
    "ensure_writable_dir",
    "load_checkpoint",
    "load_policy",
    "remove_stale_temps",
    "restore_checkpoint",
    "save_checkpoint",
]
