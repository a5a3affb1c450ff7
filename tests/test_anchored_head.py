"""memnav_rl.modules.mixture's anchored head and the DAgger loss's ``"anchored_nll"``.

The residual bounds are checked against a brute-force pass over anchor pairs, the
objective against a float64 loop and against the mixture's log-likelihood (which it
bounds), and two toy fits show the point of the head: labels that are anchors leave the
greedy action on them exactly under ``"anchored_nll"`` (and not under the latent
``"mixture_nll"``), while labels off the anchors move the residuals to them.
"""

import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memnav_rl.modules import make_policy
from memnav_rl.modules.mixture import (
    ANCHORED_LOG_STD_MIN,
    LOG_STD_MIN,
    AnchoredMixtureHead,
    anchored_log_prob,
    diagonal_gaussian_nll,
    mixture_log_prob,
    nearest_anchor,
    residual_bounds,
)
from memnav_rl.objectives import DAggerLoss

OBS = 6
LOW, HIGH = [0.0, -1.5], [1.0, 1.5]
ANCHORS = [[1.0, 0.0], [1.0, 0.75], [0.5, -1.5], [0.0, 1.5]]


def _brute_bounds(anchors, half_range):
    out = []
    for d in range(len(half_range)):
        gaps = [abs(a[d] - b[d]) for a, b in itertools.combinations(anchors, 2) if a[d] != b[d]]
        out.append(min(gaps) / 2 if gaps else half_range[d])
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_means_start_on_their_anchors_and_never_reach_another(seed):
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    anchors = torch.tensor(ANCHORS)
    head = AnchoredMixtureHead(16, anchors, low, high)
    bound = _brute_bounds(ANCHORS, ((high - low) / 2).tolist())
    assert head.bound.tolist() == pytest.approx(bound) and bound == [0.25, 0.375]
    gen = torch.Generator().manual_seed(seed)
    features = 3 * torch.randn(64, 16, generator=gen)
    with torch.no_grad():
        _, loc, _ = head(features)
    assert torch.equal(loc, anchors.expand(64, 4, 2))  # exactly, before any training
    with torch.no_grad():  # large random residual weights: the means go to their bounds
        head.residual.weight.copy_(5 * torch.randn(head.residual.weight.shape, generator=gen))
    with torch.no_grad():
        _, loc, _ = head(features)
    offset = (loc - anchors).abs()
    assert bool((offset <= head.bound).all()) and float(offset.amax()) > 0.9 * min(bound)
    # so no mean comes nearer another anchor than half a gap, in a dimension they differ
    for k, j in itertools.permutations(range(4), 2):
        differ = anchors[k] != anchors[j]
        other = (loc[:, k] - anchors[j]).abs()[:, differ]
        assert bool((other >= head.bound[differ]).any(-1).all())


def test_scales_start_on_the_anchored_floor_and_stay_in_their_bounds():
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    half = (high - low) / 2
    head = AnchoredMixtureHead(8, torch.tensor(ANCHORS), low, high)
    with torch.no_grad():
        _, _, start = head(torch.randn(3, 8))  # state-independent: one per component, dim
        torch.testing.assert_close(start, (half * math.exp(ANCHORED_LOG_STD_MIN)).expand(3, 4, 2))
        head.log_std[0].fill_(-60.0)
        head.log_std[1].fill_(5.0)
        _, _, bounded = head(torch.zeros(3, 8))
    torch.testing.assert_close(bounded[:, 0], (half * math.exp(ANCHORED_LOG_STD_MIN)).expand(3, 2))
    torch.testing.assert_close(bounded[:, 1], half.expand(3, 2))  # LOG_STD_MAX = 0
    assert ANCHORED_LOG_STD_MIN < LOG_STD_MIN


def test_a_single_shared_coordinate_gets_the_whole_half_range():
    bounds = residual_bounds(torch.tensor([[0.5, 0.0], [0.5, 1.0]]), torch.tensor([2.0, 3.0]))
    assert bounds.tolist() == [2.0, 0.5]


@pytest.mark.parametrize("seed", [0, 1])
def test_anchored_log_prob_is_the_pair_likelihood_of_the_nearest_anchor(seed):
    gen = torch.Generator().manual_seed(seed)
    anchors = torch.tensor(ANCHORS, dtype=torch.float64)
    half = torch.tensor([0.5, 1.5], dtype=torch.float64)
    logits = torch.randn(9, 4, generator=gen, dtype=torch.float64)
    loc = anchors + 0.1 * torch.randn(9, 4, 2, generator=gen, dtype=torch.float64)
    scale = 0.05 + torch.rand(9, 4, 2, generator=gen, dtype=torch.float64)
    value = torch.rand(9, 2, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 3.0]) - torch.tensor([0.0, 1.5])
    value[0] = anchors[2]  # on an anchor
    value[1] = (anchors[0] + anchors[1]) / 2  # a tie: the lower index
    ours = anchored_log_prob(logits, loc, scale, value, anchors, half)
    for b in range(9):
        dist = [math.dist((value[b] / half).tolist(), (a / half).tolist()) for a in anchors]
        k = min(range(4), key=lambda i: (dist[i], i))
        if b == 0:
            assert k == 2
        if b == 1:
            assert k == 0
        assert int(nearest_anchor(value[b], anchors, half)) == k
        log_pi = logits[b, k] - torch.logsumexp(logits[b], 0)
        hand = log_pi - diagonal_gaussian_nll(value[b], loc[b, k], scale[b, k])
        torch.testing.assert_close(ours[b], hand, rtol=0, atol=1e-12)
    assert bool((ours <= mixture_log_prob(logits, loc, scale, value) + 1e-12).all())


def _fit(objective, steps=300, offset=(0.0, 0.0), start=None):
    """An FF policy with the anchored head fitted to labels ``anchor[c] + offset`` (clipped
    to the box), the class ``c`` a fixed linear rule of the observation; returns the greedy
    component accuracy and the greedy action's largest error where the component is right."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    rule = torch.randn(OBS, 4, generator=gen)
    anchors, low, high = torch.tensor(ANCHORS), torch.tensor(LOW), torch.tensor(HIGH)
    policy = make_policy("ff", obs_dim=OBS, num_actions=2, hidden=32, action="continuous",
                         action_low=LOW, action_high=HIGH, continuous_head="anchored",
                         anchors=ANCHORS)
    if start is not None:  # the components' log-std at the start, e.g. the mixture's -1
        head = next(m for m in policy.modules() if isinstance(m, AnchoredMixtureHead))
        with torch.no_grad():
            head.log_std.fill_(start)
    loss = DAggerLoss(policy, objective=objective, reduction="step")
    optim = torch.optim.Adam(policy.parameters(), lr=3e-3)
    target_of = lambda c: torch.maximum(torch.minimum(anchors[c] + torch.tensor(offset), high), low)  # noqa: E731
    for _ in range(steps):
        x = torch.randn(2, 64, OBS, generator=gen)
        data = TensorDict({"observation": x, "expert_action": target_of((x @ rule).argmax(-1))}, [2, 64])
        optim.zero_grad()
        loss(data)["loss_objective"].backward()
        optim.step()
    x = torch.randn(512, OBS, generator=gen)
    label = (x @ rule).argmax(-1)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        out = policy(TensorDict({"observation": x}, [512]))
    right = out["logits"].argmax(-1) == label
    error = (out["action"] - target_of(label)).abs().amax(-1)
    return float(right.float().mean()), float(error[right].max())


def test_labels_on_the_anchors_keep_the_greedy_action_on_them_exactly():
    for start in (None, -1.0):  # from the head's own start and from the mixture's scale
        accuracy, error = _fit("anchored_nll", start=start)
        assert accuracy >= 0.95 and error == 0.0, (start, accuracy, error)
    # the latent mixture's likelihood on the same head and data, its scales started wide:
    # each label also pulls on the other components' means, and they drift off the anchors
    _, latent_error = _fit("mixture_nll", start=-1.0)
    assert latent_error > 1e-3


def test_labels_off_the_anchors_move_the_residuals_to_them():
    accuracy, error = _fit("anchored_nll", steps=600, offset=(-0.1, 0.2))
    assert accuracy >= 0.95 and 0 < error < 0.1  # unlearned, the residual would miss by 0.2


def test_bad_anchors_and_a_policy_without_them_are_refused():
    kw = dict(num_actions=2, action="continuous", action_low=LOW, action_high=HIGH)
    with pytest.raises(ValueError, match="continuous_head='anchored' needs anchors"):
        make_policy("ff", continuous_head="anchored", **kw)
    with pytest.raises(ValueError, match=r"inside the action box .* got \[\[2.0, 0.0\]\] \(rows \[1\]\)"):
        make_policy("ff", continuous_head="anchored", anchors=[[1.0, 0.0], [2.0, 0.0]], **kw)
    with pytest.raises(ValueError, match=r"anchors must be \[K, A\] with K >= 1 and A = 2"):
        make_policy("ff", continuous_head="anchored", anchors=[[1.0], [0.0]], **kw)
    with pytest.raises(ValueError, match="anchors must be distinct"):
        make_policy("ff", continuous_head="anchored", anchors=[[1.0, 0.0], [1.0, 0.0]], **kw)
    with pytest.raises(ValueError, match="anchors must be K actions of 2 floats"):
        make_policy("ff", continuous_head="anchored", anchors="straight", **kw)
    with pytest.raises(ValueError, match="anchors are for continuous_head='anchored'"):
        make_policy("ff", continuous_head="mixture", anchors=ANCHORS, **kw)
    with pytest.raises(ValueError, match="components is the mixture's K"):
        make_policy("ff", continuous_head="anchored", anchors=ANCHORS, components=4, **kw)
    mixture = make_policy("ff", continuous_head="mixture", components=4, **kw)
    with pytest.raises(ValueError, match="anchored_nll' needs a policy with one AnchoredMixtureHead"):
        DAggerLoss(mixture, objective="anchored_nll")


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc"])
def test_the_config_rebuilds_the_anchored_policy_and_greedy_is_the_top_anchor(arch):
    torch.manual_seed(0)
    policy = make_policy(arch, obs_dim=OBS, num_actions=2, hidden=16, action="continuous",
                         action_low=LOW, action_high=HIGH, continuous_head="anchored",
                         anchors=ANCHORS)
    assert policy.config["anchors"] == ANCHORS and policy.continuous_head == "anchored"
    rebuilt = make_policy(**policy.config)
    rebuilt.load_state_dict(policy.state_dict())
    td = TensorDict({"observation": torch.randn(5, OBS),
                     "is_init": torch.ones(5, 1, dtype=torch.bool)}, [5])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out, again = policy(td.clone()), rebuilt(td.clone())
    torch.testing.assert_close(out["action"], again["action"])
    top = torch.tensor(ANCHORS)[out["logits"].argmax(-1)]
    assert torch.equal(out["action"], top)
