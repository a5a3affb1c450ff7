"""memnav_rl.objectives: the DAgger objective (paper §V)."""

from memnav_rl.objectives.dagger import DAggerLoss

__all__ = ["DAggerLoss"]
