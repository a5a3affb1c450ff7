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
from memnav_rl.envs.render import COLORS, render_frame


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


# ---------------------------------------------------------------- seeding: one seed fixes every sub-env's map sequence
def _map_sequences(resets: int, seed: int | None = None) -> list[tuple]:
    """The map each sub-env of a new 4-env vector env runs after each of ``resets`` resets."""
    envs = gymnasium.make_vec("memnav_rl/GridNavTrain-v0", num_envs=4)
    drawn = []
    for k in range(resets):
        _, info = envs.reset(seed=seed if k == 0 else None)
        drawn.append(list(info["map"]))
    envs.close()
    return [tuple(step[i] for step in drawn) for i in range(4)]


def test_unseeded_vector_envs_draw_independent_maps():
    # fresh OS entropy per sub-env: four sequences of 5 draws from 80 maps coincide with
    # probability below 1e-8, so the test is deterministic in practice
    seqs = _map_sequences(5)
    assert len(set(seqs)) == 4
    again = _map_sequences(5)
    assert not set(seqs) & set(again)  # and two constructions differ from each other


def test_seeded_vector_envs_are_reproducible():
    runs = [_map_sequences(5, seed=7) for _ in range(2)]
    assert runs[0] == runs[1]
    assert len(set(runs[0])) == 4  # seeds 7, 8, 9, 10: one stream each
    # the map draws follow np_random: one env seeded 8 replays the vector's second sub-env
    env = gymnasium.make("memnav_rl/GridNavTrain-v0")
    alone = [env.reset(seed=8)[1]["map"]] + [env.reset()[1]["map"] for _ in range(4)]
    assert tuple(alone) == runs[0][1]


# ------------------------------------------------ episode limits and frames (point 7)
LIMITS = {
    "memnav_rl/CulDeSac-v0": 200,
    "memnav_rl/ParallelWalls-v0": 200,
    "memnav_rl/GridNavTrain-v0": 200,
    "memnav_rl/GridNavInterp-v0": 200,
    "memnav_rl/GridNavExtrap-v0": 500,
}


def _steps_to_truncation(env, seed: int, limit: int) -> int:
    """Step back and forth between the start and a free neighbour until the episode ends."""
    _, info = env.reset(seed=seed)
    grid = info["map"].build()[0]
    r, c = info["position"]
    moves = ((1, 0), (0, 1), (-1, 0), (0, -1))
    a = next(i for i, (dr, dc) in enumerate(moves) if not grid[r + dr, c + dc])
    back = (a + 2) % 4
    for t in range(1, limit + 2):
        _, reward, terminated, truncated, _ = env.step(a if t % 2 else back)
        assert reward == 0.0 and not terminated
        if truncated:
            return t
    raise AssertionError(f"no truncation within {limit + 1} steps")


@pytest.mark.parametrize("env_id", list(LIMITS))
def test_registered_max_episode_steps_is_where_the_env_truncates(env_id):
    assert gymnasium.spec(env_id).max_episode_steps == LIMITS[env_id]
    env = gymnasium.make(env_id)
    assert env.spec.max_episode_steps == LIMITS[env_id]
    assert _steps_to_truncation(env, 0, LIMITS[env_id]) == LIMITS[env_id]


def test_the_limit_is_changed_through_gymnasium():
    env = gymnasium.make("memnav_rl/CulDeSac-v0", max_episode_steps=260)
    assert env.spec.max_episode_steps == 260
    assert _steps_to_truncation(env, 1, 260) == 260  # the env's own limit is not 200
    # max_steps given to make would fight Gymnasium's TimeLimit: refused, naming the fix
    with pytest.raises(ValueError, match=r"max_steps=300.*max_episode_steps=300"):
        gymnasium.make("memnav_rl/CulDeSac-v0", max_steps=300)


@pytest.mark.parametrize("env_id", ["memnav_rl/GridNavTrain-v0", "memnav_rl/GridNavExtrap-v0"])
def test_rgb_frames_have_one_size_per_env(env_id):
    px = 3
    env = gymnasium.make(env_id, render_mode="rgb_array", cell_px=px)
    maps = env.unwrapped._env.maps
    h, w = max(m.shape[0] for m in maps), max(m.shape[1] for m in maps)
    shapes, sizes = set(), set()
    for k in range(6):
        _, info = env.reset(seed=k)
        frame = env.render()
        assert frame.shape == (h * px, w * px, 3)
        grid, start, goal = info["map"].build()
        sizes.add(grid.shape)
        mh, mw = grid.shape
        # the map at the top left, drawn as render_frame draws it alone; the rest padding
        lidar = env.unwrapped._td["lidar"][0]
        alone = render_frame(grid, start, goal, lidar, cell_px=px)
        assert np.array_equal(frame[: mh * px, : mw * px], alone)
        pad = np.concatenate(
            [frame[mh * px :].reshape(-1, 3), frame[:, mw * px :].reshape(-1, 3)]
        )
        assert (pad == COLORS["pad"]).all()
        env.step(0)
        shapes |= {frame.shape, env.render().shape}
    assert len(sizes) > 1  # the maps differ in size ...
    assert shapes == {(h * px, w * px, 3)}  # ... the frames do not


# ------------------------------------------------ constructor arguments (point 12)
@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"max_steps": 2.5}, r"max_steps must be None or an int >= 1, got 2\.5"),
        ({"max_steps": 0}, r"max_steps must be None or an int >= 1, got 0"),
        ({"max_steps": True}, r"max_steps .* got True"),
        ({"cell_px": 0}, r"cell_px must be an int >= 2, got 0"),
        ({"cell_px": 4.0}, r"cell_px must be an int >= 2, got 4\.0"),
        ({"maps": "nope"}, r"name must be one of .* got 'nope'"),
        ({"maps": [1, 2]}, r"maps must be"),
        ({"maps": [MapSpec("cul_de_sac", 4, 0)], "kind": "parallel_walls"},
         r"kind='parallel_walls' keeps none of the 1 maps"),
        ({"render_mode": "human"}, r"render_mode must be None or one of"),
    ],
)
def test_bad_kwargs_are_refused_at_construction(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        GridNavGymEnv(**kwargs)


def test_bad_kwargs_through_make_name_the_argument():
    with pytest.raises(ValueError, match=r"max_steps must be None or an int >= 1, got 2\.5"):
        gymnasium.make("memnav_rl/CulDeSac-v0", max_steps=2.5)
    with pytest.raises(ValueError, match=r"cell_px must be an int >= 2, got 0"):
        gymnasium.make("memnav_rl/CulDeSac-v0", render_mode="rgb_array", cell_px=0)
