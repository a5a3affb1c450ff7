"""Learning-rate decay over a training budget, in frames.

:class:`LRDecay` is the factor of the optimizer's initial learning rate after a number of
collected frames; :class:`~memnav_rl.trainers.AsyncDAgger` applies it
(``lr_schedule=``) before every optimizer step, so a run whose budget ends also ends with
small steps: the last validation sees a policy that has settled rather than one taken
mid-stride (with a constant rate, successive validations of the same run swing by tens of
points). Algorithm 1 of the paper has no decay; ``lr_schedule=None`` keeps it.
"""

from __future__ import annotations

import math

__all__ = ["LRDecay"]

_SHAPES = ("cosine", "linear")


class LRDecay:
    """The factor of the initial learning rate at ``frames``: 1 at 0, ``end`` from
    ``frames_to_end`` on.

    ``cosine``: ``end + (1 - end) * (1 + cos(pi * f)) / 2``; ``linear``:
    ``end + (1 - end) * (1 - f)``, with ``f = min(frames / frames_to_end, 1)``.

    >>> decay = LRDecay(frames_to_end=1000, shape="linear", end=0.1)
    >>> decay(0), round(decay(500), 6), decay(1000), decay(5000)
    (1.0, 0.55, 0.1, 0.1)
    >>> LRDecay(1000)(500)  # cosine, to 0: half way down
    0.5
    """

    def __init__(self, frames_to_end: int, shape: str = "cosine", end: float = 0.0) -> None:
        if not isinstance(frames_to_end, int) or isinstance(frames_to_end, bool) or frames_to_end < 1:
            raise ValueError(f"frames_to_end must be a positive int, got {frames_to_end!r}")
        if shape not in _SHAPES:
            raise ValueError(f"shape must be one of {_SHAPES}, got {shape!r}")
        if isinstance(end, bool) or not isinstance(end, (int, float)) or not 0.0 <= float(end) <= 1.0:
            raise ValueError(f"end must be a fraction of the initial rate in [0, 1], got {end!r}")
        self.frames_to_end, self.shape, self.end = frames_to_end, shape, float(end)

    def __call__(self, frames: int) -> float:
        if frames < 0:
            raise ValueError(f"frames must be >= 0, got {frames}")
        f = min(frames / self.frames_to_end, 1.0)
        if self.shape == "linear":
            return self.end + (1.0 - self.end) * (1.0 - f)  # exactly ``end`` at f = 1
        return self.end + (1.0 - self.end) * 0.5 * (1.0 + math.cos(math.pi * f))

    def __repr__(self) -> str:
        return f"LRDecay(frames_to_end={self.frames_to_end}, shape={self.shape!r}, end={self.end})"
