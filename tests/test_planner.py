"""Incremental planner: every label equals the reference A* on a copy of the expert's map."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from memnav_rl.envs.lidar import lidar_scan
from memnav_rl.experts.astar import ACTION_DELTAS, astar, path_actions
from memnav_rl.experts.occupancy import OCCUPIED
from memnav_rl.experts.planner import UNREACHABLE_ACTION, IncrementalPlanner


def _reference(planner: IncrementalPlanner, b: int, extent, pos, goal):
    """Label from astar on a copy of env b's map built here: occupied cells of the extent box
    are obstacles, unknown and free cells are free."""
    r0, c0, h, w = extent
    grid = planner.occupancy[b, r0 : r0 + h, c0 : c0 + w].copy() == OCCUPIED
    path = astar(grid, (pos[0] - r0, pos[1] - c0), (goal[0] - r0, goal[1] - c0))
    if path is None:
        return UNREACHABLE_ACTION, False
    if len(path) == 1:
        return UNREACHABLE_ACTION, True
    return path_actions(path[:2])[0], True


def _random_worlds(rng, n_env, canvas, density):
    """Random walled maps of random sizes at the top-left of a canvas padded with wall."""
    hc, wc = canvas
    grid = np.ones((n_env, hc, wc), dtype=bool)
    extents = np.zeros((n_env, 4), dtype=np.int64)
    starts = np.zeros((n_env, 2), dtype=np.int64)
    goals = np.zeros((n_env, 2), dtype=np.int64)
    for b in range(n_env):
        h, w = int(rng.integers(5, hc + 1)), int(rng.integers(5, wc + 1))
        g = rng.random((h, w)) < density
        g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = True
        free = np.argwhere(~g)
        while len(free) < 2:
            g[1:-1, 1:-1] = False
            free = np.argwhere(~g)
        i, j = rng.choice(len(free), 2, replace=False)
        grid[b, :h, :w] = g
        extents[b] = (0, 0, h, w)
        starts[b], goals[b] = free[i], free[j]
    return grid, extents, starts, goals


def test_labels_equal_reference_under_noisy_driver():
    rng = np.random.default_rng(0)
    n_env, canvas = 12, (13, 15)
    grid, extents, pos, goals = _random_worlds(rng, n_env, canvas, 0.22)
    true = torch.as_tensor(grid)
    planner = IncrementalPlanner(n_env, canvas)
    reset = np.ones(n_env, dtype=bool)
    checked = n_reset = n_unreachable = 0
    moves = np.array(ACTION_DELTAS)
    for _ in range(110):
        scan = lidar_scan(true, torch.as_tensor(pos))
        action, reachable = planner.observe(scan, pos, goals, extents, reset=reset)
        n_reset += int(reset.sum())
        for b in range(n_env):
            ref = _reference(planner, b, extents[b], pos[b], goals[b])
            assert (int(action[b]), bool(reachable[b])) == ref, b
            checked += 1
            n_unreachable += not ref[1]
        # learner-like driver: 30% random actions, else the label
        drive = np.where(rng.random(n_env) < 0.3, rng.integers(0, 4, n_env), action)
        target = pos + moves[drive]
        hit = grid[np.arange(n_env), target[:, 0], target[:, 1]]
        at_goal = (target == goals).all(1) & ~hit
        pos = np.where(hit[:, None], pos, target)
        reset = hit | at_goal
        if reset.any():  # a new episode on a fresh random world where one ended
            g2, e2, s2, q2 = _random_worlds(rng, n_env, canvas, 0.22)
            grid[reset], extents[reset], pos[reset], goals[reset] = (
                g2[reset], e2[reset], s2[reset], q2[reset],
            )
            true = torch.as_tensor(grid)
    assert checked >= 1000
    assert n_unreachable > 0
    searches = int(planner.num_searches.sum())
    assert n_reset < searches < checked / 3  # obstacles forced replans, yet most steps had none


def test_follows_plan_without_searching_on_open_ground():
    grid = torch.ones(1, 12, 12, dtype=torch.bool)
    grid[0, 1:-1, 1:-1] = False
    pos, goal = np.array([[1, 1]]), np.array([[10, 10]])
    planner = IncrementalPlanner(1, (12, 12))
    actions = []
    reset = [True]
    while not (pos == goal).all():
        a, ok = planner.observe(lidar_scan(grid, torch.as_tensor(pos)), pos, goal, reset=reset)
        reset = [False]
        assert ok[0]
        actions.append(int(a[0]))
        pos = pos + np.array(ACTION_DELTAS)[a]
    assert actions == [0] * 9 + [1] * 9  # lexicographic: all the way down, then right
    assert planner.num_searches.tolist() == [1]  # the border walls never touch the plan


def test_unreachable_goal_and_goal_cell():
    grid = torch.ones(2, 7, 13, dtype=torch.bool)
    grid[:, 1:-1, 1:-1] = False
    grid[0, 3, 9:12] = True  # walls closing off the goal (4, 11) of env 0
    grid[0, 5, 9:12] = True
    grid[0, 4, 9] = True
    pos = np.array([[4, 1], [4, 11]])
    goal = np.array([[4, 11], [4, 11]])
    extent = np.array([[0, 0, 7, 13]] * 2)
    planner = IncrementalPlanner(2, (7, 13))
    reset = [True, True]
    seen = []
    for _ in range(12):
        action, reachable = planner.observe(lidar_scan(grid, torch.as_tensor(pos)), pos, goal,
                                            reset=reset)
        reset = [False, False]
        assert (int(action[0]), bool(reachable[0])) == _reference(
            planner, 0, extent[0], pos[0], goal[0]
        )
        # env 1 stands on its goal: reachable, with the fixed label
        assert reachable[1] and action[1] == UNREACHABLE_ACTION
        seen.append(bool(reachable[0]))
        if reachable[0]:
            pos[0] += ACTION_DELTAS[action[0]]
    # optimistic at first (the enclosure is out of range), then it sees it is closed
    assert seen[0] and not seen[-1]
    assert seen == sorted(seen, reverse=True)  # once unreachable, it stays so
    assert action[0] == UNREACHABLE_ACTION
    assert astar(planner.planning_grid(0), pos[0], goal[0]) is None


def test_partial_update_keeps_other_labels():
    grid = torch.ones(2, 6, 6, dtype=torch.bool)
    grid[:, 1:-1, 1:-1] = False
    pos = np.array([[1, 1], [4, 4]])
    goal = np.array([[4, 4], [1, 1]])
    planner = IncrementalPlanner(2, (6, 6))
    a, _ = planner.observe(lidar_scan(grid, torch.as_tensor(pos)), pos, goal, reset=[True, True])
    assert a.tolist() == [0, 2]
    pos2 = np.array([[2, 1], [4, 4]])
    a, _ = planner.observe(lidar_scan(grid, torch.as_tensor(pos2)), pos2, active=[True, False])
    assert a.tolist() == [0, 2]
    with pytest.raises(ValueError, match="reset must be True"):
        IncrementalPlanner(1, (6, 6)).observe(lidar_scan(grid[:1], torch.as_tensor(pos[:1])),
                                              pos[:1], goal[:1])
    with pytest.raises(ValueError, match="batch_size"):
        IncrementalPlanner(0, (6, 6))


def test_large_canvas_uses_wide_fields_and_agrees():
    # 190 x 190 = 36,100 cells: the distance field and plan index need int32
    grid = torch.zeros(1, 190, 190, dtype=torch.bool)
    grid[0, 0, :] = grid[0, -1, :] = grid[0, :, 0] = grid[0, :, -1] = True
    grid[0, 5:180, 95] = True
    pos, goal = np.array([[100, 90]]), np.array([[100, 100]])
    extent = np.array([[0, 0, 190, 190]])
    planner = IncrementalPlanner(1, (190, 190))
    assert planner.distance.dtype == np.int32
    reset = [True]
    for _ in range(8):
        a, ok = planner.observe(lidar_scan(grid, torch.as_tensor(pos)), pos, goal, extent, reset)
        reset = [False]
        assert (int(a[0]), bool(ok[0])) == _reference(planner, 0, extent[0], pos[0], goal[0])
        pos = pos + np.array(ACTION_DELTAS)[a]
    assert planner.distance[0, 100, 100] == 0
