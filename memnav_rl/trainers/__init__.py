"""memnav_rl.trainers: asynchronous DAgger (paper §V, Algorithm 1), its expert mixing, stop
signals and window-state collector, its worker backends (local processes, Ray,
torch.distributed) and checkpoints."""

from memnav_rl.trainers.async_dagger import AsyncDAgger, GreedyValidation, WorkerError
from memnav_rl.trainers.backends import (
    BACKENDS,
    LAUNCHERS,
    CollectorBackend,
    DistributedBackend,
    LocalBackend,
    RayBackend,
    make_backend,
    require_ray,
)
from memnav_rl.trainers.checkpoint import (
    ensure_writable_dir,
    load_checkpoint,
    load_policy,
    remove_stale_temps,
    restore_checkpoint,
    save_checkpoint,
)
from memnav_rl.trainers.expert_mixing import NOISE_ON, ExpertMixing, LinearBeta
from memnav_rl.trainers.lr_decay import LRDecay
from memnav_rl.trainers.signals import TrainingInterrupted
from memnav_rl.trainers.window_state import WindowStateCollector

__all__ = [
    "BACKENDS",
    "LAUNCHERS",
    "NOISE_ON",
    "AsyncDAgger",
    "CollectorBackend",
    "DistributedBackend",
    "ExpertMixing",
    "GreedyValidation",
    "LRDecay",
    "LinearBeta",
    "LocalBackend",
    "RayBackend",
    "TrainingInterrupted",
    "WindowStateCollector",
    "WorkerError",
    "ensure_writable_dir",
    "load_checkpoint",
    "load_policy",
    "make_backend",
    "remove_stale_temps",
    "require_ray",
    "restore_checkpoint",
    "save_checkpoint",
]
