"""Hybrid A* over the SE(2) robot's motion primitives: an expert that plans in the policy's actions.

:class:`SE2LatticeExpert` is a second expert of :class:`~memnav_rl.envs.se2.SE2NavEnv`,
beside the pure-pursuit :class:`~memnav_rl.experts.se2_expert.SE2Expert`, with the same keys.
Its label is not a primitive that approximates a continuous command: it is the first
primitive of a plan made of the env's primitives, so the label is something the policy can
execute exactly. Per env, on every reset and step:

1. **Mapping.** The occupancy grid of :class:`SE2Expert` (the same scan update, imported
   from it): unknown / free / occupied, never read from the true map.
2. **Planning** (hybrid A*, Dolgov et al. 2008), only when needed (below). The search
   starts from the robot's exact pose (the ``"pose"`` it observes) and expands a node with
   each primitive ``(v, ω)`` integrated as the env integrates it (the arc of
   :func:`~memnav_rl.envs.se2.unicycle_step`, from the same float64 constants). A
   successor is kept when the robot's disc clears every *known* obstacle (unknown counts
   as free, cells outside the map as obstacles) at the env's collision points: the
   ``collision_substeps`` evenly spaced points of the arc, its end included, with the
   env's exact disc–square test. Every step costs 1, and a node within ``goal_radius``
   of the goal cell's centre is a goal, as the env's success test. A closed set over bins
   of ``(x, y, θ)`` (``xy_resolution`` metres by ``heading_resolution`` radians, centred
   on the search's root pose; a dense array over the map's bins, or a hash table where
   that array would be too large, as with fine bins) keeps one expanded node per bin. Goal nodes
   bypass the bins and the search stops when one is popped.

   **Optimality.** With bins finer than the distance between any two distinct poses the
   primitives reach (``1e-6``), only poses that two sequences both reach (a left turn and
   a right turn in place, say) share a bin, and the search is A* with a consistent
   heuristic over the primitive sequences: the plan is a shortest one. Coarse bins (the
   default 0.25 m and π/8, as in Dolgov et al.) keep only the first node to reach a bin,
   which is much faster and can return a longer plan where a pose the bin discarded
   would have led to a shorter one; the plan is always a sequence of the env's
   primitives that reaches the goal on the known map.
3. **Label.** ``"expert_primitive"`` is the first primitive of the plan still ahead of the
   robot; ``"expert_action"`` is that primitive's ``(v, ω)``.

**Heuristic** (admissible and consistent, in steps). With ``ℓ`` the longest chord of a
primitive (the most a step moves the robot: 0.5 m by default), the larger of

- the Euclidean bound ``ceil((|p − g| − goal_radius) / ℓ)``, and
- the known-map BFS bound: a breadth-first distance to the goal over sub-cells of side
  ``s = 1 / floor(1 / ℓ) ≥ ℓ`` (so 2 x 2 per cell by default), 8-connected, over the
  sub-cells of the cells not known occupied, from those that touch the goal disc. A step
  moves the robot at most ``ℓ ≤ s``, so its sub-cell changes by at most one in each
  axis (a BFS edge); every pose the robot ends a step at is in a free cell; so at least
  that many steps remain. A node on a sub-cell the BFS did not reach cannot reach the goal
  and is pruned. (For ``ℓ > 1`` m only the Euclidean bound is used.)

Both bounds drop by at most 1 per step, so the heuristic is consistent as well.

**Tie-break** (one documented order). The open list pops the lowest ``f = g + h``, then the
lowest ``h`` (the deepest node), then the node generated first; children are generated in
the primitives' order ``0, 1, ..., P − 1``. A bin keeps the first node that reaches it with
its lowest ``g`` (a later node replaces it only with a strictly lower ``g``).

**When it replans.** The plan stores the pose the env will be in after each of its
primitives. At each step the robot is *on the plan* when its pose is within
``plan_tolerance`` (metres, and radians of heading) of the next stored pose; the stored
plan then moves one primitive on. It searches again only:

- at a reset (the episode's first plan);
- when the pose leaves the plan (another driver chose another action, or a collision);
- when a newly mapped obstacle blocks the rest of the plan (one of its collision points);
- when a plan longer than the stored capacity runs out before the goal;
- when the plan is used up but the robot is outside the goal: the pose follows the plan
  within ``plan_tolerance``, so the plan's last pose can be within ``goal_radius`` and the
  robot's not (a continuous-action driver off the primitives by float rounding or a
  residual). Without this search the at-goal label below would stop the robot there.

Otherwise the plan ahead is still valid, and with exact bins still a shortest one:
obstacles only appear, so the paths of the new map are paths of the old one, and the plan
ahead, the tail of a shortest path, is among the shortest from the robot's pose if it is
still free (the grid planner's argument, :mod:`memnav_rl.experts.planner`). When no plan exists the label is primitive 0
with ``(0, 0)`` and ``"expert_reachable"`` False, and it searches again only once the pose
changes (from the same pose, on a map with more obstacles, there is still no plan). At the
goal (the plan used up, the robot within ``goal_radius``) the label is primitive 0 with its
``(v, ω)``, reachable: the same label in both action interfaces, and one that moves the
robot, should the env's goal test and the expert's part on a boundary rounding.

A label call maps every env and marks the envs that need a search (compiled with numba,
``@njit(cache=True, nogil=True)``, as the other experts' loops), answers those searches
whose inputs (known map, pose, goal, extent) an earlier search had from a memo of results,
runs the others, and reads each label off its plan. The search's buffers (node pool, open
list, closed set of bins) are shared by the searches of a thread, which run one after the
other, and grow on demand. With ``threads > 1`` the mapping's chunks and the searches are
shared out among that many threads, each with its own buffers: the labels are the same.
Before a search, two tables of the known map make its collision check cheap without
changing its answer: a summed-area table of the obstacles, so that a primitive whose
points' bounding box (plus the radius) holds no blocked cell is passed at once, and each
cell's 3 x 3 mask of blocked neighbours, so that the disc test reads only the cells that
are blocked.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from numba import njit
from tensordict import TensorDictBase

from memnav_rl._checks import _int_at_least as _positive_int
from memnav_rl._checks import _positive_float as _positive
from memnav_rl.experts._expert_frame import _ExpertTransform
from memnav_rl.experts.occupancy import OCCUPIED, UNKNOWN
from memnav_rl.experts.se2_expert import (
    SE2Expert,
    _map_scan,
    _scan_buffers,
    _write_labels,
)

__all__ = ["SE2LatticeExpert", "lattice_plan"]

_IN_KEYS = ["lidar", "pose", "goal"]
_OUT_KEYS = ["expert_action", "expert_primitive", "expert_reachable"]
_UNSEEN = -1  # BFS distance of a sub-cell the goal's BFS did not reach
_NODE_BITS = 31  # open-list key: f (16 bits) | h (15 bits) | node id (31 bits)
_H_BITS = 15
_MAX_COST = (1 << _H_BITS) - 1  # f and h saturate here (far beyond any map's plan)
_POOL_FULL = -2
_NO_PATH = -1
_FIRST_POOL = 1 << 16
_MAX_DENSE = 1 << 22  # bins of the largest dense closed set (larger: the hash table)
_MEMO_SIZE = 4096  # search results kept for reuse (then the memo starts afresh)
_NO_PLAN = "no path"  # the memo's entry of a search that found none


# --------------------------------------------------------------------------- geometry
class _Lattice:
    """The primitives' constants as the env computes them, and the search's parameters.

    The env holds ``(v, ω)`` as float32 and steps in float64: the arc point at fraction
    ``s = k / n`` of a step (``n = collision_substeps``) is ``x + chord_k cos(θ + φ_k / 2)``,
    ``y + chord_k sin(θ + φ_k / 2)`` with ``φ_k = ω (dt s)``,
    ``chord_k = v (dt s) sinc(φ_k / 2π)``. The same torch ops give the same constants here.
    """

    def __init__(self, primitives: torch.Tensor, dt: float, robot_radius: float,
                 goal_radius: float, collision_substeps: int, xy_resolution: float,
                 heading_resolution: float) -> None:
        vw = primitives.detach().cpu().to(torch.float32).to(torch.float64)
        n = int(collision_substeps)
        s = torch.arange(1, n + 1, dtype=torch.float64) / n
        phi = vw[:, 1:] * (dt * s)  # [P, n]
        chord = vw[:, :1] * (dt * s) * torch.sinc(phi / (2 * math.pi))
        half = 0.5 * phi
        self.vw = vw.numpy().copy()
        self.chord_end = chord[:, -1].numpy().copy()
        self.half_end = half[:, -1].numpy().copy()
        self.phi_end = phi[:, -1].numpy().copy()
        # the inner points in the rotated form (a, b) of the arc's local frame: one cos and
        # one sin per node instead of one per point (the end point keeps the env's formula)
        self.along = (chord * torch.cos(half))[:, :-1].numpy().copy()
        self.across = (chord * torch.sin(half))[:, :-1].numpy().copy()
        self.moving = (vw[:, 0] != 0).numpy().copy()
        longest = float(chord[:, -1].abs().max())
        self.step = max(longest, 1e-12)
        # each primitive's collision points (inner and end) in the frame of the node's pose:
        # the centre and half sides (along, across) of their bounding box, so that a node
        # finds the cells its check can read from one rotation (the box test)
        a, b = chord * torch.cos(half), chord * torch.sin(half)
        lo_a, hi_a = a.min(1).values, a.max(1).values
        lo_b, hi_b = b.min(1).values, b.max(1).values
        self.box = torch.stack([(lo_a + hi_a) / 2, (lo_b + hi_b) / 2, (hi_a - lo_a) / 2,
                                (hi_b - lo_b) / 2], 1).numpy().copy()
        # sub-cells per cell of the BFS bound: side 1 / m >= the longest step (0: no BFS)
        sub = math.floor(1.0 / longest) if 0 < longest <= 1 else 0
        self.sub = sub - 1 if sub > 1 and 1.0 / sub < longest else sub
        self.params = np.array(
            [robot_radius * robot_radius, goal_radius, self.step, xy_resolution,
             heading_resolution, robot_radius], np.float64,
        )

    def geometry(self) -> tuple[np.ndarray, ...]:
        return (self.along, self.across, self.chord_end, self.half_end, self.phi_end,
                self.moving, self.box)


# --------------------------------------------------------------------------- numba kernels
@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


@njit(cache=True)
def _blocked(occ, extent, r, c):
    """Cell ``(r, c)`` is a known obstacle or outside the env's map."""
    if r < extent[0] or r >= extent[0] + extent[2] or c < extent[1] or c >= extent[1] + extent[3]:
        return True
    return occ[r, c] == OCCUPIED


@njit(cache=True)
def _edge_sq(f, k):
    """The squared distance along one axis from a centre at offset ``f`` in its cell to
    the neighbour cell ``k`` (−1, 0, 1) on that axis: ``f²``, 0 or ``(1 − f)²``."""
    if k < 0:
        return f * f
    if k == 0:
        return 0.0
    return (1.0 - f) * (1.0 - f)


@njit(cache=True)
def _disc_hit(occ, extent, x, y, r2):
    """The env's disc–square test (``disc_collides``) against the known obstacles: the disc
    at ``(x, y)`` overlaps cell ``(r + i, c + j)`` when ``e_y[i] + e_x[j] < radius²`` with
    ``e = (f², 0, (1 − f)²)``, ``f`` the centre's offset in its cell."""
    r = math.floor(y)
    c = math.floor(x)
    if _blocked(occ, extent, r, c):
        return True
    fy = y - r
    fx = x - c
    for i in range(-1, 2):
        ey = _edge_sq(fy, i)
        for j in range(-1, 2):
            if i == 0 and j == 0:
                continue
            ex = _edge_sq(fx, j)
            if ey + ex < r2 and _blocked(occ, extent, r + i, c + j):
                return True
    return False


@njit(cache=True)
def _arc_hits(occ, extent, x, y, theta, p, geo, r2):
    """Whether primitive ``p`` from ``(x, y, θ)`` touches a known obstacle at one of the env's
    collision points; also returns the end point."""
    along, across, chord_end, half_end, moving = geo[0], geo[1], geo[2], geo[3], geo[5]
    mid = theta + half_end[p]
    ex = x + chord_end[p] * math.cos(mid)
    ey = y + chord_end[p] * math.sin(mid)
    if moving[p]:
        ct, st = math.cos(theta), math.sin(theta)
        for k in range(along.shape[1]):
            a, b = along[p, k], across[p, k]
            if _disc_hit(occ, extent, x + a * ct - b * st, y + a * st + b * ct, r2):
                return True, ex, ey
    # a turn in place stays where the last step ended (a collision point already checked)
    return _disc_hit(occ, extent, ex, ey, r2), ex, ey


_CENTRE = 1 << 4  # the point's own cell in a 3 x 3 neighbourhood mask (bit 3 (i + 1) + j + 1)


@njit(cache=True)
def _neighbourhoods(occ, extent, nb, sat):
    """The collision check's tables for one search, over the extent's cells: ``nb[i, j]``
    has bit ``3 (di + 1) + dj + 1`` set when cell ``(i + di, j + dj)`` is blocked
    (:func:`_blocked`), and ``sat[i, j]`` counts the known obstacles in rows ``< i`` and
    columns ``< j`` (a summed-area table: any rectangle's count from four entries)."""
    r0, c0, hh, ww = extent[0], extent[1], extent[2], extent[3]
    for j in range(ww + 1):
        sat[0, j] = 0
    for i in range(hh):
        sat[i + 1, 0] = 0
        row = 0
        for j in range(ww):
            mask = 0
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    if _blocked(occ, extent, r0 + i + di, c0 + j + dj):
                        mask |= 1 << (3 * (di + 1) + dj + 1)
            nb[i, j] = mask
            row += (mask & _CENTRE) != 0
            sat[i + 1, j + 1] = sat[i, j + 1] + row


@njit(cache=True)
def _box_clear(sat, extent, x, y, ct, st, box, pad):
    """Whether no cell that primitive ``box``'s collision check can read from ``(x, y)`` at
    heading ``(cos θ, sin θ) = (ct, st)`` is blocked, so that the check finds no hit.

    The disc test at a point reads the point's cell and the cells it overlaps, all within
    ``radius`` of the point in each axis; the points lie in the primitive's box (centre
    ``box[:2]``, half sides ``box[2:]`` in the pose's frame), rotated here to an
    axis-aligned one. ``pad`` is the radius plus a margin far above float rounding and far
    below a cell. A box that leaves the extent is not clear (the outside is blocked)."""
    cx = x + box[0] * ct - box[1] * st
    cy = y + box[0] * st + box[1] * ct
    hx = abs(ct) * box[2] + abs(st) * box[3] + pad
    hy = abs(st) * box[2] + abs(ct) * box[3] + pad
    r_lo, r_hi = math.floor(cy - hy) - extent[0], math.floor(cy + hy) - extent[0]
    c_lo, c_hi = math.floor(cx - hx) - extent[1], math.floor(cx + hx) - extent[1]
    if r_lo < 0 or c_lo < 0 or r_hi >= extent[2] or c_hi >= extent[3]:
        return False
    return sat[r_hi + 1, c_hi + 1] - sat[r_lo, c_hi + 1] - sat[r_hi + 1, c_lo] + sat[r_lo, c_lo] == 0


@njit(cache=True)
def _disc_hit_masked(nb, extent, x, y, r2):
    """:func:`_disc_hit` read from the neighbourhood masks: the same test on the same cells
    with the same float expressions, skipping the cells that are not blocked."""
    r = math.floor(y)
    c = math.floor(x)
    i0, j0 = r - extent[0], c - extent[1]
    if i0 < 0 or i0 >= extent[2] or j0 < 0 or j0 >= extent[3]:
        return True
    mask = nb[i0, j0]
    if mask == 0:
        return False
    if mask & _CENTRE:
        return True
    fy = y - r
    fx = x - c
    for i in range(-1, 2):
        ey = _edge_sq(fy, i)
        for j in range(-1, 2):
            if mask & (1 << (3 * (i + 1) + j + 1)):
                ex = _edge_sq(fx, j)
                if ey + ex < r2:
                    return True
    return False


@njit(cache=True)
def _primitive_hits(nb, sat, extent, x, y, theta, ct, st, p, geo, r2, pad):
    """:func:`_arc_hits` from the search's tables (same points, same float expressions, same
    result): the box test first, then the disc test at the end point and the inner points
    from the last one back (the points nearest the obstacle that blocks the box first; the
    order does not change whether one hits)."""
    along, across, chord_end, half_end, moving = geo[0], geo[1], geo[2], geo[3], geo[5]
    mid = theta + half_end[p]
    ex = x + chord_end[p] * math.cos(mid)
    ey = y + chord_end[p] * math.sin(mid)
    if _box_clear(sat, extent, x, y, ct, st, geo[6][p], pad):
        return False, ex, ey
    if _disc_hit_masked(nb, extent, ex, ey, r2):
        return True, ex, ey
    if moving[p]:
        for k in range(along.shape[1] - 1, -1, -1):
            a, b = along[p, k], across[p, k]
            if _disc_hit_masked(nb, extent, x + a * ct - b * st, y + a * st + b * ct, r2):
                return True, ex, ey
    return False, ex, ey


@njit(cache=True)
def _goal_field(occ, extent, gx, gy, goal_radius, m, field, queue):
    """The BFS bound: 8-connected BFS distances over the ``m x m`` sub-cells of the
    extent's cells that are not known obstacles, from those whose square touches the goal
    disc."""
    r0, c0 = extent[0], extent[1]
    hh, ww = extent[2] * m, extent[3] * m
    side = 1.0 / m
    tail = 0
    for i in range(hh):
        for j in range(ww):
            field[i, j] = _UNSEEN
            if occ[r0 + i // m, c0 + j // m] == OCCUPIED:
                continue
            y0, x0 = r0 + i * side, c0 + j * side
            dy = max(y0 - gy, 0.0, gy - (y0 + side))
            dx = max(x0 - gx, 0.0, gx - (x0 + side))
            if dx * dx + dy * dy <= goal_radius * goal_radius:
                field[i, j] = 0
                queue[tail] = i * ww + j
                tail += 1
    head = 0
    while head < tail:
        v = queue[head]
        head += 1
        i, j = v // ww, v % ww
        nd = field[i, j] + 1
        for di in range(-1, 2):
            for dj in range(-1, 2):
                ii, jj = i + di, j + dj
                if ii < 0 or ii >= hh or jj < 0 or jj >= ww or field[ii, jj] != _UNSEEN:
                    continue
                if occ[r0 + ii // m, c0 + jj // m] == OCCUPIED:
                    continue
                field[ii, jj] = nd
                queue[tail] = ii * ww + jj
                tail += 1


@njit(cache=True)
def _heuristic(x, y, gx, gy, params, extent, m, field):
    """Lower bound on the steps to the goal from ``(x, y)``; -1 where none can reach it."""
    goal_radius, step = params[1], params[2]
    d = math.sqrt((x - gx) * (x - gx) + (y - gy) * (y - gy))
    # the 1e-9 keeps a bound that float rounding lifts past an integer admissible
    h = max(0.0, math.ceil((d - goal_radius) / step - 1e-9) * 1.0)
    if m == 0:
        return int(min(h, _MAX_COST * 1.0))
    i = min(max(math.floor((y - extent[0]) * m), 0), extent[2] * m - 1)
    j = min(max(math.floor((x - extent[1]) * m), 0), extent[3] * m - 1)
    f = field[i, j]
    if f == _UNSEEN:
        return -1
    return int(min(max(h, f * 1.0), _MAX_COST * 1.0))


@njit(cache=True)
def _bin_of(x, y, theta, rx, ry, rt, params):
    """Closed-set bin ``(i_x, i_y, i_θ)`` of a pose: ``xy_resolution`` squares and
    ``heading_resolution`` arcs, centred on the root pose ``(rx, ry, rt)``."""
    res, hres = params[3], params[4]
    ix = math.floor((x - rx) / res + 0.5)
    iy = math.floor((y - ry) / res + 0.5)
    k = math.floor(_wrap(theta - rt) / hres + 0.5)
    return ix, iy, k


@njit(cache=True)
def _slot(ix, iy, k, keys, used, stamp):
    """Slot of bin ``(ix, iy, k)`` in the open-addressing table (linear probing) and whether
    it is new; a slot whose ``used`` stamp is not this search's is empty. The table is
    never full (it has twice the node pool's size)."""
    mask = keys.shape[0] - 1
    i = ((ix * 73856093) ^ (iy * 19349663) ^ (k * 83492791)) & mask
    while used[i] == stamp:
        if keys[i, 0] == ix and keys[i, 1] == iy and keys[i, 2] == k:
            return i, False
        i = (i + 1) & mask
    used[i] = stamp
    keys[i, 0], keys[i, 1], keys[i, 2] = ix, iy, k
    return i, True


@njit(cache=True)
def _dense_range(extent, rx, ry, params):
    """The closed set's bins as a dense array for a search from ``(rx, ry)``: the lowest
    ``(i_x, i_y, i_θ)`` and the counts per axis, from the bins of the extent's corners and
    of ``θ − θ_root = ±π`` (every node's pose lies in the extent, and the binning is
    monotone in each coordinate), one bin wider on each side."""
    res, hres = params[3], params[4]
    ix0 = math.floor((extent[1] - rx) / res + 0.5) - 1
    iy0 = math.floor((extent[0] - ry) / res + 0.5) - 1
    k0 = math.floor(-math.pi / hres + 0.5) - 1
    nx = math.floor((extent[1] + extent[3] - rx) / res + 0.5) + 2 - ix0
    ny = math.floor((extent[0] + extent[2] - ry) / res + 0.5) + 2 - iy0
    nk = math.floor(math.pi / hres + 0.5) + 2 - k0
    return ix0, iy0, k0, nx, ny, nk


@njit(cache=True)
def _bin_slot(ix, iy, k, dense, keys, used, stamp):
    """Slot of bin ``(ix, iy, k)`` and whether it is new this search: its index in the dense
    array ``dense = (i_x0, i_y0, i_θ0, n_x, n_y, n_θ)`` when ``n_x > 0``, else
    :func:`_slot` in the hash table. Both give each bin its own slot, so the search is the
    same either way."""
    if dense[3] > 0:
        i = ((ix - dense[0]) * dense[4] + (iy - dense[1])) * dense[5] + (k - dense[2])
        new = used[i] != stamp
        used[i] = stamp
        return i, new
    return _slot(ix, iy, k, keys, used, stamp)


@njit(cache=True)
def _push(heap, size, key):
    i = size
    while i > 0:
        parent = (i - 1) >> 1
        if heap[parent] <= key:
            break
        heap[i] = heap[parent]
        i = parent
    heap[i] = key
    return size + 1


@njit(cache=True)
def _pop(heap, size):
    top = heap[0]
    size -= 1
    last = heap[size]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        if child + 1 < size and heap[child + 1] < heap[child]:
            child += 1
        if heap[child] >= last:
            break
        heap[i] = heap[child]
        i = child
    if size > 0:
        heap[i] = last
    return top, size


@njit(cache=True)
def _key(f, h, node):
    return (min(f, _MAX_COST) << (_H_BITS + _NODE_BITS)) | (min(h, _MAX_COST) << _NODE_BITS) | node


@njit(cache=True)
def _search(occ, extent, rx, ry, rt, gx, gy, geo, params, m, buf, stamp):
    """Hybrid A* from ``(rx, ry, rt)``; returns the goal node, ``_NO_PATH`` or ``_POOL_FULL``.

    A bin's table slot holds the lowest ``g`` pushed into it by this search
    (``best_g``) and whether it was expanded (``closed == stamp``)."""
    (nx_, ny_, nt_, ng_, npar, nprim, ngoal, nslot, heap, keys, used, closed, best_g,
     field, queue, nb, sat) = buf
    r2, goal_radius = params[0], params[1]
    if m > 0:
        _goal_field(occ, extent, gx, gy, goal_radius, m, field, queue)
    _neighbourhoods(occ, extent, nb, sat)
    pad = params[5] + 1e-9
    cap = nx_.shape[0]
    mask = (1 << _NODE_BITS) - 1
    phi_end = geo[4]
    nx_[0], ny_[0], nt_[0], ng_[0], npar[0], nprim[0] = rx, ry, rt, 0, -1, -1
    ngoal[0] = (rx - gx) * (rx - gx) + (ry - gy) * (ry - gy) <= goal_radius * goal_radius
    h0 = 0 if ngoal[0] else _heuristic(rx, ry, gx, gy, params, extent, m, field)
    if h0 < 0:
        return _NO_PATH
    ix0, iy0, k0, nx, ny, nk = _dense_range(extent, rx, ry, params)
    # a dense closed set where it fits (the default bins): no probing, neighbours nearby
    fits = nx * 1.0 * ny * nk <= used.shape[0]
    dense = (ix0, iy0, k0, nx if fits else 0, ny, nk)
    slot, _ = _bin_slot(0, 0, 0, dense, keys, used, stamp)
    nslot[0] = slot
    best_g[slot] = 0
    n_nodes = 1
    size = _push(heap, 0, _key(h0, h0, 0))
    n_prims = phi_end.shape[0]
    while size > 0:
        key, size = _pop(heap, size)
        node = key & mask
        if ngoal[node]:
            return node
        b = nslot[node]
        if closed[b] == stamp or ng_[node] > best_g[b]:
            continue  # the bin was expanded, or a cheaper node reached it later
        closed[b] = stamp
        x, y, theta, g = nx_[node], ny_[node], nt_[node], ng_[node] + 1
        ct, st = math.cos(theta), math.sin(theta)
        for p in range(n_prims):
            hit, ex, ey = _primitive_hits(nb, sat, extent, x, y, theta, ct, st, p, geo, r2, pad)
            if hit:
                continue
            et = _wrap(theta + phi_end[p])
            goal = (ex - gx) * (ex - gx) + (ey - gy) * (ey - gy) <= goal_radius * goal_radius
            if goal:
                h = 0
                b2 = -1
            else:
                h = _heuristic(ex, ey, gx, gy, params, extent, m, field)
                if h < 0:
                    continue
                ix, iy, ik = _bin_of(ex, ey, et, rx, ry, rt, params)
                b2, new = _bin_slot(ix, iy, ik, dense, keys, used, stamp)
                if new:
                    closed[b2] = 0
                elif closed[b2] == stamp or best_g[b2] <= g:
                    continue
                best_g[b2] = g
            if n_nodes >= cap:
                return _POOL_FULL
            nx_[n_nodes], ny_[n_nodes], nt_[n_nodes] = ex, ey, et
            ng_[n_nodes], npar[n_nodes], nprim[n_nodes] = g, node, p
            ngoal[n_nodes], nslot[n_nodes] = goal, b2
            size = _push(heap, size, _key(g + h, h, n_nodes))
            n_nodes += 1
    return _NO_PATH


@njit(cache=True)
def _store(node, ng_, npar, nprim, nx_, ny_, nt_, prims_out, poses_out):
    """Write the path to ``node`` (at most the buffers' capacity of its first steps);
    return its full length."""
    n = ng_[node]
    cap = prims_out.shape[0]
    i = n
    v = node
    while v >= 0:
        if i <= cap:
            poses_out[i, 0], poses_out[i, 1], poses_out[i, 2] = nx_[v], ny_[v], nt_[v]
            if i > 0:
                prims_out[i - 1] = nprim[v]
        i -= 1
        v = npar[v]
    return n


@njit(cache=True)
def _near(x, y, theta, pose, tol):
    return (abs(x - pose[0]) <= tol and abs(y - pose[1]) <= tol
            and abs(_wrap(theta - pose[2])) <= tol)


@njit(cache=True, nogil=True)
def _map_batch(lo, hi, occ, scans, poses, goals, extents, reset, active, beam_offsets,
               max_range, rows, cols, ts, touch, counts, fresh, geo, params, tol, plan_prim,
               plan_pose, plan_len, plan_full, plan_idx, has_plan, failed, failed_pose,
               pending):
    """Map envs ``lo..hi-1`` and move their plans on; set ``pending`` where a search is
    needed (a reset; the pose left the plan; a new obstacle blocks it; a stored plan ran
    out; a plan used up with the robot outside the goal; no plan, and the pose moved since
    the last failed search). Every array written is
    one env's row or the scan's scratch, so disjoint ranges run at once given their own
    scratch each."""
    for b in range(lo, hi):
        pending[b] = False
        if not active[b]:
            continue
        x, y, theta = poses[b, 0], poses[b, 1], poses[b, 2]
        if reset[b]:
            occ[b, :, :] = UNKNOWN
            has_plan[b] = False
            failed[b] = False
        # inflation 0 marks exactly the hit cells (the occupancy is its own planning grid)
        n_new = _map_scan(occ[b], occ[b], x, y, theta, scans[b], beam_offsets, max_range,
                          extents[b], 0.0, rows, cols, ts, touch, counts, fresh)
        need = bool(reset[b])
        if not need and has_plan[b]:
            i = plan_idx[b]
            if i < plan_len[b] and _near(x, y, theta, plan_pose[b, i + 1], tol):
                i += 1
                plan_idx[b] = i
            elif not (i == plan_len[b] and _near(x, y, theta, plan_pose[b, i], tol)):
                need = True  # the pose left the plan
            if not need and i == plan_len[b] and not plan_full[b]:
                need = True  # a plan longer than the buffer ran out before the goal
            if not need and i == plan_len[b]:
                # the plan ended within the goal, but the pose is only within the plan's
                # tolerance of its end: outside the goal (the env goes on), search again
                gx, gy = goals[b, 1] + 0.5, goals[b, 0] + 0.5
                if (x - gx) * (x - gx) + (y - gy) * (y - gy) > params[1] * params[1]:
                    need = True
            if not need and n_new > 0:
                # the plan ahead cleared every obstacle known before this scan (obstacles
                # only appear), so only its new cells (fresh[:n_new]) can block it: a step
                # whose start is farther on either axis from a new cell's centre than half
                # a cell, the radius and two chords (more than any arc of at most a half
                # turn strays) cannot touch that cell
                reach = 0.5 + math.sqrt(params[0]) + 2 * params[2]
                for j in range(i, plan_len[b]):
                    px, py = plan_pose[b, j, 0], plan_pose[b, j, 1]
                    near = False
                    for q in range(n_new):
                        if (abs(fresh[q, 1] + 0.5 - px) <= reach
                                and abs(fresh[q, 0] + 0.5 - py) <= reach):
                            near = True
                            break
                    if not near:
                        continue
                    hit, _, _ = _arc_hits(occ[b], extents[b], px, py, plan_pose[b, j, 2],
                                          plan_prim[b, j], geo, params[0])
                    if hit:
                        need = True  # a new obstacle blocks the plan ahead
                        break
        elif not need:
            need = not (failed[b] and _near(x, y, theta, failed_pose[b], tol))
        pending[b] = need


@njit(cache=True, nogil=True)
def _search_batch(envs, start, occ, poses, goals, extents, reset, geo, params, m, buf, stamp,
                  plan_prim, plan_pose, plan_len, plan_full, plan_idx, has_plan, failed,
                  failed_pose, searches, replans):
    """Search from the pose of each env ``envs[start:]`` and store its plan (or its
    failure). Returns ``len(envs)`` when done, or the index in ``envs`` whose search ran
    out of node pool (the caller grows it and calls again from there). Writes those envs'
    rows and the pool ``buf`` and ``stamp``: disjoint lists run at once given a pool each."""
    cap = plan_prim.shape[1]
    nx_, ny_, nt_, ng_, npar, nprim = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5]
    used, closed = buf[10], buf[11]
    for k in range(start, envs.shape[0]):
        b = envs[k]
        x, y, theta = poses[b, 0], poses[b, 1], poses[b, 2]
        stamp[0] += 1
        if stamp[0] >= (1 << 30):  # stamps wrap: forget every bin
            used[:] = 0
            closed[:] = 0
            stamp[0] = 1
        gx, gy = goals[b, 1] + 0.5, goals[b, 0] + 0.5
        node = _search(occ[b], extents[b], x, y, theta, gx, gy, geo, params, m, buf, stamp[0])
        if node == _POOL_FULL:
            return k
        searches[b] += 1
        if not reset[b]:
            replans[b] += 1
        if node == _NO_PATH:
            has_plan[b] = False
            failed[b] = True
            failed_pose[b, 0], failed_pose[b, 1], failed_pose[b, 2] = x, y, theta
        else:
            n = _store(node, ng_, npar, nprim, nx_, ny_, nt_, plan_prim[b], plan_pose[b])
            plan_len[b] = min(n, cap)
            plan_full[b] = n <= cap
            plan_idx[b] = 0
            has_plan[b] = True
            failed[b] = False
    return envs.shape[0]


def _plan_labels(st: dict, active: np.ndarray, vw: np.ndarray):
    """The labels of the ``active`` envs from their plans: the next primitive, its ``(v, ω)``
    and whether a plan exists (primitive 0 at a plan's end, with its ``(v, ω)``; primitive 0
    and ``(0, 0)`` without a plan, unreachable)."""
    idx = st["plan_idx"][active]
    has_plan = st["has_plan"][active]
    ok = has_plan & (idx < st["plan_len"][active])
    rows = np.flatnonzero(active)
    prim = np.where(ok, st["plan_prim"][rows, np.minimum(idx, st["plan_prim"].shape[1] - 1)], 0)
    action = np.where(has_plan[:, None], vw[prim], 0.0)
    return prim, action, has_plan


# --------------------------------------------------------------------------- search buffers
class _Pool:
    """The search's shared buffers: node pool, open list and bin table (grown on demand), and
    the tables of the BFS bound and of the collision check."""

    def __init__(self, lattice: _Lattice, h: int, w: int, capacity: int = _FIRST_POOL) -> None:
        shape = (max(1, h * lattice.sub), max(1, w * lattice.sub))
        # the dense closed set of an h x w map from any root (as _dense_range counts it,
        # rounded up), where it fits under _MAX_DENSE: else the bins use the hash table
        res, hres = float(lattice.params[3]), float(lattice.params[4])
        bins = ((math.ceil(w / res) + 4) * (math.ceil(h / res) + 4)
                * (math.ceil(2 * math.pi / hres) + 5))
        self.dense = bins if bins <= _MAX_DENSE else 0
        self.tables = (np.zeros(shape, np.int32), np.zeros(shape[0] * shape[1], np.int64),
                       np.zeros((h, w), np.int16), np.zeros((h + 1, w + 1), np.int32))
        self.stamp = np.zeros(1, np.int64)
        self.allocate(capacity)

    def allocate(self, capacity: int) -> None:
        if capacity >= 1 << _NODE_BITS:
            raise RuntimeError(f"lattice search needs more than {capacity} nodes")
        self.capacity = capacity
        self.g = np.zeros(capacity, np.int64)
        self.parent = np.zeros(capacity, np.int64)
        self.prim = np.zeros(capacity, np.int64)
        self.xyt = tuple(np.zeros(capacity, np.float64) for _ in range(3))
        table = 2 * capacity  # a power of two, at least twice the pool: never full
        bins = max(table, self.dense)  # a slot per bin: the hash table's or the dense set's
        self.nodes = (
            *self.xyt, self.g, self.parent, self.prim, np.zeros(capacity, np.bool_),
            np.zeros(capacity, np.int64), np.zeros(capacity, np.int64),
            np.zeros((table, 3), np.int64), np.zeros(bins, np.int32),
            np.zeros(bins, np.int32), np.zeros(bins, np.int32),
        )
        self.stamp[0] = 0

    def buffers(self) -> tuple[np.ndarray, ...]:
        return (*self.nodes, *self.tables)

    def grow(self) -> None:
        self.allocate(2 * self.capacity)


# --------------------------------------------------------------------------- one plan
def lattice_plan(
    occupied: torch.Tensor | np.ndarray,
    pose: torch.Tensor | np.ndarray,
    goal: tuple[int, int],
    primitives: torch.Tensor,
    dt: float = 0.5,
    robot_radius: float = 0.25,
    goal_radius: float = 0.5,
    collision_substeps: int = 10,
    xy_resolution: float = 1e-6,
    heading_resolution: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The hybrid-A* plan :class:`SE2LatticeExpert` makes, on one given map.

    Args:
        occupied: ``[H, W]`` bool, the obstacles the planner knows (the rest is free; the
            outside of the array is an obstacle).
        pose: ``[3]`` float ``(x, y, θ)``, the root.
        goal: the goal cell ``(row, col)``; success within ``goal_radius`` of its centre.
        primitives: ``[P, 2]`` the env's ``(v, ω)`` (``SE2NavEnv.primitives``).
        dt, robot_radius, goal_radius, collision_substeps: the env's (``SE2NavEnv.dt``, ...).
        xy_resolution, heading_resolution: the closed set's bins (metres, radians).

    Returns:
        ``(prims [L] int64, poses [L + 1, 3] float64)``: the primitives and the pose after
        each (``poses[0]`` the root, ``poses[L]`` within the goal radius), or ``None``
        when no primitive sequence reaches the goal on this map.

    >>> from memnav_rl.envs.se2 import SE2NavEnv
    >>> env = SE2NavEnv("train", action="primitives")
    >>> free = torch.zeros(3, 6, dtype=torch.bool)
    >>> prims, poses = lattice_plan(free, torch.tensor([0.5, 1.5, 0.0]), (1, 4),
    ...                             env.primitives)
    >>> prims.tolist(), poses[-1].tolist()      # 3.5 m ahead, within 0.5 m of x = 4.5
    ([0, 0, 0, 0, 0, 0, 0], [4.0, 1.5, 0.0])
    """
    occ_t = torch.as_tensor(occupied)
    if occ_t.ndim != 2 or occ_t.dtype != torch.bool:
        raise ValueError(
            f"occupied must be an [H, W] bool array, got {tuple(occ_t.shape)} {occ_t.dtype}"
        )
    h, w = occ_t.shape
    root = torch.as_tensor(pose, dtype=torch.float64).reshape(-1)
    if root.shape != (3,) or not bool(torch.isfinite(root).all()):
        raise ValueError(f"pose must be a finite (x, y, theta), got {pose!r}")
    if not (0 <= root[0] <= w and 0 <= root[1] <= h):
        raise ValueError(f"pose (x, y) must lie inside the {h} x {w} map, got {root[:2].tolist()}")
    if len(goal) != 2 or not (0 <= int(goal[0]) < h and 0 <= int(goal[1]) < w):
        raise ValueError(f"goal must be a (row, col) cell of the {h} x {w} map, got {goal!r}")
    lat = _Lattice(torch.as_tensor(primitives), float(dt), float(robot_radius),
                   float(goal_radius), _positive_int("collision_substeps", collision_substeps),
                   _positive("xy_resolution", xy_resolution),
                   _positive("heading_resolution", heading_resolution))
    occ = np.where(occ_t.numpy(), OCCUPIED, UNKNOWN).astype(np.uint8)
    extent = np.array([0, 0, h, w], np.int64)
    pool = _Pool(lat, h, w)
    gx, gy = int(goal[1]) + 0.5, int(goal[0]) + 0.5
    while True:
        pool.stamp[0] += 1
        node = _search(occ, extent, float(root[0]), float(root[1]), float(root[2]), gx, gy,
                       lat.geometry(), lat.params, lat.sub, pool.buffers(), pool.stamp[0])
        if node != _POOL_FULL:
            break
        pool.grow()
    if node == _NO_PATH:
        return None
    n = int(pool.g[node])
    prims = np.zeros(n, np.int64)
    poses = np.zeros((n + 1, 3), np.float64)
    _store(node, pool.g, pool.parent, pool.prim, *pool.xyt, prims, poses)
    return torch.from_numpy(prims), torch.from_numpy(poses)


# --------------------------------------------------------------------------- the Transform
_THREAD_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def _thread_pool(workers: int) -> ThreadPoolExecutor:
    """This process's executor of ``workers`` threads (one per process and size: a forked
    child starts its own)."""
    key = (os.getpid(), workers)
    if key not in _THREAD_POOLS:
        _THREAD_POOLS[key] = ThreadPoolExecutor(workers, thread_name_prefix="se2-lattice")
    return _THREAD_POOLS[key]


class SE2LatticeExpert(_ExpertTransform):
    """Occupancy mapping + hybrid A* over the env's primitives, replanned only when needed.

    Args:
        xy_resolution: side in metres of the closed set's position bins, ``> 0``.
        heading_resolution: width in radians of its heading bins, ``> 0`` (π/8: the default
            primitives' smallest turn, so each of the 16 headings they reach has its bin).
            Bins far finer than the primitives' moves (``1e-6``) make the search exact A*.
        plan_tolerance: how far (metres, and radians of heading) the pose may be from the
            plan's next pose and still count as on the plan, ``> 0`` (the observed pose is
            float32; a different primitive lands ``>= 0.1`` m or 22.5° away by default).
        plan_capacity: the most steps of a plan stored per env (``None``: the number of
            cells of the largest map; a longer plan is searched again when it runs out).
        threads: threads that label at once, ``>= 1``. With more than one, the batch's
            mapping is cut into chunks and its searches are shared out, which that many
            threads take in turn (the compiled loops release the GIL), each with its own
            search buffers: the labels are the same as with one thread, env for env. Leave it at 1 where every core already runs a process
            (DAgger's workers); use the cores of an otherwise idle machine with more.

    Reads ``"lidar"`` ``[B, K]``, ``"pose"`` ``[B, 3]`` and ``"goal"`` ``[B, 2]``; writes
    ``"expert_primitive"`` ``[B]`` int64 (the plan's next primitive), ``"expert_action"``
    ``[B, 2]`` float32 (its ``(v, ω)``) and ``"expert_reachable"`` ``[B, 1]`` bool, with the
    specs of :class:`~memnav_rl.experts.se2_expert.SE2Expert`. The parent must be a
    :class:`~memnav_rl.envs.se2.SE2NavEnv`: from it the expert takes the canvas shape, each
    map's extent, the lidar geometry, the primitives, ``dt``, the robot's radius, the goal
    radius and the collision points per step, never the grid. Each env's map and plan are
    cleared when it resets; only envs that step (``"_step"``) are updated.
    :attr:`num_searches` and :attr:`num_replans` count the searches run per env. A search
    is a function of the known map, the pose, the goal and the map's extent; one whose
    inputs an earlier search had (the same episode start, facing the goal; the expert's own
    steps again) takes that search's result instead, the same plan
    (:attr:`num_reused_plans`; the memo keeps up to 4096 results, then starts afresh).

    >>> from torchrl.envs import TransformedEnv
    >>> from memnav_rl.envs import MapSpec, SE2NavEnv
    >>> from memnav_rl.experts import SE2ExpertPolicy
    >>> env = TransformedEnv(SE2NavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1], seed=0,
    ...                                action="primitives"), SE2LatticeExpert())
    >>> td = env.rollout(200, SE2ExpertPolicy("primitives"))
    >>> td["next", "reward"][0, -1].item(), bool((td["action"] == td["expert_primitive"]).all())
    (1.0, True)
    """

    _IN_KEYS = _IN_KEYS
    _OUT_KEYS = _OUT_KEYS
    _ENV_ATTRS = ("canvas_shape", "maps", "map_index", "v_max", "w_max", "dt", "primitives",
                  "robot_radius", "goal_radius", "collision_substeps", "num_beams", "max_range")
    _ENV_NAME = "an SE2NavEnv"

    def __init__(
        self,
        xy_resolution: float = 0.25,
        heading_resolution: float = math.pi / 8,
        plan_tolerance: float = 1e-3,
        plan_capacity: int | None = None,
        threads: int = 1,
    ) -> None:
        super().__init__()
        self.threads = _positive_int("threads", threads)
        self.xy_resolution = _positive("xy_resolution", xy_resolution)
        self.heading_resolution = _positive("heading_resolution", heading_resolution)
        self.plan_tolerance = _positive("plan_tolerance", plan_tolerance)
        self.plan_capacity = (
            None if plan_capacity is None else _positive_int("plan_capacity", plan_capacity)
        )
        self._state: dict | None = None

    # the same three keys and specs as the pure-pursuit expert's
    transform_observation_spec = SE2Expert.transform_observation_spec

    # ------------------------------------------------------------------ state
    def _ensure_state(self, n: int):
        base = self._base_env()
        if self._state is None or self._state["occ"].shape[0] != n:
            h, w = base.canvas_shape
            k = base.num_beams
            shapes = np.array([m.shape for m in base.maps], dtype=np.int64)
            lat = _Lattice(base.primitives, float(base.dt), float(base.robot_radius),
                           float(base.goal_radius), int(base.collision_substeps),
                           self.xy_resolution, self.heading_resolution)
            mh, mw = int(shapes[:, 0].max()), int(shapes[:, 1].max())
            cap = self.plan_capacity or int((shapes[:, 0] * shapes[:, 1]).max())
            self._state = {
                "occ": np.zeros((n, h, w), np.uint8),
                "lattice": lat,
                # per thread: the search's buffers and the scan's work arrays
                "pools": [_Pool(lat, mh, mw) for _ in range(self.threads)],
                "scans": [_scan_buffers(k) for _ in range(self.threads)],
                "goal": np.zeros((n, 2), np.int64),
                "extent": np.tile(np.array([0, 0, h, w], np.int64), (n, 1)),
                "shapes": shapes,
                "max_range": float(base.max_range),
                "plan_prim": np.zeros((n, cap), np.int64),
                "plan_pose": np.zeros((n, cap + 1, 3), np.float64),
                "plan_len": np.zeros(n, np.int64),
                "plan_full": np.zeros(n, np.bool_),
                "plan_idx": np.zeros(n, np.int64),
                "has_plan": np.zeros(n, np.bool_),
                "failed": np.zeros(n, np.bool_),
                "failed_pose": np.zeros((n, 3), np.float64),
                "pending": np.zeros(n, np.bool_),
                "searches": np.zeros(n, np.int64),
                "replans": np.zeros(n, np.int64),
                "action": np.zeros((n, 2), np.float64),
                "primitive": np.zeros(n, np.int64),
                "reachable": np.zeros(n, np.bool_),
                "seen": np.zeros(n, np.bool_),
                "reused": np.zeros(n, np.int64),
                "memo": {},  # known map, pose, goal, extent -> that search's plan
            }
        return base

    def _require_state(self) -> dict:
        if self._state is None:
            raise RuntimeError("SE2LatticeExpert has no state yet: reset its env first")
        return self._state

    @property
    def occupancy(self) -> torch.Tensor:
        """``[B, H, W]`` uint8 copy of the expert's maps: 0 unknown, 1 free, 2 occupied."""
        return torch.from_numpy(self._require_state()["occ"].copy())

    @property
    def num_searches(self) -> torch.Tensor:
        """``[B]`` int64: searches run per env since construction (each episode's first
        plan included)."""
        return torch.from_numpy(self._require_state()["searches"].copy())

    @property
    def num_replans(self) -> torch.Tensor:
        """``[B]`` int64: searches run per env at a step, not a reset (the plan was left,
        blocked, or ran out)."""
        return torch.from_numpy(self._require_state()["replans"].copy())

    @property
    def num_reused_plans(self) -> torch.Tensor:
        """``[B]`` int64: searches per env answered by an earlier search's result, from the
        same known map, pose, goal and extent (none run: the same plan, or no path)."""
        return torch.from_numpy(self._require_state()["reused"].copy())

    def plan(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The rest of env ``index``'s plan: ``(prims [L] int64, poses [L + 1, 3] float64)``,
        ``poses[0]`` the pose the plan expects now, ``prims[0]`` the current label (``L =
        0`` at the goal or without a plan)."""
        st = self._require_state()
        n = st["occ"].shape[0]
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not (
            0 <= index < n
        ):
            raise ValueError(f"index must be an env index in 0..{n - 1}, got {index!r}")
        if not st["has_plan"][index]:
            return torch.zeros(0, dtype=torch.int64), torch.zeros(0, 3, dtype=torch.float64)
        i, end = int(st["plan_idx"][index]), int(st["plan_len"][index])
        return (torch.from_numpy(st["plan_prim"][index, i:end].copy()),
                torch.from_numpy(st["plan_pose"][index, i:end + 1].copy()))

    # ------------------------------------------------------------------ labelling
    def _inputs(self, data: TensorDictBase, n: int) -> tuple[np.ndarray, np.ndarray]:
        self._check_inputs(data)
        k = self._state["scans"][0]["rows"].shape[0]
        lidar, pose, goal = (data.get(key) for key in _IN_KEYS)
        for key, value, shape in (("lidar", lidar, (n, k)), ("pose", pose, (n, 3)),
                                  ("goal", goal, (n, 2))):
            if tuple(value.shape) != shape:
                raise ValueError(f"'{key}' must have shape {list(shape)}, got {list(value.shape)}")
        pose = pose.detach().cpu().numpy().astype(np.float64)
        if not np.isfinite(pose).all():
            raise ValueError(f"'pose' must be finite, got {pose[~np.isfinite(pose).all(1)].tolist()}")
        return lidar.detach().cpu().numpy().astype(np.float64), pose

    def _label(self, data: TensorDictBase, reset: np.ndarray, active: np.ndarray) -> TensorDictBase:
        st = self._state
        n = st["occ"].shape[0]
        lidar, pose = self._inputs(data, n)
        pending = active & ~reset
        if pending.any() and not st["seen"][pending].all():
            raise ValueError("SE2LatticeExpert: an env's first observation must be a reset")
        if reset.any():
            goal = data.get("goal").detach().cpu().numpy()
            ext = st["extent"]
            bad = reset & ~((goal >= 0) & (goal < ext[:, 2:])).all(1)
            if bad.any():
                raise ValueError(f"'goal' must be a cell of each env's map, got {goal[bad].tolist()}")
            st["goal"][reset] = goal[reset]
            st["seen"] |= reset
        ext = st["extent"]
        outside = active & ~((pose[:, 0] >= 0) & (pose[:, 0] <= ext[:, 3]) & (pose[:, 1] >= 0)
                             & (pose[:, 1] <= ext[:, 2]))
        if outside.any():
            raise ValueError(
                f"'pose' (x, y) must lie inside each env's map, got {pose[outside, :2].tolist()}"
            )
        threads = len(st["pools"])
        # 1. map every env and move its plan on; mark the envs that need a search
        size = n if threads == 1 else max(8, -(-n // (4 * threads)))
        self._run(threads, [(lo, min(lo + size, n)) for lo in range(0, n, size)],
                  lambda k, lo, hi: self._map_range(lo, hi, k, lidar, pose, reset, active))
        # 2. a search whose inputs (known map, pose, goal, extent) an earlier search had
        # gets that search's result; the others search, one env per task
        envs, keys = self._reuse_plans(pose)
        if len(envs):
            tasks = [(envs,)] if threads == 1 else [(envs[i:i + 1],) for i in range(len(envs))]
            self._run(threads, tasks, lambda k, part: self._search_envs(part, k, pose, reset))
            self._remember_plans(envs, keys)
        # 3. the label: the plan's next primitive
        st["primitive"][active], st["action"][active], st["reachable"][active] = _plan_labels(
            st, active, st["lattice"].vw)
        return _write_labels(data, st["action"], st["primitive"], st["reachable"])

    @staticmethod
    def _run(threads: int, tasks: list, fn) -> None:
        """``fn(k, *task)`` for every task, thread ``k`` (0: this one) taking them in turn
        (a list iterator's ``next()`` is atomic), so that one long search does not hold
        the other threads back."""
        if threads == 1 or len(tasks) == 1:
            for task in tasks:
                fn(0, *task)
            return
        queue = iter(tasks)

        def work(k: int) -> None:
            for task in queue:
                fn(k, *task)

        futures = [_thread_pool(threads - 1).submit(work, k) for k in range(1, threads)]
        try:
            work(0)
        finally:
            for future in futures:
                future.result()

    def _search_key(self, b: int, pose: np.ndarray) -> bytes:
        """What a search of env ``b`` depends on: its known map, pose, goal and extent."""
        st = self._state
        return b"".join((st["occ"][b].tobytes(), pose[b].tobytes(), st["goal"][b].tobytes(),
                         st["extent"][b].tobytes()))

    def _reuse_plans(self, pose: np.ndarray) -> tuple[np.ndarray, list[bytes]]:
        """Give each pending env the result of an earlier search from the same known map,
        pose, goal and extent (the search would find it again); return the envs left to
        search ``[S]`` int64 and their memo keys."""
        st = self._state
        memo, left, keys = st["memo"], [], []
        for b in np.flatnonzero(st["pending"]).tolist():
            key = self._search_key(b, pose)
            plan = memo.get(key)
            if plan is None:
                left.append(b)
                keys.append(key)
                continue
            st["reused"][b] += 1
            if plan is _NO_PLAN:
                st["has_plan"][b], st["failed"][b] = False, True
                st["failed_pose"][b] = pose[b]
                continue
            prims, poses, full = plan
            end = len(prims)
            st["plan_prim"][b, :end] = prims
            st["plan_pose"][b, :end + 1] = poses
            st["plan_len"][b], st["plan_full"][b], st["plan_idx"][b] = end, full, 0
            st["has_plan"][b], st["failed"][b] = True, False
        return np.array(left, np.int64), keys

    def _remember_plans(self, envs: np.ndarray, keys: list[bytes]) -> None:
        """Keep the searches' results of ``envs`` under their ``keys`` (the memo starts
        afresh when full)."""
        st = self._state
        memo = st["memo"]
        if len(memo) + len(envs) > _MEMO_SIZE:
            memo.clear()
        for b, key in zip(envs.tolist(), keys):
            if len(memo) >= _MEMO_SIZE:
                break
            if st["has_plan"][b]:
                end = int(st["plan_len"][b])
                plan = (st["plan_prim"][b, :end].copy(), st["plan_pose"][b, :end + 1].copy(),
                        bool(st["plan_full"][b]))
            else:
                plan = _NO_PLAN
            memo[key] = plan

    def _map_range(self, lo: int, hi: int, k: int, lidar: np.ndarray, pose: np.ndarray,
                   reset: np.ndarray, active: np.ndarray) -> None:
        """Map envs ``lo..hi-1`` with thread ``k``'s scan scratch (:func:`_map_batch`)."""
        st = self._state
        lat, scan = st["lattice"], st["scans"][k]
        _map_batch(
            lo, hi, st["occ"], lidar, pose, st["goal"], st["extent"], reset, active,
            scan["offsets"],
            st["max_range"], scan["rows"], scan["cols"], scan["ts"], scan["touch"],
            scan["counts"], scan["fresh"], lat.geometry(), lat.params, self.plan_tolerance,
            st["plan_prim"], st["plan_pose"], st["plan_len"], st["plan_full"], st["plan_idx"],
            st["has_plan"], st["failed"], st["failed_pose"], st["pending"],
        )

    def _search_envs(self, envs: np.ndarray, k: int, pose: np.ndarray, reset: np.ndarray) -> None:
        """Search for ``envs`` with thread ``k``'s pool, growing it as needed."""
        st = self._state
        lat, pool = st["lattice"], st["pools"][k]
        start = 0
        while True:
            start = _search_batch(
                envs, start, st["occ"], pose, st["goal"], st["extent"], reset, lat.geometry(),
                lat.params, lat.sub, pool.buffers(), pool.stamp, st["plan_prim"],
                st["plan_pose"], st["plan_len"], st["plan_full"], st["plan_idx"],
                st["has_plan"], st["failed"], st["failed_pose"], st["searches"], st["replans"],
            )
            if start == len(envs):
                return
            pool.grow()  # the node pool ran out: grow it, go on from that env

    def _label_reset(self, data: TensorDictBase, n: int, mask: torch.Tensor | None) -> TensorDictBase:
        base = self._ensure_state(n)
        reset = np.ones(n, np.bool_) if mask is None else mask.reshape(n).cpu().numpy()
        st = self._state
        shapes = st["shapes"][base.map_index.cpu().numpy()]
        st["extent"][reset, 2:] = shapes[reset]
        return self._label(data, reset, reset.copy())

    def _label_step(self, data: TensorDictBase, stepping: torch.Tensor | None) -> TensorDictBase:
        n = self._require_state()["occ"].shape[0]
        active = np.ones(n, np.bool_) if stepping is None else stepping.reshape(n).cpu().numpy()
        return self._label(data, np.zeros(n, np.bool_), active)
