"""estimate_vc: a configuration with a known margin, one-vs-all against sklearn, the table."""

import math
import re

import numpy as np
import pytest
import torch
from sklearn.svm import SVC
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import set_recurrent_mode

from memnav_rl.envs import MapSpec, map_set
from memnav_rl.evaluation.generalization.enclosing_ball import min_enclosing_ball
from memnav_rl.evaluation.generalization.vc import (
    VCEstimate,
    collect_vc_dataset,
    estimate_vc,
    vc_table,
)
from memnav_rl.evaluation.metrics import evaluate
from memnav_rl.experts import ExpertPolicy
from memnav_rl.modules import make_policy


def _known_margin_features(a: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Class k at a·e_k (+ a push r·e_k, r >= 0) + noise u orthogonal to e_0..e_3, D = 12.

    One-vs-all for class k: the closest points of the two hulls are a·e_k + u and the mean of
    the three other vertices + u (the u-parts are symmetric, so their hulls share u = 0), at
    distance a·sqrt(4/3); the maximal margin is half of it, a/√3, with w ∝ e_k − ⅓Σ_{j≠k} e_j.
    The push r only moves points away from that hyperplane, and u is orthogonal to it.
    """
    rng = np.random.default_rng(seed)
    rows, labels = [], []
    for k in range(4):
        u = rng.normal(size=(20, 8))
        u = np.vstack([u, -u])  # symmetric, so 0 is in the hull of every class's u-part
        push = np.zeros(40)
        push[10:20] = rng.uniform(0.1, 2.0, 10)  # pushed points (their mirrors too) ...
        push[30:40] = rng.uniform(0.1, 2.0, 10)  # ... leave ±u of rows 0-9 unpushed
        x = np.zeros((40, 12))
        x[:, k] = a + push
        x[:, 4:] = u
        rows.append(x)
        labels.append(np.full(40, k))
    return np.vstack(rows), np.concatenate(labels)


def test_known_margin_and_eta():
    a = 3.0
    x, y = _known_margin_features(a)
    est = estimate_vc(x, y)
    radius = min_enclosing_ball(x, method="dense").radius
    assert est.radius == pytest.approx(radius, rel=1e-10)
    for row in est.classes:
        assert row.margin == pytest.approx(a / np.sqrt(3), rel=1e-6)
        assert row.eta == pytest.approx(radius**2 * 3 / a**2, rel=1e-6)
        assert row.train_error == 0.0
        assert row.count == 40
        assert row.n_support >= 2
    assert [row.name for row in est.classes] == ["down", "right", "up", "left"]
    assert est.n_samples == 160 and est.dim == 12 and est.C == 1.0


def test_eta_scales_as_the_square_of_the_feature_scale_when_hard_margin():
    # With all αᵢ < C (a wide margin), scaling Ψ by s leaves R·|w₀| unchanged.
    x, y = _known_margin_features(3.0, seed=1)
    base, scaled = estimate_vc(x, y), estimate_vc(2.0 * x, y)
    assert scaled.radius == pytest.approx(2 * base.radius, rel=1e-10)
    for a, b in zip(base.classes, scaled.classes):
        assert b.margin == pytest.approx(2 * a.margin, rel=1e-6)
        assert b.eta == pytest.approx(a.eta, rel=1e-6)


def test_one_vs_all_matches_sklearn_on_overlapping_classes():
    rng = np.random.default_rng(2)
    truth = rng.integers(0, 4, 400)
    x = rng.normal(size=(4, 10))[truth] * 1.5 + rng.normal(size=(400, 10))
    labels = np.where(rng.random(400) < 0.05, rng.integers(0, 4, 400), truth)
    est = estimate_vc(x, labels, class_names=("d", "r", "u", "l"))
    radius = min_enclosing_ball(x).radius
    for k, row in enumerate(est.classes):
        yk = np.where(labels == k, 1, -1)
        ref = SVC(kernel="linear", C=1.0, tol=1e-6).fit(x, yk)
        w_sq = float(ref.coef_[0] @ ref.coef_[0])
        assert row.label == k and row.count == int((labels == k).sum())
        assert row.margin == pytest.approx(1 / np.sqrt(w_sq), rel=1e-4)
        assert row.eta == pytest.approx(radius**2 * w_sq, rel=2e-4)
        assert row.n_support == ref.n_support_.sum()
        assert row.train_error == pytest.approx(100 * np.mean(ref.predict(x) != yk))


def test_table_and_rows():
    x, y = _known_margin_features(3.0)
    est = estimate_vc(x, y)
    table = est.table("toy")
    lines = table.splitlines()
    assert lines[0] == "| Model (radius) | Measure | down | right | up | left |"
    assert lines[2].startswith(f"| toy ({est.radius:.2f}) | η_est | ")
    assert [line.split("|")[2].strip() for line in lines[2:]] == [
        "η_est",
        "margin",
        "nSV",
        "Training Err. (%)",
    ]
    assert lines[3].split("|")[3].strip() == f"{est['down'].margin:.2f}"
    two = vc_table({"a": est, "b": est}).splitlines()
    assert len(two) == 2 + 8 and two[6].startswith("| b (")
    rows = est.rows("toy")
    assert [r["class"] for r in rows] == ["down", "right", "up", "left"]
    assert rows[1]["eta_est"] == est["right"].eta and rows[0]["radius"] == est.radius
    assert est.eta == {r.name: r.eta for r in est.classes}
    with pytest.raises(KeyError, match="stay"):
        est["stay"]


def test_absent_class_is_an_error_naming_it():
    x, y = _known_margin_features(3.0)
    keep = y != 2
    with pytest.raises(ValueError, match=r"class 'up' \(label 2\) has no sample"):
        estimate_vc(x[keep], y[keep])
    only = estimate_vc(x[keep], np.searchsorted([0, 1, 3], y[keep]), class_names=("d", "r", "l"))
    assert isinstance(only, VCEstimate) and len(only.classes) == 3
    with pytest.raises(ValueError, match="every sample"):
        estimate_vc(x[:40], y[:40], class_names=("down", "right"))


@pytest.mark.parametrize(
    ("features", "labels", "kwargs", "error", "match"),
    [
        (np.zeros((4, 2)), [0, 1, 2], {}, ValueError, "shape"),
        (np.eye(4), [0, 1, 2, 4], {}, ValueError, r"0\.\.3"),
        (np.eye(4), [0.0, 1.0, 2.0, 3.0], {}, TypeError, "integers"),
        (np.eye(4), [0, 1, 2, 3], {"class_names": ("a", "a")}, ValueError, "distinct"),
        (np.array([[0.0, np.inf], [1, 1], [2, 2], [3, 3]]), [0, 1, 2, 3], {}, ValueError, "finite"),
        (np.eye(4), [0, 1, 2, 3], {"C": -1.0}, ValueError, "C must"),
    ],
)
def test_rejects_bad_input(features, labels, kwargs, error, match):
    with pytest.raises(error, match=match):
        estimate_vc(features, labels, **kwargs)


# ---------------------------------------------------------------------------------------
# collect_vc_dataset
# ---------------------------------------------------------------------------------------


def test_collected_labels_are_the_expert_episodes():
    torch.manual_seed(0)
    data = collect_vc_dataset(make_policy("ff"), episodes=5, seed=3, batch_size=3)
    train = map_set("train")
    assert len(data.maps) == 5 and len(set(data.maps)) == 5 and set(data.maps) <= set(train)
    # An independent rollout of the expert on the same maps (evaluate's own loop).
    ref = evaluate(ExpertPolicy(), list(data.maps), max_steps=200)
    assert all(e["success"] for e in ref.episodes)
    for i, traj in enumerate(ref.trajectories):
        mine = data.episode == i
        np.testing.assert_array_equal(data.actions[mine].numpy(), traj.actions)
        np.testing.assert_array_equal(data.step[mine].numpy(), np.arange(len(traj.actions)))
    assert len(data.actions) == sum(e["steps"] for e in ref.episodes)
    assert data.features.shape == (len(data.actions), 128)
    assert data.features.dtype == torch.float32 and data.actions.dtype == torch.int64
    # Deterministic given the seed; the map order follows it.
    again = collect_vc_dataset(make_policy("ff"), episodes=5, seed=3, batch_size=5)
    assert again.maps == data.maps
    np.testing.assert_array_equal(again.actions.numpy(), data.actions.numpy())


def test_first_pass_covers_the_map_set_once():
    maps = map_set("train")[:6]
    data = collect_vc_dataset(make_policy("ff"), episodes=8, map_set=maps, seed=0)
    assert set(data.maps[:6]) == set(maps) and len(data.maps) == 8


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc"])
def test_features_are_the_policy_on_the_episode_history(arch):
    """Each episode's features = the policy run over that episode alone from a fresh state."""
    torch.manual_seed(1)
    policy = make_policy(arch)
    data = collect_vc_dataset(policy, episodes=3, seed=4, batch_size=2)
    zeros = policy.make_tensordict_primer()
    for e in range(3):
        mine = data.episode == e
        obs = data.observations[mine][None]
        steps = obs.shape[1]
        is_init = torch.zeros(1, steps, 1, dtype=torch.bool)
        is_init[0, 0] = True
        td = TensorDict({"observation": obs, "is_init": is_init}, [1, steps])
        for key, value in getattr(zeros, "primers", {}).zero().items(True, True):
            td.set(key, value.expand(1, steps, *value.shape).clone())
        with torch.no_grad(), set_recurrent_mode(True):
            out = policy(td)
        torch.testing.assert_close(out["features"][0], data.features[mine], atol=1e-5, rtol=1e-5)


def test_collect_rejects_a_policy_without_features_and_bad_args():
    no_features = TensorDictModule(
        lambda obs: torch.zeros(obs.shape[0], 4), ["observation"], ["logits"]
    )
    with pytest.raises(ValueError, match="'features'"):
        collect_vc_dataset(no_features, episodes=1)
    with pytest.raises(ValueError, match="episodes"):
        collect_vc_dataset(make_policy("ff"), episodes=0)
    with pytest.raises(ValueError, match="map_set name"):
        collect_vc_dataset(make_policy("ff"), episodes=1, map_set="test")


def test_huge_features_give_a_clear_error_not_nan():
    # Finite features times 1e300 were reported as "X[0, 0] = nan"; the ball is now exact
    # there, and the SVM names the scale (C·spread² ~ 1e600 does not fit in float64).
    x, y = _known_margin_features(3.0)
    with pytest.raises(ValueError, match=r"X's scale is out of range.*rescale X"):
        estimate_vc(x * 1e300, y)
    # 2^100 (~1e30) still works: η_est = (R/Δ)² is computed without overflowing R².
    big = estimate_vc(np.ldexp(x, 100), y, C=2.0**-200)
    ref = estimate_vc(x, y)
    for row, row_ref in zip(big.classes, ref.classes):
        assert row.eta == pytest.approx(row_ref.eta, rel=1e-6)
        assert row.margin == pytest.approx(np.ldexp(row_ref.margin, 100), rel=1e-6)


# ---------------------------------------------------------------------------------------
# what the data set and the estimate hold, field by field
# ---------------------------------------------------------------------------------------


def test_the_data_set_keeps_the_policy_s_own_logits_and_int64_indices():
    """An FF reads one observation at a time: its logits on the recorded observations are
    the data set's logits; a policy without logits (a continuous head) gives ``None``."""
    torch.manual_seed(5)
    policy = make_policy("ff", hidden=32)
    data = collect_vc_dataset(policy, episodes=3, seed=2, batch_size=2)
    with torch.no_grad():
        out = policy(TensorDict({"observation": data.observations}, [len(data.actions)]))
    assert data.logits is not None and data.logits.shape == (len(data.actions), 4)
    torch.testing.assert_close(data.logits, out["logits"], atol=1e-6, rtol=1e-6)
    assert [t.dtype for t in (data.actions, data.episode, data.step)] == [torch.int64] * 3
    assert data.episode.tolist() == sorted(data.episode.tolist())  # episode-major
    continuous = make_policy("ff", hidden=32, num_actions=2, action="continuous",
                             action_low=[-1.0, -1.0], action_high=[1.0, 1.0])
    assert collect_vc_dataset(continuous, episodes=2, seed=2).logits is None


def test_the_data_set_is_collected_in_eval_mode_and_leaves_the_mode_as_it_was(capsys):
    policy = make_policy("ff", hidden=16)
    modes = []
    policy.register_forward_pre_hook(lambda module, args: modes.append(module.training))
    for mode in (True, False):
        modes.clear()
        collect_vc_dataset(policy.train(mode), episodes=1, seed=0)
        assert modes and not any(modes) and policy.training is mode
    collect_vc_dataset(policy, episodes=2, seed=0, batch_size=1, progress=True)
    err = capsys.readouterr().err
    assert re.search(r"(^|\r)VC data set: ", err) and "2/2 [" in err
    assert re.search(r"(batch/s|s/batch)\]", err)
    # the defaults: the paper's 100 episodes, 200 steps, 50 side by side, seed 0, no bar
    import inspect

    params = inspect.signature(collect_vc_dataset).parameters
    assert {k: params[k].default for k in ("episodes", "max_steps", "batch_size", "seed",
                                           "progress", "map_set")} == {
        "episodes": 100, "max_steps": 200, "batch_size": 50, "seed": 0, "progress": False,
        "map_set": "train"}


@pytest.mark.parametrize("kwargs, match", [
    ({"episodes": 0}, "episodes must be an int >= 1, got 0"),
    ({"max_steps": 0}, "max_steps must be an int >= 1, got 0"),
    ({"batch_size": 0}, "batch_size must be an int >= 1, got 0"),
    ({"seed": 1.5}, "seed must be an int, got 1.5"),
    ({"seed": True}, "seed must be an int, got True"),
])
def test_collect_names_each_bad_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        collect_vc_dataset(make_policy("ff", hidden=8), **{"episodes": 1, **kwargs})


def test_collect_refuses_a_map_list_with_something_else_in_it():
    maps = [*map_set("train")[:2], "cul_de_sac"]
    with pytest.raises(TypeError, match="map_set must be a map-set name or a sequence of MapSpec"):
        collect_vc_dataset(make_policy("ff", hidden=8), episodes=1, map_set=maps)


def test_the_estimate_keeps_its_ball_and_settings_and_reads_float32_as_float64():
    x, y = _known_margin_features(2.0)
    for normalize in (None, "radius", "per_unit"):
        est = estimate_vc(x, y, C=2.0, normalize=normalize)
        assert est.normalize == normalize and est.C == 2.0
        assert est.ball.radius == est.radius and est.ball.center.shape == (x.shape[1],)
    # float32 features are read in float64: the same estimate as their float64 copy
    x32 = x.astype(np.float32)
    a = estimate_vc(x32, y)
    b = estimate_vc(x32.astype(np.float64), y)
    assert [c.eta for c in a.classes] == [c.eta for c in b.classes] and a.radius == b.radius


def test_a_class_missing_at_the_end_or_holding_every_sample_is_named():
    x = np.array([[0.0, 1.0], [1.0, 0.0], [2.0, 1.0], [0.5, 0.5]])
    with pytest.raises(ValueError, match=r"class 'left' \(label 3\) has no sample of the N=4"):
        estimate_vc(x, [0, 1, 2, 1])
    with pytest.raises(ValueError, match=r"class 'a' \(label 0\) has every sample of the N=4"):
        estimate_vc(x, [0, 0, 0, 0], class_names=("a", "b"))
    with pytest.raises(ValueError, match=r"labels must have shape \[N\] = \(4,\)"):
        estimate_vc(x, [0, 1, 0])


def test_a_class_the_svm_cannot_tell_apart_has_zero_weight_and_zero_eta():
    """Each feature value carries both labels equally: the best w is 0 exactly (every α at
    C: w = C·(1 − 1 − 1 + 1)), so η_est = (R·|w|)² = 0 and the margin is infinite."""
    x, y = np.array([[1.0], [-1.0], [1.0], [-1.0]]), np.array([0, 0, 1, 1])
    est = estimate_vc(x, y, C=1.0, class_names=("a", "b"))
    assert est.radius == 1.0
    assert [(c.eta, c.margin, c.train_error) for c in est.classes] == [(0.0, math.inf, 50.0)] * 2


def test_a_hard_margin_class_that_is_not_separable_has_no_support_and_no_error():
    """Alternating labels on a line: no threshold separates them, for either class."""
    x, y = np.array([[0.0], [1.0], [2.0], [3.0]]), np.array([0, 1, 0, 1])
    est = estimate_vc(x, y, C=math.inf, class_names=("a", "b"))
    assert [c.separable for c in est.classes] == [False, False]
    for c in est.classes:
        assert c.n_support == 0 and math.isnan(c.eta) and math.isnan(c.margin)
        assert math.isnan(c.train_error) and c.count == 2
    assert [(c.name, c.label) for c in est.classes] == [("a", 0), ("b", 1)]


def _hand_estimate(radius, rows):
    from memnav_rl.evaluation.generalization.vc import VCClassEstimate

    classes = tuple(VCClassEstimate(name, i, count, eta, margin, nsv, err)
                    for i, (name, count, eta, margin, nsv, err) in enumerate(rows))
    return VCEstimate(radius=radius, ball=None, classes=classes, n_samples=30, dim=4, C=0.5)


def test_table_ii_and_the_csv_rows_of_hand_written_estimates_cell_by_cell():
    """Every cell written out: η_est with one decimal and thousands grouped, the margin with
    two, nSV, the error with one; NaN as "nan"; a class the first model has and another
    lacks is "absent"."""
    a = _hand_estimate(3.14159, [("down", 10, 12345.678, 0.5, 7, 2.25),
                                 ("up", 20, math.nan, math.nan, 0, 50.0)])
    b = _hand_estimate(10.0, [("down", 30, 0.04, 1234.5, 3, 0.0)])
    assert vc_table({"ff": a, "dnc": b}).splitlines() == [
        "| Model (radius) | Measure | down | up |",
        "|---|---|---|---|",
        "| ff (3.14) | η_est | 12,345.7 | nan |",
        "|  | margin | 0.50 | nan |",
        "|  | nSV | 7 | 0 |",
        "|  | Training Err. (%) | 2.2 | 50.0 |",
        "| dnc (10.00) | η_est | 0.0 | absent |",
        "|  | margin | 1,234.50 | absent |",
        "|  | nSV | 3 | absent |",
        "|  | Training Err. (%) | 0.0 | absent |",
    ]
    assert a.table("ff") == vc_table({"ff": a}) and a.table().startswith(
        "| Model (radius) | Measure | down | up |\n|---|---|---|---|\n| model (3.14) |")
    assert a.rows("ff") == [
        {"model": "ff", "radius": 3.14159, "class": "down", "count": 10, "eta_est": 12345.678,
         "margin": 0.5, "n_support": 7, "train_error_pct": 2.25, "n_samples": 30, "C": 0.5},
        {"model": "ff", "radius": 3.14159, "class": "up", "count": 20, "eta_est": a["up"].eta,
         "margin": a["up"].margin, "n_support": 0, "train_error_pct": 50.0, "n_samples": 30,
         "C": 0.5},
    ]
    assert b.rows()[0]["model"] == ""


def test_per_unit_standardizing_drops_constant_units_even_with_a_rounded_spread():
    """A unit constant over the data set has no scale and is dropped; 0.1 repeated has a
    float64 std of 1.4e-17, not 0, and is dropped all the same. The rest is standardized."""
    x, y = _known_margin_features(2.0)
    rng = np.random.default_rng(4)
    x = x * rng.uniform(0.5, 4.0, x.shape[1])  # unequal unit scales
    wide = np.hstack([x, np.full((len(x), 1), 0.1), np.full((len(x), 1), 7.0)])
    assert np.std(wide[:, -2]) > 0.0  # the rounding the rule guards against
    got = estimate_vc(wide, y, normalize="per_unit")
    assert got.dropped_units == 2 and estimate_vc(x, y, normalize="per_unit").dropped_units == 0
    z = (x - x.mean(0)) / x.std(0)
    ref = estimate_vc(z / min_enclosing_ball(z).radius, y)  # standardized, then unit radius
    np.testing.assert_allclose([c.eta for c in got.classes], [c.eta for c in ref.classes],
                               rtol=1e-6)
    assert got.radius == pytest.approx(1.0)


def test_radius_normalizing_drops_no_unit_and_a_spread_that_underflows_counts_as_constant():
    """normalize="radius" rescales the whole space: a constant unit stays, nothing is
    dropped, and the estimate is the plain one's (eta is scale free). Under "per_unit" a
    unit whose values differ by 1e-200 has a variance that underflows to 0 in float64: it
    cannot be standardized, and is dropped as a constant one is."""
    x, y = _known_margin_features(2.0)
    wide = np.hstack([x, np.full((len(x), 1), 7.0)])
    radius = estimate_vc(wide, y, normalize="radius")
    assert radius.dropped_units == 0
    np.testing.assert_allclose([c.eta for c in radius.classes],
                               [c.eta for c in estimate_vc(x, y).classes], rtol=1e-6)
    tiny = np.zeros((len(x), 1))
    tiny[::2] = 1e-200
    assert np.any(tiny != tiny[:1]) and np.sqrt(((tiny - tiny.mean()) ** 2).mean()) == 0.0
    got = estimate_vc(np.hstack([x, tiny]), y, normalize="per_unit")
    assert got.dropped_units == 1
    ref = estimate_vc(x, y, normalize="per_unit")
    np.testing.assert_allclose([c.eta for c in got.classes], [c.eta for c in ref.classes], rtol=1e-9)


def test_unit_radius_features_stay_as_they_are_and_a_single_point_is_refused():
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # ball radius exactly 1
    y = np.array([0, 0, 1, 1])
    got = estimate_vc(x, y, class_names=("a", "b"), normalize="radius")
    plain = estimate_vc(x, y, class_names=("a", "b"))
    assert got.radius == plain.radius == 1.0
    assert [c.eta for c in got.classes] == pytest.approx([c.eta for c in plain.classes])
    with pytest.raises(ValueError, match="radius"):
        estimate_vc(np.ones((4, 2)), y, class_names=("a", "b"), normalize="radius")


def test_a_named_test_set_is_drawn_with_the_seed_and_a_plain_callable_policy_works():
    ff = make_policy("ff", hidden=8)
    data = collect_vc_dataset(ff, episodes=3, map_set="extrap", seed=3)
    drawn = map_set("extrap", seed=3)  # the extrapolation set's draw of seed 3 ...
    other = map_set("extrap", seed=0)  # ... is not seed 0's, on the third map picked
    picked = np.random.default_rng(3).permutation(len(drawn))[:3]
    assert [drawn[i] == other[i] for i in picked] == [True, True, False]
    assert list(data.maps) == [drawn[i] for i in picked]
    assert data.maps == collect_vc_dataset(ff, episodes=3, map_set=drawn, seed=3).maps
    again = collect_vc_dataset(lambda td: ff(td), episodes=3, map_set="extrap", seed=3)
    assert torch.equal(again.features, data.features) and again.maps == data.maps


def test_the_default_data_set_is_the_paper_s_100_seed_0_episodes_without_a_bar(capsys):
    ff = make_policy("ff", hidden=8)
    data = collect_vc_dataset(ff)
    assert len(data.maps) == 100 and int(data.episode.max()) == 99
    assert capsys.readouterr().err == ""
    one = collect_vc_dataset(ff, episodes=1, seed=0)
    assert data.maps[0] == one.maps[0] != collect_vc_dataset(ff, episodes=1, seed=1).maps[0]


def test_features_that_require_grad_are_read_as_their_values():
    # features straight out of a network (autograd on) give the estimate of their values
    x, y = _known_margin_features(2.0)
    live = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    got, ref = estimate_vc(live, y), estimate_vc(x, y)
    assert [c.eta for c in got.classes] == pytest.approx([c.eta for c in ref.classes], rel=1e-12)
    assert got.radius == pytest.approx(ref.radius, rel=1e-12)


@pytest.mark.parametrize("scale", [1e-4, 1e4])
def test_the_hard_margin_is_found_at_any_feature_scale(scale):
    """The penalties tried are in units of the features' span: features scaled by 1e-4 or
    1e4 give the same hard-margin eta (scale free) and a margin scaled with them, the
    known a/sqrt(3) of the construction."""
    x, y = _known_margin_features(2.0)
    base, scaled = estimate_vc(x, y, C=math.inf), estimate_vc(x * scale, y, C=math.inf)
    assert [c.eta for c in scaled.classes] == pytest.approx([c.eta for c in base.classes], rel=1e-6)
    assert [c.margin for c in scaled.classes] == pytest.approx(
        [scale * 2.0 / math.sqrt(3.0)] * 4, rel=1e-6)


def test_a_solver_error_moves_on_to_the_next_penalty_and_is_named_when_every_one_fails(monkeypatch):
    from memnav_rl.evaluation.generalization import vc

    x, y = _known_margin_features(2.0)
    ref = estimate_vc(x, y, C=math.inf)
    real, calls = vc.linear_svm, []

    def fails_first(*args, **kwargs):  # the certificate refuses the first penalty only
        calls.append(kwargs["C"])
        if len(calls) == 1:
            raise RuntimeError("no certificate at this penalty")
        return real(*args, **kwargs)

    monkeypatch.setattr(vc, "linear_svm", fails_first)
    got = estimate_vc(x, y, C=math.inf)
    assert [c.eta for c in got.classes] == pytest.approx([c.eta for c in ref.classes], rel=1e-6)
    assert calls[1] > calls[0]  # went on to the next, larger penalty

    def always_fails(*args, **kwargs):
        raise RuntimeError("no certificate at this penalty")

    monkeypatch.setattr(vc, "linear_svm", always_fails)
    with pytest.raises(RuntimeError, match=r"did not converge for C up to 1e\+12 \(in units of "
                                           r"the features' span\): no certificate at this penalty"):
        estimate_vc(x, y, C=math.inf)


def test_an_expert_episode_longer_than_the_step_limit_is_cut_at_200_steps_by_default():
    # The longest expert episode of the paper's sets: the length-120 U of the extrapolation
    # set, 362 steps (evaluate(ExpertPolicy(), map_set("extrap"), max_steps=400)); the data
    # set keeps its first 200 by default, or max_steps of them.
    u = MapSpec("cul_de_sac", 120, 0)
    ff = make_policy("ff", hidden=8)
    assert len(collect_vc_dataset(ff, episodes=1, map_set=[u]).features) == 200
    assert len(collect_vc_dataset(ff, episodes=1, map_set=[u], max_steps=37).features) == 37
