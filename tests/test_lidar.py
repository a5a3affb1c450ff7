"""Lidar: hand-worked scenes, the corner rule and a brute-force ray march on random maps."""

import math

import numpy as np
import pytest
import torch

from memnav_rl.envs.lidar import (
    MAX_RANGE,
    NUM_BEAMS,
    beam_angles,
    beam_table,
    lidar_scan,
)

SQRT2 = math.sqrt(2.0)


def _beam(deg):
    return round(deg / 2.5)


def _scan(grid, pos):
    g = torch.as_tensor(np.asarray(grid, dtype=bool))[None]
    return lidar_scan(g, torch.tensor([pos]))[0]


def test_constants_and_angles():
    assert NUM_BEAMS == 144 and MAX_RANGE == 5.0
    a = beam_angles().double()
    assert torch.allclose(a, torch.arange(144, dtype=torch.float64) * math.radians(2.5), atol=1e-6)


def test_robot_beside_a_wall_hand_worked():
    # robot at row 5, col 5 (x = y = 5.5); a wall occupying column 7 (x in [7, 8]);
    # a wall occupying row 9 (y in [9, 10]); everything else free on a 12 x 12 grid.
    grid = np.zeros((12, 12), dtype=bool)
    grid[:, 7] = True
    grid[9, :] = True
    z = _scan(grid, (5, 5))
    assert z[_beam(0)].item() == pytest.approx(1.5, abs=1e-6)  # x: 5.5 -> 7
    # 45°: reaches the wall's face x = 7 at y = 7, exactly at a lattice corner
    assert z[_beam(45)].item() == pytest.approx(1.5 * SQRT2, abs=1e-6)
    assert z[_beam(90)].item() == pytest.approx(3.5, abs=1e-6)  # y: 5.5 -> 9
    # 30°: reaches x = 7 after 1.5 / cos 30°, at y = 5.5 + 0.866 < 9
    assert z[_beam(30)].item() == pytest.approx(1.5 / math.cos(math.radians(30)), abs=1e-6)
    # 180° and 270°: the canvas edge (occupied) is 5.5 m away, beyond the range
    assert z[_beam(180)].item() == MAX_RANGE
    assert z[_beam(270)].item() == MAX_RANGE
    # 135°: (-x, +y) meets row 9 at y = 9 after 3.5·√2 ≈ 4.95 m (x = 2, inside the grid)
    assert z[_beam(135)].item() == pytest.approx(3.5 * SQRT2, abs=1e-6)


def test_out_of_canvas_counts_as_occupied():
    z = _scan(np.zeros((1, 1), dtype=bool), (0, 0))
    assert torch.allclose(z[[0, 36, 72, 108]], torch.full((4,), 0.5))
    assert torch.allclose(z[[18, 54, 90, 126]], torch.full((4,), 0.5 * SQRT2))
    # every beam leaves the unit cell somewhere on its boundary: 0.5 <= d <= 0.5·√2
    assert (z >= 0.5 - 1e-6).all() and (z <= 0.5 * SQRT2 + 1e-6).all()


def test_corner_rule_diagonal_gap_blocks_the_beam():
    # two wall cells touching only at the lattice corner (x, y) = (7, 7): the 45° beam from
    # (5.5, 5.5) passes exactly through that corner and counts both cells as entered.
    grid = np.zeros((12, 12), dtype=bool)
    grid[6, 7] = grid[7, 6] = True
    z = _scan(grid, (5, 5))
    assert z[_beam(45)].item() == pytest.approx(1.5 * SQRT2, abs=1e-6)
    # one of the two alone also blocks it (the beam touches it at the corner)
    grid[7, 6] = False
    assert _scan(grid, (5, 5))[_beam(45)].item() == pytest.approx(1.5 * SQRT2, abs=1e-6)
    # a beam 2.5° off the diagonal is no longer at a corner: it enters only one of them
    grid[6, 7] = False
    grid[7, 6] = True
    z = _scan(grid, (5, 5))
    # 47.5° goes below the corner (more +y): it crosses y = 7 before x = 7, into (7, 6)
    d = 1.5 / math.sin(math.radians(47.5))
    assert z[_beam(47.5)].item() == pytest.approx(d, abs=1e-6)
    assert z[_beam(42.5)].item() > d  # 42.5° passes beside (7, 6)


def test_beam_table_structure():
    t = beam_table()
    assert t.offsets.shape[:2] == t.entry.shape == t.valid.shape
    assert t.offsets.shape[0] == NUM_BEAMS
    valid = t.valid
    # valid entries form a prefix, entries are non-decreasing and below the range
    assert (valid[:, 1:] <= valid[:, :-1]).all()
    assert (t.entry[valid] < MAX_RANGE).all() and (t.entry[valid] >= 0.5).all()
    e = torch.where(valid, t.entry, torch.inf)
    assert (e[:, 1:] >= e[:, :-1]).all()
    # consecutive cells are 4-neighbours, except around a corner (then within one step)
    steps = (t.offsets[:, 1:] - t.offsets[:, :-1]).abs().sum(-1)
    pair = valid[:, 1:]
    assert (steps[pair] <= 2).all()
    # a quarter turn of the beam is a quarter turn of its cells, (x, y) -> (-y, x), exactly
    k2 = (torch.arange(NUM_BEAMS) + 36) % NUM_BEAMS
    rotated = torch.stack([t.offsets[..., 1], -t.offsets[..., 0]], -1)
    assert torch.equal(t.entry[k2], t.entry) and torch.equal(t.valid[k2], t.valid)
    assert torch.equal(torch.where(t.valid[..., None], rotated, 0),
                       torch.where(t.valid[..., None], t.offsets[k2], 0))
    # and the traced distances match the straight-line geometry: entering a cell across
    # the vertical line x = c (or horizontal y = r) happens at |c - 0.5| / |cos θ|
    theta = beam_angles().double()
    for k in (1, 7, 13, 30, 41):
        for j in range(int(t.valid[k].sum())):
            dr, dc = t.offsets[k, j].tolist()
            prev = t.offsets[k, j - 1].tolist() if j else [0, 0]
            if dc != prev[1]:
                d = (abs(dc) - 0.5) / abs(math.cos(theta[k]))
            else:
                d = (abs(dr) - 0.5) / abs(math.sin(theta[k]))
            assert t.entry[k, j].item() == pytest.approx(d, abs=1e-5)


def _march(grid, pos, step, shift):
    """Brute force: sample points every `step` m along each ray, first occupied sample.

    On the four diagonal beams, which pass exactly through lattice corners, the
    corner rule (a corner touches the cells on both sides) is reproduced by marching two
    rays displaced by ±`shift` sideways instead and keeping the nearer hit."""
    h, w = grid.shape
    theta = np.arange(NUM_BEAMS) * 2 * math.pi / NUM_BEAMS
    direction = np.stack([np.cos(theta), np.sin(theta)], -1)
    normal = direction[:, ::-1] * np.array([-1.0, 1.0])
    t = np.arange(0.0, MAX_RANGE, step)
    diagonal = (np.arange(NUM_BEAMS) % 36 == 18)[:, None]
    best = np.full(NUM_BEAMS, MAX_RANGE)
    for side in (-1.0, 1.0):
        offset = np.where(diagonal, side * shift, 0.0) * normal
        origin = np.array([pos[1] + 0.5, pos[0] + 0.5]) + offset  # (x, y)
        pts = origin[:, None, :] + t[None, :, None] * direction[:, None, :]
        col = np.floor(pts[..., 0]).astype(int)
        row = np.floor(pts[..., 1]).astype(int)
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        occ = ~inside
        occ[inside] = grid[row[inside], col[inside]]
        hit = occ.any(-1)
        first = np.where(hit, t[occ.argmax(-1)], MAX_RANGE)
        best = np.minimum(best, first)
    return best


def test_matches_brute_force_ray_march_on_random_maps():
    rng = np.random.default_rng(0)
    step, shift = 2e-3, 1e-2
    diagonal = np.arange(NUM_BEAMS) % 36 == 18
    # a shift s moves the first contact by at most s·√2 along a diagonal beam
    tol = np.where(diagonal, step + shift * SQRT2, step) + 1e-6
    grids, positions = [], []
    for _ in range(12):
        h, w = rng.integers(4, 14, size=2)
        grid = rng.random((h, w)) < 0.25
        r, c = int(rng.integers(h)), int(rng.integers(w))
        grid[r, c] = False
        grids.append(grid)
        positions.append((r, c))
    for grid, pos in zip(grids, positions):
        expected = _march(grid, pos, step, shift)
        got = _scan(grid, pos).double().numpy()
        # the march finds the first sample past the boundary: within one step after it
        assert np.all(np.abs(expected - got) <= tol), (grid, pos)
        assert np.all(got[~diagonal] <= expected[~diagonal] + 1e-6), (grid, pos)


def test_batched_scan_equals_single_scans():
    rng = np.random.default_rng(1)
    grids = torch.as_tensor(rng.random((5, 9, 11)) < 0.3)
    pos = torch.stack([torch.randint(9, (5,)), torch.randint(11, (5,))], -1)
    batched = lidar_scan(grids, pos)
    for i in range(5):
        assert torch.equal(batched[i], lidar_scan(grids[i : i + 1], pos[i : i + 1])[0])


def test_bad_inputs_raise():
    grid = torch.zeros(2, 4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="grid"):
        lidar_scan(grid.float(), torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="grid"):
        lidar_scan(grid[0], torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="position"):
        lidar_scan(grid, torch.zeros(3, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="position"):
        lidar_scan(grid, torch.zeros(2, 2, dtype=torch.int32))
    with pytest.raises(ValueError, match="num_beams"):
        beam_table(num_beams=0)
    with pytest.raises(ValueError, match="max_range"):
        beam_table(max_range=-1.0)


def test_other_beam_counts_and_ranges():
    t = beam_table(num_beams=8, max_range=2.0)
    grid = torch.zeros(1, 9, 9, dtype=torch.bool)
    z = lidar_scan(grid, torch.tensor([[4, 4]]), t)
    # 9 x 9 free grid, centre cell: the edges are 4.5 m away, beyond the 2 m range
    assert torch.equal(z, torch.full((1, 8), 2.0))
