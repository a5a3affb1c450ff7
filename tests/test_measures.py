"""The generalization measures beside η_est, each against a hand-worked case or an
independent computation."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from memnav_rl.evaluation.generalization import (
    cross_entropy,
    generalization_measures,
    logit_margins,
    normalized_margins,
    quantiles,
    rescale_features,
    sharpness,
    spectral_complexity,
    weight_matrices,
    weight_norm,
)
from memnav_rl.modules import make_policy


def test_logit_margins_by_hand():
    logits = [[3.0, 1.0, 2.5], [0.0, 0.0, 1.0], [-1.0, 4.0, 4.0]]
    assert logit_margins(logits, [0, 2, 1]).tolist() == [0.5, 1.0, 0.0]


def test_normalized_margins_against_a_brute_force_distance_to_the_decision_regions():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(30, 2))
    a, bias = rng.normal(size=(3, 2)), rng.normal(size=3)
    logits = feats @ a.T + bias
    labels = logits.argmax(1)  # every point classified right: positive distances
    got = normalized_margins(feats, logits, labels, a)
    spread = math.sqrt(feats.var(axis=0).sum())
    # brute force: the nearest point of a fine grid where another class wins
    g = np.stack(np.meshgrid(np.linspace(-8, 8, 801), np.linspace(-8, 8, 801)), -1).reshape(-1, 2)
    grid_label = (g @ a.T + bias).argmax(1)
    for i in range(0, 30, 6):
        other = g[grid_label != labels[i]]
        nearest = np.sqrt(((other - feats[i]) ** 2).sum(1)).min()
        assert got[i] * spread == pytest.approx(nearest, abs=0.03)


def test_normalized_margins_are_invariant_to_a_global_rescaling_of_the_features():
    rng = np.random.default_rng(1)
    feats, a = rng.normal(size=(20, 4)), rng.normal(size=(3, 4))
    logits, labels = feats @ a.T, rng.integers(0, 3, 20)
    base = normalized_margins(feats, logits, labels, a)
    np.testing.assert_allclose(normalized_margins(7 * feats, logits, labels, a / 7), base, rtol=1e-12)


def test_quantiles_and_cross_entropy_by_hand():
    assert quantiles([4.0, 0.0, 2.0, 1.0, 3.0]) == {"q05": 0.2, "q25": 1.0, "q50": 2.0, "q75": 3.0, "q95": 3.8}
    # -log softmax: [log(1 + e^-2), log(1 + e^2)] for logits (2, 0) against labels 0, 1
    want = (math.log1p(math.exp(-2)) + math.log1p(math.exp(2))) / 2
    assert cross_entropy([[2.0, 0.0], [2.0, 0.0]], [0, 1]) == pytest.approx(want, rel=1e-12)


def _linear_problem(n, data_seed, unit):
    """A 3 -> 2 linear net (drawn from the global seed), n standard-normal inputs from
    ``data_seed``, labels ``x[:, unit] > 0``, and the ``logits_of`` sharpness calls."""
    net = nn.Linear(3, 2)
    x = torch.randn(n, 3, generator=torch.Generator().manual_seed(data_seed))
    y = (x[:, unit] > 0).long()

    def logits_of(m):
        return m(x).detach(), y

    return net, x, y, logits_of


def test_sharpness_of_a_linear_model_against_its_own_perturbations():
    torch.manual_seed(0)
    net, x, y, logits_of = _linear_problem(40, data_seed=1, unit=0)
    got = sharpness(net, logits_of, sigma=0.2, draws=3, seed=5)
    base = cross_entropy(net(x).detach(), y)
    rises = []
    for k in range(3):  # the documented noise: θ(1 + σε), ε from Generator(seed + k), in order
        gen = torch.Generator().manual_seed(5 + k)
        w = net.weight.detach() * (1 + 0.2 * torch.randn(net.weight.shape, generator=gen, dtype=torch.float64)).float()
        b = net.bias.detach() * (1 + 0.2 * torch.randn(net.bias.shape, generator=gen, dtype=torch.float64)).float()
        rises.append(cross_entropy(x @ w.T + b, y) - base)
    assert got.base == pytest.approx(base) and got.rise == pytest.approx(np.mean(rises), rel=1e-9)
    assert got.rise_std == pytest.approx(np.std(rises, ddof=1), rel=1e-9)
    assert torch.equal(logits_of(net)[0], net(x).detach())  # the net itself is unchanged


def test_norms_by_hand_and_their_dependence_on_the_parametrization():
    net = nn.Sequential(nn.Linear(2, 2, bias=False), nn.ReLU(), nn.Linear(2, 1, bias=False))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[3.0, 0.0], [0.0, 1.0]]))  # spectral 3, Frobenius √10
        net[2].weight.copy_(torch.tensor([[0.0, 2.0]]))  # spectral 2, Frobenius 2
    assert [n for n, _ in weight_matrices(net)] == ["0.weight", "2.weight"]
    assert weight_norm(net) == pytest.approx(math.sqrt(14.0))
    got = spectral_complexity(net, margin=0.5)
    assert got["log10_spectral_product"] == pytest.approx(math.log10(6.0))
    assert got["log10_spectral_over_margin"] == pytest.approx(math.log10(12.0))
    assert spectral_complexity(net, margin=-1.0)["log10_spectral_over_margin"] == math.inf
    # a global rescaling keeps the spectral product, a per-unit one does not
    policy = make_policy("ff")
    prod = spectral_complexity(policy, 1.0)["log10_spectral_product"]
    assert spectral_complexity(rescale_features(policy, 10.0), 1.0)["log10_spectral_product"] == pytest.approx(prod, abs=1e-5)
    skew = torch.exp(torch.linspace(-2, 2, 128))
    assert abs(spectral_complexity(rescale_features(policy, skew), 1.0)["log10_spectral_product"] - prod) > 0.1


def test_complex_lru_matrices_are_one_matrix_each():
    names = [n for n, _ in weight_matrices(make_policy("lru"))]
    assert any(n.endswith("lru.B") for n in names) and not any(n.endswith(("_real", "_imag")) for n in names)


def test_generalization_measures_of_an_untrained_dnc_are_consistent_and_deterministic():
    torch.manual_seed(3)
    policy = make_policy("dnc_reg")
    kw = dict(episodes=3, seed=1, sharpness_draws=2)
    a = generalization_measures(policy, **kw)
    b = generalization_measures(policy, **kw)
    assert a.keys() == b.keys()
    # to the 10 significant digits measures.csv keeps (the solvers' last bits can depend on
    # the solves before them), except the hard-margin reading, iterated to a tolerance
    assert all(f"{a[k]:.10g}" == f"{b[k]:.10g}" for k in a if k != "eta_hard")
    assert a["eta_hard"] == pytest.approx(b["eta_hard"], rel=1e-6, nan_ok=True)
    # the rescaled policies act the same; their radius scales, the invariant forms do not move
    assert a["reparam_10_max_logit_change"] < 1e-4 and a["reparam_per_unit_max_logit_change"] < 1e-4
    assert a["reparam_10_radius"] == pytest.approx(10 * a["radius"], rel=1e-5)
    assert a["reparam_0.1_radius"] == pytest.approx(0.1 * a["radius"], rel=1e-5)
    assert a["reparam_10_eta_est_radius"] == pytest.approx(a["eta_est_radius"], rel=1e-4)
    assert a["reparam_per_unit_eta_est_per_unit"] == pytest.approx(a["eta_est_per_unit"], rel=1e-4)
    assert a["logit_margin_q05"] <= a["logit_margin_q50"] <= a["logit_margin_q95"]
    lstm = generalization_measures(make_policy("lstm"), **kw)
    assert not any(k.startswith("reparam_") for k in lstm)  # no rescaling exists there


def test_bad_inputs_are_refused_with_the_argument_named():
    good = [[1.0, 0.0], [0.0, 1.0]]
    for labels, match in (([0], r"labels must be \[N\] = \[2\] integers, got shape \(1,\)"),
                          ([0.0, 1.0], "integers, got shape .* dtype torch.float"),
                          ([True, False], "dtype torch.bool"),
                          ([0, 2], r"labels must lie in 0..1, got 0..2"),
                          ([-1, 0], r"labels must lie in 0..1, got -1..0")):
        with pytest.raises(ValueError, match=match):
            logit_margins(good, labels)
    for logits in ([[1.0], [2.0]], [1.0, 2.0], np.zeros((0, 3))):
        with pytest.raises(ValueError, match=r"logits must be \[N, K\] with N >= 1 and K >= 2"):
            cross_entropy(logits, [0, 0][: len(logits)])
    with pytest.raises(ValueError, match="logits must be finite"):
        logit_margins([[1.0, math.nan], [0.0, 1.0]], [0, 1])
    with pytest.raises(ValueError, match="features must be \\[N, H\\] and readout_weight \\[K, H\\]"):
        normalized_margins([[0.0], [1.0], [2.0]], good, [0, 1], [[1.0], [-1.0]])
    with pytest.raises(ValueError, match="features must be"):
        normalized_margins([[0.0], [1.0]], good, [0, 1], [[1.0, 0.0], [-1.0, 0.0]])
    with pytest.raises(ValueError, match="their total variation is 0"):
        normalized_margins([[1.0], [1.0]], good, [0, 1], [[1.0], [-1.0]])
    for values in ([], [[1.0, 2.0]]):
        with pytest.raises(ValueError, match="values must be a non-empty 1-D array"):
            quantiles(values)
    net = nn.Linear(2, 2)
    for sigma in (0.0, -0.1, math.inf, math.nan, "0.1"):
        with pytest.raises(ValueError, match="sigma must be a finite number > 0"):
            sharpness(net, lambda m: (torch.zeros(1, 2), torch.zeros(1, dtype=torch.long)), sigma=sigma)
    for draws in (0, 1.5, True):
        with pytest.raises(ValueError, match="draws must be an int >= 1"):
            sharpness(net, lambda m: (torch.zeros(1, 2), torch.zeros(1, dtype=torch.long)), draws=draws)
    with pytest.raises(ValueError, match="policy ReLU has no 2-D weight"):
        weight_matrices(nn.ReLU())


def test_one_sharpness_draw_has_no_spread_and_the_draws_follow_the_seed():
    net, _, _, logits_of = _linear_problem(20, data_seed=0, unit=1)
    one = sharpness(net, logits_of, sigma=0.3, draws=1, seed=2)
    assert one.rise_std == 0.0 and (one.draws, one.sigma) == (1, 0.3)
    # the defaults: sigma 0.05, 8 draws, seed 0
    default = sharpness(net, logits_of)
    assert (default.sigma, default.draws) == (0.05, 8)
    assert default == sharpness(net, logits_of, sigma=0.05, draws=8, seed=0)
    assert default.rise != sharpness(net, logits_of, sigma=0.05, draws=8, seed=1).rise
    # draw k of seed s is draw 0 of seed s + k
    two = sharpness(net, logits_of, sigma=0.3, draws=2, seed=1)
    first = sharpness(net, logits_of, sigma=0.3, draws=1, seed=1)
    assert two.rise == pytest.approx((first.rise + one.rise) / 2, rel=1e-12)
    assert two.rise_std == pytest.approx(abs(first.rise - one.rise) / math.sqrt(2), rel=1e-9)


def test_a_real_and_imaginary_pair_is_one_complex_matrix_and_a_lone_half_is_real():
    class Pairs(nn.Module):
        def __init__(self):
            super().__init__()
            self.B_real = nn.Parameter(torch.tensor([[3.0, 0.0], [0.0, 0.0]]))
            self.B_imag = nn.Parameter(torch.tensor([[0.0, 0.0], [0.0, 4.0]]))
            self.C_imag = nn.Parameter(torch.tensor([[1.0, 2.0]]))  # no C_real: a real matrix
            self.gain = nn.Parameter(torch.ones(2))  # 1-D: not a matrix

    got = dict(weight_matrices(Pairs()))
    assert list(got) == ["B", "C_imag"]

    class Lookalikes(nn.Module):  # names that only look like halves of a pair
        def __init__(self):
            super().__init__()
            self.A = nn.Parameter(torch.ones(1, 1))
            self.A_imag = nn.Parameter(torch.ones(1, 1))  # no A_real
            self.D = nn.Parameter(torch.ones(1, 1))
            self.D_real = nn.Parameter(torch.ones(1, 1))  # no D_imag

    assert [(n, w.dtype) for n, w in weight_matrices(Lookalikes())] == [
        (n, torch.float64) for n in ("A", "A_imag", "D", "D_real")]
    assert torch.equal(got["B"], torch.tensor([[3.0, 0.0], [0.0, 4.0j]], dtype=torch.complex128))
    assert got["C_imag"].dtype == torch.float64
    # |B|_F² = 9 + 16, |C|_F² = 5; spectral norms 4 and √5
    assert weight_norm(Pairs()) == pytest.approx(math.sqrt(30.0))
    assert spectral_complexity(Pairs(), 2.0)["log10_spectral_over_margin"] == pytest.approx(
        math.log10(4.0 * math.sqrt(5.0) / 2.0))


def test_edge_cases_of_the_margins_and_quantiles_by_hand():
    # one sample is a data set; int32 labels are labels
    assert logit_margins([[2.0, 0.5]], [0]).tolist() == [1.5]
    assert logit_margins([[2.0, 0.5], [0.0, 1.0]], np.array([0, 1], dtype=np.int32)).tolist() == [1.5, 1.0]
    assert quantiles([3.0], (0.1, 0.9)) == {"q10": 3.0, "q90": 3.0}
    # a margin of 0 (or below) has no finite log: the bound is inf
    assert spectral_complexity(nn.Linear(2, 2), 0.0)["log10_spectral_over_margin"] == math.inf
    # float32 inputs are computed in float64: the same digits as float64 inputs
    rng = np.random.default_rng(3)
    feats, a = rng.normal(size=(12, 3)).astype(np.float32), rng.normal(size=(2, 3)).astype(np.float32)
    logits, labels = (feats @ a.T).astype(np.float32), rng.integers(0, 2, 12)
    np.testing.assert_array_equal(
        normalized_margins(torch.from_numpy(feats), logits, labels, torch.from_numpy(a)),
        normalized_margins(feats.astype(np.float64), logits.astype(np.float64), labels,
                           a.astype(np.float64)))


def _mean(values):
    arr = np.asarray(values, dtype=np.float64)
    return float(arr.mean()) if np.all(np.isfinite(arr)) else math.nan


def test_every_measure_is_its_documented_computation_on_the_expert_driven_data():
    """Each key of ``generalization_measures``, recomputed from the functions it names
    (each tested above against a hand-worked case) on the data set the docstring names:
    ``episodes`` expert-driven episodes on the training maps, seeded by ``seed``."""
    from memnav_rl.evaluation.generalization import collect_vc_dataset, estimate_vc

    torch.manual_seed(2)
    policy = make_policy("ff", hidden=16)
    episodes, seed, sigma, draws = 3, 4, 0.1, 2
    calls = []

    def train_success(net):
        calls.append(net)
        return {"success": 0.75, "steps": 12}

    got = generalization_measures(policy, episodes=episodes, seed=seed, sigma=sigma,
                                  sharpness_draws=draws, train_success=train_success)
    data = collect_vc_dataset(policy, episodes=episodes, map_set="train", seed=seed,
                              batch_size=episodes)
    feats, labels, logits = data.features, data.actions, data.logits
    want = {}
    paper = estimate_vc(feats, labels, C=1.0)
    want["eta_est"] = _mean([c.eta for c in paper.classes])
    want["margin"] = _mean([c.margin for c in paper.classes])
    want["radius"] = paper.radius
    want["train_error_pct"] = _mean([c.train_error for c in paper.classes])
    want["eta_est_radius"] = _mean([c.eta for c in estimate_vc(feats, labels, C=1.0, normalize="radius").classes])
    unit = estimate_vc(feats, labels, C=1.0, normalize="per_unit")
    want["eta_est_per_unit"] = _mean([c.eta for c in unit.classes])
    want["dropped_units"] = float(unit.dropped_units)
    hard = estimate_vc(feats, labels, C=math.inf)
    want["eta_hard"] = _mean([c.eta for c in hard.classes])
    want["separable_classes"] = float(sum(bool(c.separable) for c in hard.classes))
    margins = logit_margins(logits, labels)
    for q, key in zip((0.05, 0.25, 0.5, 0.75, 0.95), ("q05", "q25", "q50", "q75", "q95")):
        want[f"logit_margin_{key}"] = float(np.quantile(margins, q))
    readout = weight_matrices(policy)[-1][1]  # the last matrix: the readout A [K, H]
    assert readout.shape == (4, 16)
    normalized = normalized_margins(feats, logits, labels, readout)
    for q, key in zip((0.05, 0.25, 0.5, 0.75, 0.95), ("q05", "q25", "q50", "q75", "q95")):
        want[f"normalized_margin_{key}"] = float(np.quantile(normalized, q))

    def logits_of(net):
        d = collect_vc_dataset(net, episodes=episodes, map_set="train", seed=seed, batch_size=episodes)
        return d.logits, d.actions

    sharp = sharpness(policy, logits_of, sigma=sigma, draws=draws, seed=seed)
    want.update(train_cross_entropy=sharp.base, sharpness=sharp.rise, sharpness_std=sharp.rise_std)
    want.update(spectral_complexity(policy, float(np.quantile(margins, 0.1))))
    want["weight_norm"] = weight_norm(policy)
    want.update(train_success=0.75, train_steps=12.0)
    gen = torch.Generator().manual_seed(seed)  # the per-unit factors: log-uniform in [0.1, 10]
    per = 10.0 ** (-1 + 2 * torch.rand(16, generator=gen, dtype=torch.float64))
    for tag, scale, norm in (("0.1", 0.1, "radius"), ("10", 10.0, "radius"),
                             ("per_unit", per, "per_unit")):
        d = collect_vc_dataset(rescale_features(policy, scale), episodes=episodes,
                               map_set="train", seed=seed, batch_size=episodes)
        est = estimate_vc(d.features, d.actions, C=1.0)
        want[f"reparam_{tag}_eta_est"] = _mean([c.eta for c in est.classes])
        want[f"reparam_{tag}_radius"] = est.radius
        want[f"reparam_{tag}_margin"] = _mean([c.margin for c in est.classes])
        want[f"reparam_{tag}_eta_est_{norm}"] = _mean(
            [c.eta for c in estimate_vc(d.features, d.actions, C=1.0, normalize=norm).classes])
        want[f"reparam_{tag}_max_logit_change"] = float((d.logits - logits).abs().max())
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-12, nan_ok=True), key
    assert calls == [policy] and not policy.training
    # the numbers are not degenerate: the data has every class it claims, margins vary
    assert 0 < got["train_error_pct"] < 100 and got["logit_margin_q05"] < got["logit_margin_q95"]
    assert got["reparam_10_radius"] == pytest.approx(100 * got["reparam_0.1_radius"], rel=1e-5)
    # without reparametrize the rescaled rows are left out, and nothing else changes
    plain = generalization_measures(policy, episodes=episodes, seed=seed, sigma=sigma,
                                    sharpness_draws=draws, reparametrize=False)
    assert set(plain) == {k for k in want if not k.startswith(("reparam_", "train_s"))}
