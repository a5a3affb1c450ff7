"""Occupancy-grid mapping: marks checked against an independent ray march on the true grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from memnav_rl.envs.lidar import MAX_RANGE, BeamTable, beam_table, lidar_scan
from memnav_rl.experts.occupancy import FREE, OCCUPIED, UNKNOWN, table_arrays, update_occupancy

DIAGONALS = {18, 54, 90, 126}  # 45°, 135°, ...: rays through exact lattice corners


def _random_world(rng, n_env, h, w, density):
    grid = rng.random((n_env, h, w)) < density
    grid[:, 0, :] = grid[:, -1, :] = grid[:, :, 0] = grid[:, :, -1] = True
    pos = np.zeros((n_env, 2), dtype=np.int64)
    for b in range(n_env):
        free = np.argwhere(~grid[b])
        pos[b] = free[rng.integers(len(free))]
    return grid, pos


def _cell_at(r, c, angle, t):
    """Cell containing the point at distance t along the beam (independent of the table)."""
    x = c + 0.5 + t * math.cos(angle)
    y = r + 0.5 + t * math.sin(angle)
    return math.floor(y), math.floor(x)


def test_marks_agree_with_a_ray_march():
    rng = np.random.default_rng(0)
    grid, pos = _random_world(rng, 24, 12, 14, 0.25)
    occ = np.zeros(grid.shape, dtype=np.uint8)
    scans = lidar_scan(torch.as_tensor(grid), torch.as_tensor(pos)).numpy()
    update_occupancy(occ, scans, pos)
    for b in range(len(grid)):
        # soundness: free marks are free, occupied marks are walls (the sensor is exact)
        assert not grid[b][occ[b] == FREE].any()
        assert grid[b][occ[b] == OCCUPIED].all()
        r, c = pos[b]
        assert occ[b, r, c] == FREE
        for k in range(144):
            angle = k * 2 * math.pi / 144
            d = float(scans[b, k])
            # points strictly before the reading lie in free-marked cells (away from corners)
            for t in np.arange(0.02, d - 0.02, 0.05):
                rr, cc = _cell_at(r, c, angle, t)
                if k not in DIAGONALS:
                    assert occ[b, rr, cc] == FREE, (b, k, t)
            # just past the reading is the hit cell, marked occupied (unambiguous off-diagonal)
            if d < MAX_RANGE and k not in DIAGONALS:
                rr, cc = _cell_at(r, c, angle, d + 1e-3)
                assert grid[b, rr, cc]
                assert occ[b, rr, cc] == OCCUPIED, (b, k)


def test_scan_order_does_not_matter_and_map_only_gains():
    rng = np.random.default_rng(1)
    grid, _ = _random_world(rng, 1, 10, 10, 0.2)
    free = np.argwhere(~grid[0])[:12]
    scans = lidar_scan(
        torch.as_tensor(grid).expand(len(free), -1, -1), torch.as_tensor(free)
    ).numpy()
    maps = []
    for order in (range(len(free)), reversed(range(len(free)))):
        occ = np.zeros((1, 10, 10), dtype=np.uint8)
        n_occ = 0
        for i in order:
            before = occ.copy()
            update_occupancy(occ, scans[i : i + 1], free[i : i + 1])
            # monotone: nothing known is forgotten or flipped
            assert (occ[before != UNKNOWN] == before[before != UNKNOWN]).all()
            assert (occ == OCCUPIED).sum() >= n_occ
            n_occ = (occ == OCCUPIED).sum()
        maps.append(occ)
    np.testing.assert_array_equal(maps[0], maps[1])


def test_corner_tie_resolved_by_the_edge_neighbours():
    # only the diagonal cell is a wall: beam 18 (45°) touches (2,3), (3,2), (3,3) at the same
    # distance; beams 0 and 36 show (2,3) and (3,2) free, so (3,3) is the hit.
    grid = torch.zeros(1, 6, 6, dtype=torch.bool)
    grid[0, 3, 3] = True
    pos = torch.tensor([[2, 2]])
    scan = lidar_scan(grid, pos)
    assert math.isclose(scan[0, 18].item(), math.sqrt(0.5), rel_tol=1e-6)
    occ = np.zeros((1, 6, 6), dtype=np.uint8)
    update_occupancy(occ, scan, pos)
    assert occ[0, 3, 3] == OCCUPIED
    assert occ[0, 2, 3] == FREE and occ[0, 3, 2] == FREE


@pytest.mark.parametrize("wall", [(2, 3), (3, 3)])
def test_an_ambiguous_corner_hit_marks_nothing(wall):
    # One beam only, at 45° (beam 1 of 8) from (2, 2): it enters (2, 3), (3, 2) and (3, 3)
    # at the same distance √0.5, and one of them is the wall. No other beam tells which:
    # all three stay unknown, only the robot's own cell is known (free).
    full = beam_table(num_beams=8)
    table = BeamTable(full.offsets[1:2], full.entry[1:2], full.valid[1:2], full.max_range)
    assert table.offsets[0, :3].tolist() == [[0, 1], [1, 0], [1, 1]]
    grid = torch.zeros(1, 6, 6, dtype=torch.bool)
    grid[0, wall[0], wall[1]] = True
    pos = torch.tensor([[2, 2]])
    scan = lidar_scan(grid, pos, table)
    assert math.isclose(scan[0, 0].item(), math.sqrt(0.5), rel_tol=1e-6)
    occ = np.zeros((1, 6, 6), dtype=np.uint8)
    assert update_occupancy(occ, scan, pos, table=table).tolist() == [0]
    want = np.zeros((6, 6), dtype=np.uint8)
    want[2, 2] = FREE
    np.testing.assert_array_equal(occ[0], want)


def test_extent_bounds_the_map():
    # a map in the top-left 5 x 6 box of a larger canvas whose padding is not wall:
    # nothing outside the box is ever written, the box edge acts as an obstacle
    grid = torch.zeros(1, 9, 9, dtype=torch.bool)
    pos = torch.tensor([[2, 2]])
    occ = np.zeros((1, 9, 9), dtype=np.uint8)
    extent = np.array([[0, 0, 5, 6]])
    new = update_occupancy(occ, lidar_scan(grid, pos), pos, extent)
    assert new.tolist() == [0]  # readings are max range: nothing was hit
    assert (occ[0, 5:, :] == UNKNOWN).all() and (occ[0, :, 6:] == UNKNOWN).all()
    assert (occ[0, :5, :6] != OCCUPIED).all()
    assert occ[0, 2, 5] == FREE


def test_mask_and_errors():
    grid = torch.ones(2, 3, 3, dtype=torch.bool)
    grid[:, 1, 1] = False
    pos = torch.tensor([[1, 1], [1, 1]])
    occ = np.zeros((2, 3, 3), dtype=np.uint8)
    assert update_occupancy(occ, lidar_scan(grid, pos), pos, mask=[True, False]).tolist() == [4, 0]
    assert (occ[1] == UNKNOWN).all()
    assert (occ[0] == np.array([[0, 2, 0], [2, 1, 2], [0, 2, 0]])).all()
    with pytest.raises(TypeError, match="occ must be"):
        update_occupancy(occ.astype(np.int32), lidar_scan(grid, pos), pos)
    with pytest.raises(ValueError, match="lidar must have shape"):
        update_occupancy(occ, np.zeros((2, 10)), pos)
    with pytest.raises(ValueError, match="position must lie inside"):
        update_occupancy(occ, lidar_scan(grid, pos), pos, extent=[[0, 0, 1, 1]] * 2)
    assert table_arrays()[0].shape[:1] == (144,)
