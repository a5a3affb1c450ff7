"""memnav_rl.trainers: asynchronous DAgger (paper §V, Algorithm 1) and checkpoints."""

from memnav_rl.trainers.async_dagger import AsyncDAgger, ExpertMixing, GreedyValidation, LinearBeta
from memnav_rl.trainers.checkpoint import (
    load_checkpoint,
    load_policy,
    restore_checkpoint,
    save_checkpoint,
)

__all__ = [
    "AsyncDAgger",
    "ExpertMixing",
    "GreedyValidation",
    "LinearBeta",
    "load_checkpoint",
    "load_policy",
    "restore_checkpoint",
    "save_checkpoint",
]
