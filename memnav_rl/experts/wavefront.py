"""The expert's planner in torch: batched mapping + wavefront labels on any device (paper §III).

:class:`WavefrontPlanner` is the tensor counterpart of
:class:`~memnav_rl.experts.planner.IncrementalPlanner`: the same per-env occupancy grid
(:mod:`memnav_rl.experts.occupancy`), the same goal-rooted distance field, the same plan
and the same decisions about when to replan, but every piece of state is a ``[B, ...]``
tensor on one device and every operation is a batched tensor op. No Python loop runs over
the batch, and nothing of the batch goes to the host.

The label is the one :func:`~memnav_rl.experts.astar.astar` gives on the expert's map: the
first action of the lexicographically smallest shortest 4-connected path (order down <
right < up < left), unknown cells free, cells outside the env's extent obstacles. The
reasoning that lets it skip searches is :mod:`memnav_rl.experts.planner`'s: obstacles only
appear, so an old distance field ``D0`` whose greedy path ``Q`` from the robot is still free
gives the exact label, and a goal unreachable on an older map stays unreachable.

One observation, for all envs at once:

1. *Mapping.* The scan is inverted through the beam table as in
   :func:`~memnav_rl.experts.occupancy.update_occupancy` (frees before hits; a hit marked
   only when exactly one cell of the beam's tie set is unknown and none is already an
   obstacle or outside the map), as ``[m, num_beams, K]`` gathers and one scatter per
   pass, ``m`` the envs on a cell not yet scanned in the episode (a scan is a function of
   the cell). The maps sit on a canvas padded by the beams' reach, with the cells outside
   each env's extent marked, so a beam cell's state and whether it is inside the map are
   one gather. The marks of one scan do not depend on the order of its beams (a beam whose tie set
   holds a cell another beam marks is ambiguous or explained either way), so the batched
   pass marks exactly the cells of the sequential one.
2. *Plan check.* The plan is stored as a ``[B, H, W]`` index field (the position of each
   cell along the path, -1 off it). The robot is on its plan if its cell's index is at
   least the plan's usable start; a new obstacle whose index is at least the robot's
   blocks the plan, one behind it moves the usable start past it.
3. *Replanning,* only for the envs off their plan or blocked (one ``nonzero`` picks them):
   the greedy path is read out on the stored field by pointer doubling on the field's
   successor map (``log2`` of the path length gathers); where a cell of it is an obstacle
   now, or there is no field yet, the field is recomputed by a wavefront: breadth-first
   relaxation from the goal over ``[m, H, W]`` (``m`` the envs that search), one ring of
   cells per iteration, until no cell changes.
4. *Label,* read off the plan: the neighbour whose index is one more than the robot's.

Host synchronisation: the labels and the maps never leave the device. To size the work,
each call reads a few scalars back: whether any position is outside its map, how many envs
map a scan, how many replan and how many of them search, the longest path to read out, and
every 8 wavefront iterations whether the wavefront is still moving (and, on reset calls,
whether the goals and boxes are valid). That is a few bytes per step, whatever ``B``.

Where the device has no float64 (Apple's ``mps``), the readings are compared with the
table in float32; on every other device in float64, as the numba kernels do.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from memnav_rl.envs.lidar import BeamTable
from memnav_rl.experts.occupancy import _TOL, FREE, OCCUPIED, UNKNOWN, table_arrays
from memnav_rl.experts.planner import UNREACHABLE_ACTION, _check_batch, _check_observation

__all__ = ["WavefrontPlanner", "wavefront_distance"]

_UNSEEN = -1  # distance of a cell the wavefront did not reach
_OUTSIDE = 3  # map state of a cell outside the env's extent (planner-internal)
_CHECK_EVERY = 8  # wavefront iterations between two convergence checks (one host sync each)
#: ``(d_row, d_col)`` per action, the paper's order down, right, up, left.
_DELTAS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _shift(x: torch.Tensor, d_row: int, d_col: int, fill: int | bool) -> torch.Tensor:
    """``out[..., r, c] = x[..., r + d_row, c + d_col]`` for ``x`` ``[m, H, W]``; ``fill``
    where that cell is off the canvas."""
    out = torch.full_like(x, fill)
    h, w = x.shape[-2:]
    rs, rd = (slice(d_row, h), slice(0, h - d_row)) if d_row >= 0 else (
        slice(0, h + d_row), slice(-d_row, h))
    cs, cd = (slice(d_col, w), slice(0, w - d_col)) if d_col >= 0 else (
        slice(0, w + d_col), slice(-d_col, w))
    out[..., rd, cd] = x[..., rs, cs]
    return out


def wavefront_distance(free: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Breadth-first 4-connected distances to the goal, batched, by wavefront relaxation.

    Iteration ``k`` marks the free, not yet reached 4-neighbours of the cells reached at
    iteration ``k - 1`` with distance ``k``; it stops once an iteration reaches nothing in
    any env of the batch (checked every few iterations: one host sync each).

    Args:
        free: ``[m, H, W]`` bool, ``True`` where the robot may stand; off the array is
            blocked.
        goal: ``[m, 2]`` int64 ``(row, col)`` goal cells inside the arrays.

    Returns:
        ``[m, H, W]`` int32 distances, -1 where the goal cannot be reached (everywhere when
        the goal cell is not free).

    >>> free = torch.ones(1, 3, 4, dtype=torch.bool)
    >>> free[0, 0:2, 1] = False                      # a wall beside the goal (0, 0)
    >>> wavefront_distance(free, torch.tensor([[0, 0]]))[0].tolist()
    [[0, -1, 6, 7], [1, -1, 5, 6], [2, 3, 4, 5]]
    """
    if free.ndim != 3 or free.dtype != torch.bool:
        raise ValueError(
            f"free must be a [m, H, W] bool tensor, got shape {tuple(free.shape)} {free.dtype}"
        )
    m = free.shape[0]
    if goal.shape != (m, 2):
        raise ValueError(f"goal must have shape [{m}, 2], got {tuple(goal.shape)}")
    dist = torch.full(free.shape, _UNSEEN, dtype=torch.int32, device=free.device)
    if m == 0:
        return dist
    goal = goal.to(free.device, torch.int64)
    envs = torch.arange(m, device=free.device)
    # the front on a canvas with a blocked border, so that its shifts are plain views
    border = torch.zeros(m, free.shape[1] + 2, free.shape[2] + 2, dtype=torch.bool,
                         device=free.device)
    front = border[:, 1:-1, 1:-1]
    front[envs, goal[:, 0], goal[:, 1]] = free[envs, goal[:, 0], goal[:, 1]]
    dist.masked_fill_(front, 0)
    todo = free & ~front  # free cells not reached yet
    k = 0
    while True:
        for _ in range(_CHECK_EVERY):
            k += 1
            grown = border[:, 2:, 1:-1] | border[:, :-2, 1:-1]
            grown |= border[:, 1:-1, 2:]
            grown |= border[:, 1:-1, :-2]
            grown &= todo
            todo ^= grown
            dist.masked_fill_(grown, k)
            front.copy_(grown)
        if not bool(front.any()):
            return dist


class WavefrontPlanner:
    """Per-env occupancy maps and lazily replanned shortest-path labels, as device tensors.

    The same labels, maps and search decisions as
    :class:`~memnav_rl.experts.planner.IncrementalPlanner` (``num_searches`` included),
    computed with batched torch ops on ``device`` (see the module docstring).

    Args:
        batch_size: number of envs ``B``.
        canvas_shape: ``(H, W)`` of the common canvas the positions live on.
        table: the beam table the scans are taken with (default
            :func:`~memnav_rl.envs.lidar.beam_table`).
        device: where every tensor of the state lives (default CPU).

    State (tensors on ``device``): :attr:`occupancy` ``[B, H, W]`` uint8 (0 unknown,
    1 free, 2 occupied; a copy), ``distance [B, H, W]`` (int16, or int32 on canvases of
    32,767 cells or more; -1 where the last search did not reach), ``num_searches [B]``
    int64.

    >>> from memnav_rl.envs.lidar import lidar_scan
    >>> from memnav_rl.experts.planner import IncrementalPlanner
    >>> grid = torch.zeros(2, 5, 6, dtype=torch.bool)
    >>> grid[:, 2, 1:5] = True                   # a wall across the middle of both maps
    >>> pos, goal = torch.tensor([[0, 2], [4, 3]]), torch.tensor([[4, 2], [0, 3]])
    >>> scans = lidar_scan(grid, pos)
    >>> action, ok = WavefrontPlanner(2, (5, 6)).observe(scans, pos, goal, reset=[True, True])
    >>> action.tolist(), ok.tolist()   # down ties with left on the way round: down first
    ([0, 1], [True, True])
    >>> IncrementalPlanner(2, (5, 6)).observe(scans, pos, goal, reset=[True, True])[0].tolist()
    [0, 1]
    """

    def __init__(
        self,
        batch_size: int,
        canvas_shape: tuple[int, int],
        table: BeamTable | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        n, (h, w) = _check_batch(batch_size, canvas_shape)
        try:
            dev = torch.device("cpu" if device is None else device)
        except (TypeError, RuntimeError):
            raise ValueError(f"device must be a torch device or its name, got {device!r}") from None
        self.batch_size = n
        self.canvas_shape = (h, w)
        self.device = dev
        d_row, d_col, entry, n_valid, max_range = table_arrays(table)
        self._num_beams = entry.shape[0]
        self._cmp = torch.float32 if dev.type == "mps" else torch.float64
        self._max_range = max_range
        # The maps live on a canvas padded by the beams' reach, the cells outside an env's
        # extent holding _OUTSIDE: one gather then gives a beam cell's state and whether it
        # is inside the map, with no bounds arithmetic. One spare cell at the very end
        # takes the masked-out writes.
        self._pad = pad = int(max(np.abs(d_row).max(), np.abs(d_col).max(), 1))
        self._padded = (h + 2 * pad, w + 2 * pad)
        cells = self._padded[0] * self._padded[1]
        self._maps = torch.full((n * cells + 1,), _OUTSIDE, dtype=torch.uint8, device=dev)
        self._spare = n * cells
        self._env_base = torch.arange(n, device=dev) * cells
        # Beams in two groups by the number of cells they enter (most enter 5-7 cells, the
        # four diagonals 12), each padded only to its own longest beam: less work per scan.
        offset = d_row * self._padded[1] + d_col
        short = int(np.quantile(n_valid, 0.9, method="higher"))
        self._groups = []
        for beams in (np.flatnonzero(n_valid <= short), np.flatnonzero(n_valid > short)):
            if beams.size:
                k = int(n_valid[beams].max())
                as_t = functools.partial(torch.as_tensor, device=dev)
                self._groups.append((
                    as_t(beams), as_t(offset[beams, :k]),
                    as_t(entry[beams, :k]).to(self._cmp),
                    as_t(np.arange(k) < n_valid[beams, None]), as_t(n_valid[beams]),
                ))
        self._interior()[:] = UNKNOWN  # until the first reset, the whole canvas is the map
        small = torch.int16 if h * w < torch.iinfo(torch.int16).max else torch.int32
        self.distance = torch.full((n, h, w), _UNSEEN, dtype=small, device=dev)
        self._plan_idx = torch.full((n, h, w), -1, dtype=small, device=dev)
        self._plan_len = torch.zeros(n, dtype=torch.int64, device=dev)
        self._plan_lo = torch.zeros(n, dtype=torch.int64, device=dev)
        self._has_field = torch.zeros(n, dtype=torch.bool, device=dev)
        self._scanned = torch.zeros(n, h, w, dtype=torch.bool, device=dev)
        self.num_searches = torch.zeros(n, dtype=torch.int64, device=dev)
        self._goal = torch.zeros(n, 2, dtype=torch.int64, device=dev)
        self._extent = torch.tensor([0, 0, h, w], dtype=torch.int64, device=dev).repeat(n, 1)
        self._seen = torch.zeros(n, dtype=torch.bool, device=dev)
        self._all_seen = False
        self._step_rc = torch.tensor(_DELTAS, dtype=torch.int64, device=dev)
        self.action = torch.full((n,), UNREACHABLE_ACTION, dtype=torch.int64, device=dev)
        self.reachable = torch.zeros(n, dtype=torch.bool, device=dev)

    # ------------------------------------------------------------------ maps
    def _interior(self) -> torch.Tensor:
        """``[B, H, W]`` view of the padded maps over the canvas (uint8; 3 = outside)."""
        ph, pw = self._padded
        h, w = self.canvas_shape
        pad = self._pad
        maps = self._maps[: self._spare].view(self.batch_size, ph, pw)
        return maps[:, pad : pad + h, pad : pad + w]

    @property
    def occupancy(self) -> torch.Tensor:
        """``[B, H, W]`` uint8 copy of the maps on the canvas: 0 unknown (and outside the
        env's extent, never written, as in the numba planner), 1 free, 2 occupied."""
        inner = self._interior()
        return torch.where(inner == _OUTSIDE, UNKNOWN, inner)

    # ------------------------------------------------------------------ inputs
    def _as(self, x: object, dtype: torch.dtype, name: str) -> torch.Tensor:
        try:
            t = torch.as_tensor(x, device=self.device)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(
                f"{name} must be a tensor, array or nested list, got {type(x).__name__}"
            ) from None
        return t.to(dtype)

    def observe(
        self,
        lidar: torch.Tensor | np.ndarray,
        position: torch.Tensor | np.ndarray,
        goal: torch.Tensor | np.ndarray | None = None,
        extent: torch.Tensor | np.ndarray | None = None,
        reset: torch.Tensor | np.ndarray | list | None = None,
        active: torch.Tensor | np.ndarray | list | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Map one scan per env and return the labels.

        The arguments are those of
        :meth:`IncrementalPlanner.observe <memnav_rl.experts.planner.IncrementalPlanner.observe>`
        (``lidar`` ``[B, num_beams]``, ``position`` ``[B, 2]``, ``goal`` ``[B, 2]``,
        ``extent`` ``[B, 4]``, ``reset`` and ``active`` ``[B]`` bool); inputs on another
        device (or numpy) are moved to the planner's device.

        Returns:
            ``(action [B] int64, reachable [B] bool)`` on the planner's device, owned by
            the planner (clone them to keep them across calls).
        """
        n = self.batch_size
        scans = self._as(lidar, torch.float32, "lidar")
        pos = self._as(position, torch.int64, "position")
        resets = None if reset is None else self._as(reset, torch.bool, "reset").reshape(-1)
        actives = None if active is None else self._as(active, torch.bool, "active").reshape(-1)
        _check_observation(
            n, self._num_beams, tuple(scans.shape), tuple(pos.shape),
            None if resets is None else tuple(resets.shape),
            None if actives is None else tuple(actives.shape),
        )
        if actives is None:
            actives = torch.ones(n, dtype=torch.bool, device=self.device)
        if resets is not None:
            actives = actives | resets
            self._start_episodes(resets, goal, extent)
        if not self._all_seen and bool((actives & ~self._seen).any()):
            raise ValueError("reset must be True for an env's first observation")
        r, c = pos[:, 0], pos[:, 1]
        e = self._extent
        inside = (r >= e[:, 0]) & (r < e[:, 0] + e[:, 2]) & (c >= e[:, 1]) & (c < e[:, 1] + e[:, 3])
        act = actives & inside
        r, c = torch.where(act, r, 0), torch.where(act, c, 0)  # any cell of the canvas
        if resets is not None:
            self._clear(resets & act)
        self._update(scans, r, c, act)
        bad = actives & ~inside
        if bool(bad.any()):
            raise ValueError(
                f"position must lie inside each env's map extent, got {pos[bad].tolist()} "
                f"outside {e[bad].tolist()}"
            )
        return self.action, self.reachable

    def _start_episodes(self, resets: torch.Tensor, goal: object, extent: object) -> None:
        """Record goal and extent of the envs in ``resets`` ``[B]``, validated."""
        n = self.batch_size
        h, w = self.canvas_shape
        if goal is not None:
            goals = self._as(goal, torch.int64, "goal")
            if goals.shape != (n, 2):
                raise ValueError(f"goal must have shape [{n}, 2], got {tuple(goals.shape)}")
            new_goal = torch.where(resets[:, None], goals, self._goal)
        else:
            new_goal = self._goal
        if extent is not None:
            extents = self._as(extent, torch.int64, "extent")
            if extents.shape != (n, 4):
                raise ValueError(f"extent must have shape [{n}, 4], got {tuple(extents.shape)}")
            new_extent = torch.where(resets[:, None], extents, self._extent)
        else:
            new_extent = self._extent
        r0, c0 = new_extent[:, 0], new_extent[:, 1]
        r1, c1 = r0 + new_extent[:, 2], c0 + new_extent[:, 3]
        box_bad = resets & ((r0 < 0) | (c0 < 0) | (r1 > h) | (c1 > w))
        gr, gc = new_goal[:, 0], new_goal[:, 1]
        goal_bad = resets & ((gr < r0) | (gr >= r1) | (gc < c0) | (gc >= c1))
        if bool((box_bad | goal_bad).any()):  # one host sync, only on reset calls
            if bool(box_bad.any()):
                raise ValueError(
                    f"extent boxes must lie inside the canvas ({h}, {w}), got "
                    f"{new_extent[resets].tolist()}"
                )
            raise ValueError(
                f"goal must lie inside each env's map extent, got {new_goal[goal_bad].tolist()} "
                f"outside {new_extent[goal_bad].tolist()}"
            )
        self._goal = new_goal
        self._extent = new_extent
        self._seen = self._seen | resets
        if not self._all_seen:
            self._all_seen = bool(self._seen.all())

    def _clear(self, mask: torch.Tensor) -> None:
        """Forget map, scans, field and plan of the envs in ``mask`` ``[B]``; their map is
        unknown inside their extent and outside elsewhere."""
        envs = mask.nonzero().squeeze(1)
        if not envs.numel():
            return
        ph, pw = self._padded
        pad = self._pad
        e = self._extent[envs]
        rr = torch.arange(ph, device=self.device)[None, :, None] - pad
        cc = torch.arange(pw, device=self.device)[None, None, :] - pad
        box = ((rr >= e[:, 0, None, None]) & (rr < (e[:, 0] + e[:, 2])[:, None, None])
               & (cc >= e[:, 1, None, None]) & (cc < (e[:, 1] + e[:, 3])[:, None, None]))
        maps = self._maps[: self._spare].view(self.batch_size, ph, pw)
        maps[envs] = torch.where(box, UNKNOWN, _OUTSIDE).to(torch.uint8)
        self._scanned[envs] = False
        self._plan_idx[envs] = -1
        self._plan_len[envs] = 0
        self._plan_lo[envs] = 0
        self._has_field[envs] = False

    # ------------------------------------------------------------------ one observation
    def _update(self, scans: torch.Tensor, r: torch.Tensor, c: torch.Tensor, act: torch.Tensor):
        n = self.batch_size
        h, w = self.canvas_shape
        flat_pos = (r * w + c)[:, None]  # [B, 1]
        plan_flat = self._plan_idx.view(n, h * w)
        pidx = plan_flat.gather(1, flat_pos).squeeze(1).long()
        j = torch.where(pidx >= self._plan_lo, pidx, -1)  # the robot's index on its plan
        scanned = self._scanned.view(n, h * w)
        was = scanned.gather(1, flat_pos).squeeze(1)
        do = act & ~was
        scanned.scatter_(1, flat_pos, (was | do)[:, None])
        envs = do.nonzero().squeeze(1)
        if envs.numel():
            new_cells, marked = self._map_scan(scans[envs], r[envs], c[envs], envs)
            # new obstacles on the plan: ahead of the robot they block it, behind it they
            # cut it (its part up to them can no longer be used)
            i = plan_flat[envs].gather(1, new_cells).long()
            js = j[envs, None]
            on_plan = marked & (i >= 0) & (js >= 0)
            blocked = (on_plan & (i >= js)).any(1)
            cut = torch.where(on_plan & (i < js), i + 1, 0).amax(1)
            self._plan_lo[envs] = torch.maximum(self._plan_lo[envs], cut)
            j[envs] = torch.where(blocked, -1, js.squeeze(1))
        need = act & (j < 0)
        j = torch.where(need, 0, j)
        replan = need.nonzero().squeeze(1)
        if replan.numel():
            self._replan(replan, flat_pos.squeeze(1)[replan])
        # the label: the neighbour one further along the plan
        length = self._plan_len
        nr = r[:, None] + self._step_rc[:, 0]
        nc = c[:, None] + self._step_rc[:, 1]
        on_canvas = (nr >= 0) & (nr < h) & (nc >= 0) & (nc < w)
        nxt = plan_flat.gather(1, nr.clamp(0, h - 1) * w + nc.clamp(0, w - 1)).long()
        follows = on_canvas & (nxt == (j + 1)[:, None])
        # one neighbour follows on the plan; argmax returns the first maximum, so where
        # none does (no plan, at the goal) it is action 0, overwritten by the label below
        a = follows.to(torch.uint8).argmax(1)
        label = torch.where((length > 0) & (j < length - 1), a, UNREACHABLE_ACTION)
        self.action.copy_(torch.where(act, label, self.action))
        self.reachable.copy_(torch.where(act, length > 0, self.reachable))

    def _map_scan(
        self, scans: torch.Tensor, r: torch.Tensor, c: torch.Tensor, envs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Apply the scans ``[m, num_beams]`` taken at ``(r, c)`` ``[m]`` to the maps of
        ``envs`` ``[m]``.

        Returns ``(cells [m, num_beams] int64, marked [m, num_beams] bool)``: the canvas
        cell ``row * W + col`` each beam marked occupied, where ``marked`` (beams in group
        order; a cell may appear twice).
        """
        maps = self._maps
        spare = self._spare
        pw = self._padded[1]
        pad = self._pad
        here = self._env_base[envs] + (r + pad) * pw + (c + pad)  # [m] flat padded cells
        state = maps[here]
        maps[torch.where(state == UNKNOWN, here, spare)] = FREE
        # pass 1, every beam: cells entered before the reading are free, up to the first
        # one outside the map
        beams = []
        for index, offset, entry, valid, n_valid in self._groups:
            cells = here[:, None, None] + offset  # [m, beams of the group, K]
            state = maps.take(cells)
            inside = state != _OUTSIDE
            reading = scans[:, index].to(self._cmp)[:, :, None]
            before = valid & (entry < reading - _TOL)
            free = before & ((~inside).cumsum(-1) == 0) & (state == UNKNOWN)
            maps[torch.where(free, cells, spare)] = FREE
            has_hit = (before.sum(-1) < n_valid) & ~(before & ~inside).any(-1)
            has_hit &= reading[..., 0] < self._max_range - _TOL
            tie = valid & (entry >= reading - _TOL) & (entry <= reading + _TOL)
            beams.append((cells, has_hit, tie))
        # pass 2, on the map after every free of the scan: the hit cell, where unambiguous
        found = []
        for cells, has_hit, tie in beams:
            state = maps.take(cells)
            explained = (tie & (state >= OCCUPIED)).any(-1)  # occupied, or outside the map
            cand = tie & (state == UNKNOWN)
            marked = has_hit & ~explained & (cand.sum(-1) == 1)
            found.append((marked, torch.where(marked, (cells * cand).sum(-1), spare)))
        marked = torch.cat([f[0] for f in found], 1)
        cell = torch.cat([f[1] for f in found], 1)  # the one candidate, or the spare cell
        maps[cell] = OCCUPIED
        maps[spare] = _OUTSIDE
        local = cell - self._env_base[envs, None]
        h_w = self.canvas_shape[1]
        canvas_cell = (local // pw - pad) * h_w + (local % pw - pad)
        return torch.where(marked, canvas_cell, 0), marked

    # ------------------------------------------------------------------ replanning
    def _replan(self, envs: torch.Tensor, start: torch.Tensor) -> None:
        """New plans for ``envs`` ``[m]`` (indices) from the flat cells ``start`` ``[m]``."""
        m = envs.numel()
        h, w = self.canvas_shape
        dist = self.distance[envs].long()
        has_field = self._has_field[envs]
        d0 = dist.view(m, h * w).gather(1, start[:, None]).squeeze(1)
        d0 = torch.where(has_field, d0, _UNSEEN)
        inner = self._interior()
        chain, blocked = self._read_out(dist, start, d0, inner[envs] == OCCUPIED)
        search = ~has_field | ((d0 >= 0) & blocked)
        which = search.nonzero().squeeze(1)
        if which.numel():
            ids = envs[which]
            field = wavefront_distance(inner[ids] < OCCUPIED, self._goal[ids])
            self.distance[ids] = field.to(self.distance.dtype)
            self._has_field[ids] = True
            self.num_searches[ids] += 1
            fresh = field.long()
            d1 = fresh.view(-1, h * w).gather(1, start[which, None]).squeeze(1)
            chain1, _ = self._read_out(fresh, start[which], d1, None)
            # pad the shorter one by repeating its last cell (never read: beyond the goal)
            width = max(chain.shape[1], chain1.shape[1])
            chain = torch.cat([chain, chain[:, -1:].expand(m, width - chain.shape[1])], 1)
            chain1 = torch.cat([chain1, chain1[:, -1:].expand(-1, width - chain1.shape[1])], 1)
            chain[which] = chain1
            d0 = d0.clone()
            d0[which] = d1
        steps = torch.arange(chain.shape[1], device=self.device)
        on = steps[None, :] <= d0[:, None]  # the path's cells, d0 + 1 of them (none: -1)
        rows = torch.full((m, h * w + 1), -1, dtype=self._plan_idx.dtype, device=self.device)
        rows.scatter_(1, torch.where(on, chain, h * w), steps.to(rows.dtype).expand(m, -1).contiguous())
        self._plan_idx[envs] = rows[:, :-1].view(m, h, w)
        self._plan_len[envs] = d0 + 1
        self._plan_lo[envs] = 0

    def _read_out(
        self, dist: torch.Tensor, start: torch.Tensor, d0: torch.Tensor,
        obstacle: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Greedy paths on the fields ``dist`` ``[m, H, W]`` from the flat cells ``start``.

        From each cell the successor is the lowest action's neighbour one closer to the
        goal. ``chain[:, t]`` is the cell after ``t`` moves (the goal repeats after it
        is reached), for ``t`` up to the longest ``d0`` ``[m]`` (the start's distance, -1:
        no path). Returns ``(chain [m, T] int64, blocked [m] bool)``, ``blocked`` where a
        cell of the path after the start is an ``obstacle`` ``[m, H, W]`` bool (``None``:
        not checked).
        """
        m = dist.shape[0]
        h, w = self.canvas_shape
        flat = torch.arange(h * w, device=self.device).view(1, h, w)
        succ = flat.expand(m, h, w).clone()
        one_less = dist - 1
        # the lowest action (down < right < up < left) one step closer is the successor, as
        # in the numba read-out: written last, it wins; the path is then the
        # lexicographically smallest shortest one, the label astar gives
        for a in reversed(range(4)):
            dr, dc = _DELTAS[a]
            closer = (_shift(dist, dr, dc, -2) == one_less) & (dist > 0)
            succ = torch.where(closer, flat + (dr * w + dc), succ)
        jump = succ.view(m, h * w)
        chain = start[:, None]
        longest = int(d0.max()) if m else -1
        while chain.shape[1] < longest + 1:
            chain = torch.cat([chain, jump.gather(1, chain)], 1)
            if chain.shape[1] < longest + 1:
                jump = jump.gather(1, jump)
        if obstacle is None:
            return chain, torch.zeros(m, dtype=torch.bool, device=self.device)
        steps = torch.arange(chain.shape[1], device=self.device)
        ahead = (steps[None, :] >= 1) & (steps[None, :] <= d0[:, None])
        blocked = (obstacle.reshape(m, h * w).gather(1, chain) & ahead).any(1)
        return chain, blocked

    # ------------------------------------------------------------------ views
    def planning_grid(self, index: int) -> torch.Tensor:
        """Env ``index``'s map as the planner sees it, ``[H, W]`` bool on the planner's
        device (``True`` = obstacle): occupied cells and everything outside the env's
        extent; unknown counts as free."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not (
            0 <= index < self.batch_size
        ):
            raise ValueError(f"index must be an int in [0, {self.batch_size}), got {index!r}")
        return self._interior()[index] >= OCCUPIED
