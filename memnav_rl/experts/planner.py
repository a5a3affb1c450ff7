"""The expert's batched, incremental planner: occupancy mapping + shortest-path labels (paper §III).

For each env of the batch, :class:`IncrementalPlanner` keeps the occupancy grid of
:mod:`memnav_rl.experts.occupancy`, a goal-rooted distance field and the current plan,
and at each observation returns the label the reference :func:`~memnav_rl.experts.astar.astar`
would give on the same map: the first action of the lexicographically smallest shortest
4-connected path (order down < right < up < left) from the robot to the goal, unknown
cells counting as free and cells outside the env's map extent as obstacles.

Why it need not search at every step. Let ``M0`` be the map the distance field ``D0`` was
computed on (breadth-first from the goal) and ``M1`` the current map. Unknown counts as
free and the map only gains obstacles, so the obstacles of ``M0`` are a subset of those
of ``M1``, and every distance can only grow: ``D1 >= D0``. Let ``Q`` be the path read out
greedily on ``D0`` from the robot's cell ``p`` (lowest action whose successor has ``D0``
one less); it is the lexicographically smallest shortest path on ``M0``. If no cell of
``Q`` is an obstacle of ``M1`` then

1. ``Q`` is a path of ``M1`` of length ``D0(p) <= D1(p)``, so it is shortest on ``M1``;
2. the shortest paths of ``M1`` from ``p`` all have that length and are free on ``M0``:
   they are a subset of the shortest paths of ``M0``. ``Q`` is the lexicographic minimum
   of the larger set and belongs to the smaller one, so it is its minimum too.

So ``Q``'s first action is exactly the reference label on ``M1``. The greedy read-out is
memoryless, so the rest of ``Q`` is the greedy path from each of its cells: while the
robot stays on ``Q`` and no new obstacle lands on the part still ahead of it, the label
is read off the stored plan in O(1). When the robot leaves the plan (another driver) the
greedy path is re-read on ``D0`` from the new cell, O(path length), and checked against
``M1``; only when a new obstacle lies on it is the field recomputed (one BFS over the
env's own map extent, not the padded canvas). A goal unreachable on ``M0`` stays
unreachable on ``M1``, which needs no search either.

Unreachable goal: ``reachable`` is False and the label is :data:`UNREACHABLE_ACTION`
(0, down), a fixed value rather than an invented plan. At the goal itself (a terminal
state) the label is also :data:`UNREACHABLE_ACTION` with ``reachable`` True.

A scan is a function of the robot's cell (static world, exact sensor), so a cell already
scanned in the current episode is not mapped again.

The batch loop is compiled with numba (``@njit(cache=True)``) and runs on one thread by
design: numba's OpenMP pool would compete with torch's threads in the same process, and
the training pipeline gets its parallelism from collector processes. Arrays are numpy.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from memnav_rl._checks import _positive_int
from memnav_rl.envs.lidar import BeamTable
from memnav_rl.experts.occupancy import (
    OCCUPIED,
    _check_inside,
    _np,
    _scan_update,
    table_arrays,
)

__all__ = ["UNREACHABLE_ACTION", "IncrementalPlanner"]

#: Label written where the goal is unreachable on the expert's map (and at the goal).
UNREACHABLE_ACTION: int = 0

_UNSEEN = -1  # distance of a cell the last search did not reach
_DR = np.array([1, 0, -1, 0], dtype=np.int64)
_DC = np.array([0, 1, 0, -1], dtype=np.int64)


def _check_batch(batch_size: object, canvas_shape: object) -> tuple[int, tuple[int, int]]:
    """``(B, (H, W))`` of a planner, checked (both planners take the same two)."""
    n = _positive_int("batch_size", batch_size)
    try:
        h, w = (int(x) for x in canvas_shape)
    except (TypeError, ValueError):
        raise ValueError(f"canvas_shape must be a pair (H, W), got {canvas_shape!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"canvas_shape must be positive, got {canvas_shape!r}")
    return n, (h, w)


def _check_observation(
    n: int, num_beams: int, lidar: tuple, position: tuple, reset: tuple | None,
    active: tuple | None,
) -> None:
    """The shapes of one ``observe`` call's arrays (numpy or torch), against ``B = n``."""
    if lidar != (n, num_beams):
        raise ValueError(f"lidar must have shape [{n}, {num_beams}], got {lidar}")
    if position != (n, 2):
        raise ValueError(f"position must have shape [{n}, 2], got {position}")
    for name, shape in (("reset", reset), ("active", active)):
        if shape is not None and shape != (n,):
            raise ValueError(f"{name} must have {n} entries, got {shape}")


@njit(cache=True)
def _bfs(occ, dist, goal_r, goal_c, extent, queue):
    """Breadth-first distances to the goal over the extent box; obstacles are ``OCCUPIED``."""
    r0, c0, r1, c1 = extent[0], extent[1], extent[0] + extent[2], extent[1] + extent[3]
    width = occ.shape[1]
    for r in range(r0, r1):
        for c in range(c0, c1):
            dist[r, c] = _UNSEEN
    if occ[goal_r, goal_c] == OCCUPIED:
        return
    dist[goal_r, goal_c] = 0
    queue[0] = goal_r * width + goal_c
    head, tail = 0, 1
    while head < tail:
        v = queue[head]
        head += 1
        r, c = v // width, v % width
        nd = dist[r, c] + 1
        for a in range(4):
            rr, cc = r + _DR[a], c + _DC[a]
            if rr < r0 or rr >= r1 or cc < c0 or cc >= c1:
                continue
            if dist[rr, cc] == _UNSEEN and occ[rr, cc] != OCCUPIED:
                dist[rr, cc] = nd
                queue[tail] = rr * width + cc
                tail += 1


@njit(cache=True)
def _read_out(occ, dist, r, c, extent, buf):
    """Greedy path on ``dist`` from ``(r, c)`` into ``buf`` (flat cells); its length in
    cells, or -1 if a cell of it is ``OCCUPIED`` on ``occ`` (the field is stale there)."""
    r0, c0, r1, c1 = extent[0], extent[1], extent[0] + extent[2], extent[1] + extent[3]
    width = occ.shape[1]
    n = 0
    buf[n] = r * width + c
    n += 1
    d = dist[r, c]
    while d > 0:
        # the first action (down < right < up < left) one step closer wins: this tie-break
        # makes the path the lexicographically smallest shortest one, astar's label
        for a in range(4):
            rr, cc = r + _DR[a], c + _DC[a]
            if r0 <= rr < r1 and c0 <= cc < c1 and dist[rr, cc] == d - 1:
                r, c = rr, cc
                break
        if occ[r, c] == OCCUPIED:
            return -1
        buf[n] = r * width + c
        n += 1
        d -= 1
    return n


@njit(cache=True)
def _install(b, buf, n, path, path_len, path_lo, path_pos, width):
    """Make ``buf[:n]`` env ``b``'s plan (``n = 0``: no plan)."""
    for i in range(path_len[b]):
        v = path[b, i]
        path_pos[b, v // width, v % width] = -1
    for i in range(n):
        v = buf[i]
        path[b, i] = v
        path_pos[b, v // width, v % width] = i
    path_len[b] = n
    path_lo[b] = 0


@njit(cache=True)
def _observe_one(
    b, occ, dist, path, path_len, path_lo, path_pos, has_field, n_search, scanned,
    first_hit, new_cells, scan, r, c, goal_r, goal_c, extent, reset,
    d_row, d_col, entry, n_valid, max_range, action, reachable,
):
    """Map env ``b``'s scan at ``(r, c)`` and write its label into ``action[b]``, ``reachable[b]``."""
    height, width = occ.shape[1], occ.shape[2]
    if r < extent[0] or r >= extent[0] + extent[2] or c < extent[1] or c >= extent[1] + extent[3]:
        action[b] = -1  # the caller raises: the robot is outside its map
        return
    if reset:
        _install(b, path[b], 0, path, path_len, path_lo, path_pos, width)
        occ[b, :, :] = 0
        scanned[b, :, :] = False
        has_field[b] = False
    # where the robot stands on the current plan, if anywhere
    j = -1
    if path_len[b] > 0:
        j = path_pos[b, r, c]
        if j < path_lo[b]:
            j = -1
    # a scan is a function of the cell (static world, exact sensor): one per cell and episode
    n_new = 0
    if not scanned[b, r, c]:
        scanned[b, r, c] = True
        n_new = _scan_update(
            occ[b], r, c, scan, d_row, d_col, entry, n_valid, max_range, extent, first_hit[b],
            new_cells[b],
        )
    for q in range(n_new):
        v = new_cells[b, q]
        i = path_pos[b, v // width, v % width]
        if i >= 0 and j >= 0:
            if i >= j:
                j = -1  # a new obstacle on the plan ahead
            elif i + 1 > path_lo[b]:
                path_lo[b] = i + 1  # behind the robot: that part can no longer be used
    if j < 0:
        buf = np.empty(height * width, dtype=np.int64)
        n = -1
        if has_field[b]:
            if dist[b, r, c] == _UNSEEN:
                n = 0
            else:
                n = _read_out(occ[b], dist[b], r, c, extent, buf)
        if n < 0:
            _bfs(occ[b], dist[b], goal_r, goal_c, extent, buf)
            n_search[b] += 1
            has_field[b] = True
            n = 0 if dist[b, r, c] == _UNSEEN else _read_out(occ[b], dist[b], r, c, extent, buf)
        _install(b, buf, n, path, path_len, path_lo, path_pos, width)
        if n == 0:
            action[b] = UNREACHABLE_ACTION
            reachable[b] = False
            return
        j = 0
    reachable[b] = True
    if j == path_len[b] - 1:
        action[b] = UNREACHABLE_ACTION  # at the goal
        return
    v = path[b, j + 1]
    dr = v // width - r
    dc = v % width - c
    for a in range(4):
        if _DR[a] == dr and _DC[a] == dc:
            action[b] = a


@njit(cache=True)
def _observe_batch(
    occ, dist, path, path_len, path_lo, path_pos, has_field, n_search, scanned,
    first_hit, new_cells, scans, positions, goals, extents, reset, active,
    d_row, d_col, entry, n_valid, max_range, action, reachable,
):
    for b in range(occ.shape[0]):
        if active[b]:
            _observe_one(
                b, occ, dist, path, path_len, path_lo, path_pos, has_field, n_search, scanned,
                first_hit, new_cells, scans[b], positions[b, 0], positions[b, 1],
                goals[b, 0], goals[b, 1], extents[b], reset[b],
                d_row, d_col, entry, n_valid, max_range, action, reachable,
            )


class IncrementalPlanner:
    """Per-env occupancy maps and lazily replanned lexicographic shortest-path labels.

    Args:
        batch_size: number of envs ``B``.
        canvas_shape: ``(H, W)`` of the common canvas the positions live on.
        table: the beam table the scans are taken with (default
            :func:`~memnav_rl.envs.lidar.beam_table`).

    State (numpy, per env): ``occupancy [B, H, W]`` uint8 (see
    :mod:`~memnav_rl.experts.occupancy`), the distance field ``[B, H, W]`` (int16, or
    int32 on canvases of 32,767 cells or more; -1 where the last search did not reach), the
    plan, and ``num_searches [B]``: how many BFS were run (the cost the lazy replanning
    saves).

    >>> from memnav_rl.envs.lidar import lidar_scan
    >>> grid = torch.zeros(1, 6, 7, dtype=torch.bool)
    >>> grid[0, 1:5, 3] = True                     # a wall between robot and goal
    >>> pos, goal = torch.tensor([[2, 1]]), torch.tensor([[2, 5]])
    >>> planner = IncrementalPlanner(1, (6, 7))
    >>> action, ok = planner.observe(lidar_scan(grid, pos), pos, goal, reset=[True])
    >>> action.tolist(), ok.tolist()   # round the wall's upper end; right comes before up
    ([1], [True])
    """

    def __init__(
        self,
        batch_size: int,
        canvas_shape: tuple[int, int],
        table: BeamTable | None = None,
    ) -> None:
        self.batch_size, (h, w) = _check_batch(batch_size, canvas_shape)
        self.canvas_shape = (h, w)
        self._table = table_arrays(table)
        n = self.batch_size
        self.occupancy = np.zeros((n, h, w), dtype=np.uint8)
        small = np.int16 if h * w < np.iinfo(np.int16).max else np.int32  # less memory traffic
        self.distance = np.full((n, h, w), _UNSEEN, dtype=small)
        self._path = np.zeros((n, h * w), dtype=np.int32)
        self._path_len = np.zeros(n, dtype=np.int64)
        self._path_lo = np.zeros(n, dtype=np.int64)
        self._path_pos = np.full((n, h, w), -1, dtype=small)
        self._has_field = np.zeros(n, dtype=np.bool_)
        self._scanned = np.zeros((n, h, w), dtype=np.bool_)
        self._first_hit = np.zeros((n, self._table[2].shape[0]), dtype=np.int64)
        self._new_cells = np.zeros((n, self._table[2].shape[0]), dtype=np.int64)
        self.num_searches = np.zeros(n, dtype=np.int64)
        self._goal = np.zeros((n, 2), dtype=np.int64)
        self._extent = np.tile(np.array([0, 0, h, w], dtype=np.int64), (n, 1))
        self._seen = np.zeros(n, dtype=np.bool_)
        self._all_seen = False
        self._none = np.zeros(n, dtype=np.bool_)
        self._all = np.ones(n, dtype=np.bool_)
        self.action = np.full(n, UNREACHABLE_ACTION, dtype=np.int64)
        self.reachable = np.zeros(n, dtype=np.bool_)

    def observe(
        self,
        lidar: np.ndarray | torch.Tensor,
        position: np.ndarray | torch.Tensor,
        goal: np.ndarray | torch.Tensor | None = None,
        extent: np.ndarray | torch.Tensor | None = None,
        reset: np.ndarray | torch.Tensor | list | None = None,
        active: np.ndarray | torch.Tensor | list | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Map one scan per env and return the labels.

        Args:
            lidar: ``[B, num_beams]`` readings in metres at ``position``.
            position: ``[B, 2]`` ``(row, col)`` robot cells.
            goal: ``[B, 2]`` goal cells; read for the envs being reset (default: keep).
            extent: ``[B, 4]`` ``(row0, col0, H, W)`` of each env's map on the canvas; read
                for the envs being reset (default: keep; initially the whole canvas).
            reset: ``[B]`` bool, envs starting a new episode (their map is cleared first).
                An env's first observation must be a reset.
            active: ``[B]`` bool, envs to update (default all); the others keep their
                previous label.

        Returns:
            ``(action [B] int64, reachable [B] bool)``, numpy, owned by the planner (copy
            them to keep them across calls).
        """
        n = self.batch_size
        scans = _np(lidar, np.float32, "lidar")
        positions = _np(position, np.int64, "position")
        resets = self._none if reset is None else _np(reset, np.bool_, "reset").reshape(-1)
        actives = self._all if active is None else _np(active, np.bool_, "active").reshape(-1)
        _check_observation(n, self._table[2].shape[0], scans.shape, positions.shape,
                           resets.shape, actives.shape)
        if reset is not None:
            actives = actives | resets
            self._start_episodes(resets, goal, extent)
        if not self._all_seen and not self._seen[actives].all():
            raise ValueError("reset must be True for an env's first observation")
        previous = self.action.copy()
        _observe_batch(
            self.occupancy, self.distance, self._path, self._path_len, self._path_lo,
            self._path_pos, self._has_field, self.num_searches, self._scanned,
            self._first_hit, self._new_cells, scans, positions, self._goal, self._extent,
            resets, actives, *self._table, self.action, self.reachable,
        )
        bad = self.action < 0
        if bad.any():
            self.action[bad] = previous[bad]
            raise ValueError(
                f"position must lie inside each env's map extent, got {positions[bad].tolist()} "
                f"outside {self._extent[bad].tolist()}"
            )
        return self.action, self.reachable

    def _start_episodes(self, resets: np.ndarray, goal: object, extent: object) -> None:
        """Record goal and extent of the envs in ``resets`` ``[B]``, validated."""
        if not resets.any():
            return
        n = self.batch_size
        if goal is not None:
            goals = _np(goal, np.int64, "goal")
            if goals.shape != (n, 2):
                raise ValueError(f"goal must have shape [{n}, 2], got {goals.shape}")
        if extent is not None:
            extents = _np(extent, np.int64, "extent")
            if extents.shape != (n, 4):
                raise ValueError(f"extent must have shape [{n}, 4], got {extents.shape}")
        new_goal = goals[resets] if goal is not None else self._goal[resets]
        new_extent = extents[resets] if extent is not None else self._extent[resets]
        _check_inside(new_goal, new_extent, *self.canvas_shape, name="goal")
        self._goal[resets] = new_goal
        self._extent[resets] = new_extent
        self._seen |= resets
        self._all_seen = bool(self._seen.all())

    def planning_grid(self, index: int) -> np.ndarray:
        """Env ``index``'s map as the planner sees it, ``[H, W]`` bool (``True`` = obstacle):
        occupied cells and everything outside the env's extent; unknown counts as free.
        ``astar(planner.planning_grid(b), position, goal)`` gives the same first action.
        """
        r0, c0, h, w = (int(x) for x in self._extent[index])
        grid = np.ones(self.canvas_shape, dtype=np.bool_)
        grid[r0 : r0 + h, c0 : c0 + w] = self.occupancy[index, r0 : r0 + h, c0 : c0 + w] == OCCUPIED
        return grid
