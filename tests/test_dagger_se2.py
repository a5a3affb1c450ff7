"""DAgger on the SE(2) robot learns on a tiny budget, for both action interfaces.

The trainer runs in this process (``mode="single"``) with the expert driving (``beta = 1``,
so the data are stationary) on four cul-de-sacs. Before and after training, the policy is
scored on a held-out set of expert steps (the same maps, another seed: one window of
``[8, 120]`` steps) with the loss itself: the loss must fall and the accuracy (same
primitive, or ``(v, ω)`` within 0.1 in both components) rise. ``(v, ω)`` is fitted by
the Gaussian head and by the mixture head (``"mixture"``: the same env, K = 3; its accuracy
and error are the greedy action's). One window of 40 steps is too correlated to be a
measure, so the trainer's own per-update figures are not used.
"""

import functools
import math

import pytest
import torch
from torchrl.envs import TransformedEnv

from memnav_rl.envs import MapSpec, SE2NavEnv
from memnav_rl.experts import SE2Expert, SE2ExpertPolicy
from memnav_rl.modules import make_policy
from memnav_rl.objectives import DAggerLoss
from memnav_rl.trainers import AsyncDAgger

MAPS = [MapSpec("cul_de_sac", n, o) for n, o in ((4, 0), (6, 90), (8, 180), (10, 270))]


def _env(action: str, seed: int | None = None) -> TransformedEnv:
    env = SE2NavEnv(MAPS, batch_size=[8], max_steps=200, action=action, seed=seed,
                    start_heading="random")
    return TransformedEnv(env, SE2Expert())


def _held_out(action: str):
    env = _env(action, seed=123)
    torch.manual_seed(123)
    data = env.rollout(120, SE2ExpertPolicy(action), break_when_any_done=False)
    env.close()
    return data


def _score(loss: DAggerLoss, data) -> tuple[float, float, float]:
    with torch.no_grad():
        out = loss(data)
    error = float(out["action_error"]) if "action_error" in out.keys() else math.nan
    return float(out["loss_objective"]), float(out["accuracy"]), error


def _train(action: str, updates: int = 60):
    torch.manual_seed(0)
    if action == "primitives":
        policy = make_policy("ff", obs_dim=146, num_actions=7, hidden=64)
        loss = DAggerLoss(policy)
        loss.set_keys(expert_action="expert_primitive")
    else:
        head = {"continuous_head": "mixture", "components": 3} if action == "mixture" else {}
        policy = make_policy("ff", obs_dim=146, num_actions=2, hidden=64, action="continuous",
                             action_low=[0.0, -math.pi / 2], action_high=[1.0, math.pi / 2],
                             **head)
        loss = DAggerLoss(policy, objective=f"{'mixture' if head else 'gaussian'}_nll")
        action = "continuous"  # the env's interface, whichever head
    data = _held_out(action)
    before = _score(loss, data)
    trainer = AsyncDAgger(
        policy, functools.partial(_env, action), mode="single", frames_per_batch=40,
        total_frames=40 * updates, loss_module=loss, beta=1.0, progress_bar=False,
        optimizer=torch.optim.Adam(policy.parameters(), lr=3e-3), seed=0,
    )
    trainer.train()
    return before, _score(loss, data), trainer.history


@pytest.mark.parametrize("action", ["primitives", "continuous", "mixture"])
def test_dagger_on_se2_lowers_the_loss_and_raises_the_accuracy(action):
    (loss_before, acc_before, err_before), (loss_after, acc_after, err_after), history = (
        _train(action)
    )
    assert len(history) == 60 and all(h["expert_acted"] == 1.0 for h in history)
    assert loss_after < loss_before - 0.3 * abs(loss_before), (loss_before, loss_after)
    assert acc_after > acc_before + 0.1, (acc_before, acc_after)
    if action == "continuous":  # the mean action's |a - a_expert|, m/s and rad/s
        assert err_after < 0.7 * err_before, (err_before, err_after)
    if action == "mixture":
        # the greedy action is one component's mean, on a mode: where it picks the wrong
        # mode it errs by a whole mode's distance (|Δv| = v_max), so its mean error falls
        # less than a Gaussian's and its agreement (within 0.1) is the figure to watch
        assert acc_after > acc_before + 0.3, (acc_before, acc_after)
        assert err_after < 0.8 * err_before, (err_before, err_after)
