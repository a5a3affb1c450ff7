"""The fast pieces of memnav_rl.experts.se2_lattice against the plain ones they replace: the
search's table-driven collision check against the direct disc test, and whole searches on the
maps, poses and goals of a seeded rollout against a reference hybrid A* kept here (the
search as first written: direct collision checks, a hash table of bins), plan for plan."""

import math

import numpy as np
import pytest
import torch
from numba import njit
from torchrl.envs import TransformedEnv

from memnav_rl.envs import MapSpec
from memnav_rl.envs.se2 import SE2NavEnv
from memnav_rl.experts.occupancy import OCCUPIED, UNKNOWN
from memnav_rl.experts.se2_lattice import (
    SE2LatticeExpert,
    _arc_hits,
    _bin_of,
    _goal_field,
    _heuristic,
    _key,
    _Lattice,
    _neighbourhoods,
    _Pool,
    _pop,
    _primitive_hits,
    _push,
    _wrap,
    lattice_plan,
)

_PRIMS = SE2NavEnv([MapSpec("cul_de_sac", 2, 0)], action="primitives").primitives
_COARSE = {"xy_resolution": 0.25, "heading_resolution": math.pi / 8}
_EXACT = {"xy_resolution": 1e-6, "heading_resolution": 1e-6}


def _lattice(**bins):
    bins = bins or _COARSE
    return _Lattice(_PRIMS, 0.5, 0.25, 0.5, 10, bins["xy_resolution"], bins["heading_resolution"])


# ------------------------------------------------------------------ the collision check
def test_the_table_driven_collision_check_is_the_direct_disc_test():
    """On random maps (inside an extent offset on a larger canvas), from random poses, every
    primitive: the same hit and the same end point, bit for bit, with the box test both
    deciding alone (clear) and handing over to the disc tests."""
    rng = np.random.default_rng(0)
    lat = _lattice()
    geo, r2, pad = lat.geometry(), lat.params[0], lat.params[5] + 1e-9
    cleared = hits = total = 0
    for trial in range(12):
        h, w = int(rng.integers(3, 9)), int(rng.integers(3, 9))
        occ = np.full((h + 3, w + 2), UNKNOWN, np.uint8)
        occ[rng.random(occ.shape) < 0.15 + 0.03 * trial] = OCCUPIED
        extent = np.array([2, 1, h, w], np.int64)
        nb, sat = np.zeros((h, w), np.int16), np.zeros((h + 1, w + 1), np.int32)
        _neighbourhoods(occ, extent, nb, sat)
        for _ in range(300):
            x, y = 1 + rng.random() * w, 2 + rng.random() * h
            if rng.random() < 0.2:  # on a cell border, where the tests' edges are
                x = float(round(x * 4) / 4)
            theta = float(rng.uniform(-math.pi, math.pi))
            ct, st = math.cos(theta), math.sin(theta)
            for p in range(geo[2].shape[0]):
                want = _arc_hits(occ, extent, x, y, theta, p, geo, r2)
                got = _primitive_hits(nb, sat, extent, x, y, theta, ct, st, p, geo, r2, pad)
                assert got == want, (trial, x, y, theta, p)
                hits += want[0]
                total += 1
        # the box test alone: the count of obstacles in the summed-area table's rectangles
        blocked = (occ[2:2 + h, 1:1 + w] == OCCUPIED).astype(np.int64)
        assert (sat[1:, 1:] == blocked.cumsum(0).cumsum(1)).all()
        cleared += int((nb == 0).sum())
    assert 0.1 * total < hits < 0.9 * total and cleared > 0


# ------------------------------------------------------------------ the reference search
@njit
def _ref_slot(ix, iy, k, keys, used):
    mask = used.shape[0] - 1
    i = ((ix * 73856093) ^ (iy * 19349663) ^ (k * 83492791)) & mask
    while used[i]:
        if keys[i, 0] == ix and keys[i, 1] == iy and keys[i, 2] == k:
            return i, False
        i = (i + 1) & mask
    used[i] = True
    keys[i, 0], keys[i, 1], keys[i, 2] = ix, iy, k
    return i, True


@njit
def _ref_search(occ, extent, rx, ry, rt, gx, gy, geo, params, m, cap):
    """The hybrid A* of the module's docstring, written directly: every successor's arc
    checked point by point on the map, bins in a fresh hash table. Returns the node pool
    and the goal node (-1: none)."""
    nx_, ny_, nt_ = np.zeros(cap), np.zeros(cap), np.zeros(cap)
    ng_, npar, nprim = np.zeros(cap, np.int64), np.zeros(cap, np.int64), np.zeros(cap, np.int64)
    ngoal, nslot = np.zeros(cap, np.bool_), np.zeros(cap, np.int64)
    heap = np.zeros(cap, np.int64)
    keys = np.zeros((2 * cap, 3), np.int64)
    used, closed = np.zeros(2 * cap, np.bool_), np.zeros(2 * cap, np.bool_)
    best_g = np.zeros(2 * cap, np.int64)
    field = np.zeros((max(1, extent[2] * m), max(1, extent[3] * m)), np.int32)
    queue = np.zeros(field.size, np.int64)
    r2, goal_radius = params[0], params[1]
    if m > 0:
        _goal_field(occ, extent, gx, gy, goal_radius, m, field, queue)
    nx_[0], ny_[0], nt_[0], npar[0] = rx, ry, rt, -1
    ngoal[0] = (rx - gx) ** 2 + (ry - gy) ** 2 <= goal_radius * goal_radius
    h0 = 0 if ngoal[0] else _heuristic(rx, ry, gx, gy, params, extent, m, field)
    if h0 < 0:
        return nx_, ny_, nt_, ng_, npar, nprim, -1
    nslot[0], _ = _ref_slot(0, 0, 0, keys, used)
    n_nodes, size = 1, _push(heap, 0, _key(h0, h0, 0))
    while size > 0:
        key, size = _pop(heap, size)
        node = key & ((1 << 31) - 1)
        if ngoal[node]:
            return nx_, ny_, nt_, ng_, npar, nprim, node
        b = nslot[node]
        if closed[b] or ng_[node] > best_g[b]:
            continue
        closed[b] = True
        x, y, theta, g = nx_[node], ny_[node], nt_[node], ng_[node] + 1
        for p in range(geo[4].shape[0]):
            hit, ex, ey = _arc_hits(occ, extent, x, y, theta, p, geo, r2)
            if hit:
                continue
            et = _wrap(theta + geo[4][p])
            goal = (ex - gx) * (ex - gx) + (ey - gy) * (ey - gy) <= goal_radius * goal_radius
            b2, h = -1, 0
            if not goal:
                h = _heuristic(ex, ey, gx, gy, params, extent, m, field)
                if h < 0:
                    continue
                ix, iy, ik = _bin_of(ex, ey, et, rx, ry, rt, params)
                b2, new = _ref_slot(ix, iy, ik, keys, used)
                if not new and (closed[b2] or best_g[b2] <= g):
                    continue
                best_g[b2] = g
            if n_nodes >= cap:
                raise RuntimeError("reference search: node pool full")
            nx_[n_nodes], ny_[n_nodes], nt_[n_nodes] = ex, ey, et
            ng_[n_nodes], npar[n_nodes], nprim[n_nodes] = g, node, p
            ngoal[n_nodes], nslot[n_nodes] = goal, b2
            size = _push(heap, size, _key(g + h, h, n_nodes))
            n_nodes += 1
    return nx_, ny_, nt_, ng_, npar, nprim, -1


def _reference_plan(occupied, pose, goal, **bins):
    """``lattice_plan``'s answer by the reference search."""
    lat = _lattice(**bins)
    h, w = occupied.shape
    occ = np.where(occupied.numpy(), OCCUPIED, UNKNOWN).astype(np.uint8)
    nx_, ny_, nt_, _g, npar, nprim, node = _ref_search(
        occ, np.array([0, 0, h, w], np.int64), float(pose[0]), float(pose[1]), float(pose[2]),
        goal[1] + 0.5, goal[0] + 0.5, lat.geometry(), lat.params, lat.sub, 1 << 20,
    )
    if node < 0:
        return None
    prims, poses = [], []
    while node >= 0:
        poses.append((nx_[node], ny_[node], nt_[node]))
        prims.append(nprim[node])
        node = npar[node]
    return torch.tensor(prims[-2::-1], dtype=torch.int64), torch.tensor(poses[::-1])


def _rollout_states(maps, steps, every):
    """(known obstacles [H, W] bool on the env's map, pose [3], goal cell) of every env at
    every ``every``-th step of a seeded rollout driven by the expert."""
    base = SE2NavEnv(maps, batch_size=[len(maps)], sampling="cycle", seed=0,
                     action="primitives")
    env = TransformedEnv(base, SE2LatticeExpert())
    td, states = env.reset(), []
    for t in range(steps):
        if t % every == 0:
            occ = env.transform.occupancy == OCCUPIED
            for b in range(len(maps)):
                h, w = base.maps[int(base.map_index[b])].shape
                states.append((occ[b, :h, :w].clone(), td["pose"][b].to(torch.float64),
                               tuple(td["goal"][b].tolist())))
        td["action"] = td["expert_primitive"]
        _, td = env.step_and_maybe_reset(td)
    return states


_MAPS = [MapSpec("cul_de_sac", 4, 0), MapSpec("parallel_walls", 6, 90),
         MapSpec("cul_de_sac", 8, 180), MapSpec("parallel_walls", 3, 270)]
_SMALL = [MapSpec("cul_de_sac", 2, 0), MapSpec("parallel_walls", 2, 0)]  # exact A* stays cheap


@pytest.mark.parametrize("bins", ["coarse", "exact"])
def test_searches_on_a_seeded_rollout_give_the_reference_plans(bins):
    """From the known maps and poses a rollout passes through (partly mapped, mid-turn, near
    walls), the module's search returns exactly the reference's plan: the same primitives
    (so the same tie-breaking) and the same poses, bit for bit, or no plan for both. The
    coarse bins use the dense closed set, the exact ones the hash table."""
    if bins == "coarse":
        kwargs, states = _COARSE, _rollout_states(_MAPS, 90, 3)
    else:
        kwargs, states = _EXACT, _rollout_states(_SMALL, 40, 4)
    assert (_Pool(_lattice(**kwargs), 17, 17).dense > 0) == (bins == "coarse")
    lengths = []
    for occupied, pose, goal in states:
        got = lattice_plan(occupied, pose, goal, _PRIMS, **kwargs)
        want = _reference_plan(occupied, pose, goal, **kwargs)
        assert (got is None) == (want is None)
        if got is not None:
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
            lengths.append(len(got[0]))
    assert len(lengths) >= len(states) // 2 and max(lengths) >= 8  # real searches, not trivia
