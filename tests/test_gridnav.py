"""GridNavEnv: specs, dynamics, rewards, resets, seeding and observation consistency."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from memnav_rl.envs import GridNavEnv, MapSpec, lidar_scan, map_set

DOWN, RIGHT, UP, LEFT = 0, 1, 2, 3
MIXED = [
    MapSpec("cul_de_sac", 4, 0),
    MapSpec("parallel_walls", 6, 90),
    MapSpec("cul_de_sac", 10, 180),
    MapSpec("parallel_walls", 2, 270),
    MapSpec("cul_de_sac", 7, 90, width=2),
]


def _act(env, td, actions):
    td["action"] = torch.as_tensor(actions, dtype=torch.int64).reshape(env.batch_size)
    td = env.step(td)
    return td, step_mdp(td)


@pytest.mark.parametrize("batch", [1, 8])
@pytest.mark.parametrize("cache", [True, False])
def test_check_env_specs_mixed_maps(batch, cache):
    env = GridNavEnv(MIXED, batch_size=[batch], seed=0, lidar_cache=cache, max_steps=30)
    check_env_specs(env, seed=None)
    td = env.rollout(40, break_when_any_done=False)
    assert td.batch_size == (batch, 40)
    spec = env.full_observation_spec
    for t in range(40):
        assert spec.is_in(td["next"][:, t].select(*env.observation_keys))
    assert env.full_reward_spec.is_in(td["next"][:, 0].select("reward"))


def test_canvas_padding_and_grid():
    env = GridNavEnv(MIXED, batch_size=[5], sampling="cycle", seed=0)
    h = max(s.shape[0] for s in MIXED)
    w = max(s.shape[1] for s in MIXED)
    assert env.canvas_shape == (h, w)
    grid = env.grid
    assert grid.shape == (5, h, w) and grid.dtype == torch.bool
    for i, spec in enumerate(MIXED):
        g, _, _ = spec.build()
        assert torch.equal(grid[i, : g.shape[0], : g.shape[1]], torch.as_tensor(g))
        assert grid[i, g.shape[0] :].all() and grid[i, :, g.shape[1] :].all()
    assert env.map_specs == MIXED


def test_reset_observation_matches_independent_computation():
    env = GridNavEnv(MIXED, batch_size=[5], sampling="cycle", seed=0)
    td = env.reset()
    for i, spec in enumerate(MIXED):
        _, start, goal = spec.build()
        assert td["position"][i].tolist() == list(start)
        assert td["goal"][i].tolist() == list(goal)
        assert td["obstacle_length"][i].item() == spec.length
        assert td["cul_de_sac"][i].item() == spec.cul_de_sac
        heading = math.atan2(start[0] - goal[0], start[1] - goal[1])
        assert td["goal_heading"][i].item() == pytest.approx(heading, abs=1e-6)
    assert torch.equal(td["lidar"], lidar_scan(env.grid, td["position"]))
    assert torch.equal(td["observation"], torch.cat([td["lidar"], td["goal_heading"]], -1))
    assert td["is_init"].all() and (td["step_count"] == 0).all()
    assert not td["done"].any()


def test_cached_and_traced_observations_agree_along_a_rollout():
    envs = [GridNavEnv(MIXED, batch_size=[6], seed=3, lidar_cache=c) for c in (True, False)]
    actions = torch.randint(4, (60, 6), generator=torch.Generator().manual_seed(0))
    tds = [env.reset() for env in envs]
    for t in range(60):
        outs = []
        grid = envs[0].grid  # the maps change only at a reset, after the step
        for k, env in enumerate(envs):
            tds[k]["action"] = actions[t]
            out, tds[k] = env.step_and_maybe_reset(tds[k])
            outs.append(out)
        assert torch.equal(outs[0]["next", "observation"], outs[1]["next", "observation"])
        assert torch.equal(outs[0]["next", "position"], outs[1]["next", "position"])
        nxt = outs[0]["next"]
        assert torch.equal(nxt["lidar"], lidar_scan(grid, nxt["position"]))


def test_moves_follow_the_action_convention():
    spec = MapSpec("cul_de_sac", 4, 0)
    _, start, _ = spec.build()
    env = GridNavEnv([spec], seed=0)
    td = env.reset()
    r, c = start
    for action, (dr, dc) in [(DOWN, (1, 0)), (RIGHT, (0, 1)), (UP, (-1, 0)), (LEFT, (0, -1))]:
        out, td = _act(env, td, [action])
        r, c = r + dr, c + dc
        assert out["next", "position"][0].tolist() == [r, c]
        assert out["next", "reward"].item() == 0.0 and not out["next", "done"].item()
        assert out["next", "step_count"].item() == td["step_count"].item()
        assert not out["next", "is_init"].item()


def test_collision_terminates_with_minus_one_and_the_robot_stays():
    spec = MapSpec("parallel_walls", 3, 0)
    grid, start, _ = spec.build()
    env = GridNavEnv([spec], seed=0)
    td = env.reset()
    free_above = next(k for k in range(1, 10) if grid[start[0] - k, start[1]]) - 1
    for _ in range(free_above):
        out, td = _act(env, td, [UP])
        assert out["next", "reward"].item() == 0.0 and not out["next", "done"].item()
    out, td = _act(env, td, [UP])  # into the border wall
    assert out["next", "reward"].item() == -1.0
    assert out["next", "terminated"].item() and out["next", "done"].item()
    assert not out["next", "truncated"].item()
    assert out["next", "position"][0].tolist() == [start[0] - free_above, start[1]]
    assert torch.equal(out["next", "position"], out["position"])


def test_reaching_the_goal_gives_plus_one():
    spec = MapSpec("parallel_walls", 5, 0)  # straight through the open corridor
    _, start, goal = spec.build()
    env = GridNavEnv([spec], seed=0)
    td = env.reset()
    rewards = []
    for _ in range(goal[1] - start[1]):
        out, td = _act(env, td, [RIGHT])
        rewards.append(out["next", "reward"].item())
    assert rewards == [0.0] * (len(rewards) - 1) + [1.0]
    assert out["next", "terminated"].item() and not out["next", "truncated"].item()
    assert out["next", "position"][0].tolist() == list(goal)


def test_cul_de_sac_end_is_a_collision():
    spec = MapSpec("cul_de_sac", 5, 0)
    env = GridNavEnv([spec], seed=0)
    td = env.reset()
    steps = spec.start_offset + spec.length  # to the last corridor cell
    for _ in range(steps - 1):
        out, td = _act(env, td, [RIGHT])
        assert out["next", "reward"].item() == 0.0
    out, td = _act(env, td, [RIGHT])
    assert out["next", "reward"].item() == -1.0


def test_truncation_at_max_steps_per_env():
    spec = MapSpec("cul_de_sac", 4, 0)
    env = GridNavEnv([spec], batch_size=[2], max_steps=[3, 5], seed=0)
    td = env.reset()
    history = []
    for t in range(5):
        out, td = _act(env, td, [UP, UP] if t % 2 == 0 else [DOWN, DOWN])
        history.append(out["next", "truncated"].squeeze(-1).tolist())
        assert not out["next", "terminated"].any()
        assert torch.equal(out["next", "done"], out["next", "truncated"])
        if t == 2:
            td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    assert history == [[False, False], [False, False], [True, False], [False, False],
                       [False, True]]


def test_partial_reset_leaves_other_envs_untouched():
    env = GridNavEnv("train", batch_size=[4], seed=1, max_steps=100)
    td = env.reset()
    # move every robot away from its start without colliding: up then down then up
    for a in (UP, DOWN, UP):
        _, td = _act(env, td, [a] * 4)
    before = td.clone()
    specs_before = env.map_specs
    mask = torch.tensor([[True], [False], [True], [False]])
    after = env.reset(td.clone().set("_reset", mask))
    for i in (1, 3):
        assert (after[i] == before[i].exclude("_reset")).all()
        assert env.map_specs[i] == specs_before[i]
    for i in (0, 2):
        _, start, _ = env.map_specs[i].build()
        assert after["position"][i].tolist() == list(start)
        assert after["step_count"][i].item() == 0 and after["is_init"][i].item()
    # stepping continues from the untouched state
    out, _ = _act(env, after, [DOWN] * 4)
    assert out["next", "step_count"].squeeze(-1).tolist() == [1, 4, 1, 4]


def test_auto_reset_in_rollout_restarts_at_the_start():
    spec = MapSpec("parallel_walls", 3, 0)
    _, start, _ = spec.build()
    env = GridNavEnv([spec], seed=0)
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.tensor([UP])
        out, td = env.step_and_maybe_reset(td)
    td["action"] = torch.tensor([UP])
    out, td = env.step_and_maybe_reset(td)  # the collision
    assert out["next", "done"].item()
    assert td["position"][0].tolist() == list(start) and td["is_init"].item()


def test_sampling_cycle_and_random():
    maps = map_set("train")[:6]
    env = GridNavEnv(maps, batch_size=[4], sampling="cycle", seed=0)
    assert env.map_specs == maps[:4]
    td = env.reset()
    env.reset(td.set("_reset", torch.tensor([[True], [True], [False], [False]])))
    assert env.map_specs == [maps[4], maps[5], maps[2], maps[3]]
    env = GridNavEnv(maps, batch_size=[256], seed=0)
    counts = np.bincount(env.map_index.numpy(), minlength=6)
    assert counts.min() > 20  # every map is drawn, roughly uniformly


def _rollout(seed, actions):
    env = GridNavEnv("train", batch_size=[8], seed=seed, max_steps=20)
    td = env.reset()
    steps = []
    for a in actions:
        td["action"] = a
        out, td = env.step_and_maybe_reset(td)
        steps.append(out.clone())
    return torch.stack(steps)


def test_seed_makes_rollouts_bit_identical():
    actions = torch.randint(4, (50, 8), generator=torch.Generator().manual_seed(1))
    a, b = _rollout(7, actions), _rollout(7, actions)
    assert (a == b).all()
    c = _rollout(8, actions)
    assert not torch.equal(a["obstacle_length"], c["obstacle_length"])
    env = GridNavEnv("train", batch_size=[8], seed=0)
    env.set_seed(7)
    first = env.reset()["position"]
    env.set_seed(7)
    assert torch.equal(env.reset()["position"], first)


@pytest.mark.parametrize(
    "action",
    [
        torch.tensor([[1], [2]]),  # [B, 1]
        torch.tensor([[1, 0], [0, 1]]),  # [B, 2]
        torch.tensor([1, 2], dtype=torch.int32),
        torch.tensor([1.0, 2.0]),
        torch.tensor([4, 0]),
        torch.tensor([0, -1]),
    ],
)
def test_bad_actions_raise_and_change_nothing(action):
    env = GridNavEnv(MIXED[:2], batch_size=[2], sampling="cycle", seed=0)
    td = env.reset()
    pos = env.position
    with pytest.raises(ValueError, match="action"):
        env.step(TensorDict({"action": action}, batch_size=[2]))
    assert torch.equal(env.position, pos)
    with pytest.raises(ValueError, match="action"):
        env.step(td.exclude("action"))


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="maps"):
        GridNavEnv([])
    with pytest.raises(ValueError, match="maps"):
        GridNavEnv([("cul_de_sac", 4, 0)])
    with pytest.raises(ValueError, match="name"):
        GridNavEnv("nope")
    with pytest.raises(ValueError, match="batch_size"):
        GridNavEnv(MIXED, batch_size=[2, 2])
    with pytest.raises(ValueError, match="max_steps"):
        GridNavEnv(MIXED, batch_size=[2], max_steps=[5])
    with pytest.raises(ValueError, match="max_steps"):
        GridNavEnv(MIXED, max_steps=0)
    with pytest.raises(ValueError, match="sampling"):
        GridNavEnv(MIXED, sampling="shuffle")


def test_readings_depend_only_on_the_cell_entering_and_leaving():
    # drive into a long cul-de-sac and back out; deep in the corridor the two kinds
    # look identical, and every cell reads the same on the way in and on the way out
    maps = [MapSpec("cul_de_sac", 12, 270), MapSpec("parallel_walls", 12, 270)]
    env = GridNavEnv(maps, batch_size=[2], sampling="cycle", seed=0)
    td = env.reset()
    first = maps[0].start_offset
    seen_in, seen_out = {}, {}
    for _ in range(first + 11):  # down (orientation 270), to the last corridor cell
        out, td = _act(env, td, [DOWN, DOWN])
        assert not out["next", "done"].any()
        seen_in[tuple(td["position"][0].tolist())] = td["observation"].clone()
    for _ in range(first + 11):
        out, td = _act(env, td, [UP, UP])
        assert not out["next", "done"].any()
        cell = tuple(td["position"][0].tolist())
        if cell in seen_in:
            seen_out[cell] = td["observation"].clone()
    assert len(seen_out) == len(seen_in) - 1
    for cell, obs in seen_out.items():
        assert torch.equal(obs, seen_in[cell])
    # more than 5 m from the corridor's ends, a cul-de-sac and parallel walls read the same
    corridor = sorted(seen_in)[first - 1 :]
    deep = corridor[5:-6]
    assert len(deep) >= 1
    for cell in deep:
        assert torch.equal(seen_in[cell][0], seen_in[cell][1])


def test_device_follows_the_argument():
    env = GridNavEnv(MIXED, batch_size=[2], device="cpu", seed=0)
    td = env.rollout(3)
    assert td.device == torch.device("cpu") and env.grid.device == torch.device("cpu")


def test_cached_map_lidar_equals_tracing_every_free_cell():
    from memnav_rl.envs.gridnav import _map_lidar

    for spec in [MapSpec(k, n, o, width=w) for k in ("cul_de_sac", "parallel_walls")
                 for n, w in ((3, 1), (8, 2)) for o in (0, 90, 180, 270)]:
        grid, _, _ = spec.build()
        free = torch.as_tensor(np.argwhere(~grid))
        traced = lidar_scan(torch.as_tensor(grid)[None].expand(len(free), -1, -1).contiguous(),
                            free)
        cached = torch.as_tensor(_map_lidar(spec)).reshape(*grid.shape, -1)
        assert torch.equal(cached[free[:, 0], free[:, 1]], traced), spec


def test_partial_step_advances_only_the_marked_envs():
    env = GridNavEnv(MIXED[:3], batch_size=[3], sampling="cycle", seed=0)
    td = env.reset()
    pos = env.position
    td["action"] = torch.tensor([UP, UP, UP])
    td["_step"] = torch.tensor([True, False, True])
    out = env.step(td)["next"]
    assert out["position"][1].tolist() == pos[1].tolist()
    assert out["step_count"].squeeze(-1).tolist() == [1, 0, 1]
    assert out["reward"][1].item() == 0.0 and not out["done"][1].item()
    assert out["position"][0].tolist() == [pos[0, 0].item() - 1, pos[0, 1].item()]


@pytest.mark.parametrize("orientation", [0, 90, 180, 270])
def test_corridor_readings_same_entering_and_leaving_every_kind_and_length(orientation):
    maps = [MapSpec(k, n, orientation) for k in ("cul_de_sac", "parallel_walls")
            for n in (1, 2, 5, 11)]
    env = GridNavEnv(maps, batch_size=[len(maps)], sampling="cycle", seed=0)
    forward = {0: RIGHT, 90: UP, 180: LEFT, 270: DOWN}[orientation]
    backward = {RIGHT: LEFT, LEFT: RIGHT, UP: DOWN, DOWN: UP}[forward]
    depth = torch.tensor([s.start_offset + s.length - 1 for s in maps])  # to the last cell
    td = env.reset()
    seen = [{} for _ in maps]
    for phase, action in enumerate((forward, backward)):
        for t in range(int(depth.max())):
            td["action"] = torch.full((len(maps),), action)
            td["_step"] = t < depth
            out = env.step(td)
            assert not out["next", "done"].any()
            td = step_mdp(out)
            for i in torch.nonzero(t < depth).flatten().tolist():
                cell = tuple(td["position"][i].tolist())
                if phase == 0:
                    seen[i][cell] = td["observation"][i].clone()
                elif cell in seen[i]:
                    assert torch.equal(td["observation"][i], seen[i][cell]), (maps[i], cell)
    # the walk went all the way in: the deepest cell is walled on both sides
    for i, spec in enumerate(maps):
        grid, start, goal = spec.build()
        assert len(seen[i]) == int(depth[i])
        d = np.sign(np.subtract(goal, start))
        deepest = np.add(start, d * int(depth[i]))
        side = d[::-1]
        assert grid[tuple(deepest + side)] and grid[tuple(deepest - side)]
        assert tuple(deepest) in seen[i]


# ---------------------------------------------------------------- dtype: the env's dtype casts every float key, and only those
FLOATS = ("lidar", "goal_heading", "observation")


@pytest.mark.parametrize("cache", [True, False])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_dtype_casts_every_float_entry_and_only_that(dtype, cache):
    envs = [
        GridNavEnv(MIXED, batch_size=[5], seed=2, max_steps=30, lidar_cache=cache, dtype=dt)
        for dt in (torch.float32, dtype)
    ]
    assert envs[1].dtype == dtype
    check_env_specs(GridNavEnv(MIXED, batch_size=[5], lidar_cache=cache, dtype=dtype), seed=None)
    for key in FLOATS:
        assert envs[1].observation_spec[key].dtype == dtype
    assert envs[1].reward_spec.dtype == dtype
    assert envs[1].observation_spec["position"].dtype == torch.int64
    actions = torch.randint(4, (40, 5), generator=torch.Generator().manual_seed(1))
    tds = [env.reset() for env in envs]
    for t in range(40):
        for key in FLOATS:
            assert tds[1][key].dtype == dtype
            # the same readings as the float32 env, rounded once to the dtype
            assert torch.equal(tds[1][key], tds[0][key].to(dtype)), (t, key)
        assert torch.equal(tds[1]["position"], tds[0]["position"])
        outs = []
        for k, env in enumerate(envs):
            tds[k]["action"] = actions[t]
            out, tds[k] = env.step_and_maybe_reset(tds[k])
            outs.append(out["next"])
        assert outs[1]["reward"].dtype == dtype
        assert torch.equal(outs[1]["reward"], outs[0]["reward"].to(dtype))
        assert torch.equal(outs[1]["done"], outs[0]["done"])


def test_float64_policy_rolls_out_on_a_float64_env():
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from memnav_rl import make_policy

    torch.manual_seed(0)
    policy32 = make_policy("lstm")
    policy64 = make_policy("lstm")
    policy64.load_state_dict(policy32.state_dict())
    policy64 = policy64.to(torch.float64)
    rollouts = []
    for policy, dtype in ((policy32, torch.float32), (policy64, torch.float64)):
        env = GridNavEnv(MIXED, batch_size=[3], seed=4, max_steps=25, dtype=dtype)
        env = TransformedEnv(env, policy.make_tensordict_primer())
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            rollouts.append(env.rollout(30, policy, break_when_any_done=False))
    td32, td64 = rollouts
    assert td64["logits"].dtype == torch.float64
    assert td64["next", "recurrent_state_h"].dtype == torch.float64
    # the float64 policy computes what the float32 one does, to float32 rounding
    torch.testing.assert_close(td64["logits"], td32["logits"].double(), atol=1e-5, rtol=1e-5)
    assert torch.equal(td64["action"], td32["action"])
    assert torch.equal(td64["next", "position"], td32["next", "position"])


@pytest.mark.parametrize("bad", [torch.int64, torch.bool, torch.complex64, "float64", np.float64])
def test_dtype_must_be_a_floating_torch_dtype(bad):
    with pytest.raises(ValueError, match=r"dtype must be one of .*float64.* got"):
        GridNavEnv(MIXED, dtype=bad)


def test_non_integer_arguments_are_named():
    with pytest.raises(ValueError, match=r"max_steps must be an int >= 1 .* got 2\.5"):
        GridNavEnv(MIXED, max_steps=2.5)
    with pytest.raises(ValueError, match=r"max_steps must be an int >= 1 .* got '200'"):
        GridNavEnv(MIXED, max_steps="200")
    with pytest.raises(ValueError, match=r"seed must be None or an int, got 1\.5"):
        GridNavEnv(MIXED, seed=1.5)


def test_expert_labels_a_float64_env_as_a_float32_one():
    from torchrl.envs import TransformedEnv

    from memnav_rl.experts import AStarExpert

    rollouts = []
    for dtype in (torch.float32, torch.float64):
        torch.manual_seed(0)  # the rollout's random actions
        env = TransformedEnv(GridNavEnv(MIXED, batch_size=[5], seed=0, dtype=dtype), AStarExpert())
        rollouts.append(env.rollout(80, break_when_any_done=False))
    assert torch.equal(rollouts[0]["expert_action"], rollouts[1]["expert_action"])
    assert torch.equal(rollouts[0]["next", "position"], rollouts[1]["next", "position"])
