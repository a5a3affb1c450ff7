"""Reference A* planner on a 2-D occupancy array (paper §III), with a fixed tie-break.

The expert labels a state with the first action of a shortest 4-connected path from the
robot to the goal. Shortest paths are rarely unique, so the label needs a tie-break; this
module fixes it once for the whole package:

    Among all shortest paths, take the one whose action sequence is lexicographically
    smallest in the paper's action order ``down (0) < right (1) < up (2) < left (3)``.

Equivalently, with ``d(v)`` the length of a shortest path from ``v`` to the goal, the
path is read out greedily: from each cell take the lowest-index action whose successor
``s`` is free with ``d(s) = d(v) - 1``. (A lexicographically smallest sequence picks the
smallest first action that can still be completed optimally, then recurses.) The fast
batched labeller in :mod:`memnav_rl.experts.planner` applies the same rule to a
breadth-first distance field, so the two agree on every map.

:func:`astar` is deliberately plain Python (``heapq``): it is the reference the fast path is
tested against, and the "naive expert" of ``benchmarks/expert_throughput.py``.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["ACTION_DELTAS", "astar", "path_actions"]

#: ``(d_row, d_col)`` of the actions, in the paper's order: down, right, up, left.
ACTION_DELTAS: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _as_grid(grid: object) -> np.ndarray:
    if isinstance(grid, torch.Tensor):
        grid = grid.detach().cpu().numpy()
    if not isinstance(grid, np.ndarray):
        raise TypeError(
            f"grid must be a 2-D numpy array or torch tensor, got {type(grid).__name__}"
        )
    if grid.ndim != 2 or grid.shape[0] < 1 or grid.shape[1] < 1:
        raise ValueError(f"grid must be a non-empty 2-D array [H, W], got shape {grid.shape}")
    return grid.astype(np.bool_, copy=False)


def _as_cell(name: str, cell: object, grid: np.ndarray) -> tuple[int, int]:
    try:
        r, c = (int(v) for v in cell)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (row, col) pair of ints, got {cell!r}") from None
    h, w = grid.shape
    if not (0 <= r < h and 0 <= c < w):
        raise ValueError(f"{name} must lie inside the grid of shape ({h}, {w}), got {(r, c)}")
    if grid[r, c]:
        raise ValueError(f"{name} must be a free cell, got {(r, c)}, which is an obstacle")
    return r, c


def astar(
    grid: np.ndarray | torch.Tensor,
    start: Sequence[int],
    goal: Sequence[int],
) -> list[tuple[int, int]] | None:
    """Shortest 4-connected path from ``start`` to ``goal`` by A*, with the module's tie-break.

    The search runs from the goal towards the start (4-connected moves are reversible, so
    this is the same graph) with the Manhattan distance to the start as heuristic, which is
    consistent: every closed cell ``v`` carries its exact distance ``d(v)`` to the goal.
    It does not stop at the first pop of the start but closes every cell with
    ``f = d(v) + |v - start|_1 <= C*`` (``C*`` the optimal length). Every cell of every shortest
    path has ``f <= C*``, so all of them are closed with exact ``d``, and the path is then
    read out greedily from the start: lowest-index action (down, right, up, left) whose
    successor is closed with ``d`` one less. That is the lexicographically smallest shortest
    action sequence.

    Args:
        grid: ``[H, W]`` bool (numpy or torch), ``True`` = obstacle. Cells outside the
            array are obstacles.
        start: ``(row, col)`` free cell.
        goal: ``(row, col)`` free cell.

    Returns:
        The path as a list of ``(row, col)`` cells from ``start`` to ``goal`` inclusive
        (``[start]`` when they coincide), or ``None`` when the goal is unreachable.

    Raises:
        ValueError: ``grid`` is not 2-D, or ``start`` / ``goal`` is outside it or on an
            obstacle.

    >>> g = np.zeros((3, 3), dtype=bool)
    >>> g[1, 1] = True
    >>> astar(g, (0, 0), (2, 2))   # down first: down < right
    [(0, 0), (1, 0), (2, 0), (2, 1), (2, 2)]
    >>> g[:, 1] = True
    >>> astar(g, (0, 0), (2, 2)) is None
    True
    """
    grid = _as_grid(grid)
    start = _as_cell("start", start, grid)
    goal = _as_cell("goal", goal, grid)
    h, w = grid.shape
    sr, sc = start

    dist: dict[tuple[int, int], int] = {}  # closed cells: exact distance to the goal
    best: dict[tuple[int, int], int] = {goal: 0}  # tentative distances of open cells
    heap = [(abs(goal[0] - sr) + abs(goal[1] - sc), 0, goal)]
    c_star = None
    while heap:
        f, g, v = heapq.heappop(heap)
        if c_star is not None and f > c_star:
            break
        if v in dist:
            continue
        dist[v] = g
        if v == start:
            c_star = g
        r, c = v
        for dr, dc in ACTION_DELTAS:
            s = (r + dr, c + dc)
            if not (0 <= s[0] < h and 0 <= s[1] < w) or grid[s] or s in dist:
                continue
            if g + 1 < best.get(s, g + 2):
                best[s] = g + 1
                heapq.heappush(heap, (g + 1 + abs(s[0] - sr) + abs(s[1] - sc), g + 1, s))
    if c_star is None:
        return None

    path = [start]
    v = start
    while v != goal:
        for dr, dc in ACTION_DELTAS:
            s = (v[0] + dr, v[1] + dc)
            if dist.get(s, -1) == dist[v] - 1:
                v = s
                break
        path.append(v)
    return path


def path_actions(path: Sequence[Sequence[int]]) -> list[int]:
    """Actions (0 down, 1 right, 2 up, 3 left) that move along ``path``, one per step.

    Args:
        path: ``(row, col)`` cells, consecutive ones 4-adjacent.

    Returns:
        ``len(path) - 1`` actions.

    >>> path_actions([(0, 0), (1, 0), (1, 1), (0, 1), (0, 0)])
    [0, 1, 2, 3]
    """
    actions = []
    for (r0, c0), (r1, c1) in itertools.pairwise(path):
        delta = (int(r1) - int(r0), int(c1) - int(c0))
        if delta not in ACTION_DELTAS:
            raise ValueError(
                f"path must step between 4-adjacent cells, got {(r0, c0)} -> {(r1, c1)}"
            )
        actions.append(ACTION_DELTAS.index(delta))
    return actions
