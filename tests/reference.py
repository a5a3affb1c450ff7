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


def toward_goal_action(position, goal):
    """Grid action along the axis of the larger offset to the goal (never around obstacles).

    ``position``, ``goal``: ``[B, 2]`` int64 ``(row, col)``; returns ``[B]`` int64 actions
    (0 down, 1 right, 2 up, 3 left). On a parallel-walls map it drives the straight line
    to the goal; on a cul-de-sac, into the closing wall.
    """
    import torch

    d = goal - position
    use_row = d[:, 0].abs() >= d[:, 1].abs()
    row_action = torch.where(d[:, 0] > 0, 0, 2)
    col_action = torch.where(d[:, 1] > 0, 1, 3)
    return torch.where(use_row, row_action, col_action).long()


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


def exact_bootstrap_interval(values, weights, confidence: float) -> tuple[float, float]:
    """The percentile-bootstrap interval of ``sum(w·v) / sum(w)`` taken from the *exact*
    bootstrap distribution: all ``n**n`` equally likely resamples of ``n`` items, enumerated.

    A Monte-Carlo bootstrap with many resamples must land on the same atoms, provided the
    exact CDF is not close to ``(1 ± confidence) / 2`` where the quantile is taken: this
    asserts a margin of 0.02 there, so a test built on it is not at the mercy of its seed.
    For small ``n`` only (``n <= 6``).
    """
    from itertools import product

    v = np.asarray(values, dtype=np.float64)
    w = np.ones_like(v) if weights is None else np.asarray(weights, dtype=np.float64)
    n = len(v)
    assert n <= 6, "n**n resamples: keep n small"
    stats = []
    for idx in product(range(n), repeat=n):
        ws = w[list(idx)]
        stats.append(float((ws * v[list(idx)]).sum() / ws.sum()))
    atoms, counts = np.unique(np.round(stats, 12), return_counts=True)
    cdf = np.cumsum(counts) / len(stats)
    alpha = (1.0 - confidence) / 2.0
    out = []
    for p in (alpha, 1.0 - alpha):
        assert np.min(np.abs(cdf - p)) > 0.02, "quantile too close to a jump of the CDF"
        out.append(float(atoms[np.searchsorted(cdf, p)]))
    return out[0], out[1]
