"""The frame both map-set envs stand on (memnav_rl/envs/_mapset.py): map draws, resets,
episode keys and truncation, checked on GridNavEnv and SE2NavEnv alike."""

from __future__ import annotations

import pytest
import torch

from memnav_rl.envs import GridNavEnv, MapSpec, SE2NavEnv, map_set
from memnav_rl.envs._mapset import _as_maps, _MapSetEnv

MAPS = [
    MapSpec("cul_de_sac", 3, 0),
    MapSpec("parallel_walls", 4, 90),
    MapSpec("cul_de_sac", 5, 180),
    MapSpec("parallel_walls", 2, 270),
    MapSpec("cul_de_sac", 6, 90),
]
ENVS = [GridNavEnv, SE2NavEnv]


def _idle(env) -> torch.Tensor:
    """SE(2): ``(v, ω) = 0``, the robot stays. Grid (no "stay" action): right, which on an
    orientation-0 map walks along the corridor's axis from the start, into free cells."""
    if isinstance(env, SE2NavEnv):
        return torch.zeros(*env.batch_size, 2)
    return torch.ones(env.batch_size, dtype=torch.int64)


@pytest.mark.parametrize("cls", ENVS)
def test_cycle_gives_env_i_the_maps_i_plus_k_b(cls):
    b = 2
    env = cls(MAPS, batch_size=[b], sampling="cycle", seed=0)
    seen = []
    for _ in range(4):
        env.reset()
        seen.append(env.map_index.tolist())
    # reset k gives env i the map (i + k B) mod M, computed by hand
    assert seen == [[(i + k * b) % len(MAPS) for i in range(b)] for k in range(4)]
    assert env.map_specs == [MAPS[i] for i in seen[-1]]


def test_both_envs_draw_the_same_maps_from_the_same_seed():
    # the draws are the frame's, so a grid and an SE(2) env with one seed run the same maps
    grid = GridNavEnv(MAPS, batch_size=[3], seed=11)
    se2 = SE2NavEnv(MAPS, batch_size=[3], seed=11)
    for _ in range(5):
        grid.reset()
        se2.reset()
        assert grid.map_index.tolist() == se2.map_index.tolist()
        assert torch.equal(grid.grid, se2.grid)


@pytest.mark.parametrize("cls", ENVS)
def test_partial_reset_touches_only_the_masked_envs(cls):
    env = cls(MAPS, batch_size=[4], sampling="cycle", seed=0, max_steps=50)
    td = env.reset()
    for _ in range(3):
        td["action"] = _idle(env)
        td = env.step(td)["next"]
    before = env.map_index.tolist()
    steps = td["step_count"].squeeze(-1).tolist()
    mask = torch.tensor([True, False, True, False])
    out = env.reset(td.set("_reset", mask.unsqueeze(-1)))
    after = env.map_index.tolist()
    # env i's second reset is its reset number 1: map (i + 4) mod 5
    assert after == [(0 + 4) % 5, before[1], (2 + 4) % 5, before[3]]
    assert out["step_count"].squeeze(-1).tolist() == [0, steps[1], 0, steps[3]]
    assert out["is_init"][mask].all() and not out["done"][mask].any()
    goals = torch.stack([torch.tensor(MAPS[m].build()[2]) for m in after])
    assert torch.equal(out["goal"], goals)
    assert out["obstacle_length"].squeeze(-1).tolist() == [MAPS[m].length for m in after]
    assert out["cul_de_sac"].squeeze(-1).tolist() == [MAPS[m].cul_de_sac for m in after]


@pytest.mark.parametrize("cls", ENVS)
def test_truncation_at_each_envs_own_limit(cls):
    env = cls([MapSpec("cul_de_sac", 6, 0)], batch_size=[2], seed=0, max_steps=[2, 3])
    td = env.reset()
    truncated, terminated = [], []
    for _ in range(3):
        td["action"] = _idle(env)
        td = env.step(td)["next"]
        truncated.append(td["truncated"].squeeze(-1).tolist())
        terminated.append(td["terminated"].any().item())
    assert terminated == [False, False, False]
    assert truncated == [[False, False], [True, False], [True, True]]
    assert td["step_count"].squeeze(-1).tolist() == [3, 3]


@pytest.mark.parametrize("cls", ENVS)
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"batch_size": [2, 2]}, r"batch_size must be \[B\] with B >= 1, got \[2, 2\]"),
        ({"sampling": "sorted"}, r"sampling must be one of \('random', 'cycle'\), got 'sorted'"),
        ({"seed": 1.5}, r"seed must be None or an int, got 1\.5"),
        ({"max_steps": [3, 0]}, r"max_steps must be an int >= 1 or 2 such ints, got \[3, 0\]"),
        ({"max_steps": "9"}, r"max_steps must be an int >= 1 or 2 such ints, got '9'"),
        ({"maps": []}, r"maps must be a map-set name or a non-empty sequence of MapSpec"),
    ],
)
def test_the_same_arguments_are_refused_with_the_same_words(cls, kwargs, message):
    args = {"maps": MAPS, "batch_size": [2], **kwargs}
    with pytest.raises(ValueError, match=message):
        cls(**args)


def test_as_maps_forms():
    assert _as_maps("interp") == map_set("interp")
    assert _as_maps(MAPS[0]) == [MAPS[0]]
    assert _as_maps(tuple(MAPS)) == MAPS
    with pytest.raises(ValueError, match=r"got \['int', 'MapSpec'\]"):
        _as_maps([1, MAPS[0]])
    assert issubclass(GridNavEnv, _MapSetEnv) and issubclass(SE2NavEnv, _MapSetEnv)
