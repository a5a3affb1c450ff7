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

from memnav_rl.evaluation.proxqp import solve_dense

__all__ = ["SVMResult", "linear_svm"]


@dataclass(frozen=True)
class SVMResult:
    """A trained linear SVM f(x) = weights·x + bias.

    Attributes:
        weights: [D] float64, w₀.
        bias: b.
        margin: Δ = 1/|w₀|, in the units of x; ``inf`` when w₀ = 0 (|w₀|·max|xᵢ − x̄| below
            1e-7: the bias alone classifies, as for uninformative data with a small C).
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
    solution = solve_dense(problem, x0, eps, "the SVM dual")
    return np.clip(solution.x, 0.0, c), float(solution.y[0])


def _bias(f0: np.ndarray, y: np.ndarray, alpha: np.ndarray, c: float, multiplier: float) -> float:
    """b that best satisfies the KKT conditions of all points, given w (f0 [N] = w·xᵢ).

    Candidates: ProxQP's multiplier of Σαᵢyᵢ = 0 (the bias at the QP's optimum), the mean of
    yᵢ − f0ᵢ over the clearly free support vectors (there yᵢ(f0ᵢ + b) = 1), and the middle
    of the interval of b that the KKT conditions allow when no vector is free. The one with
    the smallest largest KKT violation wins.
    """
    candidates = [multiplier]
    free = (alpha > 1e-6 * c) & (alpha < c * (1.0 - 1e-6))
    if np.any(free):
        candidates.append(float(np.mean(y[free] - f0[free])))
    # yᵢ(f0ᵢ + b) >= 1 where αᵢ = 0 and <= 1 where αᵢ = C bound b from below or above.
    at_zero = alpha <= 0.5 * c
    lower_mask = (at_zero & (y > 0)) | (~at_zero & (y < 0))
    bound = y - f0  # b = y − f0 makes yᵢ(f0ᵢ + b) = 1
    if np.any(lower_mask) and np.any(~lower_mask):
        candidates.append(float(0.5 * (bound[lower_mask].max() + bound[~lower_mask].min())))
    worst = [float(_kkt_violation(alpha, y * (f0 + b), c).max()) for b in candidates]
    return candidates[int(np.argmin(worst))]


def _at_least(work: np.ndarray, margins: np.ndarray, y: np.ndarray, size: int) -> np.ndarray:
    """``work`` (indices) grown to ``size`` with the points nearest their margin, both classes.

    A working set of one point (or of one class) cannot move under Σαᵢyᵢ = 0; this keeps at
    least ``size`` points, including the point of each class nearest its margin.
    """
    chosen = np.zeros(y.size, dtype=bool)
    chosen[work] = True
    distance = np.abs(margins - 1.0)
    for label in (1.0, -1.0):
        members = np.flatnonzero(y == label)
        chosen[members[np.argmin(distance[members])]] = True
    missing = size - int(chosen.sum())
    if missing > 0:
        order = np.argsort(np.where(chosen, np.inf, distance), kind="stable")
        chosen[order[:missing]] = True
    return np.flatnonzero(chosen)


def _balance(alpha: np.ndarray, y: np.ndarray) -> np.ndarray:
    """α [N] with the larger class's total scaled down so that Σαᵢyᵢ = 0 (stays in the box)."""
    pos, neg = float(alpha[y > 0].sum()), float(alpha[y < 0].sum())
    alpha = alpha.copy()
    if pos > neg:
        alpha[y > 0] *= neg / pos
    elif neg > pos:
        alpha[y < 0] *= pos / neg
    return alpha


def _kkt_violation(alpha: np.ndarray, margins: np.ndarray, c: float) -> np.ndarray:
    """[N] how far each point is from its KKT condition, given αᵢ and yᵢf(xᵢ).

    αᵢ = 0 needs yᵢf(xᵢ) >= 1, αᵢ = C needs yᵢf(xᵢ) <= 1, 0 < αᵢ < C needs yᵢf(xᵢ) = 1;
    αᵢ within 1e-6·C of a bound (the QP solver's accuracy) counts as at the bound.
    """
    at_zero, at_c = alpha <= 1e-6 * c, alpha >= c * (1.0 - 1e-6)
    return np.where(at_zero, 1.0 - margins, np.where(at_c, margins - 1.0, np.abs(margins - 1.0)))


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
    >>> (res.weights.round(6) + 0.0).tolist(), round(res.bias, 6), round(res.margin, 6), res.n_support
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
    min_work = min(n, 64)  # a working set needs room to move under Σαᵢyᵢ = 0

    with threadpoolctl.threadpool_limits(1):
        v, alpha = _smoothed_primal(np.hstack([xc, np.ones((n, 1))]), labels, c, smoothing)
        # Snap to the bounds, then scale one class down so that Σαᵢyᵢ = 0: a feasible start.
        free = (alpha > tiny) & (alpha < c - tiny)
        alpha = _balance(np.where(free, alpha, np.where(alpha > 0.5 * c, c, 0.0)), labels)
        margins = labels * (xc @ v[:-1] + v[-1])
        free = (alpha > tiny) & (alpha < c - tiny)
        near = free | (np.abs(margins - 1.0) < band)
        work = _at_least(np.flatnonzero(near), margins, labels, min_work)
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
            b = _bias(f0, labels, alpha, c, multiplier)
            margins = labels * (f0 + b)
            violation = _kkt_violation(alpha, margins, c)
            violators = np.flatnonzero(fixed & (violation > tol))
            if violators.size == 0:
                # The working-set QP itself must have been solved (and feasible).
                inner = float(violation[work].max())
                balance = abs(float(alpha @ labels))
                if inner > 1e-5 or balance > 1e-6 * max(1.0, float(alpha.sum())):
                    raise RuntimeError(
                        f"linear_svm: the ProxQP working-set solution violates the KKT "
                        f"conditions by {inner:.1e} (|Σαy| = {balance:.1e}); try eps_abs smaller"
                    )
                break
            worst = violators[np.argsort(-violation[violators])[:batch]]
            # Keep free vectors and points near the margin; fix the others at their bound.
            a_w, m_w = alpha[work], margins[work]
            keep = ((a_w > tiny) & (a_w < c - tiny)) | (np.abs(m_w - 1.0) < band)
            leaving = work[~keep]
            alpha[leaving] = np.where(alpha[leaving] > 0.5 * c, c, 0.0)
            work = _at_least(np.concatenate([work[keep], worst]), margins, labels, min_work)
        else:
            raise RuntimeError(f"linear_svm did not converge in max_rounds={max_rounds} rounds")

    support = np.flatnonzero(alpha > tiny)
    norm = float(np.linalg.norm(w))
    if norm * float(np.linalg.norm(xc, axis=1).max()) < 1e-7:
        # w₀ = 0 up to rounding (the bias alone classifies, e.g. no signal and a small C):
        # report it exactly, so the margin is inf and η_est = R²·|w₀|² = 0.
        w, norm = np.zeros_like(w), 0.0
        f0 = np.zeros(n)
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
