"""Tests of memnav_rl.envs.se2_gym: the registered SE(2) ids, the Gymnasium API, rendering."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import memnav_rl  # noqa: F401  (registers the ids)
from memnav_rl.envs import MapSpec
from memnav_rl.envs.se2_gym import SE2_GYM_IDS, SE2NavGymEnv, render_se2_frame


@pytest.mark.filterwarnings("ignore::UserWarning")  # the checker prefers a [-1, 1] Box
@pytest.mark.parametrize("env_id", sorted(SE2_GYM_IDS))
def test_registered_ids_pass_gymnasiums_checker(env_id):
    env = gymnasium.make(env_id)
    assert env.spec.max_episode_steps == SE2_GYM_IDS[env_id]["max_episode_steps"]
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (146,) and env.observation_space.contains(obs)
    kind = SE2_GYM_IDS[env_id].get("kind")
    assert kind is None or info["map"].kind == kind


def test_seeded_resets_repeat_and_primitives_are_discrete():
    env = gymnasium.make("memnav_rl/SE2NavInterp-v0", action="primitives")
    assert env.action_space == gymnasium.spaces.Discrete(7)
    first = [env.reset(seed=s)[1]["map"] for s in range(6)]
    again = [env.reset(seed=s)[1]["map"] for s in range(6)]
    assert first == again and len(set(first)) > 1
    pose = env.unwrapped.env.pose[0].tolist()
    _, reward, terminated, _, info = env.step(5)  # primitive 5: turn in place by +w_max dt
    assert reward == 0.0 and not terminated
    assert info["pose"][:2].tolist() == pytest.approx(pose[:2])
    assert info["pose"][2] == pytest.approx(pose[2] + np.pi / 4, abs=1e-5)


def test_time_limit_truncates_at_the_registered_budget():
    env = gymnasium.make("memnav_rl/SE2CulDeSac-v0")
    env.reset(seed=0)
    steps = 0
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(np.array([0.0, 1.0], np.float32))
        assert not terminated
        steps += 1
    assert steps == 400


def test_render_draws_the_robot_the_goal_and_the_beams():
    env = SE2NavGymEnv([MapSpec("cul_de_sac", 3, 0)], render_mode="rgb_array", cell_px=8)
    _, info = env.reset(seed=0)
    img = env.render()
    (r, c), (gr, gc) = info["position"], info["goal"]
    assert img.shape == (9 * 8, 16 * 8, 3)
    assert img[r * 8 + 4, c * 8 + 2].tolist() == [220, 30, 30]         # robot
    assert img[gr * 8 + 4, gc * 8 + 4].tolist() == [40, 170, 60]       # goal
    assert (img == np.array([250, 160, 40], np.uint8)).all(-1).sum() > 100  # beams


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="render_mode"):
        SE2NavGymEnv(render_mode="human")
    with pytest.raises(ValueError, match="kind"):
        SE2NavGymEnv(kind="maze")
    with pytest.raises(ValueError, match="cell_px"):
        render_se2_frame(np.zeros((2, 2), bool), (0.5, 0.5, 0.0), (1, 1), cell_px=2)
    with pytest.raises(RuntimeError, match="reset"):
        SE2NavGymEnv().step(np.zeros(2, np.float32))
