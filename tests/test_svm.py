"""linear_svm: against scikit-learn's SVC(kernel="linear"), hand cases and the KKT conditions."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.svm import SVC

from memnav_rl.evaluation.generalization.svm import SVMResult, linear_svm


def _primal(res_w: np.ndarray, res_b: float, x: np.ndarray, y: np.ndarray, c: float) -> float:
    return 0.5 * res_w @ res_w + c * np.maximum(0.0, 1.0 - y * (x @ res_w + res_b)).sum()


def _reference(x: np.ndarray, y: np.ndarray, c: float = 1.0) -> SVC:
    return SVC(kernel="linear", C=c, tol=1e-6, max_iter=-1).fit(x, y)


def _check_kkt(
    res: SVMResult,
    x: np.ndarray,
    y: np.ndarray,
    c: float,
    tol: float = 1e-6,
    balance: float = 1e-8,
    w_atol: float = 1e-8,
) -> None:
    """Dual feasibility, w = Σαᵢyᵢxᵢ, and complementary slackness on every point."""
    alpha = np.zeros(len(y))
    alpha[res.support] = res.dual_coef
    assert np.all((alpha >= 0) & (alpha <= c * (1 + 1e-12)))
    assert abs(alpha @ y) < balance * max(1.0, alpha.sum())
    np.testing.assert_allclose((alpha * y) @ x, res.weights, atol=w_atol)
    margins = y * (x @ res.weights + res.bias)
    assert np.all(margins[alpha == 0] >= 1 - tol)
    assert np.all(margins[alpha >= c * (1 - 1e-6)] <= 1 + tol)
    free = (alpha > 1e-6 * c) & (alpha < c * (1 - 1e-6))
    np.testing.assert_allclose(margins[free], 1.0, atol=tol)


def _blobs(n: int, dim: int, gap: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    y = np.where(rng.random(n) < 0.45, 1, -1)
    direction = rng.normal(size=dim)
    direction /= np.linalg.norm(direction)
    x = rng.normal(size=(n, dim)) + 0.5 * gap * y[:, None] * direction + rng.normal(size=dim)
    return x, y


def test_hand_case_two_points():
    res = linear_svm([[0.0, 1.0], [2.0, 1.0]], [-1, 1])
    np.testing.assert_allclose(res.weights, [1.0, 0.0], atol=1e-9)
    assert res.bias == pytest.approx(-1.0, abs=1e-9)
    assert res.margin == pytest.approx(1.0, rel=1e-9)
    assert res.n_support == 2 and res.train_error == 0.0


def test_hand_case_soft_margin_saturates():
    # Two points 0.5 apart: the hard margin needs |w| = 4, so α = 8 > C = 1 — both at the bound.
    res = linear_svm([[0.0], [0.5]], [-1, 1], C=1.0)
    # With α = C for both: w = C·0.5 = 0.5; any b in [−1.0, 0.75] works, midpoint chosen.
    np.testing.assert_allclose(res.weights, [0.5], atol=1e-9)
    assert res.margin == pytest.approx(2.0, rel=1e-9)
    np.testing.assert_allclose(res.dual_coef, [1.0, 1.0], atol=1e-9)
    assert -1.0 - 1e-9 <= res.bias <= 0.75 + 1e-9


def test_bias_only_solution_has_infinite_margin():
    # Positives in ± pairs, negatives with mean 0, twice as many positives: α = C on the
    # negatives and α = C·n₋/n₊ on the positives give w = 0, b = 1 (the KKT conditions hold).
    rng = np.random.default_rng(11)
    v, u = rng.normal(size=(30, 4)), rng.normal(size=(15, 4))
    x = np.vstack([v, -v, u, -u])
    y = np.concatenate([np.ones(60), -np.ones(30)]).astype(int)
    res = linear_svm(x, y, C=0.1)
    assert res.margin == float("inf")
    np.testing.assert_array_equal(res.weights, 0.0)
    assert res.bias == pytest.approx(1.0, abs=1e-6)
    assert res.train_error == pytest.approx(30 / 90)


@pytest.mark.parametrize(
    ("n", "dim", "gap", "seed"),
    [(200, 5, 6.0, 0), (300, 10, 8.0, 1), (60, 150, 0.5, 2)],
    ids=["separable", "separable-10d", "wide-D>N"],
)
def test_matches_sklearn_separable(n, dim, gap, seed):
    x, y = _blobs(n, dim, gap, seed)
    ref = _reference(x, y)
    res = linear_svm(x, y)
    ref_margin = 1 / np.linalg.norm(ref.coef_[0])
    assert res.margin == pytest.approx(ref_margin, rel=1e-4)
    assert res.n_support == ref.n_support_.sum()
    assert res.train_error == pytest.approx(np.mean(ref.predict(x) != y))
    np.testing.assert_allclose(res.weights, ref.coef_[0], rtol=1e-3, atol=1e-4)
    assert _primal(res.weights, res.bias, x, y, 1.0) <= _primal(
        ref.coef_[0], ref.intercept_[0], x, y, 1.0
    ) * (1 + 1e-9)
    _check_kkt(res, x, y, 1.0)


@pytest.mark.parametrize(
    ("n", "dim", "gap", "seed", "c"),
    [(300, 5, 1.5, 3, 1.0), (400, 20, 1.0, 4, 1.0), (250, 8, 0.0, 5, 0.3), (200, 3, 2.0, 6, 10.0)],
    ids=["overlap", "overlap-20d", "no-signal-C0.3", "overlap-C10"],
)
def test_matches_sklearn_non_separable(n, dim, gap, seed, c):
    x, y = _blobs(n, dim, gap, seed)
    ref = _reference(x, y, c)
    res = linear_svm(x, y, C=c)
    assert res.train_error > 0
    assert res.margin == pytest.approx(1 / np.linalg.norm(ref.coef_[0]), rel=1e-4)
    assert res.n_support == ref.n_support_.sum()
    assert res.train_error == pytest.approx(np.mean(ref.predict(x) != y))
    assert res.bias == pytest.approx(ref.intercept_[0], abs=1e-3)
    assert _primal(res.weights, res.bias, x, y, c) <= _primal(
        ref.coef_[0], ref.intercept_[0], x, y, c
    ) * (1 + 1e-9)
    _check_kkt(res, x, y, c)


def test_duplicated_points_with_conflicting_labels():
    x, y = _blobs(120, 4, 3.0, 7)
    x = np.vstack([x, x[:10]])
    y = np.concatenate([y, -y[:10]])  # the same features labelled both ways
    ref = _reference(x, y)
    res = linear_svm(x, y)
    assert res.margin == pytest.approx(1 / np.linalg.norm(ref.coef_[0]), rel=1e-4)
    assert res.train_error == pytest.approx(np.mean(ref.predict(x) != y))
    _check_kkt(res, x, y, 1.0)


def test_larger_network_like_problem_kkt():
    rng = np.random.default_rng(8)
    truth = rng.integers(0, 4, 1200)
    x = np.maximum(rng.normal(size=(4, 64))[truth] + 0.5 * rng.normal(size=(1200, 64)), 0.0) * 3
    labels = truth.copy()
    flip = rng.random(1200) < 0.08
    labels[flip] = rng.integers(0, 4, flip.sum())  # label noise: not separable
    y = np.where(labels == 2, 1, -1)
    res = linear_svm(x, y)
    assert 0 < res.train_error < 0.2
    _check_kkt(res, x, y, 1.0, tol=1e-7)


def test_translation_only_moves_the_bias():
    x, y = _blobs(150, 6, 2.0, 9)
    shift = np.arange(6.0) * 50
    a, b = linear_svm(x, y), linear_svm(x + shift, y)
    np.testing.assert_allclose(b.weights, a.weights, atol=1e-7)
    assert b.bias == pytest.approx(a.bias - a.weights @ shift, abs=1e-6)
    assert b.n_support == a.n_support


def test_predict_and_torch_input():
    x, y = _blobs(100, 3, 5.0, 10)
    res = linear_svm(torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y))
    np.testing.assert_array_equal(res.predict(x), np.where(x @ res.weights + res.bias > 0, 1, -1))
    assert np.mean(res.predict(x) != y) == res.train_error


@pytest.mark.parametrize(
    ("x", "y", "kwargs", "error", "match"),
    [
        ([[0.0], [1.0]], [0, 1], {}, ValueError, "only -1 and \\+1"),
        ([[0.0], [1.0]], [1, 1], {}, ValueError, "both classes"),
        ([[0.0]], [1], {}, ValueError, "both classes"),
        ([[0.0], [1.0]], [-1, 1, 1], {}, ValueError, "shape"),
        ([[0.0], [np.nan]], [-1, 1], {}, ValueError, "finite"),
        ([0.0, 1.0], [-1, 1], {}, ValueError, r"\[N, D\]"),
        ([[0.0], [1.0]], [True, False], {}, TypeError, "dtype"),
        ([[0.0], [1.0]], [-1, 1], {"C": 0.0}, ValueError, "C must"),
        ([[0.0], [1.0]], [-1, 1], {"C": float("inf")}, ValueError, "C must"),
    ],
)
def test_rejects_bad_input(x, y, kwargs, error, match):
    with pytest.raises(error, match=match):
        linear_svm(x, y, **kwargs)


def _check_kkt_scaled(res: SVMResult, x: np.ndarray, y: np.ndarray, c: float) -> None:
    """The KKT conditions in the units of x, with tolerances relative to the problem's terms.

    A convex QP's KKT conditions certify optimality whatever solver produced the point.
    """
    alpha = np.zeros(len(y))
    alpha[res.support] = res.dual_coef
    assert np.all((alpha >= 0) & (alpha <= c * (1 + 1e-12)))
    assert abs(alpha @ y) <= 1e-8 * alpha.sum()
    xc = x - x.mean(axis=0)
    terms = alpha @ np.linalg.norm(xc, axis=1)  # rounding scale of Σαᵢyᵢxᵢ
    residual = np.linalg.norm((alpha * y) @ xc - res.weights)
    assert residual <= 1e-6 * np.linalg.norm(res.weights) + 1e-12 * terms
    margins = y * (x @ res.weights + res.bias)
    assert np.all(margins[alpha <= 1e-9 * c] >= 1 - 1e-6)
    assert np.all(margins[alpha >= c * (1 - 1e-9)] <= 1 + 1e-6)
    free = (alpha > 1e-6 * c) & (alpha < c * (1 - 1e-6))
    np.testing.assert_allclose(margins[free], 1.0, atol=1e-6)


@pytest.mark.parametrize("scale", [1e-3, 1e-1, 1.0, 1e2, 1e4, 1e6])
def test_any_scale_matches_sklearn_on_the_same_problem(scale):
    # SVM(s·X, C) is SVM(X, C·s²) with w/s, the same b and α/s²: sklearn solves the latter
    # on unit-scale X (libsvm needs no tricks there); with C fixed the answers differ by scale.
    x, y = _blobs(120, 4, 5.0, 12)
    res = linear_svm(scale * x, y, C=1.0)
    ref = SVC(kernel="linear", C=scale**2, tol=1e-9, max_iter=-1).fit(x, y)
    w_ref = ref.coef_[0] / scale
    assert res.margin == pytest.approx(1 / np.linalg.norm(w_ref), rel=1e-5)
    np.testing.assert_allclose(res.weights, w_ref, rtol=1e-4, atol=1e-5 * np.abs(w_ref).max())
    assert res.bias == pytest.approx(ref.intercept_[0], abs=1e-4)
    assert res.n_support == ref.n_support_.sum()
    assert res.train_error == pytest.approx(np.mean(ref.predict(x) != y))
    _check_kkt_scaled(res, scale * x, y, 1.0)


@pytest.mark.parametrize("scale", [1.0, 1e2, 1e4, 1e6])
def test_gaussian_features_with_random_labels_at_real_scale(scale):
    # The reported case: N(0, 100²) features, random labels (not separable). Before, ProxQP
    # returned no solution after ~20 s; sklearn's libsvm needs minutes at these scales.
    rng = np.random.default_rng(13)
    x = rng.normal(size=(400, 32)) * scale
    y = np.where(rng.random(400) < 0.5, 1, -1)
    res = linear_svm(x, y)
    _check_kkt_scaled(res, x, y, 1.0)
    assert 0 < res.train_error < 0.5
    if scale == 1.0:
        ref = _reference(x, y)
        assert res.margin == pytest.approx(1 / np.linalg.norm(ref.coef_[0]), rel=1e-4)


def test_wide_features_are_solved_in_the_span_of_the_points():
    # D = 4096 > N = 50: the solve runs in the N coordinates of the points; it used to build
    # a (D+1)² Newton matrix (33 s per SVM). Same answer as libsvm, which works on X Xᵀ.
    rng = np.random.default_rng(14)
    x = rng.normal(size=(50, 4096)) + 3.0
    y = np.where(rng.random(50) < 0.4, 1, -1)
    x[y > 0, :8] += 0.3
    res = linear_svm(x, y, C=0.01)
    ref = _reference(x, y, 0.01)
    assert res.margin == pytest.approx(1 / np.linalg.norm(ref.coef_[0]), rel=1e-5)
    np.testing.assert_allclose(res.weights, ref.coef_[0], atol=1e-5 * np.abs(ref.coef_[0]).max())
    assert res.bias == pytest.approx(ref.intercept_[0], abs=1e-4)
    assert res.n_support == ref.n_support_.sum()
    _check_kkt_scaled(res, x, y, 0.01)
    # w lies in the span of the centred points (the row space of X − x̄).
    xc = x - x.mean(axis=0)
    coef = np.linalg.lstsq(xc.T, res.weights, rcond=None)[0]
    np.testing.assert_allclose(xc.T @ coef, res.weights, atol=1e-9 * np.abs(res.weights).max())


def test_wide_features_equal_their_narrow_embedding():
    # Points in a 6-d subspace of R^3000 give the SVM of their 6 coordinates, rotated.
    x, y = _blobs(40, 6, 2.0, 15)
    basis = np.linalg.qr(np.random.default_rng(16).normal(size=(3000, 6)))[0]  # [3000, 6]
    narrow, wide = linear_svm(x, y), linear_svm(x @ basis.T, y)
    np.testing.assert_allclose(wide.weights, basis @ narrow.weights, atol=1e-9)
    assert wide.bias == pytest.approx(narrow.bias, abs=1e-9)
    assert wide.margin == pytest.approx(narrow.margin, rel=1e-9)
    np.testing.assert_array_equal(wide.support, narrow.support)


def test_features_too_large_for_float64_name_the_scale():
    # Finite features times 1e300 used to be reported as "X[0, 0] = nan".
    x, y = _blobs(30, 3, 4.0, 17)
    with pytest.raises(ValueError, match=r"X's scale is out of range.*C·spread² ~ 1e60"):
        linear_svm(x * 1e300, y)
    res = linear_svm(x * 2.0**300, y)  # 1e90: still solved, w in its own units
    ref = linear_svm(x, y, C=2.0**600)
    assert res.margin == pytest.approx(ref.margin * 2.0**300, rel=1e-9)


def test_dual_and_active_set_routes_give_the_same_answer(monkeypatch):
    import memnav_rl.evaluation.generalization.svm as svm

    x, y = _blobs(300, 5, 1.5, 3)
    dual = linear_svm(x, y)  # C·spread² in [1, 1e4]: ProxQP's decomposition goes first

    def failing(*args, **kwargs):
        raise RuntimeError("failed")

    monkeypatch.setattr(svm, "_decomposition", failing)
    primal = linear_svm(x, y)  # the primal active set takes over
    assert primal.margin == pytest.approx(dual.margin, rel=1e-6)
    assert primal.n_support == dual.n_support
    assert primal.bias == pytest.approx(dual.bias, abs=1e-6)
    _check_kkt(primal, x, y, 1.0)
    monkeypatch.setattr(svm, "_active_set", failing)
    with pytest.raises(RuntimeError, match="nearly a linear program"):
        linear_svm(x * 1e4, y)  # C·spread² ~ 1e9: the dual cannot help there


def _repeated(n, dim, distinct, seed, signal=0.0):
    """n rows drawn from `distinct` Gaussian rows, labels random or, with ``signal``, leaning
    on the first feature: the VC data sets repeat a feature wherever the history repeats."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(distinct, dim))
    x = base[rng.integers(0, distinct, n)]
    return x, np.where(signal * x[:, 0] + rng.normal(size=n) > 0.0, 1, -1)


def test_repeated_points_at_a_large_scale_are_solved():
    # C·spread² ~ 7e7 with 50 distinct rows in 1000: the copies of a point reach their margin
    # together, a degenerate vertex at each step, where the active set cycled (RuntimeError
    # after 4000 rounds, 17 s). Merged into one point of weight m·C each, it settles.
    x, y = _repeated(1000, 32, 50, 1)
    res = linear_svm(x * 1e3, y)
    _check_kkt_scaled(res, x * 1e3, y, 1.0)
    copies = [np.flatnonzero((x == x[i]).all(axis=1) & (y == y[i])) for i in res.support[:5]]
    for group in copies:  # the copies of a support vector share its α equally
        assert set(group) <= set(res.support.tolist())


def test_merged_active_set_equals_the_dual_and_sklearn_on_repeated_points(monkeypatch):
    import memnav_rl.evaluation.generalization.svm as svm

    x, y = _repeated(300, 4, 40, 2, signal=2.0)
    dual = linear_svm(x, y)
    ref = _reference(x, y)

    def failing(*args, **kwargs):
        raise RuntimeError("failed")

    monkeypatch.setattr(svm, "_decomposition", failing)
    primal = linear_svm(x, y)  # the merged primal active set
    for res in (dual, primal):
        assert res.margin == pytest.approx(1 / np.linalg.norm(ref.coef_[0]), rel=1e-5)
        np.testing.assert_allclose(res.weights, ref.coef_[0], atol=1e-5)
    assert primal.bias == pytest.approx(dual.bias, abs=1e-6)
    _check_kkt(primal, x, y, 1.0)


def test_a_degenerate_bias_only_optimum_by_hand(monkeypatch):
    """Random labels on 40 distinct rows in 4-d with C = 16 (unit spread): the optimum is w = 0
    and b = the majority's sign, where F = ½|w|² + C·Σ hinge = 2C·(minority count). A whole
    class then sits on its margin, more held points than coordinates, and the least-norm
    multipliers leave [0, C]: the active set cycled there (RuntimeError after 1200 rounds)."""
    import memnav_rl.evaluation.generalization.svm as svm

    def failing(*args, **kwargs):
        raise RuntimeError("failed")

    monkeypatch.setattr(svm, "_decomposition", failing)  # the primal active set decides
    x, y = _repeated(300, 4, 40, 2)
    x = x / np.sqrt(np.mean(np.sum((x - x.mean(0)) ** 2, axis=1)))  # unit spread: C̃ = C
    c = 16.0
    res = linear_svm(x, y, C=c)
    assert res.margin == float("inf") and np.all(res.weights == 0.0)
    majority = 1.0 if (y > 0).sum() > (y < 0).sum() else -1.0
    assert res.bias == pytest.approx(majority, abs=1e-9)
    hinge = np.maximum(0.0, 1.0 - y * res.bias).sum()
    assert c * hinge == pytest.approx(2 * c * min((y > 0).sum(), (y < 0).sum()), rel=1e-9)


def test_points_beyond_the_margin_are_never_counted_as_support_vectors():
    """Four points on a line, hard margin: only x = 1 and x = 3 lie on it (sklearn: 2), and
    the two outer points have α = 0 by complementary slackness."""
    from sklearn.svm import SVC

    X = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    y = np.array([-1, -1, 1, 1])
    res = linear_svm(X, y, C=1.0)
    ref = SVC(kernel="linear", C=1.0).fit(X, y)
    assert res.n_support == int(ref.n_support_.sum()) == 2
    assert sorted(res.support.tolist()) == sorted(ref.support_.tolist()) == [1, 2]
    np.testing.assert_allclose(res.dual_coef, np.abs(ref.dual_coef_[0]), atol=1e-6)


def _dual_objective(res: SVMResult, x: np.ndarray, y: np.ndarray) -> float:
    """Σαᵢ − ½|Σαᵢyᵢxᵢ|² of the returned α: equal to the primal objective only at the optimum."""
    alpha = np.zeros(len(y))
    alpha[res.support] = res.dual_coef
    w = (alpha * y) @ x
    return float(alpha.sum() - 0.5 * w @ w)


def _check_against_sklearn(res: SVMResult, x: np.ndarray, y: np.ndarray, c: float) -> None:
    """Optimal, and libsvm's answer no better: F(w, b) − F* >= ½|w − w*|² (F is ½|w|² plus a
    convex hinge term), so libsvm's excess objective bounds how far its w may be from ours."""
    ref = SVC(kernel="linear", C=c, tol=1e-10, max_iter=-1).fit(x, y)
    ours = _primal(res.weights, res.bias, x, y, c)
    theirs = _primal(ref.coef_[0], ref.intercept_[0], x, y, c)
    assert ours - _dual_objective(res, x, y) <= 1e-9 * max(1.0, ours)  # the active set's α
    assert ours <= theirs * (1 + 1e-9) + 1e-12
    assert theirs - ours <= 1e-6 * max(1.0, ours)
    distance = np.linalg.norm(ref.coef_[0] - res.weights)
    assert distance <= np.sqrt(2 * max(theirs - ours, 0.0)) + 1e-9 * max(1.0, ours)


def test_two_positives_of_an_untrained_policy_settle():
    """The reported case: features [30, 16] of an untrained feed-forward policy (float32, 6
    dead units, rank 10, float32-rounded affine dependencies), one-vs-all for the action
    with 2 samples, C = 1 (C·spread² = 1/16). The optimum is a hair from w = 0, where all 28
    negatives sit on their margin: the active set held dependent points on rounding noise
    and cycled there ("did not settle in 200 rounds"). Stored, not rebuilt from the policy,
    so that it stays this problem whatever the policy's initialisation becomes."""
    from pathlib import Path

    data = np.load(Path(__file__).parent / "data" / "svm_few_positives.npz")
    x = data["X"].astype(np.float64)
    y = np.where(data["y"] == 0, 1, -1)
    assert x.shape == (30, 16) and (y > 0).sum() == 2
    res = linear_svm(x, y, C=1.0)
    _check_kkt(res, x, y, 1.0)
    _check_against_sklearn(res, x, y, 1.0)
    assert 0 < np.linalg.norm(res.weights) < 1e-2  # w ≠ 0, but close: the degenerate point
    assert res.n_support == 10  # both positives at α = C and 8 negatives on the margin


def _few_positives(n: int, dim: int, positives: int, kind: str, seed: int) -> tuple:
    rng = np.random.default_rng(seed)
    if kind == "gauss":
        x = rng.normal(size=(n, dim))
    else:  # like network features: ReLU of a low-rank map, stored as float32
        rank = max(1, dim // 2)
        x = np.maximum(rng.normal(size=(n, rank)) @ rng.normal(size=(rank, dim)), 0.0)
        x = x.astype(np.float32).astype(np.float64)
    y = -np.ones(n, dtype=int)
    y[rng.choice(n, positives, replace=False)] = 1
    return x, y


def _check_against_the_dual_qp(res: SVMResult, x: np.ndarray, y: np.ndarray, c: float) -> None:
    """Against the whole dual QP solved by ProxQP (libsvm takes up to a minute at C = 1e3 on
    these): any feasible α gives D(α) <= F* <= F(ours), so a small F(ours) − D(α_ref) proves
    both near optimal, and |w − w_ref| <= 2·sqrt(2·(F(ours) − D(α_ref))) (strong convexity)."""
    import qpsolvers

    z = y[:, None] * x
    beta = qpsolvers.solve_qp(  # in β = α/C, as the module's own dual, so eps means the same
        c * (z @ z.T), -np.ones(len(y)), A=y[None, :].astype(float), b=np.zeros(1),
        lb=np.zeros(len(y)), ub=np.ones(len(y)), solver="proxqp", eps_abs=1e-11, eps_rel=0.0,
    )
    alpha = c * np.clip(beta, 0.0, 1.0)
    pos, neg = alpha[y > 0].sum(), alpha[y < 0].sum()  # exactly feasible: Σαᵢyᵢ = 0
    alpha[y > 0 if pos > neg else y < 0] *= min(pos, neg) / max(pos, neg)
    w_ref = (alpha * y) @ x
    lower = alpha.sum() - 0.5 * w_ref @ w_ref
    ours = _primal(res.weights, res.bias, x, y, c)
    assert lower <= ours * (1 + 1e-9) + 1e-12
    # to the certified accuracy: free margins within 1e-5 allow F − F* up to ~1e-5·Σαᵢ (met
    # by ProxQP's route where C·spread² is in [1, 1e4]: 2.3e-6 above F* for n=10, dim=7,
    # one positive, C=100, seed=0, where the active set is exact)
    assert ours - lower <= 1e-5 * max(1.0, ours, alpha.sum())
    distance = np.linalg.norm(w_ref - res.weights)
    assert distance <= 2 * np.sqrt(2 * max(ours - lower, 0.0)) + 1e-6 * max(1.0, ours)


@settings(max_examples=40)
@given(
    n=st.integers(10, 40),
    dim=st.integers(2, 20),
    positives=st.integers(1, 3),
    log_c=st.floats(-3.0, 3.0),
    kind=st.sampled_from(["gauss", "relu-float32"]),
    seed=st.integers(0, 2**16),
)
def test_few_positives_settle_and_match_the_dual_qp(n, dim, positives, log_c, kind, seed):
    """One-vs-all splits with 1-3 positives: the optimum is often near w = 0 with a whole
    class on its margin, a degenerate point (10 of 60 such problems did not settle)."""
    x, y = _few_positives(n, dim, positives, kind, seed)
    c = 10.0**log_c
    res = linear_svm(x, y, C=c)
    # Σαᵢyᵢ and w − Σαᵢyᵢxᵢ to 1e-6, as certified: where C·spread² is in [1, 1e4] ProxQP's
    # route leaves ~1e-7 (e.g. n=22, dim=2, one positive, C=1, seed=1), and on collinear
    # float32 features (cond ~ 1e9) the multipliers are known to no better
    _check_kkt(res, x, y, c, balance=1e-6, w_atol=1e-6)
    _check_against_the_dual_qp(res, x, y, c)
