"""memnav_rl.objectives: the DAgger objective (paper §V)."""

from memnav_rl.objectives.dagger import DAGGER_OBJECTIVES, DAggerLoss

__all__ = ["DAGGER_OBJECTIVES", "DAggerLoss"]
