"""memnav_rl.modules.mixture: the mixture head, its distribution and its DAgger objective.

The log-likelihood is checked against torch's own ``MixtureSameFamily`` and a float64 loop;
``K = 1`` against the Gaussian NLL bit for bit; the greedy and sampled actions against
hand-built heads; and a toy bimodal fit shows the point of the head: the mixture's greedy
action lands on a mode where the single Gaussian's lands between the two.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memnav_rl.modules import make_policy
from memnav_rl.modules.mixture import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ClampedMixture,
    diagonal_gaussian_nll,
    greedy_component_mean,
    mixture_log_prob,
)
from memnav_rl.objectives import DAggerLoss

OBS = 6
LOW, HIGH = [0.0, -1.5], [1.0, 1.5]


def _random_mixture(batch, k, a, seed):
    gen = torch.Generator().manual_seed(seed)
    logits = 2 * torch.randn(*batch, k, generator=gen, dtype=torch.float64)
    loc = torch.randn(*batch, k, a, generator=gen, dtype=torch.float64)
    scale = 0.05 + torch.rand(*batch, k, a, generator=gen, dtype=torch.float64)
    value = torch.randn(*batch, a, generator=gen, dtype=torch.float64)
    return logits, loc, scale, value


def _torch_mixture(logits, loc, scale):
    return torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(loc, scale), 1),
    )


@pytest.mark.parametrize("batch, k, a, seed", [((7,), 1, 2, 0), ((3, 4), 3, 2, 1), ((5,), 6, 3, 2)])
def test_log_likelihood_equals_torchs_mixture_and_a_hand_loop(batch, k, a, seed):
    logits, loc, scale, value = _random_mixture(batch, k, a, seed)
    ours = mixture_log_prob(logits, loc, scale, value)
    torch.testing.assert_close(ours, _torch_mixture(logits, loc, scale).log_prob(value),
                               rtol=1e-12, atol=1e-12)
    # the density written out, one sample at a time, without log-sum-exp
    flat = [t.reshape(-1, *t.shape[len(batch):]) for t in (logits, loc, scale, value)]
    for n, (lg, m, s, x) in enumerate(zip(*flat)):
        weights = [math.exp(float(v)) for v in lg]
        density = sum(
            w / sum(weights) * math.prod(
                math.exp(-((float(x[i]) - float(m[j, i])) ** 2) / (2 * float(s[j, i]) ** 2))
                / (float(s[j, i]) * math.sqrt(2 * math.pi)) for i in range(a))
            for j, w in enumerate(weights))
        assert float(ours.reshape(-1)[n]) == pytest.approx(math.log(density), rel=1e-9, abs=1e-9)
    # the distribution the policy samples from scores actions the same way
    dist = ClampedMixture(logits, loc, scale, low=-10 * torch.ones(a), high=10 * torch.ones(a))
    torch.testing.assert_close(dist.log_prob(value), ours, rtol=0, atol=0)


def _window(k, seed=3):
    """A [2, 3] window with a head's outputs in the data (an identity 'policy' copies them):
    two steps unreachable, one with a NaN label."""
    logits, loc, scale, _ = _random_mixture((2, 3), k, 2, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    target = torch.rand(2, 3, 2, generator=gen)
    target[1, 2] = float("nan")  # an unreachable step's label need not even be finite
    reachable = torch.tensor([[True, False, True], [True, True, False]]).unsqueeze(-1)
    return TensorDict({"observation": torch.zeros(2, 3, OBS), "expert_action": target,
                       "expert_reachable": reachable, "head_logits": logits.float(),
                       "head_loc": loc.float(), "head_scale": scale.float()}, [2, 3])


class _Copy(torch.nn.Module):
    """The 'policy' of the loss tests: its outputs are the window's ``head_*`` entries, as
    leaves that collect gradients."""

    def forward(self, logits, loc, scale):
        self.outputs = [t.clone().requires_grad_(True) for t in (logits, loc, scale)]
        return tuple(self.outputs)


def _loss(objective, keys=("logits", "loc", "scale"), **kw):
    copy = _Copy()
    policy = TensorDictModule(copy, ["head_logits", "head_loc", "head_scale"], list(keys))
    return DAggerLoss(policy, objective=objective, **kw), copy


@pytest.mark.parametrize("reduction", ["window", "step"])
def test_the_loss_is_the_masked_negative_log_likelihood_and_scores_the_greedy_action(reduction):
    td = _window(k=3)
    loss, _ = _loss("mixture_nll", reduction=reduction, accuracy_tolerance=0.5)
    out = loss(td).detach()
    valid = [(0, 0), (0, 2), (1, 0), (1, 1)]
    dist = _torch_mixture(td["head_logits"].double(), td["head_loc"].double(),
                          td["head_scale"].double())
    log_p = dist.log_prob(td["expert_action"].double().nan_to_num())
    total = -sum(float(log_p[b, t]) for b, t in valid)
    assert float(out["loss_objective"]) == pytest.approx(
        total / (2 if reduction == "window" else 4), rel=1e-5)
    assert int(out["num_valid"]) == 4 and math.isfinite(float(out["loss_objective"]))
    # the metrics are those of the most probable component's mean, found here by a loop
    errors, close = [], 0
    for b, t in valid:
        best = max(range(3), key=lambda j: float(td["head_logits"][b, t, j]))
        diff = (td["head_loc"][b, t, best] - td["expert_action"][b, t]).abs()
        errors += diff.tolist()
        close += bool((diff <= 0.5).all())
    assert float(out["action_error"]) == pytest.approx(sum(errors) / 8, rel=1e-5)
    assert float(out["accuracy"]) == pytest.approx(close / 4)


def test_one_component_is_exactly_the_gaussian_nll_and_its_gradients():
    td = _window(k=1)
    mixture, m_copy = _loss("mixture_nll")
    gaussian, g_copy = _loss("gaussian_nll", keys=("unused", "loc", "scale"))
    squeezed = td.clone()
    squeezed["head_loc"] = td["head_loc"][..., 0, :]
    squeezed["head_scale"] = td["head_scale"][..., 0, :]
    out_m, out_g = mixture(td), gaussian(squeezed)
    for key in ("loss_objective", "accuracy", "action_error", "num_valid"):
        assert torch.equal(out_m[key], out_g[key]), key
    out_m["loss_objective"].backward()
    out_g["loss_objective"].backward()
    for i in (1, 2):  # loc, scale: the same gradients, to the last bit
        assert torch.equal(m_copy.outputs[i].grad[..., 0, :], g_copy.outputs[i].grad)
    # one component's weight is 1 whatever its logit: no gradient reaches it
    assert torch.equal(m_copy.outputs[0].grad, torch.zeros_like(m_copy.outputs[0].grad))


def _hand_built(logits, means, log_std=-1.0, **kw):
    """An FF mixture policy whose head ignores the features: zero weights, and biases that
    put component k's logit at ``logits[k]``, its mean at ``means[k]`` and its log-std at
    ``log_std`` (a float, or [K, 2]; in half-ranges)."""
    k = len(logits)
    policy = make_policy("ff", obs_dim=OBS, num_actions=2, hidden=8, action="continuous",
                         continuous_head="mixture", components=k, action_low=LOW,
                         action_high=HIGH, **kw)
    head = policy.module[0][-1].module
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    unit = (torch.tensor(means) - (high + low) / 2) / ((high - low) / 2)
    fraction = (torch.tensor(log_std).expand(k, 2) - LOG_STD_MIN) / (LOG_STD_MAX - LOG_STD_MIN)
    with torch.no_grad():
        for layer in (head.logits, head.loc, head.log_std):
            layer.weight.zero_()
        head.logits.bias.copy_(torch.tensor(logits))
        head.loc.bias.copy_(torch.atanh(unit).reshape(-1))
        head.log_std.bias.copy_(torch.log(fraction / (1 - fraction)).reshape(-1))
    return policy


def test_the_greedy_action_is_the_most_probable_components_mean():
    means = [[0.9, 0.0], [0.05, 1.2], [0.5, -1.0]]
    policy = _hand_built([0.1, 2.0, 1.9], means)
    obs = TensorDict({"observation": torch.randn(4, OBS)}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        out = policy(obs.clone())
    torch.testing.assert_close(out["action"], torch.tensor(means[1]).expand(4, 2))
    torch.testing.assert_close(out["loc"], torch.tensor(means).expand(4, 3, 2))
    mixture_mean = (torch.softmax(torch.tensor([0.1, 2.0, 1.9]), 0)[:, None]
                    * torch.tensor(means)).sum(0)
    assert float((out["action"][0] - mixture_mean).abs().max()) > 0.3  # not the mixture mean
    # ties go to the lowest index; the helper agrees with the distribution on hand values
    tie = greedy_component_mean(torch.tensor([1.0, 3.0, 3.0]), torch.tensor(means))
    assert torch.equal(tie, torch.tensor(means)[1])
    dist = ClampedMixture(torch.tensor([5.0, 0.0]), torch.tensor([[3.0, 0.0], [0.5, 0.5]]),
                          torch.ones(2, 2), low=torch.tensor([0.0, 0.0]), high=torch.ones(2))
    assert dist.deterministic_sample.tolist() == [1.0, 0.0]  # clipped to the box
    assert dist.mode.tolist() == [1.0, 0.0]


def test_a_sampled_action_draws_a_component_then_its_gaussian_inside_the_box():
    # component 0 (weight 0.2) at the box's middle, tight; component 1 (weight 0.8) near v's
    # upper bound, wide enough in v that its draws are clipped there
    means = [[0.5, -0.6], [0.9, 0.6]]
    policy = _hand_built([math.log(0.2), math.log(0.8)], means,
                         log_std=[[-2.9, -2.9], [-1.5, -2.9]], return_log_prob=True)
    n = 20000
    obs = TensorDict({"observation": torch.zeros(n, OBS)}, [n])
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        out = policy(obs)
    a, scale = out["action"], out["scale"][0]
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    assert bool(((a >= low) & (a <= high)).all())
    # which component drew is told by the sign of ω: the components' ω are 7 scales off 0
    first = a[:, 1] < 0
    assert float(first.float().mean()) == pytest.approx(0.2, abs=0.01)
    for k, rows in ((0, first), (1, ~first)):
        inner = a[rows, 1]  # ω is never clipped here: each component's own Gaussian
        assert float(inner.mean()) == pytest.approx(means[k][1], abs=0.01)
        assert float(inner.std()) == pytest.approx(float(scale[k, 1]), rel=0.05)
    normal_v = torch.distributions.Normal(torch.tensor(means[1][0]), scale[1, 0])
    clipped = float((a[~first, 0] == HIGH[0]).float().mean())
    assert clipped == pytest.approx(1 - float(normal_v.cdf(torch.tensor(HIGH[0]))), abs=0.015)
    expected = mixture_log_prob(out["logits"], out["loc"], out["scale"], a)
    torch.testing.assert_close(out["action_log_prob"], expected)


def _bimodal_fit(continuous_head, steps=300):
    """Fit one head to targets that are (1, 0) for half the steps and (0, 1) for the
    other half, from one and the same observation: the best Gaussian is their average."""
    torch.manual_seed(0)
    kw = {"continuous_head": "mixture", "components": 3} if continuous_head == "mixture" else {}
    policy = make_policy("ff", obs_dim=OBS, num_actions=2, hidden=32, action="continuous",
                         action_low=[-0.5, -0.5], action_high=[1.5, 1.5], **kw)
    loss = DAggerLoss(policy, objective=f"{continuous_head}_nll", reduction="step")
    target = torch.tensor([[1.0, 0.0], [0.0, 1.0]]).repeat(32, 1).reshape(2, 32, 2)
    data = TensorDict({"observation": torch.randn(OBS).expand(2, 32, OBS).clone(),
                       "expert_action": target}, [2, 32])
    optim = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(steps):
        optim.zero_grad()
        out = loss(data)
        out["loss_objective"].backward()
        optim.step()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        greedy = policy(data[0, :1].clone())["action"][0]
    return greedy, float(loss(data)["loss_objective"].detach())


def test_on_bimodal_targets_the_mixture_picks_a_mode_and_the_gaussian_averages():
    greedy, nll = _bimodal_fit("mixture")
    to_mode = min(float((greedy - torch.tensor(m)).abs().max()) for m in ([1.0, 0.0], [0.0, 1.0]))
    assert to_mode < 0.05, greedy
    gauss_greedy, gauss_nll = _bimodal_fit("gaussian")
    assert float((gauss_greedy - 0.5).abs().max()) < 0.05, gauss_greedy
    # the Gaussian's NLL cannot fall below that of N((.5, .5), .5²) on these targets:
    # 2 · (½ + log .5 + ½ log 2π) ≈ 1.45 nats; the mixture's goes far below (its floor,
    # two components at the smallest scale: 2 · (LOG_STD_MIN + ½ log 2π) + log 2 ≈ -3.5)
    assert gauss_nll > 2 * (0.5 + math.log(0.5) + 0.5 * math.log(2 * math.pi)) - 1e-3
    assert nll < gauss_nll - 3.0, (nll, gauss_nll)


@pytest.mark.parametrize("arch", ["ff", "lstm", "gru"])
def test_every_arch_takes_the_mixture_head_and_the_config_rebuilds_it(arch):
    torch.manual_seed(0)
    policy = make_policy(arch, obs_dim=OBS, num_actions=2, hidden=16, action="continuous",
                         continuous_head="mixture", components=4, action_low=LOW,
                         action_high=HIGH)
    assert policy.config["continuous_head"] == "mixture" and policy.config["components"] == 4
    assert policy.continuous_head == "mixture"
    rebuilt = make_policy(**policy.config)
    rebuilt.load_state_dict(policy.state_dict())
    td = TensorDict({"observation": torch.randn(5, OBS),
                     "is_init": torch.ones(5, 1, dtype=torch.bool)}, [5])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out, again = policy(td.clone()), rebuilt(td.clone())
    torch.testing.assert_close(out["action"], again["action"])
    torch.testing.assert_close(out["action"], greedy_component_mean(out["logits"], out["loc"]))
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    assert bool(((out["loc"] > low) & (out["loc"] < high)).all())
    ratio = out["scale"] / ((high - low) / 2)  # within the log-std bounds, in half-ranges
    assert bool(((ratio >= math.exp(LOG_STD_MIN)) & (ratio <= math.exp(LOG_STD_MAX))).all())
    # the default K, and the Gaussian default's config, unchanged
    default = make_policy("ff", num_actions=2, action="continuous", continuous_head="mixture")
    assert default.config["components"] == 5
    gaussian = make_policy("ff", num_actions=2, action="continuous")
    assert "continuous_head" not in gaussian.config and gaussian.continuous_head == "gaussian"


def test_bad_head_settings_and_a_mismatched_objective_are_refused():
    with pytest.raises(ValueError, match=r"continuous_head must be one of \('gaussian', 'mixture', 'anchored'\), got 'gmm'"):
        make_policy("ff", num_actions=2, action="continuous", continuous_head="gmm")
    with pytest.raises(ValueError, match=r"continuous_head='mixture' is for action='continuous', got action='discrete'"):
        make_policy("ff", continuous_head="mixture")
    with pytest.raises(ValueError, match=r"components is the mixture's K.*components=3"):
        make_policy("ff", num_actions=2, action="continuous", components=3)
    with pytest.raises(ValueError, match="components must be a positive int"):
        make_policy("ff", num_actions=2, action="continuous", continuous_head="mixture",
                    components=0)
    td = _window(k=3)
    with pytest.raises(ValueError, match="goes with objective='mixture_nll'"):
        _loss("gaussian_nll")[0](td)
    gaussian = TensorDictModule(torch.nn.Linear(OBS, 2), ["observation"], ["loc"])
    with pytest.raises(KeyError, match=r"needs the policy to write 'logits' .*continuous_head='mixture'"):
        DAggerLoss(gaussian, objective="mixture_nll")(td)
    flat = td.clone()
    flat["head_loc"] = td["head_loc"][..., 0, :]
    with pytest.raises(ValueError, match=r"'loc' \[\*B, T, K, A\] .* goes with 'gaussian_nll'"):
        _loss("mixture_nll")[0](flat)


def test_the_nll_helper_is_the_gaussian_density():
    value, loc, scale = torch.tensor([0.3, -1.0]), torch.tensor([0.0, 0.5]), torch.tensor([0.5, 2.0])
    expected = -torch.distributions.Normal(loc, scale).log_prob(value).sum()
    torch.testing.assert_close(diagonal_gaussian_nll(value, loc, scale), expected)
