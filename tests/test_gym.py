"""The Gymnasium face: registration, Gymnasium's own checker, torchrl's GymEnv wrapper."""

import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import GymEnv, GymWrapper
from torchrl.envs.utils import check_env_specs

import memnav_rl  # noqa: F401  (registers the ids)
from memnav_rl.envs import GYM_IDS, GridNavGymEnv, MapSpec


def test_ids_are_registered_on_import():
    for env_id in GYM_IDS:
        assert env_id in gymnasium.registry
    env = gymnasium.make("memnav_rl/CulDeSac-v0")
    kinds = {s.kind for s in env.unwrapped._env.maps}
    assert kinds == {"cul_de_sac"}
    assert len(env.unwrapped._env.maps) == 40
    assert {s.kind for s in gymnasium.make("memnav_rl/ParallelWalls-v0").unwrapped._env.maps} == {
        "parallel_walls"
    }


@pytest.mark.parametrize("render_mode", ["rgb_array", "ansi"])
@pytest.mark.parametrize("env_id", ["memnav_rl/CulDeSac-v0", "memnav_rl/ParallelWalls-v0"])
def test_gymnasium_check_env(env_id, render_mode):
    env = gymnasium.make(env_id, render_mode=render_mode)
    check_env(env.unwrapped, skip_render_check=False)


def test_episode_matches_the_map():
    spec = MapSpec("parallel_walls", 4, 0)
    _, start, goal = spec.build()
    env = GridNavGymEnv([spec], render_mode="ansi")
    obs, info = env.reset(seed=3)
    assert info["position"] == start and info["goal"] == goal and info["map"] == spec
    assert obs[-1] == pytest.approx(math.atan2(0, start[1] - goal[1]))
    for t in range(goal[1] - start[1]):
        obs, reward, terminated, truncated, info = env.step(np.int64(1))
        done = t == goal[1] - start[1] - 1
        assert (reward, terminated, truncated) == ((1.0, True, False) if done else (0.0, False, False))
    text = env.render()
    assert text.splitlines()[goal[0]][goal[1]] == "R"  # robot drawn on the goal
    assert text.splitlines()[start[0]][start[1]] == "o"  # the start is on the path


def test_truncation_and_bad_actions():
    env = GridNavGymEnv([MapSpec("cul_de_sac", 4, 0)], max_steps=4)
    env.reset(seed=0)
    flags = [env.step(a)[2:4] for a in (0, 2, 0, 2)]
    assert flags == [(False, False)] * 3 + [(False, True)]
    for bad in (4, -1, 1.0, "1", True, np.array([1])):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    with pytest.raises(ValueError, match="render_mode"):
        GridNavGymEnv(render_mode="human")
    with pytest.raises(ValueError, match="kind"):
        GridNavGymEnv(kind="maze")


def test_torchrl_gymenv_wraps_it():
    env = GymEnv("memnav_rl/CulDeSac-v0", categorical_action_encoding=True)
    check_env_specs(env)
    td = env.rollout(10)
    assert td["observation"].shape[-1] == 145
    assert td["action"].dtype == torch.int64
    wrapped = GymWrapper(GridNavGymEnv([MapSpec("cul_de_sac", 6, 90)]))
    check_env_specs(wrapped)
