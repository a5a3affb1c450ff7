"""Independent reference computations shared by the test modules (not part of the package)."""

from __future__ import annotations

from collections import deque

import numpy as np


def bfs_length(grid: np.ndarray, start, goal) -> int | None:
    """Length of a shortest 4-connected path over free cells of ``grid`` [H, W], or None.

    Plain breadth-first search, written independently of the package's A* and planner.
    """
    h, w = grid.shape
    start, goal = tuple(start), tuple(goal)
    dist = {start: 0}
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        if (r, c) == goal:
            return dist[(r, c)]
        for dr, dc in ((1, 0), (0, 1), (-1, 0), (0, -1)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < h and 0 <= n[1] < w and not grid[n] and n not in dist:
                dist[n] = dist[(r, c)] + 1
                queue.append(n)
    return None


def fail_after(steps: int, message: str):
    """A test-only TorchRL ``Transform`` whose env raises ``RuntimeError(message)`` after
    ``steps`` steps: a worker that breaks mid-run, for the fault tests."""
    from torchrl.envs import Transform

    class _FailAfter(Transform):
        def __init__(self) -> None:
            super().__init__()
            self.count = 0

        def _step(self, tensordict, next_tensordict):
            self.count += 1
            if self.count > steps:
                raise RuntimeError(message)
            return next_tensordict

        def _reset(self, tensordict, tensordict_reset):
            return tensordict_reset

    return _FailAfter()
