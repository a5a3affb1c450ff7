"""MapSpec geometry and the named map sets, checked cell by cell on the built grids."""

import numpy as np
import pytest
from reference import bfs_length

from memnav_rl.envs.maps import KINDS, ORIENTATIONS, MapSpec, map_set

ALL_LENGTHS = (1, 2, 3, 7, 12, 19, 20, 33)


def _walk_axis(spec):
    """Follow the start->goal axis and classify its cells; independent of the builder."""
    grid, start, goal = spec.build()
    d = np.sign(np.subtract(goal, start))
    assert (d != 0).sum() == 1, "start and goal must share a row or a column (the axis)"
    perp = d[::-1]
    cells = []
    p = np.array(start)
    while tuple(p) != tuple(goal):
        p = p + d
        cells.append(tuple(p))
    corridor = [
        c
        for c in cells
        if not grid[c] and grid[tuple(np.add(c, perp))] and grid[tuple(np.subtract(c, perp))]
    ]
    return grid, start, goal, d, cells, corridor


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_geometry_every_kind_length_orientation(kind, orientation):
    for length in ALL_LENGTHS:
        spec = MapSpec(kind, length, orientation)
        grid, start, goal, _, cells, corridor = _walk_axis(spec)
        assert grid.shape == spec.shape
        # border is wall, start and goal free
        assert grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()
        assert not grid[start] and not grid[goal]
        # the corridor: `length` consecutive axis cells walled on both sides
        assert len(corridor) == length
        first = cells.index(corridor[0])
        assert corridor == cells[first : first + length]
        assert first + 1 == spec.start_offset  # start_offset cells from start to corridor
        after = cells[first + length]
        if kind == "cul_de_sac":
            assert grid[after], "far end must be closed"
            # goal_offset cells beyond the closing wall
            assert len(cells) - 1 - (first + length) == spec.goal_offset
        else:
            assert not grid[after], "far end must be open"
            # goal_offset cells beyond the last wall cell
            assert len(cells) - 1 - (first + length - 1) == spec.goal_offset
        # every other axis cell is free (nothing else blocks the axis)
        assert not any(grid[c] for c in cells if c != after or kind != "cul_de_sac")
        # the only interior walls are the obstacle: 2 walls of `length` (+ the end cap)
        interior = grid[1:-1, 1:-1].sum()
        assert interior == 2 * length + (3 if kind == "cul_de_sac" else 0)
        # a free margin of >= 2 cells between the obstacle, start, goal and the border
        walls = np.argwhere(grid[1:-1, 1:-1]) + 1
        pts = np.vstack([walls, [start, goal]])
        h, w = grid.shape
        gap = np.minimum.reduce([pts[:, 0], pts[:, 1], h - 1 - pts[:, 0], w - 1 - pts[:, 1]])
        assert gap.min() == spec.margin + 1
        # a path exists; straight through for parallel walls, around for a cul-de-sac
        manhattan = abs(goal[0] - start[0]) + abs(goal[1] - start[1])
        steps = bfs_length(grid, start, goal)
        assert steps is not None
        if kind == "parallel_walls":
            assert steps == manhattan
        else:
            assert steps > manhattan


def test_rotation_direction_is_counter_clockwise_as_displayed():
    # orientation 0 travels right (+col); 90 up (-row); 180 left; 270 down (+row)
    expected = {0: (0, 1), 90: (-1, 0), 180: (0, -1), 270: (1, 0)}
    for orientation, direction in expected.items():
        _, start, goal = MapSpec("parallel_walls", 5, orientation).build()
        assert tuple(np.sign(np.subtract(goal, start))) == direction
    g0 = MapSpec("cul_de_sac", 6, 0).build()[0]
    for k, orientation in enumerate(ORIENTATIONS):
        assert np.array_equal(MapSpec("cul_de_sac", 6, orientation).build()[0], np.rot90(g0, k))


def test_width_and_offsets_are_honoured():
    spec = MapSpec("cul_de_sac", 5, 0, width=3, start_offset=1, goal_offset=4, margin=3)
    grid, start, goal = spec.build()
    row = start[0]
    # interior of width 3 around the axis row, walls just outside it
    c0 = start[1] + 1
    assert not grid[row - 1 : row + 2, c0 : c0 + 5].any()
    assert grid[row - 2, c0 : c0 + 5].all() and grid[row + 2, c0 : c0 + 5].all()
    assert grid[row - 2 : row + 3, c0 + 5].all()
    assert goal == (row, c0 + 5 + 4)
    assert bfs_length(grid, start, goal) is not None


def test_build_returns_fresh_arrays():
    spec = MapSpec("parallel_walls", 4, 90)
    g1, _, _ = spec.build()
    g1[:] = False
    assert spec.build()[0].any()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "maze"}, "kind"),
        ({"length": 0}, "length"),
        ({"length": -3}, "length"),
        ({"length": 2.5}, "length"),
        ({"orientation": 45}, "orientation"),
        ({"orientation": 360}, "orientation"),
        ({"orientation": 90.0}, "orientation"),
        ({"width": 0}, "width"),
        ({"start_offset": 0}, "start_offset"),
        ({"goal_offset": 0}, "goal_offset"),
        ({"margin": 1}, "margin"),
        ({"length": True}, "length"),
    ],
)
def test_bad_fields_raise_naming_the_field(kwargs, field):
    args = {"kind": "cul_de_sac", "length": 4, "orientation": 0, **kwargs}
    with pytest.raises(ValueError, match=field):
        MapSpec(**args)


def test_numpy_ints_are_accepted_and_normalised():
    spec = MapSpec("cul_de_sac", np.int64(4), np.int32(90))
    assert type(spec.length) is int and type(spec.orientation) is int
    assert spec == MapSpec("cul_de_sac", 4, 90)


def test_train_set_is_the_full_family():
    train = map_set("train")
    assert len(train) == len(set(train)) == 80
    combos = {(s.kind, s.length, s.orientation) for s in train}
    assert combos == {(k, n, o) for k in KINDS for n in range(2, 21, 2) for o in ORIENTATIONS}
    assert map_set("train", seed=5) == train


def test_interp_set():
    interp = map_set("interp", seed=0)
    assert len(interp) == 100
    for kind in KINDS:
        of_kind = [s for s in interp if s.kind == kind]
        assert len(of_kind) == 50
        # every (odd length, orientation) combination appears at least once per kind
        combos = {(s.length, s.orientation) for s in of_kind}
        assert combos == {(n, o) for n in range(3, 20, 2) for o in ORIENTATIONS}
        counts = np.unique([(s.length, s.orientation) for s in of_kind], axis=0, return_counts=True)
        assert counts[1].max() <= 2
    assert map_set("interp", seed=0) == interp
    assert map_set("interp", seed=1) != interp
    assert not {s.length for s in interp} & {s.length for s in map_set("train")}


def test_extrap_set():
    extrap = map_set("extrap", seed=3)
    assert len(extrap) == 202
    for length in range(20, 121):
        pair = [s for s in extrap if s.length == length]
        assert sorted(s.kind for s in pair) == sorted(KINDS)
    assert {s.orientation for s in extrap} == set(ORIENTATIONS)
    assert map_set("extrap", seed=3) == extrap
    assert [s.orientation for s in map_set("extrap", seed=4)] != [s.orientation for s in extrap]


def test_bad_set_name_and_seed():
    with pytest.raises(ValueError, match="name"):
        map_set("test")
    with pytest.raises(ValueError, match="seed"):
        map_set("interp", seed="0")
