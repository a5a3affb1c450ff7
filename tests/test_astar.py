"""Reference A*: against breadth-first search and a brute-force tie-break enumeration."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from reference import bfs_length

from memnav_rl.experts.astar import ACTION_DELTAS, astar, path_actions


def _lexmin_by_enumeration(grid: np.ndarray, start, goal, length: int) -> list[int]:
    """Depth-first enumeration of action sequences of exactly ``length`` in lexicographic
    order (down < right < up < left); the first one that stays free and ends at the goal is
    the lexicographically smallest shortest sequence. Pruned only by the Manhattan bound."""
    h, w = grid.shape
    goal = tuple(goal)

    def rec(v, left, seq):
        if left == 0:
            return list(seq) if v == goal else None
        if abs(v[0] - goal[0]) + abs(v[1] - goal[1]) > left:
            return None
        for a, (dr, dc) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
            s = (v[0] + dr, v[1] + dc)
            if 0 <= s[0] < h and 0 <= s[1] < w and not grid[s]:
                seq.append(a)
                found = rec(s, left - 1, seq)
                seq.pop()
                if found is not None:
                    return found
        return None

    return rec(tuple(start), length, [])


def _random_case(rng: np.random.Generator, h: int, w: int, density: float):
    grid = rng.random((h, w)) < density
    free = np.argwhere(~grid)
    if len(free) < 2:
        grid[0, 0] = grid[h - 1, w - 1] = False
        free = np.argwhere(~grid)
    i, j = rng.choice(len(free), size=2, replace=len(free) < 2)
    return grid, tuple(int(x) for x in free[i]), tuple(int(x) for x in free[j])


def test_astar_matches_bfs_on_random_grids():
    rng = np.random.default_rng(0)
    n_none = 0
    for _ in range(300):
        h, w = int(rng.integers(1, 16)), int(rng.integers(1, 16))
        grid, start, goal = _random_case(rng, h, w, float(rng.uniform(0.0, 0.45)))
        path = astar(grid, start, goal)
        ref = bfs_length(grid, start, goal)
        if ref is None:
            assert path is None
            n_none += 1
            continue
        assert path is not None
        assert len(path) - 1 == ref
        assert path[0] == start and path[-1] == goal
        for (r0, c0), (r1, c1) in itertools.pairwise(path):
            assert abs(r1 - r0) + abs(c1 - c0) == 1
            assert not grid[r1, c1]
    assert 10 < n_none < 200  # both outcomes are exercised


def test_tie_break_is_lexicographic_minimum():
    rng = np.random.default_rng(1)
    checked = 0
    while checked < 150:
        h, w = int(rng.integers(2, 7)), int(rng.integers(2, 7))
        grid, start, goal = _random_case(rng, h, w, float(rng.uniform(0.0, 0.3)))
        path = astar(grid, start, goal)
        if path is None:
            continue
        expected = _lexmin_by_enumeration(grid, start, goal, len(path) - 1)
        assert path_actions(path) == expected
        checked += 1


def test_hand_worked_open_grid():
    # On an empty grid the lex-min sequence goes all the way down first, then right/left,
    # and "up" is preferred over "left" once down/right are exhausted.
    grid = np.zeros((4, 4), dtype=bool)
    assert path_actions(astar(grid, (0, 0), (3, 3))) == [0, 0, 0, 1, 1, 1]
    assert path_actions(astar(grid, (3, 3), (0, 0))) == [2, 2, 2, 3, 3, 3]
    assert path_actions(astar(grid, (0, 3), (3, 0))) == [0, 0, 0, 3, 3, 3]
    assert astar(grid, (2, 1), (2, 1)) == [(2, 1)]
    # a wall forcing a detour: the lex-min route goes down around the wall
    grid[0:3, 2] = True
    assert path_actions(astar(grid, (0, 0), (0, 3))) == [0, 0, 0, 1, 1, 1, 2, 2, 2]


def test_accepts_torch_and_int_like_cells():
    grid = torch.zeros(3, 3, dtype=torch.bool)
    assert astar(grid, torch.tensor([0, 0]), np.array([0, 2])) == [(0, 0), (0, 1), (0, 2)]


@pytest.mark.parametrize(
    ("start", "goal", "match"),
    [
        ((3, 0), (0, 0), "start must lie inside"),
        ((0, 0), (0, -1), "goal must lie inside"),
        ((1, 1), (0, 0), "start must be a free cell"),
        ((0, 0), (1, 1), "goal must be a free cell"),
        ((0,), (0, 0), "start must be a"),
    ],
)
def test_errors_name_the_argument(start, goal, match):
    grid = np.zeros((3, 3), dtype=bool)
    grid[1, 1] = True
    with pytest.raises(ValueError, match=match):
        astar(grid, start, goal)


def test_bad_grid_and_path():
    with pytest.raises(ValueError, match="grid must be a non-empty 2-D"):
        astar(np.zeros((2, 2, 2), dtype=bool), (0, 0), (0, 0))
    with pytest.raises(TypeError, match="grid must be"):
        astar([[0, 0]], (0, 0), (0, 1))
    with pytest.raises(ValueError, match="4-adjacent"):
        path_actions([(0, 0), (1, 1)])
    assert len(ACTION_DELTAS) == 4
