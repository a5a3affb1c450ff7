"""min_enclosing_ball: hand-worked balls, an exact brute force in 2-D, and a Frank–Wolfe sandwich."""

import itertools

import numpy as np
import pytest
import torch

from memnav_rl.evaluation.generalization.enclosing_ball import Ball, min_enclosing_ball


def _check_ball(ball: Ball, points: np.ndarray, rtol: float = 1e-8) -> None:
    """Every point inside R·(1 + rtol); the certificate is consistent with the weights."""
    distance = np.linalg.norm(points - ball.center, axis=1)
    assert distance.max() <= ball.radius * (1.0 + rtol) + 1e-12
    assert ball.max_distance == pytest.approx(distance.max(), rel=1e-12, abs=1e-12)
    assert ball.radius <= ball.max_distance * (1.0 + 1e-12) + 1e-15
    assert np.all(ball.weights > 0.0)
    assert ball.weights.sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(ball.weights @ points[ball.support], ball.center, atol=1e-9)
    # Support points lie on the sphere.
    np.testing.assert_allclose(distance[ball.support], ball.radius, rtol=1e-8, atol=1e-12)
    assert ball.contains(points, rtol=rtol).all()


def _brute_force_2d(points: np.ndarray) -> float:
    """Exact smallest enclosing circle: best circle through 2 (as diameter) or 3 points."""
    best = np.inf
    candidates = []
    for i, j in itertools.combinations(range(len(points)), 2):
        candidates.append(((points[i] + points[j]) / 2, np.linalg.norm(points[i] - points[j]) / 2))
    for i, j, k in itertools.combinations(range(len(points)), 3):
        a, b, c = points[i], points[j], points[k]
        d = 2 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
        if abs(d) < 1e-12:
            continue
        ux = (a @ a * (b[1] - c[1]) + b @ b * (c[1] - a[1]) + c @ c * (a[1] - b[1])) / d
        uy = (a @ a * (c[0] - b[0]) + b @ b * (a[0] - c[0]) + c @ c * (b[0] - a[0])) / d
        centre = np.array([ux, uy])
        candidates.append((centre, np.linalg.norm(a - centre)))
    for centre, radius in candidates:
        if np.linalg.norm(points - centre, axis=1).max() <= radius * (1 + 1e-12):
            best = min(best, radius)
    return best


def _frank_wolfe_bounds(points: np.ndarray, iters: int = 20000) -> tuple[float, float]:
    """(lower, upper) bounds on R from Frank–Wolfe with away steps on the dual simplex QP."""
    n = len(points)
    p = np.zeros(n)
    first = int(np.argmax(np.linalg.norm(points - points[0], axis=1)))
    second = int(np.argmax(np.linalg.norm(points - points[first], axis=1)))
    p[[first, second]] = 0.5
    for _ in range(iters):
        centre = p @ points
        dist2 = np.einsum("nd,nd->n", points - centre, points - centre)
        gamma = p @ dist2
        j = int(np.argmax(dist2))
        support = np.flatnonzero(p > 0)
        k = support[np.argmin(dist2[support])]
        plus, minus = dist2[j] / gamma - 1.0, 1.0 - dist2[k] / gamma
        if plus <= 1e-13:
            break
        if plus >= minus:
            lam = plus / (2 * (1 + plus))
            p *= 1 - lam
            p[j] += lam
        else:
            lam = min(minus / (2 * (1 - minus)), p[k] / (1 - p[k]))
            p *= 1 + lam
            p[k] -= lam
            p = np.clip(p, 0.0, None)
    centre = p @ points
    dist = np.linalg.norm(points - centre, axis=1)
    return float(np.sqrt(p @ dist**2)), float(dist.max())


def test_two_points():
    pts = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, -1.0]])
    ball = min_enclosing_ball(pts)
    np.testing.assert_allclose(ball.center, [2.0, 2.0, 1.0], atol=1e-12)
    assert ball.radius == pytest.approx(np.sqrt(5.0), rel=1e-12)
    assert sorted(ball.support.tolist()) == [0, 1]
    _check_ball(ball, pts)


def test_equilateral_triangle_embedded_and_rotated():
    side = 3.0
    tri = np.array([[0.0, 0.0], [side, 0.0], [side / 2, side * np.sqrt(3) / 2]])
    rng = np.random.default_rng(0)
    rotation, _ = np.linalg.qr(rng.normal(size=(5, 5)))
    pts = np.hstack([tri, np.zeros((3, 3))]) @ rotation.T + rng.normal(size=5)
    pts = np.vstack([pts, pts.mean(axis=0)])  # the centroid is inside, not a support point
    ball = min_enclosing_ball(pts)
    assert ball.radius == pytest.approx(side / np.sqrt(3), rel=1e-12)
    np.testing.assert_allclose(ball.center, pts[:3].mean(axis=0), atol=1e-12)
    assert sorted(ball.support.tolist()) == [0, 1, 2]
    np.testing.assert_allclose(ball.weights, 1 / 3, atol=1e-12)
    _check_ball(ball, pts)


def test_obtuse_triangle_is_the_diameter_ball():
    # The circumcircle is not the answer for an obtuse triangle: the longest edge is.
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [2.0, 0.5]])
    ball = min_enclosing_ball(pts)
    assert ball.radius == pytest.approx(2.0, rel=1e-12)
    np.testing.assert_allclose(ball.center, [2.0, 0.0], atol=1e-12)
    assert sorted(ball.support.tolist()) == [0, 1]
    _check_ball(ball, pts)


@pytest.mark.parametrize("dim", [3, 10, 40])
def test_regular_simplex_with_interior_points(dim):
    n = dim + 1
    vertices = np.eye(n)  # a regular simplex with n vertices, side sqrt(2)
    rng = np.random.default_rng(dim)
    inside = rng.dirichlet(np.ones(n), size=50) @ vertices
    pts = np.vstack([inside, vertices])
    ball = min_enclosing_ball(pts)
    assert ball.radius == pytest.approx(np.sqrt(1 - 1 / n), rel=1e-12)
    np.testing.assert_allclose(ball.center, np.full(n, 1 / n), atol=1e-12)
    assert sorted(ball.support.tolist()) == list(range(50, 50 + n))
    _check_ball(ball, pts)


def test_points_on_a_sphere():
    rng = np.random.default_rng(1)
    dim, radius, centre = 6, 2.5, rng.normal(size=6) * 10
    directions = rng.normal(size=(300, dim))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    directions = np.vstack([directions, np.eye(dim), -np.eye(dim)])  # antipodes: centre in hull
    shell = centre + radius * directions
    interior = centre + radius * 0.9 * rng.uniform(-1, 1, size=(200, dim)) / np.sqrt(dim)
    pts = rng.permutation(np.vstack([shell, interior]))
    ball = min_enclosing_ball(pts)
    assert ball.radius == pytest.approx(radius, rel=1e-10)
    np.testing.assert_allclose(ball.center, centre, atol=1e-9)
    _check_ball(ball, pts)


@pytest.mark.parametrize("seed", range(6))
def test_matches_exact_brute_force_in_2d(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(14, 2)) * rng.uniform(0.1, 10)
    ball = min_enclosing_ball(pts)
    assert ball.radius == pytest.approx(_brute_force_2d(pts), rel=1e-10)
    _check_ball(ball, pts)


@pytest.mark.parametrize(("n", "dim", "seed"), [(300, 5, 0), (500, 30, 1), (40, 100, 2)])
def test_within_frank_wolfe_bounds(n, dim, seed):
    rng = np.random.default_rng(seed)
    pts = rng.standard_t(3, size=(n, dim)) + rng.normal(size=(4, dim))[rng.integers(0, 4, n)] * 3
    lower, upper = _frank_wolfe_bounds(pts)
    ball = min_enclosing_ball(pts)
    assert lower * (1 - 1e-12) <= ball.radius <= upper * (1 + 1e-12)
    assert upper / lower - 1 < 1e-6  # the independent bounds are themselves tight
    _check_ball(ball, pts)


def test_working_set_equals_dense_qp_and_network_like_features():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 4, 400)
    pts = np.maximum(rng.normal(size=(4, 64))[labels] + 0.5 * rng.normal(size=(400, 64)), 0.0)
    fast = min_enclosing_ball(pts)
    dense = min_enclosing_ball(pts, method="dense")
    assert fast.radius == pytest.approx(dense.radius, rel=1e-10)
    np.testing.assert_allclose(fast.center, dense.center, atol=1e-8)
    assert set(fast.support.tolist()) == set(dense.support.tolist())
    _check_ball(fast, pts)
    _check_ball(dense, pts)


def test_large_set_certificate_is_tight():
    rng = np.random.default_rng(4)
    labels = rng.integers(0, 4, 2180)
    pts = np.tanh(rng.normal(size=(4, 128))[labels] + 0.3 * rng.normal(size=(2180, 128)))
    ball = min_enclosing_ball(pts)
    assert ball.gap < 1e-9
    _check_ball(ball, pts)


def test_similarity_invariance():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(80, 7))
    rotation, _ = np.linalg.qr(rng.normal(size=(7, 7)))
    shift, scale = rng.normal(size=7) * 100, 0.01
    ball = min_enclosing_ball(pts)
    moved = min_enclosing_ball(scale * pts @ rotation.T + shift)
    assert moved.radius == pytest.approx(scale * ball.radius, rel=1e-10)
    np.testing.assert_allclose(moved.center, scale * rotation @ ball.center + shift, atol=1e-10)
    assert set(moved.support.tolist()) == set(ball.support.tolist())


def test_degenerate_inputs():
    one = min_enclosing_ball([[1.5, -2.0, 0.0]])
    assert one.radius == 0.0 and one.max_distance == 0.0 and one.support.tolist() == [0]
    np.testing.assert_array_equal(one.center, [1.5, -2.0, 0.0])

    same = min_enclosing_ball(np.tile([3.0, 4.0], (7, 1)))
    assert same.radius == 0.0 and same.gap == 0.0
    np.testing.assert_array_equal(same.center, [3.0, 4.0])

    rng = np.random.default_rng(6)
    base = rng.normal(size=(9, 4))
    dup = min_enclosing_ball(np.repeat(base, 5, axis=0))
    assert dup.radius == pytest.approx(min_enclosing_ball(base).radius, rel=1e-12)
    _check_ball(dup, np.repeat(base, 5, axis=0))

    wide = rng.normal(size=(5, 60))  # D > N: all 5 points lie on the ball (general position)
    ball = min_enclosing_ball(wide)
    lower, upper = _frank_wolfe_bounds(wide)
    assert lower * (1 - 1e-12) <= ball.radius <= upper * (1 + 1e-12)
    _check_ball(ball, wide)

    collinear = np.outer(np.linspace(-1, 3, 11), [1.0, 2.0, 2.0])
    assert min_enclosing_ball(collinear).radius == pytest.approx(6.0, rel=1e-12)


def test_accepts_torch_tensors():
    pts = torch.tensor([[0.0, 0.0], [2.0, 0.0], [1.0, 0.5]], dtype=torch.float32)
    ball = min_enclosing_ball(pts)
    assert ball.radius == pytest.approx(1.0, rel=1e-7)
    assert isinstance(ball.center, np.ndarray) and ball.center.dtype == np.float64


@pytest.mark.parametrize(
    ("points", "kwargs", "error", "match"),
    [
        ([[0.0, np.nan]], {}, ValueError, "finite"),
        ([[0.0, 1.0], [np.inf, 0.0]], {}, ValueError, "finite"),
        ([1.0, 2.0, 3.0], {}, ValueError, r"shape \[N, D\]"),
        (np.zeros((0, 3)), {}, ValueError, "N >= 1"),
        ([["a", "b"]], {}, TypeError, "real"),
        ([[0.0, 1.0]], {"method": "simplex"}, ValueError, "method"),
        ([[0.0, 1.0]], {"tol": 0.0}, ValueError, "tol"),
        ([[0.0, 1.0]], {"batch": 0}, ValueError, "batch"),
    ],
)
def test_rejects_bad_input(points, kwargs, error, match):
    with pytest.raises(error, match=match):
        min_enclosing_ball(points, **kwargs)


def test_huge_finite_points_give_a_finite_ball():
    # Finite features times 1e300 used to overflow |ψ|² and come back as NaN.
    rng = np.random.default_rng(21)
    x = rng.normal(size=(200, 16))
    ref = min_enclosing_ball(x)
    exact = min_enclosing_ball(np.ldexp(x, 996))  # ~1e300, a power of two: exact
    assert exact.radius == np.ldexp(ref.radius, 996)
    np.testing.assert_array_equal(exact.center, np.ldexp(ref.center, 996))
    huge = min_enclosing_ball(x * 1e300)
    assert huge.radius == pytest.approx(ref.radius * 1e300, rel=1e-12)
    np.testing.assert_allclose(huge.center, ref.center * 1e300, rtol=0, atol=1e-12 * 1e300)
    assert huge.contains(x * 1e300).all() and huge.gap <= 1e-9
    tiny = min_enclosing_ball(x * 1e-300)
    assert tiny.radius == pytest.approx(ref.radius * 1e-300, rel=1e-12)


def test_a_radius_beyond_float64_is_refused_by_name():
    with pytest.raises(ValueError, match=r"radius .* exceeds float64's largest number"):
        min_enclosing_ball([[-1.7e308, -1.7e308], [1.7e308, 1.7e308]])
