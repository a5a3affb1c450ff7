"""Soft-margin linear SVM (paper §VI): the optimal weights w₀ of η_est = R²·|w₀|².

The SVM with slack penalty C,

    minimize_{w, b, ξ}  ½|w|² + C Σᵢ ξᵢ    subject to  yᵢ(w·xᵢ + b) ≥ 1 − ξᵢ,  ξ ≥ 0,

is solved in its dual form,

    minimize_α  ½ αᵀQα − Σᵢ αᵢ    subject to  Σᵢ αᵢyᵢ = 0,  0 ≤ αᵢ ≤ C,   Q_ij = yᵢyⱼ xᵢ·xⱼ,

with ProxSuite's ProxQP (through qpsolvers) by decomposition. A few Newton steps on the
primal with a smoothed hinge (D + 1 unknowns, continuation on the smoothing width) find which
points are support vectors, which sit at the bound αᵢ = C and which are inactive; ProxQP then
solves the dual exactly on the working set of free and near-margin points, with every other
αᵢ fixed at 0 or C. A fixed point is a KKT violator when αᵢ = 0 and yᵢf(xᵢ) < 1,
or αᵢ = C and yᵢf(xᵢ) > 1; the worst violators join the working set and points that settled
at a bound leave it, until no point violates by more than ``tol``. Then w = Σᵢ αᵢyᵢxᵢ and the
margin is Δ = 1/|w|.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import qpsolvers
import threadpoolctl

__all__ = ["SVMResult", "linear_svm"]


@dataclass(frozen=True)
class SVMResult:
    """A trained linear SVM f(x) = weights·x + bias.

    Attributes:
        weights: [D] float64, w₀.
        bias: b.
        margin: Δ = 1/|w₀| (``inf`` when w₀ = 0), in the units of x.
        n_support: number of support vectors (αᵢ > 0).
        train_error: fraction (0..1) of training points with sign(f(xᵢ)) ≠ yᵢ, where
            f(x) > 0 predicts +1 and f(x) <= 0 predicts −1.
        support: [n_support] int64 indices of the support vectors.
        dual_coef: [n_support] float64, αᵢ of the support vectors (0 < αᵢ <= C).
    """

    weights: np.ndarray
    bias: float
    margin: float
    n_support: int
    train_error: float
    support: np.ndarray
    dual_coef: np.ndarray

    def decision_function(self, x: Any) -> np.ndarray:
        """[M] f(x) = weights·x + bias for ``x`` [M, D]."""
        return np.asarray(x, dtype=np.float64) @ self.weights + self.bias

    def predict(self, x: Any) -> np.ndarray:
        """[M] labels in {−1, +1} for ``x`` [M, D]."""
        return np.where(self.decision_function(x) > 0.0, 1, -1)


def _as_matrix(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"X must be a real [N, D] array or tensor, got {type(x).__name__}") from err
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"X must have shape [N, D] with N >= 1 and D >= 1, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"X must be finite; X[{bad[0]}, {bad[1]}] = {arr[bad[0], bad[1]]}")
    return arr


def _as_labels(y: Any, n: int) -> np.ndarray:
    if hasattr(y, "detach"):
        y = y.detach().cpu().numpy()
    arr = np.asarray(y)
    if arr.shape != (n,):
        raise ValueError(f"y must have shape [N] = ({n},) to match X, got shape {arr.shape}")
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.number):
        raise TypeError(f"y must hold the numbers -1 and +1, got dtype {arr.dtype}")
    values = np.unique(arr)
    if not np.all(np.isin(values, (-1, 1))):
        raise ValueError(f"y must contain only -1 and +1, got values {values[:10].tolist()}")
    if values.size < 2:
        raise ValueError(
            f"y must contain both classes -1 and +1, got only {values.tolist()} "
            "(a one-class SVM has no separating hyperplane)"
        )
    return arr.astype(np.float64)


def _solve_dual(
    z: np.ndarray,
    y: np.ndarray,
    linear: np.ndarray,
    rhs: float,
    c: float,
    x0: np.ndarray | None,
    eps: float,
) -> tuple[np.ndarray, float]:
    """Dual QP restricted to a working set, by ProxQP (qpsolvers).

    Minimises ½αᵀ(zzᵀ)α + linearᵀα subject to yᵀα = rhs, 0 <= α <= C, where z = yᵢxᵢ [M, D]
    are the working rows and ``linear`` [M] holds −1 plus the coupling to the fixed points.
    Returns (α [M], multiplier of the equality constraint, which is the bias at the optimum).
    """
    m = z.shape[0]
    problem = qpsolvers.Problem(
        P=z @ z.T,
        q=linear,
        A=y[None, :].copy(),
        b=np.array([rhs]),
        lb=np.zeros(m),
        ub=np.full(m, c),
    )
    solution = qpsolvers.solve_problem(
        problem,
        solver="proxqp",
        initvals=x0,
        backend="dense",
        eps_abs=eps,
        eps_rel=0.0,
        max_iter=100_000,
    )
    if solution.x is None or not np.all(np.isfinite(solution.x)):
        raise RuntimeError(f"ProxQP returned no solution for the SVM dual on {m} points")
    return np.clip(solution.x, 0.0, c), float(solution.y[0])


def _bias(
    f0: np.ndarray, y: np.ndarray, alpha: np.ndarray, c: float, tiny: float, fallback: float
) -> float:
    """b from the free support vectors (0 < α < C: yᵢ(f0ᵢ + b) = 1), else the KKT interval.

    f0 [N] is w·xᵢ without bias, alpha [N] the dual variables of all points.
    """
    free = (alpha > tiny) & (alpha < c - tiny)
    if np.any(free):
        return float(np.mean(y[free] - f0[free]))
    # No free vector: b lies in the interval allowed by the KKT conditions of all points,
    # yᵢ(f0ᵢ + b) >= 1 where αᵢ = 0 and <= 1 where αᵢ = C.
    at_zero = alpha <= tiny
    lower_mask = (at_zero & (y > 0)) | (~at_zero & (y < 0))
    upper_mask = ~lower_mask
    bound = y - f0  # b = y − f0 makes yᵢ(f0ᵢ + b) = 1
    lower = bound[lower_mask].max() if np.any(lower_mask) else -np.inf
    upper = bound[upper_mask].min() if np.any(upper_mask) else np.inf
    if np.isfinite(lower) and np.isfinite(upper):
        return float(0.5 * (lower + upper))
    return float(np.clip(fallback, lower, upper))


def _smoothed_primal(
    xt: np.ndarray, y: np.ndarray, c: float, h_min: float, max_newton: int = 50
) -> tuple[np.ndarray, np.ndarray]:
    """Approximate SVM by Newton's method on a smoothed hinge, h → h_min by continuation.

    Minimises ½|w|² + C Σᵢ ℓ_h(1 − yᵢ x̃ᵢ·(w, b)) over (w, b), where x̃ᵢ = (xᵢ, 1) [N, D+1]
    and ℓ_h(s) = 0 (s <= 0), s²/(2h) (0 < s < h), s − h/2 (s >= h) tends to max(0, s).
    Returns ((w, b) [D+1], α [N]) with αᵢ = C·ℓ_h'(sᵢ) in [0, C], the dual variables of the
    smoothed problem: at its optimum w = Σαᵢyᵢxᵢ and Σαᵢyᵢ = 0.
    """
    dim = xt.shape[1]
    reg = np.ones(dim)
    reg[-1] = 0.0  # the bias is not regularised

    def objective(v: np.ndarray, s: np.ndarray, h: float) -> float:
        loss = np.where(s >= h, s - 0.5 * h, np.where(s > 0.0, 0.5 * s * s / h, 0.0))
        return 0.5 * float(v[:-1] @ v[:-1]) + c * float(loss.sum())

    v = np.zeros(dim)
    s = np.ones_like(y)  # slacks 1 − yᵢx̃ᵢ·v at v = 0
    h = 2.0
    while True:
        for _ in range(max_newton):
            slope = np.clip(s / h, 0.0, 1.0)  # ℓ_h'(s)
            grad = reg * v - c * (xt.T @ (y * slope))
            quad = (s > 0.0) & (s < h)
            hess = np.diag(reg + 1e-12) + (c / h) * (xt[quad].T @ xt[quad])
            step = -np.linalg.solve(hess, grad)
            decrease = float(grad @ step)
            f_old = objective(v, s, h)
            if -decrease < 1e-12 * (1.0 + f_old):
                break
            ds = -y * (xt @ step)  # slacks move linearly along the step
            t = 1.0
            while objective(v + t * step, s + t * ds, h) > f_old + 1e-4 * t * decrease:
                t *= 0.5
                if t < 1e-12:
                    break
            else:
                v = v + t * step
                s = s + t * ds
                continue
            break  # no descent along the Newton step: go to the next width
        if h <= h_min:
            break
        h = max(h / 5.0, h_min)
    s = 1.0 - y * (xt @ v)
    return v, c * np.clip(s / h, 0.0, 1.0)


def linear_svm(
    X: Any,
    y: Any,
    C: float = 1.0,
    *,
    tol: float = 1e-8,
    smoothing: float = 1e-2,
    band: float = 1e-2,
    batch: int = 128,
    eps_abs: float = 1e-10,
    max_rounds: int = 200,
) -> SVMResult:
    """Soft-margin linear SVM on ``X`` [N, D] with labels ``y`` [N] in {−1, +1}, by ProxQP.

    Args:
        X: [N, D] finite real array or tensor.
        y: [N] labels, each −1 or +1, both present.
        C: slack penalty (the paper uses C = 1), > 0.
        tol: KKT tolerance on the margins yᵢf(xᵢ) of the points fixed at a bound.
        smoothing: final width h of the smoothed hinge whose Newton solution seeds the
            working set (points within h of the margin start as free support vectors).
        band: points with |yᵢf(xᵢ) − 1| < band stay in the working set.
        batch: at most this many violators join the working set per round (the worst ones).
        eps_abs: ProxQP's absolute accuracy on the dual QP.
        max_rounds: limit on decomposition rounds (a RuntimeError is raised beyond it).

    Returns:
        `SVMResult` with weights [D], bias, margin 1/|w|, support count and training error.

    >>> res = linear_svm([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 1.0]], [-1, -1, 1, 1])
    >>> res.weights.round(6).tolist(), round(res.bias, 6), round(res.margin, 6), res.n_support
    ([1.0, 0.0], -2.0, 1.0, 2)
    """
    if isinstance(C, bool) or not isinstance(C, (int, float, np.floating)) or not 0 < C < np.inf:
        raise ValueError(f"C must be a finite number > 0, got {C!r}")
    c = float(C)
    for name, value in (("batch", batch), ("max_rounds", max_rounds)):
        if not (isinstance(value, (int, np.integer)) and value >= 1):
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    for name, value in (("tol", tol), ("smoothing", smoothing), ("band", band)):
        if not (isinstance(value, (int, float)) and 0.0 < value < 1.0):
            raise ValueError(f"{name} must be a float in (0, 1), got {value!r}")
    x = _as_matrix(X)
    labels = _as_labels(y, x.shape[0])
    n = x.shape[0]
    mean = x.mean(axis=0)
    xc = x - mean  # translation changes only the bias: b = b_c − w·mean
    z = labels[:, None] * xc
    tiny = 1e-8 * c

    with threadpoolctl.threadpool_limits(1):
        v, alpha = _smoothed_primal(np.hstack([xc, np.ones((n, 1))]), labels, c, smoothing)
        margins = labels * (xc @ v[:-1] + v[-1])
        free = (alpha > tiny) & (alpha < c - tiny)
        near = free | (np.abs(margins - 1.0) < band)
        for label in (1.0, -1.0):  # at least the point of each class nearest its margin
            members = np.flatnonzero(labels == label)
            near[members[np.argmin(np.abs(margins[members] - 1.0))]] = True
        work = np.flatnonzero(near)
        alpha = np.where(free, alpha, np.where(alpha > 0.5 * c, c, 0.0))
        # Decomposition: points outside the working set keep αᵢ fixed at 0 or at C.
        for _ in range(max_rounds):
            fixed = np.ones(n, dtype=bool)
            fixed[work] = False
            w_fixed = alpha[fixed] @ z[fixed]
            linear = z[work] @ w_fixed - 1.0
            rhs = -float(alpha[fixed] @ labels[fixed])
            alpha_work, multiplier = _solve_dual(
                z[work], labels[work], linear, rhs, c, alpha[work], eps_abs
            )
            alpha[work] = alpha_work
            w = alpha @ z
            f0 = xc @ w
            b = _bias(f0, labels, alpha, c, tiny, multiplier)
            margins = labels * (f0 + b)
            violation = np.where(alpha > 0.5 * c, margins - 1.0, 1.0 - margins)
            violators = np.flatnonzero(fixed & (violation > tol))
            if violators.size == 0:
                break
            worst = violators[np.argsort(-violation[violators])[:batch]]
            # Keep free vectors and points near the margin; fix the others at their bound.
            a_w, m_w = alpha[work], margins[work]
            keep = ((a_w > tiny) & (a_w < c - tiny)) | (np.abs(m_w - 1.0) < band)
            leaving = work[~keep]
            alpha[leaving] = np.where(alpha[leaving] > 0.5 * c, c, 0.0)
            work = np.concatenate([work[keep], worst])
        else:
            raise RuntimeError(f"linear_svm did not converge in max_rounds={max_rounds} rounds")

    support = np.flatnonzero(alpha > tiny)
    norm = float(np.linalg.norm(w))
    f = f0 + b
    predicted = np.where(f > 0.0, 1.0, -1.0)
    return SVMResult(
        weights=w,
        bias=float(b - w @ mean),
        margin=1.0 / norm if norm > 0.0 else float("inf"),
        n_support=int(support.size),
        train_error=float(np.mean(predicted != labels)),
        support=support.astype(np.int64),
        dual_coef=alpha[support],
    )
