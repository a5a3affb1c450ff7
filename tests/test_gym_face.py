"""The Gymnasium adapter both faces share (memnav_rl/envs/_gym_face.py), checked on
GridNavGymEnv and SE2NavGymEnv alike."""

from __future__ import annotations

import numpy as np
import pytest

from memnav_rl.envs import GridNavGymEnv, MapSpec, SE2NavGymEnv
from memnav_rl.envs._gym_face import _NO_LIMIT, _MapSetGymEnv

MAPS = [MapSpec("cul_de_sac", 3, 0), MapSpec("parallel_walls", 5, 90), MapSpec("cul_de_sac", 4, 270)]
FACES = [GridNavGymEnv, SE2NavGymEnv]


def _stay(env) -> object:
    return np.zeros(2, np.float32) if isinstance(env, SE2NavGymEnv) else 1


def test_both_faces_draw_the_same_maps_from_the_same_seed():
    # the map draw goes through the shared reseeding from np_random: same seed, same maps
    grid, se2 = GridNavGymEnv(MAPS), SE2NavGymEnv(MAPS)
    got = {GridNavGymEnv: [], SE2NavGymEnv: []}
    for env in (grid, se2):
        for seed in (0, 1, 2, 3):
            got[type(env)].append(env.reset(seed=seed)[1]["map"])
        got[type(env)].extend(env.reset()[1]["map"] for _ in range(4))
    assert got[GridNavGymEnv] == got[SE2NavGymEnv]
    assert len(set(got[GridNavGymEnv])) > 1  # the draws do vary


@pytest.mark.parametrize("cls", FACES)
def test_reset_with_a_seed_replays_the_episode(cls):
    # orientation 0: the grid face's "right" walks the corridor's free axis, no collision
    env = cls([MapSpec("cul_de_sac", 6, 0), MapSpec("parallel_walls", 6, 0)], max_steps=6)
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=7)
        trace = [(obs, info["position"], info["map"])]
        for _ in range(6):
            obs, reward, terminated, truncated, info = env.step(_stay(env))
            trace.append((obs, info["position"], reward, terminated, truncated))
        runs.append(trace)
    for a, b in zip(*runs):
        assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
    assert runs[0][-1][-1] is True  # truncated at its own max_steps
    assert len(env._trail) == 7  # one point per observation of the episode


@pytest.mark.parametrize("cls", FACES)
def test_info_holds_the_episode_constants(cls):
    env = cls(MAPS, max_steps=None)
    obs, info = env.reset(seed=3)
    spec = info["map"]
    _, start, goal = spec.build()
    assert info["position"] == tuple(start) and info["goal"] == tuple(goal)
    assert info["obstacle_length"] == spec.length and info["cul_de_sac"] == spec.cul_de_sac
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert env.max_steps is None and env._env._max_steps.item() == _NO_LIMIT


@pytest.mark.parametrize("cls", FACES)
@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"render_mode": "human"}, ValueError, r"render_mode must be None or one of"),
        ({"kind": "maze"}, ValueError, r"kind must be None or one of \('cul_de_sac', 'parallel_walls'\)"),
        ({"max_steps": 0}, ValueError, r"max_steps must be None or an int >= 1, got 0"),
        ({"max_steps": True}, ValueError, r"max_steps must be None or an int >= 1, got True"),
        ({"maps": [MAPS[0]], "kind": "parallel_walls"}, ValueError,
         r"kind='parallel_walls' keeps none of the 1 maps .* their kinds are \['cul_de_sac'\]"),
        ({"maps": [1]}, ValueError, r"maps must be a map-set name or a non-empty sequence"),
    ],
)
def test_both_faces_refuse_the_same_arguments_with_the_same_words(cls, kwargs, error, message):
    with pytest.raises(error, match=message):
        cls(**{"maps": MAPS, **kwargs})


@pytest.mark.parametrize("cls", FACES)
def test_step_before_reset_is_refused(cls):
    env = cls(MAPS)
    assert isinstance(env, _MapSetGymEnv)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(_stay(env))
