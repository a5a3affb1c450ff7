"""AStarExpert on the real maps: success, optimality, cul-de-sac behaviour, labels vs A*."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from reference import bfs_length
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from memnav_rl.envs import GridNavEnv, MapSpec, map_set
from memnav_rl.experts.astar import astar, path_actions
from memnav_rl.experts.expert import AStarExpert, ExpertPolicy
from memnav_rl.experts.occupancy import update_occupancy


def _expert_env(maps, max_steps=200, seed=0, sampling="cycle", batch=None):
    base = GridNavEnv(
        maps, batch_size=[batch or len(maps)], max_steps=max_steps, seed=seed, sampling=sampling
    )
    return TransformedEnv(base, AStarExpert())


def _first_episodes(maps, max_steps):
    """Drive every map once by the expert; per env the visited cells and the final reward."""
    env = _expert_env(maps, max_steps)
    td = env.reset()
    n = len(maps)
    positions = [td["position"]]
    first_done = torch.full((n,), -1)
    rewards = torch.zeros(n)
    for t in range(max_steps):
        td["action"] = td["expert_action"]
        td = env.step(td)
        nxt = td["next"]
        positions.append(nxt["position"])
        new = nxt["done"].squeeze(-1) & (first_done < 0)
        first_done[new] = t
        rewards[new] = nxt["reward"].squeeze(-1)[new]
        if (first_done >= 0).all():
            break
        td = step_mdp(td)
    positions = torch.stack(positions, 1).tolist()
    trails = [[tuple(p) for p in positions[b][: int(first_done[b]) + 2]] for b in range(n)]
    return trails, [float(r) if d >= 0 else None for r, d in zip(rewards, first_done)]


def _rotate(cell, shape, orientation):
    """A canonical cell in the rotated map (the quarter turn of MapSpec's docstring)."""
    (r, c), (h, w) = cell, shape
    for _ in range(orientation // 90):
        r, c = w - 1 - c, r
        h, w = w, h
    return r, c


def _corridor(spec: MapSpec):
    """Corridor cells on the axis, ordered from the opening to the far end, and the cell of
    the closing wall, in the map's frame (from the canonical geometry)."""
    _, start, _ = spec.build_canonical()
    first = start[1] + spec.start_offset
    shape = spec.canonical_shape
    cells = [_rotate((start[0], first + i), shape, spec.orientation) for i in range(spec.length)]
    return cells, _rotate((start[0], first + spec.length), shape, spec.orientation)


@pytest.mark.parametrize(
    ("name", "max_steps"),
    [("train", 200), ("interp", 200), ("extrap", 500)],
)
def test_expert_reaches_every_goal(name, max_steps):
    maps = map_set(name)
    if name == "extrap":
        maps = [m for m in maps if m.length % 8 == 0 or m.length == 120]
        assert {m.length for m in maps} >= {120} and len(maps) >= 24
    trails, reward = _first_episodes(maps, max_steps)
    assert reward == [1.0] * len(maps)
    for spec, trail in zip(maps, trails):
        grid, start, goal = spec.build()
        assert trail[0] == start and trail[-1] == goal
        shortest = bfs_length(grid, start, goal)
        steps = len(trail) - 1
        if spec.kind == "parallel_walls":
            assert steps == shortest, spec
        else:
            cells, end = _corridor(spec)
            depth = max((i for i, c in enumerate(cells) if c in trail), default=-1)
            if spec.length >= 6:
                assert depth >= 0, spec  # it enters optimistically...
                # ...turns back once the closed end is within the 5 m range...
                assert spec.length - depth - 0.5 <= 5.0, spec
                assert steps > shortest, spec  # ...so its path is longer than the optimum
            assert trail.index(goal) == steps and end not in trail


def test_labels_are_reference_astar_under_noisy_driver():
    env = _expert_env(map_set("train")[::4], seed=1, sampling="random", batch=16)
    expert = env.transform
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    checked = 0
    for _ in range(70):
        pos, goal = td["position"].tolist(), td["goal"].tolist()
        for b in range(16):
            grid = expert.planning_grid(b).copy()
            path = astar(grid, pos[b], goal[b])
            assert bool(td["expert_reachable"][b]) == (path is not None)
            assert path is not None and len(path) > 1  # reset states are never at the goal
            assert int(td["expert_action"][b]) == path_actions(path[:2])[0]
            checked += 1
        noise = torch.rand(16, generator=gen) < 0.3
        td["action"] = torch.where(
            noise, torch.randint(0, 4, (16,), generator=gen), td["expert_action"]
        )
        _, td = env.step_and_maybe_reset(td)
    assert checked >= 1000


def test_label_depends_on_history():
    # the same corridor cell is labelled "in" (right) on the way in and "out" (left) on the
    # way back: the expert remembers the closed end it saw
    spec = MapSpec("cul_de_sac", 10, 0)
    cells, _ = _corridor(spec)
    env = _expert_env([spec])
    td = env.reset()
    labels = {}
    for _ in range(60):
        cell = tuple(td["position"][0].tolist())
        if cell == cells[2]:
            labels.setdefault(cell, []).append(int(td["expert_action"][0]))
        td["action"] = td["expert_action"]
        td = step_mdp(env.step(td))
        if cell == spec.build()[2]:
            break
    assert labels[cells[2]] == [1, 3]


def test_partial_reset_clears_only_those_maps():
    env = _expert_env(map_set("train")[:4], sampling="cycle")
    expert = env.transform
    td = env.reset()
    for _ in range(6):
        td["action"] = td["expert_action"]
        td = step_mdp(env.step(td))
    before_occ = expert.occupancy
    before_lab = td["expert_action"].clone()
    mask = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td.clone().set("_reset", mask))  # as step_and_maybe_reset does
    keep = ~mask.squeeze(-1)
    assert torch.equal(expert.occupancy[keep], before_occ[keep])
    assert torch.equal(out["expert_action"][keep], before_lab[keep])
    # the reset maps hold exactly what the first scan of the new episode shows
    occ = np.zeros(tuple(before_occ.shape), dtype=np.uint8)
    extent = np.array([[0, 0, *s.shape] for s in env.base_env.map_specs])
    update_occupancy(occ, out["lidar"], out["position"], extent)
    np.testing.assert_array_equal(expert.occupancy.numpy()[~keep], occ[~keep.numpy()])
    assert (out["position"][~keep] != td["position"][~keep]).any()


def test_deterministic_and_independent_of_the_batch():
    maps = map_set("interp")[:6]

    def labels(env_maps, env_index, seed):
        env = _expert_env(env_maps, sampling="cycle")
        gen = torch.Generator().manual_seed(seed)
        td = env.reset()
        out = []
        for _ in range(40):
            out.append(td["expert_action"].clone())
            noise = torch.rand(len(env_maps), generator=gen) < 0.3
            rand = torch.randint(0, 4, (len(env_maps),), generator=gen)
            td["action"] = torch.where(noise, rand, td["expert_action"])
            _, td = env.step_and_maybe_reset(td)
        return torch.stack(out)[:, env_index]

    a = labels(maps, slice(None), 3)
    assert torch.equal(a, labels(maps, slice(None), 3))
    # env 4 alone on a smaller canvas, driven the same way: the same labels until its first
    # reset (after which "cycle" draws a different map than in the batch of 6)
    alone = _expert_env([maps[4]])
    td = alone.reset()
    gen = torch.Generator().manual_seed(3)
    for t in range(40):
        assert td["expert_action"][0] == a[t, 4]
        noise = torch.rand(6, generator=gen) < 0.3
        rand = torch.randint(0, 4, (6,), generator=gen)
        td["action"] = torch.where(noise, rand, a[t])[4:5]
        td = alone.step(td)
        if td["next", "done"].any():
            break
        td = step_mdp(td)


def test_specs_policy_and_errors():
    env = _expert_env(map_set("train")[:3])
    check_env_specs(env)
    td = env.rollout(5, ExpertPolicy())
    assert torch.equal(td["action"], td["expert_action"])
    assert td["expert_reachable"].all() and td["expert_reachable"].shape == (3, 5, 1)
    assert td["expert_action"].dtype == torch.int64
    with pytest.raises(RuntimeError, match="append it"):
        env.transform(td[:, 0])
    with pytest.raises(RuntimeError, match="reset its env first"):
        _ = AStarExpert().planner
