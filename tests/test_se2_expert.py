"""Tests of memnav_rl.experts.se2_expert: the SE(2) expert reaches the goal, maps correctly,
turns back from closed cul-de-sacs, and labels whatever drives."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from memnav_rl.envs import MapSpec, map_set
from memnav_rl.envs.se2 import SE2NavEnv, unicycle_step
from memnav_rl.experts.occupancy import FREE, OCCUPIED
from memnav_rl.experts.se2_expert import SE2Expert, SE2ExpertPolicy


def _drive(maps, action="continuous", max_steps=400, **env_kwargs):
    """Run the expert once on every map; return (outcome [M] in {1 success, -1 collision,
    0 timeout}, steps [M], the transformed env, the per-step poses [M, T, 3])."""
    env = TransformedEnv(
        SE2NavEnv(maps, batch_size=[len(maps)], sampling="cycle", seed=0, max_steps=max_steps,
                  action=action, **env_kwargs),
        SE2Expert(),
    )
    td = env.rollout(max_steps, SE2ExpertPolicy(action), break_when_any_done=False,
                     break_when_all_done=True)
    done = td["next", "done"].squeeze(-1)
    first = done.float().argmax(-1)
    reward = td["next", "reward"].squeeze(-1).gather(1, first[:, None]).squeeze(-1)
    outcome = torch.where(done.any(-1), reward, 0.0)
    return outcome, first + 1, env, td["next", "pose"]


@pytest.mark.parametrize("name", ["train", "interp"])
def test_expert_reaches_the_goal_on_every_train_and_interp_map(name):
    maps = map_set(name)
    outcome, steps, _, _ = _drive(maps)
    assert outcome.tolist() == [1.0] * len(maps)
    assert steps.max().item() < 200  # within the grid env's step budget


def test_expert_primitive_labels_also_reach_the_goal_on_the_interp_cul_de_sacs():
    maps = [m for m in map_set("interp") if m.cul_de_sac]
    outcome, _, _, _ = _drive(maps, action="primitives")
    assert outcome.tolist() == [1.0] * len(maps)


def test_expert_reaches_the_goal_on_extrap_maps_of_every_kind_and_size():
    """A slice of the extrapolation set (lengths 20 and 120, both kinds); the whole set is
    measured by benchmarks/se2_throughput.py --expert-rates."""
    maps = [m for m in map_set("extrap") if m.length in (20, 120)]
    outcome, _, _, _ = _drive(maps, max_steps=1200)
    assert outcome.tolist() == [1.0] * len(maps)


def test_expert_enters_a_closed_cul_de_sac_sees_its_end_and_turns_back():
    """Cul-de-sac of length 12 at orientation 0: the corridor spans x in [6, 18], closed at
    x = 18 (the far wall occupies [18, 19]). The expert drives in until the lidar (5 m)
    shows the closed end, then leaves by the opening and goes round."""
    spec = MapSpec("cul_de_sac", 12, 0)
    outcome, steps, _, pose = _drive([spec])
    assert outcome.item() == 1.0
    x, y = pose[0, : steps.item(), 0], pose[0, : steps.item(), 1]
    in_corridor = (x > 6) & (x < 18) & ((y - 4.5).abs() < 0.5)
    deepest = int(torch.where(in_corridor, x, 0.0).argmax())
    assert 18 - 5 - 0.5 <= x[deepest].item() < 18 - 0.25   # saw the end from <= 5 m
    out = deepest + int(torch.nonzero(x[deepest:] < 6)[0])  # back out through the opening
    assert (x[:out] < 18).all() and (x[out:] > 18).any()   # only then round the far end
    parallel = _drive([MapSpec("parallel_walls", 12, 0)])
    assert parallel[0].item() == 1.0 and parallel[1].item() < steps.item() / 2  # straight through


def test_expert_map_agrees_with_the_true_map_wherever_it_knows():
    maps = [m for m in map_set("train") if m.length in (4, 14)]
    _, _, env, _ = _drive(maps)
    occ = env.transform.occupancy.numpy()
    truth = env.base_env.grid.numpy()
    assert ((occ == OCCUPIED) <= truth).all()
    assert ((occ == FREE) <= ~truth).all()
    assert (occ == OCCUPIED).sum(axis=(1, 2)).min() > 10


def test_labels_follow_whoever_drives_with_partial_resets_and_stay_in_bounds():
    base = SE2NavEnv("train", batch_size=[8], seed=1, max_steps=30, start_heading="random")
    env = TransformedEnv(base, SE2Expert())
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    for _ in range(90):
        td["action"] = torch.rand(8, 2, generator=gen) * torch.tensor([base.v_max, 2 * base.w_max]) \
            - torch.tensor([0.0, base.w_max])
        _, td = env.step_and_maybe_reset(td)
        a = td["expert_action"]
        assert (a[:, 0] >= 0).all() and (a[:, 0] <= base.v_max + 1e-6).all()
        assert (a[:, 1].abs() <= base.w_max + 1e-6).all()
        assert td["expert_reachable"].all()
        assert ((td["expert_primitive"] >= 0) & (td["expert_primitive"] < 7)).all()
    occ = env.transform.occupancy.numpy()
    truth = base.grid.numpy()
    assert ((occ == OCCUPIED) <= truth).all() and ((occ == FREE) <= ~truth).all()


def test_first_label_drives_straight_at_a_goal_dead_ahead_and_turns_in_place_when_behind():
    spec = MapSpec("parallel_walls", 6, 0)
    env = TransformedEnv(SE2NavEnv([spec], batch_size=[1], seed=0), SE2Expert())
    td = env.reset()
    assert td["expert_action"].tolist() == [[1.0, 0.0]] and td["expert_primitive"].item() == 0
    # face away from the goal: turn in place by the largest rate (the bearing is ~pi)
    for _ in range(4):
        td["action"] = torch.tensor([[0.0, math.pi / 2]])
        td = env.step(td)["next"]
    v, w = td["expert_action"][0].tolist()
    assert v == 0.0 and abs(w) == pytest.approx(math.pi / 2)
    assert td["expert_primitive"].item() in (5, 6)


def test_expert_primitive_is_the_nearest_one_step_outcome():
    """Independent check of the primitive choice in open space (no known obstacle near):
    the primitive whose end pose minimises |dp|^2 + (0.5 dtheta)^2 against the continuous
    label's end pose."""
    base = SE2NavEnv([MapSpec("parallel_walls", 8, 90, margin=6)], batch_size=[1], seed=3,
                     start_heading="random", max_steps=400)
    env = TransformedEnv(base, SE2Expert())
    td = env.reset()
    checked = 0
    for _ in range(25):
        pose = td["pose"].double()
        v, w = td["expert_action"].double().unbind(-1)
        target = unicycle_step(pose, v, w, base.dt)
        prims = base.primitives.double()
        ends = unicycle_step(pose.expand(len(prims), 3), prims[:, 0], prims[:, 1], base.dt)
        dth = torch.remainder(ends[:, 2] - target[0, 2] + math.pi, 2 * math.pi) - math.pi
        cost = (ends[:, :2] - target[:, :2]).square().sum(-1) + (0.5 * dth).square()
        if cost.sort().values[1] - cost.min() > 1e-6:  # skip near-ties
            assert td["expert_primitive"].item() == int(cost.argmin())
            checked += 1
        td["action"] = td["expert_action"]
        td = env.step(td)["next"]
        if td["done"].item():
            break
    assert checked >= 10


def test_specs_of_the_transformed_env():
    env = TransformedEnv(SE2NavEnv("train", batch_size=[3], seed=0, start_heading="random"),
                         SE2Expert())
    check_env_specs(env, seed=0)


def test_misuse_raises_clear_errors():
    with pytest.raises(ValueError, match="lookahead"):
        SE2Expert(lookahead=0)
    with pytest.raises(ValueError, match="turn_angle"):
        SE2Expert(turn_angle=4.0)
    with pytest.raises(ValueError, match="inflation"):
        SE2Expert(inflation=-0.1)
    with pytest.raises(ValueError, match="action"):
        SE2ExpertPolicy("discrete")
    with pytest.raises(RuntimeError, match="append it"):
        SE2Expert()(TensorDict({}, batch_size=[1]))


def test_inflation_blocks_cells_whose_centre_is_near_an_obstacle():
    """inflation 0.6: a cell whose centre is 0.5 m from an obstacle's face is blocked, one
    at hypot(0.5, 0.5) = 0.71 m (diagonal) is not. With the default (0.25) only the
    obstacle itself. Checked through the expert's first plan on a tiny map."""
    from memnav_rl.experts.se2_expert import _block

    plan = np.zeros((5, 5), np.uint8)
    _block(plan, 2, 2, 0.6, np.array([0, 0, 5, 5]))
    blocked = np.argwhere(plan == OCCUPIED).tolist()
    assert blocked == [[1, 2], [2, 1], [2, 2], [2, 3], [3, 2]]
    plan[:] = 0
    _block(plan, 2, 2, 0.25, np.array([0, 0, 5, 5]))
    assert np.argwhere(plan == OCCUPIED).tolist() == [[2, 2]]


def test_primitive_labels_train_a_policy_with_the_unchanged_dagger_loss():
    """Cross-entropy DAgger applies unchanged to the primitive labels: an FF policy of
    make_policy (obs_dim 146, 7 actions) fitted to expert rollouts on a tiny budget; the
    loss falls and the accuracy rises above the majority label's share."""
    from memnav_rl.modules import make_policy
    from memnav_rl.objectives import DAggerLoss

    maps = [m for m in map_set("train") if m.length in (2, 8) and m.orientation in (0, 90)]
    env = TransformedEnv(
        SE2NavEnv(maps, batch_size=[len(maps)], sampling="cycle", seed=0, action="primitives"),
        SE2Expert(),
    )
    data = env.rollout(60, SE2ExpertPolicy("primitives"), break_when_any_done=False)
    torch.manual_seed(0)
    policy = make_policy("ff", obs_dim=146, num_actions=7)
    loss = DAggerLoss(policy, reduction="step")
    loss.set_keys(expert_action="expert_primitive")
    optim = torch.optim.Adam(policy.parameters(), lr=3e-3)
    history = []
    for _ in range(100):
        out = loss(data)
        optim.zero_grad()
        (out["loss_objective"] + out["loss_l2"]).backward()
        optim.step()
        history.append((out["loss_objective"].item(), out["accuracy"].item()))
    labels = data["expert_primitive"].flatten()
    majority = labels.bincount().max().item() / labels.numel()
    assert history[-1][0] < 0.5 * history[0][0]
    assert history[-1][1] > max(history[0][1], majority) + 0.1
