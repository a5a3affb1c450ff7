"""estimate_vc's invariant forms (normalize="radius" | "per_unit") and its hard-margin
reading (C = inf): invariance under the reparametrizations each claims, a hand-worked hard
margin, and the paper's form unchanged."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.svm import SVC

from memnav_rl.evaluation import estimate_vc

NAMES = ("a", "b", "c")


def _data(seed: int, n: int = 24, dim: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Three overlapping Gaussian classes (not separable), plus one dead (constant) unit."""
    rng = np.random.default_rng(seed)
    labels = np.arange(n) % 3
    centres = rng.normal(size=(3, dim)) * 1.5
    x = centres[labels] + rng.normal(size=(n, dim))
    return np.hstack([x, np.zeros((n, 1))]), labels


def _etas(est) -> np.ndarray:
    return np.array([c.eta for c in est.classes])


@settings(max_examples=12)
@given(seed=st.integers(0, 10_000), log_s=st.floats(-2.0, 2.0), shift=st.floats(-5.0, 5.0))
def test_radius_form_is_invariant_to_a_global_scale_and_a_translation(seed, log_s, shift):
    x, y = _data(seed)
    base = estimate_vc(x, y, class_names=NAMES, normalize="radius")
    moved = estimate_vc(10.0**log_s * x + shift, y, class_names=NAMES, normalize="radius")
    np.testing.assert_allclose(_etas(moved), _etas(base), rtol=1e-5)
    assert base.radius == pytest.approx(1.0, rel=1e-9) and moved.radius == pytest.approx(1.0, rel=1e-9)


@settings(max_examples=12)
@given(seed=st.integers(0, 10_000), data=st.data())
def test_per_unit_form_is_invariant_to_per_unit_scales_and_permutations(seed, data):
    x, y = _data(seed)
    dim = x.shape[1]
    scales = np.array(data.draw(st.lists(st.floats(-2.0, 2.0), min_size=dim, max_size=dim)))
    perm = np.array(data.draw(st.permutations(list(range(dim)))))
    base = estimate_vc(x, y, class_names=NAMES, normalize="per_unit")
    moved = estimate_vc((x * 10.0**scales)[:, perm] - 3.0, y, class_names=NAMES, normalize="per_unit")
    np.testing.assert_allclose(_etas(moved), _etas(base), rtol=1e-5)
    assert base.dropped_units == moved.dropped_units == 1  # the dead unit, said so


def test_the_papers_form_is_the_svm_of_penalty_c_s2_and_saturates_at_the_hard_margin():
    x, y = _data(3)  # these three classes happen to be linearly separable
    radius = estimate_vc(x, y, class_names=NAMES).radius
    etas = []
    for s in (0.01, 0.1, 1.0, 10.0):
        est = estimate_vc(s * x, y, class_names=NAMES)
        # C = 1 on s·x is the SVM of penalty s² on x: R scales by s and |w| by 1/s
        ref = SVC(kernel="linear", C=s * s, tol=1e-12).fit(x, np.where(y == 0, 1, -1))
        w = ref.coef_.ravel()
        assert est.classes[0].eta == pytest.approx(radius**2 * float(w @ w), rel=1e-3)
        etas.append(_etas(est))
    means = [e.mean() for e in etas]
    assert means[0] < means[1] < means[2] and means[2] / means[0] > 1e3  # the scale moves it
    # once C·s² exceeds the hard solution's duals, the estimate is the hard margin's (R/Δ)²
    hard = estimate_vc(x, y, C=math.inf, class_names=NAMES)
    np.testing.assert_allclose(etas[-1], _etas(hard), rtol=1e-5)


def test_normalize_none_is_the_papers_estimate_bit_for_bit():
    x, y = _data(5)
    a, b = estimate_vc(x, y, class_names=NAMES), estimate_vc(x, y, class_names=NAMES, normalize=None)
    assert a.classes == b.classes and a.radius == b.radius  # the same floats, not close ones
    assert a.normalize is None and a.dropped_units == 0 and a.classes[0].separable is None


def test_hard_margin_of_a_hand_worked_separable_set():
    # class 0 at x <= 0, class 1 at x >= 2 (y free): the hard margin is 1, w = (1, 0);
    # the ball of the four corners (0,0), (0,1), (2,0), (2,1) has R² = 1 + 1/4.
    x = np.array([[0.0, 0.0], [0.0, 1.0], [2.0, 0.0], [2.0, 1.0], [-1.0, 0.5], [3.0, 0.5]])
    y = np.array([0, 0, 1, 1, 0, 1])
    hard = estimate_vc(x, y, C=math.inf, class_names=("left", "right"))
    radius = estimate_vc(x, y, class_names=("left", "right")).radius
    assert all(c.separable for c in hard.classes)
    assert hard["left"].margin == pytest.approx(1.0, rel=1e-6)
    assert hard["left"].eta == pytest.approx(radius**2 / 1.0, rel=1e-6)
    # a soft margin may let points inside it: never narrower than the hard one
    soft = estimate_vc(x, y, C=0.01, class_names=("left", "right"))
    assert soft["left"].margin > hard["left"].margin


def test_hard_margin_says_when_a_class_is_not_separable():
    x = np.array([[0.0], [1.0], [2.0], [3.0]])
    y = np.array([0, 1, 0, 1])  # interleaved on a line: no threshold separates them
    hard = estimate_vc(x, y, C=math.inf, class_names=("even", "odd"))
    assert [c.separable for c in hard.classes] == [False, False]
    assert all(math.isnan(c.eta) and math.isnan(c.margin) for c in hard.classes)
    assert estimate_vc(x, y, class_names=("even", "odd")).classes[0].separable is None


@settings(max_examples=8)
@given(seed=st.integers(0, 10_000), log_s=st.floats(-2.0, 2.0))
def test_hard_margin_eta_is_invariant_to_a_global_scale(seed, log_s):
    rng = np.random.default_rng(seed)
    x = np.vstack([rng.normal(size=(10, 3)) + 6.0, rng.normal(size=(10, 3)) - 6.0])
    y = np.repeat([0, 1], 10)
    base = estimate_vc(x, y, C=math.inf, class_names=("p", "q"))
    moved = estimate_vc(10.0**log_s * x, y, C=math.inf, class_names=("p", "q"))
    assert all(c.separable for c in base.classes)
    np.testing.assert_allclose(_etas(moved), _etas(base), rtol=1e-5)


def test_bad_normalize_and_all_constant_units_are_named():
    x, y = _data(0)
    with pytest.raises(ValueError, match="normalize must be one of"):
        estimate_vc(x, y, class_names=NAMES, normalize="unit")
    with pytest.raises(ValueError, match="all 2 units are constant"):
        estimate_vc(np.ones((6, 2)), np.arange(6) % 3, class_names=NAMES, normalize="per_unit")


def test_the_modules_old_paths_name_the_same_modules():
    import importlib

    from memnav_rl.evaluation import generalization

    for name in ("enclosing_ball", "proxqp", "svm", "vc"):
        old = importlib.import_module(f"memnav_rl.evaluation.{name}")
        assert old is getattr(generalization, name)
    assert importlib.import_module("memnav_rl.evaluation.vc").estimate_vc is estimate_vc
