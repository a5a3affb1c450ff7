"""Tests of memnav_rl.evaluation.confidence: Wilson and bootstrap intervals."""

import math
import warnings

import numpy as np
import pytest
from reference import exact_bootstrap_interval

from memnav_rl.evaluation.confidence import bootstrap_interval, wilson_interval


def test_wilson_matches_hand_worked_example():
    # k = 8, n = 10, z = 1.959964 (95 %): p = 0.8, z² = 3.841459,
    # centre = (0.8 + 3.841459/20) / (1 + 3.841459/10) = 0.992073 / 1.384146 = 0.716740
    # half = 1.959964 / 1.384146 * sqrt(0.8*0.2/10 + 3.841459/400) = 1.416009 * 0.160011
    low, high = wilson_interval(8, 10)
    centre = 0.992073 / 1.384146
    half = 1.959964 / 1.384146 * math.sqrt(0.016 + 3.841459 / 400)
    assert low == pytest.approx(centre - half, abs=1e-5)
    assert high == pytest.approx(centre + half, abs=1e-5)
    assert (round(low, 4), round(high, 4)) == (0.4902, 0.9433)


def test_wilson_against_score_test_inversion():
    # The Wilson interval is the set of p whose score statistic |p̂ - p| / sqrt(p(1-p)/n)
    # stays below z: check it by brute force on a fine grid of p.
    z = 1.959963984540054
    for k, n in [(0, 5), (3, 7), (50, 50), (37, 100)]:
        low, high = wilson_interval(k, n)
        ps = np.linspace(1e-6, 1 - 1e-6, 200001)
        inside = np.abs(k / n - ps) <= z * np.sqrt(ps * (1 - ps) / n)
        assert low == pytest.approx(ps[inside].min(), abs=2e-5)
        assert high == pytest.approx(ps[inside].max(), abs=2e-5)


def test_wilson_edges_and_confidence_monotone():
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(10, 10)[1] == 1.0
    # all successes: exactly 1, where the formula rounds to 0.9999999999999999 (n = 13)
    assert wilson_interval(13, 13)[1] == 1.0
    # One trial is enough: with k = 0, p = 0 the upper end is (z²/2 + z/2·z) / (1 + z²)
    z2 = 1.959963984540054**2
    assert wilson_interval(0, 1) == pytest.approx((0.0, z2 / (1 + z2)))
    assert wilson_interval(1, 1) == pytest.approx((1 / (1 + z2), 1.0))
    narrow = wilson_interval(30, 60, confidence=0.5)
    wide = wilson_interval(30, 60, confidence=0.99)
    assert wide[0] < narrow[0] < 0.5 < narrow[1] < wide[1]


@pytest.mark.parametrize(
    ("args", "err", "match"),
    [
        ((1, 0), ValueError, "trials must be >= 1, got 0"),
        ((5, 4), ValueError, r"successes must lie in \[0, trials=4\], got 5"),
        ((-1, 4), ValueError, r"successes must lie in \[0, trials=4\], got -1"),
        ((1.0, 4), TypeError, "successes must be an int, got 1.0"),
        ((1, 4.0), TypeError, "trials must be an int, got 4.0"),
    ],
)
def test_wilson_rejects_bad_counts(args, err, match):
    with pytest.raises(err, match=match):
        wilson_interval(*args)


@pytest.mark.parametrize(
    ("confidence", "err"),
    [(1.0, ValueError), (0.0, ValueError), (-0.5, ValueError), (True, TypeError), ("0.9", TypeError)],
)
def test_wilson_rejects_bad_confidence(confidence, err):
    with pytest.raises(err, match="confidence must"):
        wilson_interval(1, 2, confidence=confidence)


def test_bootstrap_contains_mean_and_shrinks_with_n():
    rng = np.random.default_rng(1)
    small = rng.random(20)
    large = rng.random(2000)
    lo_s, hi_s = bootstrap_interval(small, seed=3)
    lo_l, hi_l = bootstrap_interval(large, seed=3)
    assert lo_s < small.mean() < hi_s
    assert lo_l < large.mean() < hi_l
    assert hi_l - lo_l < (hi_s - lo_s) / 3
    # Normal approximation of the mean's spread: width ≈ 2·1.96·σ/√n within 15 %.
    expected = 2 * 1.96 * large.std() / math.sqrt(large.size)
    assert hi_l - lo_l == pytest.approx(expected, rel=0.15)


def test_bootstrap_weighted_is_pooled_ratio_and_reproducible():
    acc = np.array([1.0, 0.0, 0.5])
    steps = np.array([10.0, 30.0, 20.0])
    # Every resample's statistic is sum(steps*acc)/sum(steps) of the drawn episodes; the
    # interval must contain the full-sample pooled value 20/60.
    lo, hi = bootstrap_interval(acc, steps, seed=0)
    assert lo <= 20 / 60 <= hi
    assert (lo, hi) == bootstrap_interval(acc, steps, seed=0)
    assert 0.0 <= lo and hi <= 1.0


@pytest.mark.parametrize("confidence", [0.6, 0.8])
@pytest.mark.parametrize("weights", [None, [1.0, 1.0, 8.0]])
def test_bootstrap_lands_on_the_quantiles_of_the_exact_bootstrap_distribution(confidence, weights):
    # Three items, 27 equally likely resamples, enumerated (tests/reference.py): with the
    # weights the heavy item pulls every resample's mean towards 1, so the upper end is
    # 16/17 (0.6) or 33/34 (0.8), where the unweighted mean gives 2/3 or 5/6.
    values = [0.0, 0.5, 1.0]
    want = exact_bootstrap_interval(values, weights, confidence)
    got = bootstrap_interval(values, weights, confidence, n_resamples=20000, seed=0)
    assert got == pytest.approx(want, abs=1e-12)
    if weights is not None:
        assert want != exact_bootstrap_interval(values, None, confidence)
        assert want[1] == pytest.approx({0.6: 16 / 17, 0.8: 33 / 34}[confidence])


def test_bootstrap_defaults_shapes_and_zero_weights():
    rng = np.random.default_rng(5)
    values, weights = rng.random(12), rng.integers(1, 9, 12).astype(float)
    # the reported intervals use the defaults: 2000 resamples from seed 0
    assert bootstrap_interval(values) == bootstrap_interval(values, n_resamples=2000, seed=0)
    assert bootstrap_interval(values) != bootstrap_interval(values, n_resamples=2000, seed=1)
    assert bootstrap_interval(values) != bootstrap_interval(values, n_resamples=2001, seed=0)
    # float32 inputs (a torch tensor's, say) are computed in float64 all the same
    v32, w32 = values.astype(np.float32), (rng.random(12) + 0.5).astype(np.float32)
    assert bootstrap_interval(v32) == bootstrap_interval(v32.astype(np.float64))
    assert bootstrap_interval(values, w32) == bootstrap_interval(values, w32.astype(np.float64))
    # any shape is read as its flattened items (values and weights alike)
    flat = bootstrap_interval(values, weights, seed=2)
    assert bootstrap_interval(values.reshape(3, 4), weights.reshape(3, 4), seed=2) == flat
    # one resample is a valid bootstrap: its single mean is both ends
    low, high = bootstrap_interval(values, n_resamples=1)
    assert low == high and values.min() <= low <= values.max()
    # a zero weight is allowed and counts for nothing: every resample that holds another
    # item has mean 1, one of the first item alone has no weight and is dropped (quietly)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert bootstrap_interval([0.0, 1.0, 1.0], [0.0, 1.0, 2.0]) == (1.0, 1.0)
    assert all(math.isnan(x) for x in bootstrap_interval([1.0, 2.0], [0.0, 0.0]))
    # a constant is its own interval, exactly (no rounding of a mean of 0.1s)
    assert bootstrap_interval([0.1] * 7, [1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 1.0]) == (0.1, 0.1)
    # two items: resample means 0, 1/2, 1 with probabilities 1/4, 1/2, 1/4
    assert bootstrap_interval([0.0, 1.0]) == (0.0, 1.0)
    assert bootstrap_interval([0.0, 1.0], confidence=0.4) == (0.5, 0.5)
    assert bootstrap_interval([0.0, 1.0], [0.5, 0.5], seed=3) == bootstrap_interval([0.0, 1.0], seed=3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(weights=[1.0, -1.0, 1.0]), "weights must be finite and non-negative"),
        (dict(weights=[1.0, math.nan, 1.0]), "weights must be finite and non-negative"),
        (dict(weights=[1.0, math.inf, 1.0]), "weights must be finite and non-negative"),
        (dict(n_resamples=2.5), "n_resamples must be an int >= 1, got 2.5"),
        (dict(n_resamples=True), "n_resamples must be an int >= 1, got True"),
        (dict(n_resamples=0), "n_resamples must be an int >= 1, got 0"),
    ],
)
def test_bootstrap_rejects_bad_weights_and_resample_counts(kwargs, match):
    with pytest.raises(ValueError, match=match):
        bootstrap_interval([0.0, 0.5, 1.0], **kwargs)


def test_bootstrap_drops_nan_and_degenerate_cases():
    assert bootstrap_interval([math.nan, 2.0, math.nan]) == (2.0, 2.0)
    lo, hi = bootstrap_interval([math.nan, math.nan])
    assert math.isnan(lo) and math.isnan(hi)
    with pytest.raises(ValueError, match="weights"):
        bootstrap_interval([1.0, 2.0], [1.0])


def test_seed_interval_against_a_hand_computed_t_interval():
    """Three seeds 0.90, 1.00, 0.80: mean 0.9, s = 0.1, t_{0.975, 2} = 4.302653 (tables)."""
    from memnav_rl.evaluation import seed_interval

    mean, low, high = seed_interval([0.9, 1.0, 0.8])
    half = 4.302653 * 0.1 / 3**0.5
    assert mean == pytest.approx(0.9)
    assert (low, high) == pytest.approx((0.9 - half, 0.9 + half), abs=1e-6)
    assert seed_interval([0.7, float("nan")])[0] == 0.7
    assert all(x != x for x in seed_interval([0.7])[1:])  # one seed: no interval
    assert seed_interval([0.5, 0.5, 0.5]) == (0.5, 0.5, 0.5)
    # float32 figures are averaged in float64
    f32 = np.array([0.9, 1.0, 0.8, 0.7], dtype=np.float32)
    assert seed_interval(f32) == seed_interval(f32.astype(np.float64))


def test_seed_interval_is_clipped_to_the_bounds_of_the_figure():
    # 3 seeds of a success rate, 100, 100, 70: mean 90, s = √300, t_{0.975,2} = 4.302653
    # → half-width 4.302653 · 10 = 43.03, i.e. [46.97, 133.03] before clipping to [0, 100].
    from memnav_rl.evaluation import seed_interval

    mean, low, high = seed_interval([100.0, 100.0, 70.0])
    assert mean == 90.0 and high == pytest.approx(90.0 + 43.02653, abs=1e-4)
    mean, low, high = seed_interval([100.0, 100.0, 70.0], bounds=(0.0, 100.0))
    assert (mean, high) == (90.0, 100.0) and low == pytest.approx(90.0 - 43.02653, abs=1e-4)
    assert seed_interval([0.0, 0.0, 30.0], bounds=(0.0, 100.0))[1] == 0.0
    with pytest.raises(ValueError, match="bounds must be"):
        seed_interval([1.0, 2.0], bounds=(1.0, 0.0))
    # a single admissible value is a valid range: the interval is that value
    assert seed_interval([1.0, 2.0], bounds=(1.5, 1.5)) == (1.5, 1.5, 1.5)


# --- rank correlation within strata -------------------------------------------------------

def test_stratified_rank_correlation_is_the_pair_weighted_mean_of_scipy_within_each_stratum():
    from scipy.stats import kendalltau, spearmanr

    from memnav_rl.evaluation.confidence import rank_correlation_interval

    rng = np.random.default_rng(3)
    sizes = {"ff": 4, "lstm": 6, "dnc": 9}
    x, y, labels = [], [], []
    for label, k in sizes.items():
        xs = rng.normal(size=k) + 10 * len(labels)  # strata far apart in x ...
        ys = 0.5 * xs + rng.normal(size=k) - 20 * len(labels)  # ... and trending the other way
        x += list(xs)
        y += list(ys)
        labels += [label] * k
    x += [math.nan, 1.0, 2.0]  # a NaN pair is dropped; a stratum of 2 pairs has no coefficient
    y += [0.0, 1.0, 2.0]
    labels += ["ff", "gru", "gru"]
    for method, ref in (("spearman", spearmanr), ("kendall", kendalltau)):
        est, lo, hi, n = rank_correlation_interval(x, y, method, n_resamples=500, strata=labels)
        start, expected = 0, 0.0
        for k in sizes.values():
            expected += k * ref(x[start:start + k], y[start:start + k])[0]
            start += k
        assert n == sum(sizes.values())
        assert est == pytest.approx(expected / n, abs=1e-12)
        assert lo <= est <= hi
        pooled = rank_correlation_interval(x, y, method)[0]
        assert pooled < 0 < est  # between strata the trend is down, within each it is up


def test_one_stratum_is_the_unstratified_interval_and_labels_must_pair_up():
    from memnav_rl.evaluation.confidence import rank_correlation_interval

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=12), rng.normal(size=12)
    plain = rank_correlation_interval(x, y, n_resamples=300, seed=5)
    one = rank_correlation_interval(x, y, n_resamples=300, seed=5, strata=["a"] * 12)
    assert one == pytest.approx(plain, abs=1e-12)  # same pairs, same draws
    lonely = rank_correlation_interval(x[:4], y[:4], strata=["a", "a", "b", "b"])
    assert math.isnan(lonely[0]) and lonely[3] == 0
    with pytest.raises(ValueError, match="strata must label every pair, got 3 labels for 12"):
        rank_correlation_interval(x, y, strata=["a", "b", "c"])


def test_rank_correlation_boundaries_defaults_and_constant_resamples():
    from memnav_rl.evaluation.confidence import rank_correlation_interval

    # three pairs are enough for a coefficient, two are not
    assert rank_correlation_interval([1, 2, 3], [1, 3, 2])[0] == pytest.approx(0.5)
    assert math.isnan(rank_correlation_interval([1, 2], [1, 2])[0])
    # None is a missing value, as NaN is
    assert rank_correlation_interval([1, None, 2, 3, 4], [1, 5, 2, 3, 4])[3] == 4
    # ... in y too, and the rest is ranked as if the pair had never been there
    with_gap = rank_correlation_interval([1, 5, 2, 3, 4], [1, None, 2, 4, 3])
    assert with_gap == rank_correlation_interval([1, 2, 3, 4], [1, 2, 4, 3])
    assert with_gap[0] == pytest.approx(0.8) and with_gap[3] == 4
    # the documented defaults: 2000 resamples, seed 0
    x, y = [3, 1, 4, 1, 5, 9, 2, 6], [2, 7, 1, 8, 2, 8, 1, 8]
    assert rank_correlation_interval(x, y) == rank_correlation_interval(x, y, n_resamples=2000, seed=0)
    # one resample is a valid request: its interval is that resample's coefficient
    _est, lo, hi, _n = rank_correlation_interval(x, y, n_resamples=1, seed=3)
    assert math.isfinite(lo) and lo == hi
    _est, lo, hi, _n = rank_correlation_interval(x, y, n_resamples=1, seed=3, strata=["a"] * 8)
    assert math.isfinite(lo) and lo == hi
    # x takes its larger value only at the largest y: every resample with both values of x
    # ranks positive, and the ~32 % of resamples where x is constant are left out (not 0)
    for method in ("spearman", "kendall"):
        assert rank_correlation_interval([1, 1, 1, 2], [1, 2, 3, 4], method)[1] > 0
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="confidence must be in"):
            rank_correlation_interval(x, y, confidence=bad)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="n_resamples must be an int >= 1"):
            rank_correlation_interval(x, y, n_resamples=bad)


def test_stratified_counts_a_stratum_of_three_skips_a_constant_one_and_mixed_labels():
    from scipy.stats import spearmanr

    from memnav_rl.evaluation.confidence import rank_correlation_interval

    # stratum 0: constant x, no coefficient (sorted first: must not end the loop);
    # stratum 1: 3 pairs; stratum "b": 5 pairs
    x = [5, 5, 5, 1, 2, 3, 1, 2, 3, 4, 5]
    y = [1, 2, 3, 3, 1, 2, 5, 3, 4, 1, 2]
    labels = [0, 0, 0, 1, 1, 1, "b", "b", "b", "b", "b"]
    est, _lo, _hi, n = rank_correlation_interval(x, y, strata=labels, n_resamples=200)
    want = (3 * spearmanr(x[3:6], y[3:6])[0] + 5 * spearmanr(x[6:], y[6:])[0]) / 8
    assert n == 8 and est == pytest.approx(want, abs=1e-12)


def test_a_resample_whose_stratum_is_constant_leaves_that_stratum_out_of_its_mean():
    from memnav_rl.evaluation.confidence import rank_correlation_interval

    # stratum a always ranks +1 where defined, b always -1; 3 pairs each, so about 1 in 9
    # resamples of each is constant. Means: 0 (both), +1 (only a), -1 (only b); a
    # constant stratum given any weight would pull those to ±0.75.
    x = [1, 2, 3, 1, 2, 3]
    y = [1, 2, 3, 3, 2, 1]
    est, lo, hi, _n = rank_correlation_interval(x, y, strata=list("aaabbb"), n_resamples=4000)
    assert est == 0.0 and (lo, hi) == (-1.0, 1.0)
