"""Tests for memnav_rl.objectives.dagger (DAggerLoss)."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import LSTMModule, set_recurrent_mode

from memnav_rl.objectives import DAggerLoss

OBS = 6


def _ff_policy(seed: int = 0) -> TensorDictModule:
    torch.manual_seed(seed)
    return TensorDictModule(torch.nn.Linear(OBS, 4), ["observation"], ["logits"])


def _lstm_policy(seed: int = 0) -> TensorDictSequential:
    torch.manual_seed(seed)
    lstm = LSTMModule(input_size=OBS, hidden_size=5, in_key="observation", out_key="features")
    head = TensorDictModule(torch.nn.Linear(5, 4), ["features"], ["logits"])
    return TensorDictSequential(lstm, head)


def _hand_ce(logits: torch.Tensor, target: torch.Tensor) -> float:
    """-log softmax(logits)[target] from the definition, in float64."""
    z = logits.double()
    return float(torch.logsumexp(z, -1) - z[target])


def test_ff_loss_equals_hand_computation_with_masking():
    policy = _ff_policy()
    obs = torch.randn(2, 3, OBS)
    target = torch.tensor([[0, 1, 2], [3, 3, 0]])
    reachable = torch.tensor([[True, False, True], [True, True, True]]).unsqueeze(-1)
    td = TensorDict(
        {"observation": obs, "expert_action": target, "expert_reachable": reachable}, [2, 3]
    )
    out = DAggerLoss(policy)(td).detach()
    w, b = policy.module.weight.detach(), policy.module.bias.detach()
    ces, hits = [], []
    for i in range(2):
        for t in range(3):
            if not reachable[i, t, 0]:
                continue
            z = obs[i, t] @ w.T + b
            ces.append(_hand_ce(z, target[i, t]))
            hits.append(int(z.argmax()) == int(target[i, t]))
    assert int(out["num_valid"]) == 5
    # default reduction: each learner's window summed (Algorithm 1), mean over the 2 learners
    assert float(out["loss_objective"]) == pytest.approx(sum(ces) / 2, rel=1e-5)
    per_step = DAggerLoss(policy, reduction="step")(td).detach()
    assert float(per_step["loss_objective"]) == pytest.approx(sum(ces) / 5, rel=1e-5)
    assert float(out["accuracy"]) == pytest.approx(sum(hits) / 5)
    assert float(out["loss_l2"]) == 0.0
    # The collector's padding mask removes steps too.
    td.set(("collector", "mask"), torch.tensor([[True, True, True], [False, True, True]]))
    out2 = DAggerLoss(policy, reduction="step")(td).detach()
    keep = [c for c, (i, t) in zip(ces, [(0, 0), (0, 2), (1, 0), (1, 1), (1, 2)]) if (i, t) != (1, 0)]
    assert int(out2["num_valid"]) == 4
    assert float(out2["loss_objective"]) == pytest.approx(sum(keep) / 4, rel=1e-5)


def test_recurrent_loss_restarts_from_the_stored_window_state():
    """Logits are recomputed step by step from the state stored at the window start,
    and the state is reset where ``is_init`` marks a new episode inside the window."""
    policy = _lstm_policy()
    B, T = 2, 4
    obs = torch.randn(B, T, OBS)
    h0, c0 = torch.randn(B, 1, 5), torch.randn(B, 1, 5)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[1, 2] = True  # env 1 starts a new episode at t = 2
    target = torch.randint(4, (B, T))
    td = TensorDict(
        {
            "observation": obs,
            "expert_action": target,
            "is_init": is_init,
            # the collector stores each step's incoming state; only the state at t = 0 and
            # at a reset (zeros, written by the primer) may be used: fill the rest with junk
            "recurrent_state_h": torch.randn(B, T, 1, 5),
            "recurrent_state_c": torch.randn(B, T, 1, 5),
        },
        [B, T],
    )
    td["recurrent_state_h"][:, 0] = h0
    td["recurrent_state_c"][:, 0] = c0
    td["recurrent_state_h"][1, 2] = 0.0
    td["recurrent_state_c"][1, 2] = 0.0
    out = DAggerLoss(policy)(td).detach()

    lstm = policy[0].lstm
    head = policy[1].module
    ces = []
    with torch.no_grad():
        for i in range(B):
            h, c = h0[i].unsqueeze(1).clone(), c0[i].unsqueeze(1).clone()
            for t in range(T):
                if is_init[i, t, 0]:
                    h, c = torch.zeros_like(h), torch.zeros_like(c)
                y, (h, c) = lstm(obs[i, t].view(1, 1, OBS), (h, c))
                ces.append(_hand_ce(head(y.view(5)), target[i, t]))
    assert float(out["loss_objective"]) == pytest.approx(sum(ces) / B, rel=1e-5)

    # Starting from zeros instead would give another number: the stored state is used.
    td_zero = td.clone()
    td_zero["recurrent_state_h"].zero_()
    td_zero["recurrent_state_c"].zero_()
    assert float(DAggerLoss(policy)(td_zero)["loss_objective"].detach()) != pytest.approx(
        float(out["loss_objective"]), rel=1e-4
    )


def test_gradients_reach_only_the_policy_parameters_on_the_logits_path():
    policy = _lstm_policy()
    unused = TensorDictModule(torch.nn.Linear(5, 1), ["features"], ["value"])
    net = TensorDictSequential(policy, unused)  # a head the objective does not use
    B, T = 3, 5
    h0 = torch.randn(B, T, 1, 5, requires_grad=True)
    td = TensorDict(
        {
            "observation": torch.randn(B, T, OBS),
            "expert_action": torch.randint(4, (B, T)),
            "is_init": torch.zeros(B, T, 1, dtype=torch.bool),
            "recurrent_state_h": h0,
            "recurrent_state_c": torch.zeros(B, T, 1, 5),
        },
        [B, T],
    )
    out = DAggerLoss(net)(td)
    (out["loss_objective"] + out["loss_l2"]).backward()
    for name, p in policy.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for p in unused.parameters():
        assert p.grad is None
    assert not out["accuracy"].requires_grad


def test_explicit_l2_group_adds_lambda_sum_of_squares_and_its_gradient():
    policy = _lstm_policy()
    group = list(policy[0].parameters())  # the LSTM only
    loss = DAggerLoss(policy, l2_lambda=0.1, l2_params=group, l2_norm="sum")
    td = TensorDict(
        {
            "observation": torch.randn(1, 2, OBS),
            "expert_action": torch.zeros(1, 2, dtype=torch.long),
            "is_init": torch.ones(1, 2, 1, dtype=torch.bool),
        },
        [1, 2],
    )
    out = loss(td)
    assert float(out["loss_l2"].detach()) > 0
    expected = 0.1 * sum(float(p.detach().double().pow(2).sum()) for p in group)
    assert float(out["loss_l2"].detach()) == pytest.approx(expected, rel=1e-5)
    out["loss_l2"].backward()
    for p in group:
        torch.testing.assert_close(p.grad, 0.2 * p.detach())
    for p in policy[1].parameters():
        assert p.grad is None


def test_argument_errors_name_the_argument():
    policy = _ff_policy()
    with pytest.raises(ValueError, match="l2_lambda"):
        DAggerLoss(policy, l2_lambda=-1.0)
    with pytest.raises(ValueError, match="reduction must be one of"):
        DAggerLoss(policy, reduction="sum")
    with pytest.raises(ValueError, match=r"l2_lambda=0\.5 needs parameters"):
        DAggerLoss(policy, l2_lambda=0.5)
    with pytest.raises(ValueError, match="not parameters of the policy"):
        DAggerLoss(policy, l2_lambda=0.5, l2_params=[torch.nn.Parameter(torch.ones(2))])
    loss = DAggerLoss(policy)
    td = TensorDict(
        {"observation": torch.randn(2, OBS), "expert_action": torch.zeros(2)}, [2]
    )
    with pytest.raises(TypeError, match="integer actions"):
        loss(td)


def test_loss_runs_in_recurrent_mode_and_uniform_logits_give_log4():
    policy = TensorDictModule(torch.nn.Linear(OBS, 4), ["observation"], ["logits"])
    torch.nn.init.zeros_(policy.module.weight)
    torch.nn.init.zeros_(policy.module.bias)
    td = TensorDict(
        {"observation": torch.randn(4, 5, OBS), "expert_action": torch.randint(4, (4, 5))}, [4, 5]
    )
    seen = {}

    def probe(module, args):
        from torchrl.modules.tensordict_module.rnn import recurrent_mode

        seen["recurrent"] = recurrent_mode()

    policy.register_forward_pre_hook(probe)
    with set_recurrent_mode(False):
        out = DAggerLoss(policy)(td).detach()
    assert seen["recurrent"] is True
    assert float(out["loss_objective"]) == pytest.approx(5 * math.log(4), rel=1e-6)


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc", "dnc_reg"])
def test_l2_term_appears_for_dnc_reg_only(arch):
    from memnav_rl.modules import make_policy

    torch.manual_seed(0)
    policy = make_policy(arch, hidden=16, **({"memory_size": 8, "word_size": 4} if "dnc" in arch else {}))
    B, T = 2, 3
    td = TensorDict(
        {
            "observation": torch.randn(B, T, 145),
            "expert_action": torch.randint(4, (B, T)),
            "is_init": torch.zeros(B, T, 1, dtype=torch.bool),
        },
        [B, T],
    )
    td["is_init"][:, 0] = True
    primer = policy.make_tensordict_primer()
    for key, spec in primer.primers.items(True, True):
        td.set(key, spec.zero((B, T)))
    loss = DAggerLoss(policy)
    out = loss(td)
    group = loss.l2_parameters()
    if arch != "dnc_reg":
        assert group == [] and float(out["loss_l2"].detach()) == 0.0
        return
    # by default lambda = 0.1 times the mean square over exactly the policy's declared group
    declared = {id(p) for p in policy.regularized_parameters()}
    assert {id(p) for p in group} == declared and len(group) > 0
    n = sum(p.numel() for p in group)
    expected = 0.1 * sum(float(p.detach().double().pow(2).sum()) for p in group) / n
    assert loss.l2_norm == "mean"
    assert float(out["loss_l2"].detach()) == pytest.approx(expected, rel=1e-5)
    policy.zero_grad()
    out["loss_l2"].backward()
    for p in policy.parameters():
        if id(p) in declared:
            torch.testing.assert_close(p.grad, 0.2 * p.detach() / n)
        else:
            assert p.grad is None or p.grad.abs().sum() == 0


@pytest.mark.parametrize(
    "norm, scale", [("sum", lambda s, n: s), ("half_sum", lambda s, n: s / 2), ("mean", lambda s, n: s / n)]
)
def test_l2_normalisations_against_a_hand_sum(norm, scale):
    """lambda * sum theta^2, its half, and the mean over the group's scalars."""
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 4)
    policy = TensorDictModule(net, ["observation"], ["logits"])
    loss = DAggerLoss(policy, l2_lambda=0.1, l2_params=[net.weight], l2_norm=norm)
    hand = sum(float(w) ** 2 for w in net.weight.detach().flatten().tolist())
    assert float(loss.l2_penalty()) == pytest.approx(0.1 * scale(hand, 12), rel=1e-6)
    with pytest.raises(ValueError, match=r"l2_norm must be one of \('sum', 'half_sum', 'mean'\), got 'l1'"):
        DAggerLoss(policy, l2_lambda=0.1, l2_params=[net.weight], l2_norm="l1")


# --- slim storage: only each window's start state is collected (WindowStateCollector) -------


# --------------------------------------------------------------------------- continuous
class _GaussianHead(torch.nn.Module):
    """``observation -> (loc, scale)`` with a state-independent log-std, as the policy's head."""

    def __init__(self) -> None:
        super().__init__()
        self.linear = torch.nn.Linear(OBS, 2)
        self.log_std = torch.nn.Parameter(torch.tensor([-0.3, 0.4]))

    def forward(self, obs):
        loc = self.linear(obs)
        return loc, self.log_std.exp().expand_as(loc)


def _continuous_window():
    torch.manual_seed(3)
    obs = torch.randn(2, 3, OBS)
    target = torch.randn(2, 3, 2)
    target[1, 2] = float("nan")  # an unreachable step's label need not even be finite
    reachable = torch.tensor([[True, False, True], [True, True, False]]).unsqueeze(-1)
    return TensorDict(
        {"observation": obs, "expert_action": target, "expert_reachable": reachable}, [2, 3]
    )


@pytest.mark.parametrize("reduction", ["window", "step"])
def test_gaussian_nll_equals_hand_computation_with_masking(reduction):
    torch.manual_seed(0)
    head = _GaussianHead()
    policy = TensorDictModule(head, ["observation"], ["loc", "scale"])
    td = _continuous_window()
    out = DAggerLoss(policy, objective="gaussian_nll", reduction=reduction)(td)
    loc = head.linear(td["observation"]).detach().double()
    std = head.log_std.detach().double().exp()
    valid = [(0, 0), (0, 2), (1, 0), (1, 1)]
    total = 0.0
    for b, t in valid:
        for i in range(2):
            a, m, s = float(td["expert_action"][b, t, i]), float(loc[b, t, i]), float(std[i])
            # the Gaussian density written out: -log( exp(-(a-m)^2 / 2s^2) / (s sqrt(2 pi)) )
            total += -math.log(math.exp(-((a - m) ** 2) / (2 * s * s)) / (s * math.sqrt(2 * math.pi)))
    expected = total / (2 if reduction == "window" else len(valid))
    assert float(out["loss_objective"]) == pytest.approx(expected, rel=1e-5)
    assert int(out["num_valid"]) == 4
    err = sum(abs(float(td["expert_action"][b, t, i]) - float(loc[b, t, i]))
              for b, t in valid for i in range(2)) / 8
    assert float(out["action_error"]) == pytest.approx(err, rel=1e-5)
    assert math.isfinite(float(out["loss_objective"]))


def test_gaussian_nll_gradient_of_log_std_is_one_minus_squared_z_score():
    """d/d log s of sum [(a-m)^2/(2 s^2) + log s] is sum (1 - (a-m)^2/s^2): the scale learns
    the residual error (zero gradient where s^2 equals the mean squared residual)."""
    torch.manual_seed(0)
    head = _GaussianHead()
    policy = TensorDictModule(head, ["observation"], ["loc", "scale"])
    td = _continuous_window()
    out = DAggerLoss(policy, objective="gaussian_nll", reduction="step")(td)
    out["loss_objective"].backward()
    loc = head.linear(td["observation"]).detach()
    std = head.log_std.detach().exp()
    valid = torch.tensor([[True, False, True], [True, True, False]])
    z2 = ((td["expert_action"] - loc) / std)[valid].pow(2)  # [4, 2]
    expected = (1 - z2).sum(0) / 4
    torch.testing.assert_close(head.log_std.grad, expected, rtol=1e-5, atol=1e-6)


def test_mse_equals_hand_computation_and_accuracy_counts_steps_within_tolerance():
    loc = torch.tensor([[[0.5, 0.0], [0.9, 1.0], [0.2, -0.3]]])
    policy = TensorDictModule(lambda x: loc.clone(), ["observation"], ["loc"])
    target = torch.tensor([[[0.55, 0.05], [0.9, 0.7], [0.2, -0.3]]])
    td = TensorDict({"observation": torch.zeros(1, 3, OBS), "expert_action": target}, [1, 3])
    out = DAggerLoss(policy, objective="mse", accuracy_tolerance=0.1)(td)
    hand = ((0.05**2 + 0.05**2) / 2 + (0.0 + 0.3**2) / 2 + 0.0) / 1  # window: sum over T, 1 learner
    assert float(out["loss_objective"]) == pytest.approx(hand, rel=1e-5)
    assert float(out["accuracy"]) == pytest.approx(2 / 3)  # the middle step is 0.3 rad/s off
    per_dim = DAggerLoss(policy, objective="mse", accuracy_tolerance=[0.1, 0.5])(td)
    assert float(per_dim["accuracy"]) == pytest.approx(1.0)


def test_continuous_objective_errors_name_the_argument():
    policy = TensorDictModule(torch.nn.Linear(OBS, 2), ["observation"], ["loc"])
    with pytest.raises(ValueError, match=r"objective must be one of .*'huber'"):
        DAggerLoss(policy, objective="huber")
    with pytest.raises(ValueError, match=r"accuracy_tolerance .* got -1"):
        DAggerLoss(policy, objective="mse", accuracy_tolerance=-1)
    ints = TensorDict({"observation": torch.zeros(1, 2, OBS),
                       "expert_action": torch.zeros(1, 2, dtype=torch.long)}, [1, 2])
    with pytest.raises(TypeError, match="float actions"):
        DAggerLoss(policy, objective="mse")(ints)
    floats = TensorDict({"observation": torch.zeros(1, 2, OBS),
                         "expert_action": torch.zeros(1, 2, 2)}, [1, 2])
    with pytest.raises(TypeError, match="objective='gaussian_nll', 'mse' or 'mixture_nll'"):
        DAggerLoss(_ff_policy())(floats)
    with pytest.raises(KeyError, match="'scale'"):
        DAggerLoss(policy, objective="gaussian_nll")(floats)
