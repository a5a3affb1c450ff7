"""Smallest enclosing ball of a point set (paper §VI): the radius R of η_est = R²·|w₀|².

The paper finds R from the quadratic program (Schönherr 2002)

    minimize_p   pᵀCᵀCp − Σᵢ |ψᵢ|² pᵢ    subject to  Σᵢ pᵢ = 1,  p ≥ 0,

where the columns of C are the N points ψᵢ; at the optimum p* the centre is Cp* and
R² = −objective(p*) = Σᵢ pᵢ*·|ψᵢ − Cp*|². `min_enclosing_ball` solves that QP with ProxSuite's
ProxQP (through qpsolvers), either over all N points at once (``method="dense"``, the paper's
program as written) or on a growing working set of candidate support points (the default),
which gives the same ball in a fraction of the time.

Exactness is certified, not assumed: for any weights p on the simplex, weak duality gives
Σᵢ pᵢ|ψᵢ − Cp|² ≤ R*² (the paper's −objective is a lower bound), and any centre c gives
R* ≤ maxᵢ |ψᵢ − c| (an upper bound). `Ball.radius` is the first and `Ball.max_distance` the
second, both evaluated at the returned weights, so R* lies between them; the working-set
solver only stops when no point lies beyond (1 + tol)·radius.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import threadpoolctl

from memnav_rl.evaluation.generalization.proxqp import centre_exactly, solve_dense

__all__ = ["Ball", "min_enclosing_ball"]

_METHODS = ("working_set", "dense")


@dataclass(frozen=True)
class Ball:
    """The smallest ball enclosing N points in D dimensions, with its optimality certificate.

    Attributes:
        center: [D] float64, the centre Cp* (a convex combination of the support points).
        radius: R, the paper's sqrt(−objective) at the returned weights, in the points' units.
        support: [S] int64, indices (into the input points) of the support points, pᵢ* > 0.
        weights: [S] float64, pᵢ* of the support points (non-negative, summing to 1).
        max_distance: the certificate: maxᵢ |ψᵢ − center| over all N points; the exact
            radius R* satisfies ``radius <= R* <= max_distance``.
    """

    center: np.ndarray
    radius: float
    support: np.ndarray
    weights: np.ndarray
    max_distance: float

    @property
    def gap(self) -> float:
        """Relative optimality gap ``max_distance / radius − 1`` (0.0 for a single point)."""
        if self.radius == 0.0:
            return 0.0 if self.max_distance == 0.0 else float("inf")
        return self.max_distance / self.radius - 1.0

    def contains(self, points: Any, rtol: float = 1e-8) -> np.ndarray:
        """[M] bool: whether each of ``points`` [M, D] lies within ``radius·(1 + rtol)``."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, self.center.shape[0])
        # In units of a power of two near the radius, so that huge balls do not overflow.
        exponent = math.frexp(self.radius)[1] if self.radius > 0.0 else 0
        offset = np.ldexp(pts, -exponent) - np.ldexp(self.center, -exponent)
        distance = np.linalg.norm(offset, axis=1)
        return distance <= math.ldexp(self.radius, -exponent) * (1.0 + rtol) + 1e-300


def _as_points(points: Any) -> np.ndarray:
    """[N, D] float64 copy of ``points`` (numpy array, torch tensor or nested sequence), validated."""
    if hasattr(points, "detach"):
        points = points.detach().cpu().numpy()
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"points must be a real [N, D] array or tensor, got {type(points).__name__}"
        ) from err
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(
            f"points must have shape [N, D] with N >= 1 and D >= 1, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"points must be finite; points[{bad[0]}, {bad[1]}] = {arr[bad[0], bad[1]]}"
        )
    return arr


def _farthest_points(y: np.ndarray, k: int) -> np.ndarray:
    """[k] indices chosen by farthest-point traversal from the origin (y is centred)."""
    chosen = [int(np.argmax(np.einsum("nd,nd->n", y, y)))]
    nearest = np.linalg.norm(y - y[chosen[0]], axis=1)
    while len(chosen) < k:
        i = int(np.argmax(nearest))
        if nearest[i] == 0.0:
            break
        chosen.append(i)
        nearest = np.minimum(nearest, np.linalg.norm(y - y[i], axis=1))
    return np.asarray(chosen, dtype=np.int64)


def _solve_simplex_qp(y: np.ndarray, x0: np.ndarray | None, eps: float) -> np.ndarray:
    """[M] weights p minimising pᵀYYᵀp − Σ|yᵢ|²pᵢ on the simplex, by ProxQP (qpsolvers)."""
    import qpsolvers  # imported where it is used, as in proxqp.solve_dense

    m = y.shape[0]
    gram = y @ y.T
    problem = qpsolvers.Problem(
        P=2.0 * gram,
        q=-np.diag(gram).copy(),
        A=np.ones((1, m)),
        b=np.ones(1),
        lb=np.zeros(m),
        ub=None,
    )
    return solve_dense(problem, x0, eps, "the enclosing-ball QP").x


def _on_simplex(p: np.ndarray) -> np.ndarray:
    """p clipped to p >= 0 and renormalised to Σp = 1 (so weak duality applies exactly)."""
    p = np.clip(p, 0.0, None)
    total = p.sum()
    if total <= 0.0:
        p = np.full_like(p, 1.0 / p.size)
        total = 1.0
    return p / total


def _circumcentre_weights(y: np.ndarray) -> np.ndarray | None:
    """[S] affine weights λ with Σλ = 1 putting Σλᵢyᵢ at equal distance from all S points.

    Solves, in the affine hull of the points, 2(yᵢ − y₀)·(c − y₀) = |yᵢ − y₀|² by least
    squares (minimum norm, so duplicated or affinely dependent points are fine).
    """
    if y.shape[0] == 1:
        return np.ones(1)
    base = y[0]
    diff = y[1:] - base
    rhs = 0.5 * np.einsum("kd,kd->k", diff, diff)
    offset = np.linalg.lstsq(diff, rhs, rcond=None)[0]
    lam = np.linalg.lstsq(diff.T, offset, rcond=None)[0]
    weights = np.concatenate([[1.0 - lam.sum()], lam])
    return weights if np.all(np.isfinite(weights)) else None


def _polish(y: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Refine QP weights p [N] to the exact circumcentre of their support, when valid.

    Takes the points with clearly positive weight, computes the circumcentre of their affine
    hull, and drops the most negative weight until all are non-negative. Returns the refined
    weights [N] (or ``p`` itself when the refinement does not improve the certificate).
    """
    support = np.flatnonzero(p > 1e-9 * p.max())
    while support.size:
        lam = _circumcentre_weights(y[support])
        if lam is None:
            break
        if lam.min() >= -1e-12:
            refined = np.zeros_like(p)
            refined[support] = lam
            refined = _on_simplex(refined)
            if _gap(y, refined) <= _gap(y, p):
                return refined
            break
        support = np.delete(support, int(np.argmin(lam)))
    return p


def _drop_interior(y: np.ndarray, p: np.ndarray, tol: float) -> np.ndarray:
    """Zero the (solver-noise) weights of points strictly inside the ball, then re-polish.

    At the optimum only points on the sphere carry weight; a QP solution can leave tiny
    weights on interior points. They are removed while the certificate stays within tol.
    """
    for _ in range(3):
        center, radius, _ = _bounds(y, p)
        distance = np.linalg.norm(y - center, axis=1)
        inside = (p > 0.0) & (distance < radius * (1.0 - 1e-9))
        if not inside.any():
            break
        q = p.copy()
        q[inside] = 0.0
        q = _polish(y, _on_simplex(q))
        if _gap(y, q) > max(_gap(y, p), tol * radius):
            break
        p = q
    return p


def _bounds(y: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(centre [D], dual radius sqrt(Σpᵢ|yᵢ − c|²), max distance over all points)."""
    center = p @ y
    distance = np.linalg.norm(y - center, axis=1)
    radius = float(np.sqrt(max(float(p @ distance**2), 0.0)))
    return center, radius, float(distance.max())


def _gap(y: np.ndarray, p: np.ndarray) -> float:
    _, radius, upper = _bounds(y, p)
    return upper - radius


def _working_set(
    y: np.ndarray, tol: float, initial_size: int, batch: int, eps: float
) -> np.ndarray:
    """[N] weights p of the enclosing-ball QP, solved on a growing working set of points.

    Starts from farthest-point traversal, solves the QP on the working set with ProxQP, and
    adds the (at most ``batch``) farthest points lying beyond (1 + tol)·R until none does.
    The radius grows strictly at each round, so this ends after at most N rounds.
    """
    n = y.shape[0]
    work = _farthest_points(y, min(n, initial_size))
    p_work: np.ndarray | None = None
    while True:
        p_work = _polish(y[work], _on_simplex(_solve_simplex_qp(y[work], p_work, eps)))
        p = np.zeros(n)
        p[work] = p_work
        _, radius, _ = _bounds(y, p)
        distance = np.linalg.norm(y - p @ y, axis=1)
        beyond = np.setdiff1d(np.flatnonzero(distance > radius * (1.0 + tol)), work)
        if beyond.size == 0:
            return p
        farthest = beyond[np.argsort(distance[beyond])[::-1][:batch]]
        work = np.concatenate([work, farthest])
        p_work = np.concatenate([p_work, np.zeros(farthest.size)])


def min_enclosing_ball(
    points: Any,
    *,
    method: str = "working_set",
    tol: float = 1e-9,
    initial_size: int = 16,
    batch: int = 32,
    eps_abs: float = 1e-12,
) -> Ball:
    """Smallest ball enclosing ``points`` [N, D], exact, via the paper's QP solved by ProxQP.

    Args:
        points: [N, D] real array or tensor (any units; the ball is in the same units).
        method: ``"working_set"`` (default): solve the QP on a few far points found by
            farthest-point traversal, add the points lying beyond (1 + tol)·R, repeat until
            there are none. ``"dense"``: the paper's QP over all N points in one solve
            (slow for large N; kept as the reference).
        tol: relative tolerance of the certificate: on return ``max_distance <= radius·(1+tol)``
            (a RuntimeError is raised if the solver cannot reach it).
        initial_size: number of farthest points that seed the working set.
        batch: at most this many violators are added per round (the farthest ones).
        eps_abs: ProxQP's absolute accuracy on the (centred, unit-scaled) problem.

    Returns:
        A `Ball` with centre [D], radius, support indices, weights and the certificate.

    Raises:
        TypeError / ValueError: points not a finite [N, D] real array, or bad options.

    >>> ball = min_enclosing_ball([[0.0, 0.0], [2.0, 0.0], [1.0, 0.1]])
    >>> round(ball.radius, 9), ball.center.round(9).tolist(), sorted(ball.support.tolist())
    (1.0, [1.0, 0.0], [0, 1])
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if not (isinstance(tol, (int, float)) and 0.0 < tol < 1.0):
        raise ValueError(f"tol must be a float in (0, 1), got {tol!r}")
    for name, value in (("initial_size", initial_size), ("batch", batch)):
        if not (isinstance(value, (int, np.integer)) and value >= 1):
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    pts = _as_points(points)
    # Scale by a power of two (exact, overflow-safe) and centre on the mean (the QP is
    # translation invariant on the simplex); then scale to exactly unit spread, not to a
    # power of two as the SVM does, since the tolerances below are absolute against a unit
    # radius and this keeps ProxQP's absolute tolerance meaningful whatever the units.
    y, mean, exponent = centre_exactly(pts)
    scale = float(np.linalg.norm(y, axis=1).max())
    if scale == 0.0:  # all points coincide (this includes N == 1)
        return Ball(
            center=pts[0].copy(),
            radius=0.0,
            support=np.zeros(1, dtype=np.int64),
            weights=np.ones(1),
            max_distance=0.0,
        )
    y = y / scale
    # ProxQP is multithreaded (OpenMP); on these small QPs one thread is much faster.
    with threadpoolctl.threadpool_limits(1):
        if method == "dense":
            p = _on_simplex(_solve_simplex_qp(y, None, eps_abs))
        else:
            p = _working_set(y, tol, initial_size, batch, eps_abs)
        p = _drop_interior(y, _polish(y, p), tol)
    center, radius, upper = _bounds(y, p)
    if upper > radius * (1.0 + tol):
        raise RuntimeError(
            f"enclosing-ball certificate not reached: max distance {upper * scale!r} > "
            f"radius {radius * scale!r}·(1 + {tol}); try a smaller eps_abs"
        )
    support = np.flatnonzero(p > 0.0)
    try:
        radius_out = math.ldexp(radius * scale, exponent)
        upper_out = math.ldexp(upper * scale, exponent)
    except OverflowError:
        radius_out = upper_out = math.inf
    if not (math.isfinite(radius_out) and math.isfinite(upper_out)):
        raise ValueError(
            f"points are too large: their enclosing ball's radius ~{radius * scale:.3f}·2^"
            f"{exponent} exceeds float64's largest number (~1.8e308), though every "
            f"coordinate is finite (max |points| = {float(np.abs(pts).max()):.3e}); rescale the points"
        )
    return Ball(
        center=np.ldexp(center * scale + mean, exponent),
        radius=radius_out,
        support=support.astype(np.int64),
        weights=p[support],
        max_distance=upper_out,
    )
