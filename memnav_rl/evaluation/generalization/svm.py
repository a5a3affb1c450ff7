"""Soft-margin linear SVM (paper §VI): the optimal weights w₀ of η_est = R²·|w₀|².

The SVM with slack penalty C,

    minimize_{w, b, ξ}  ½|w|² + C Σᵢ ξᵢ    subject to  yᵢ(w·xᵢ + b) ≥ 1 − ξᵢ,  ξ ≥ 0,

has the dual

    minimize_α  ½ αᵀQα − Σᵢ αᵢ    subject to  Σᵢ αᵢyᵢ = 0,  0 ≤ αᵢ ≤ C,   Q_ij = yᵢyⱼ xᵢ·xⱼ,

and w = Σᵢ αᵢyᵢxᵢ at the optimum. The problem is solved as posed (C is not rescaled with X:
the soft-margin SVM is not scale invariant), in exactly rescaled units: X = x̄ + 2ᵏ·X̃ with
max|X̃ᵢ| in (½, 1] is the SVM of penalty C̃ = C·4ᵏ on X̃, with w̃ = 2ᵏw, b̃ = b + w·x̄ and
α̃ = 4ᵏα. A power of two scales exactly, so X̃ holds the same problem. With D > N, X̃ is
replaced by its N coordinates in the span of the points (from an SVD: w lies in that span,
and the Gram matrix X̃X̃ᵀ is unchanged), so nothing costs more than O(N²D).

Newton's method on the primal with a smoothed hinge (continuation on the smoothing width)
says which points are at the bound αᵢ = C, free on their margin, or inactive; a primal
active-set method then solves the KKT conditions exactly: for a partition, (w, b) follows
from the free points' margins yᵢf(xᵢ) = 1 and stationarity by a null-space solve (no sum of
αᵢyᵢxᵢ: with a large C̃ those terms are huge and cancel); a ratio test holds the first
point that reaches its margin, and a held point whose αᵢ leaves [0, C̃] is released.
Degenerate points, where it used to cycle, are handled three ways: repeated (xᵢ, yᵢ)
pairs are merged into one point of penalty m·C̃; gaps and rates below the rounding of the
margins (eps·cond·|zᵢ|·|v|) count as 0, so only independent points are held; and where more
points lie on their margin than are held, a bounded least-squares solve over all of them
either certifies v (the multipliers are not unique there) or gives a descent direction,
along which F's exact minimum leaves the point (ties go to the smallest index, Bland's
rule, otherwise). For
1 <= C̃ <= 1e4, where it is fastest, ProxSuite's ProxQP (through qpsolvers) first solves
the dual by decomposition on a working set (the active set takes over if ProxQP fails).
Either result is certified against the KKT conditions before it is returned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import threadpoolctl

from memnav_rl._checks import _as_signs
from memnav_rl.evaluation.generalization.proxqp import centre_exactly, solve_dense

__all__ = ["SVMResult", "linear_svm"]

# C̃ where ProxQP's dual decomposition goes first (fastest there; above, its αᵢ ~ C̃ cancel
# in w = Σαᵢyᵢxᵢ); elsewhere, or when it fails, the primal active-set method solves.
_DUAL_RANGE = (1.0, 1e4)
_C_RANGE = (1e-200, 1e200)  # C̃ that float64 holds with room for N·C̃ and C̃·|w|²


@dataclass(frozen=True)
class SVMResult:
    """A trained linear SVM f(x) = weights·x + bias.

    Attributes:
        weights: [D] float64, w₀.
        bias: b.
        margin: Δ = 1/|w₀|, in the units of x; ``inf`` when w₀ = 0 (|w₀|·max|xᵢ − x̄| below
            1e-7·min(1, N·C̃), C̃ = C·max|xᵢ − x̄|² up to a power of two: the bias alone
            classifies, as for uninformative data with a small C).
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



def _solve_dual(
    z: np.ndarray,
    y: np.ndarray,
    linear: np.ndarray,
    rhs: float,
    c: float,
    x0: np.ndarray | None,
    eps: float,
) -> tuple[np.ndarray, float]:
    """Dual QP restricted to a working set, by ProxQP (qpsolvers), in the units β = α/C.

    Minimises ½αᵀ(zzᵀ)α + linearᵀα subject to yᵀα = rhs, 0 <= α <= C, where z = yᵢxᵢ [M, D]
    are the working rows and ``linear`` [M] holds −1 plus the coupling to the fixed points.
    ProxQP sees it divided by C in β = α/C ∈ [0, 1]: ½C·βᵀ(zzᵀ)β + linearᵀβ, yᵀβ = rhs/C,
    so that its primal residual (in β) and dual residual (in margins yᵢf(xᵢ)) are both
    dimensionless and ``eps`` means the same for any C.
    Returns (α [M], multiplier of the equality constraint, which is the bias at the optimum).
    """
    import qpsolvers  # imported where it is used, as in proxqp.solve_dense

    m = z.shape[0]
    problem = qpsolvers.Problem(
        P=c * (z @ z.T),
        q=linear,
        A=y[None, :].copy(),
        b=np.array([rhs / c]),
        lb=np.zeros(m),
        ub=np.ones(m),
    )
    start = None if x0 is None else x0 / c
    solution = solve_dense(problem, start, eps, "the SVM dual")
    return c * np.clip(solution.x, 0.0, 1.0), float(solution.y[0])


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

    Minimises (1/C)·½|w|² + Σᵢ ℓ_h(1 − yᵢ x̃ᵢ·(w, b)) over (w, b) (the SVM objective over C,
    so that the numbers stay of order 1 for any C), where x̃ᵢ = (xᵢ, 1) [N, R+1] and
    ℓ_h(s) = 0 (s <= 0), s²/(2h) (0 < s < h), s − h/2 (s >= h) tends to max(0, s).
    Returns ((w, b) [R+1], α [N]) with αᵢ = C·ℓ_h'(sᵢ) in [0, C], the dual variables of the
    smoothed problem: at its optimum w = Σαᵢyᵢxᵢ and Σαᵢyᵢ = 0.
    """
    dim = xt.shape[1]
    reg = np.full(dim, 1.0 / c)
    reg[-1] = 0.0  # the bias is not regularised
    # Newton's matrix, damped where 1/C is tiny (a large C leaves directions that no point
    # in the quadratic zone constrains nearly flat): any positive definite matrix gives a
    # descent direction, and the line search keeps every step a decrease.
    damping = np.maximum(reg, 1e-6)
    damping[-1] = 1e-12

    def objective(v: np.ndarray, s: np.ndarray, h: float) -> float:
        loss = np.where(s >= h, s - 0.5 * h, np.where(s > 0.0, 0.5 * s * s / h, 0.0))
        return 0.5 * float(v[:-1] @ v[:-1]) / c + float(loss.sum())

    v = np.zeros(dim)
    s = np.ones_like(y)  # slacks 1 − yᵢx̃ᵢ·v at v = 0
    h = 2.0
    while True:
        for _ in range(max_newton):
            slope = np.clip(s / h, 0.0, 1.0)  # ℓ_h'(s)
            grad = reg * v - xt.T @ (y * slope)
            quad = (s > 0.0) & (s < h)
            hess = np.diag(damping) + (xt[quad].T @ xt[quad]) / h
            step = -np.linalg.solve(hess, grad)
            decrease = float(grad @ step)
            f_old = objective(v, s, h)
            if not np.isfinite(decrease) or -decrease < 1e-12 * (1.0 + f_old):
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


_AT_ZERO, _FREE, _AT_C = 0, 1, 2
# Relative rounding of a margin zᵢ·v, in units of |zᵢ|·|v|·cond(Z_F): 64 ulps (a dot
# product of up to N + 1 terms, and the drift of a few steps, round to less).
_ROUNDING = 64 * float(np.finfo(np.float64).eps)


def _equality_solve(
    zh: np.ndarray, c: float | np.ndarray, state: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """(w, b) [R+1], α of the free points and cond(Z_F) for one partition of the points.

    With αᵢ = C on the points ``state == _AT_C``, αᵢ = 0 on ``_AT_ZERO`` and the margins of the
    free points held at 1, the SVM's KKT conditions are linear: z_F·v = 1 and
    Pv = C·Σ_{at C} zᵢ + Z_Fᵀα_F, where zᵢ = yᵢ(xᵢ, 1) [N, R+1], v = (w, b) and
    P = diag(1, …, 1, 0). v is solved in the null space of Z_F, never as a sum of αᵢyᵢxᵢ:
    with a large C those terms are huge and cancel, while v stays of order 1. Needs at
    least one free point (else b is not determined). ``c`` is C, or [N] one Cᵢ per point.
    cond(Z_F) = σ_max/σ_min over the rank kept bounds how far rounding moves the solution.
    """
    dim = zh.shape[1]
    diag = np.ones(dim)
    diag[-1] = 0.0
    at_c = state == _AT_C
    g = (np.broadcast_to(c, state.shape)[at_c, None] * zh[at_c]).sum(axis=0)
    a = zh[state == _FREE]
    u, sing, vt = np.linalg.svd(a, full_matrices=True)
    rank = int(np.sum(sing > sing[0] * 1e-12 * max(a.shape)))
    v = vt[:rank].T @ ((u[:, :rank].T @ np.ones(a.shape[0])) / sing[:rank])
    null = vt[rank:].T
    if null.shape[1]:
        reduced = null.T @ (diag[:, None] * null)
        v = v + null @ np.linalg.lstsq(reduced, null.T @ (g - diag * v), rcond=None)[0]
    alpha_free = np.linalg.lstsq(a.T, diag * v - g, rcond=None)[0]
    return v, alpha_free, float(sing[0] / sing[rank - 1])


def _bounded_multipliers(
    zh: np.ndarray, c: np.ndarray, state: np.ndarray, v: np.ndarray, condition: float = 1.0
) -> tuple[np.ndarray | None, np.ndarray]:
    """(α of the held points within [0, Cᵢ] that meets the KKT conditions at v, or None; r).

    Solves Z_Fᵀα_F = Pv − Σ_{at C} Cᵢzᵢ by bounded least squares (shapes as
    `_equality_solve`; ``c`` [N]); None when its residual r [R+1] is above rounding, i.e.
    no such α exists (rounding: 1e-12, or eps·``condition`` of the held points' solve, of
    the terms). Then −r is a descent direction of F at v when the held points are all
    the points on their margin: by the least squares' optimality conditions zᵢ·r <= 0 where
    αᵢ = 0, >= 0 where αᵢ = Cᵢ and = 0 between, so F's slope along −r is −|r|².
    """
    import scipy.optimize  # imported where it is used, as in proxqp.solve_dense

    free, at_c = state == _FREE, state == _AT_C
    diag = np.ones(zh.shape[1])
    diag[-1] = 0.0
    g = (c[at_c, None] * zh[at_c]).sum(axis=0)
    rhs = diag * v - g
    result = scipy.optimize.lsq_linear(
        zh[free].T, rhs, bounds=(np.zeros(int(free.sum())), c[free]), tol=1e-14
    )
    if not np.all(np.isfinite(result.x)):
        return None, np.zeros_like(rhs)
    r = rhs - zh[free].T @ result.x
    # rounding of the terms that cancel in r: those of the α found (not Cᵢ, which may be
    # far larger than any αᵢ of a hard margin)
    scale = float(np.linalg.norm(v) + np.linalg.norm(g) + result.x @ np.abs(zh[free]).sum(axis=1))
    tol = max(1e-12, _ROUNDING * condition) * scale
    return (result.x if float(np.linalg.norm(r)) <= tol else None), r


def _ray_minimum(
    zh: np.ndarray, c: np.ndarray, v: np.ndarray, d: np.ndarray, gap: np.ndarray
) -> float:
    """t >= 0 that minimises F(v + t·d), exactly (F is convex and piecewise quadratic in t).

    ``gap`` [N] = 1 − zᵢ·v with the points on their margin at 0. Walks the breakpoints
    tᵢ = gapᵢ/(zᵢ·d) in order; on each piece F'(t) = w·d_w + t|d_w|² − Σ_{hinge on} Cᵢ zᵢ·d.
    """
    s = zh @ d
    quad, slope = float(d[:-1] @ d[:-1]), float(v[:-1] @ d[:-1])
    on = (gap > 0.0) | ((gap == 0.0) & (s < 0.0))  # hinges that are on just after t = 0
    slope -= float((c * s)[on].sum())  # F'(t) = slope + quad·t on the current piece
    switch = (gap != 0.0) & (np.sign(gap) == np.sign(s))
    events = np.flatnonzero(switch)
    times = gap[events] / s[events]
    t = 0.0
    for i in events[np.argsort(times, kind="stable")]:
        t_next = gap[i] / s[i]
        if quad > 0.0 and -slope / quad <= t_next:
            return max(-slope / quad, t)
        if quad == 0.0 and slope >= 0.0:
            return t
        slope += float(c[i] * s[i]) if on[i] else -float(c[i] * s[i])
        on[i] = not on[i]
        t = t_next
    return max(-slope / quad, t) if quad > 0.0 else t


def _hold_independent(zh: np.ndarray, state: np.ndarray, candidates: np.ndarray) -> None:
    """Hold (state ``_FREE``) a linearly independent subset of ``candidates`` (indices)."""
    import scipy.linalg  # imported where it is used, as in proxqp.solve_dense

    if candidates.size:  # pivoted QR picks the subset
        r_factor, order = scipy.linalg.qr(zh[candidates].T, mode="r", pivoting=True)
        pivots = np.abs(np.diag(r_factor))
        rank = int(np.sum(pivots > pivots[0] * 1e-10))
        state[candidates[order[:rank]]] = _FREE


def _norm(x: np.ndarray) -> float:
    """|x|, without the overflow of Σxᵢ² (an SVM of C̃ ~ 1e200 has entries ~1e200)."""
    top = float(np.abs(x).max(initial=0.0))
    return top * float(np.linalg.norm(x / top)) if top > 0.0 else 0.0


def _objective(zh: np.ndarray, c: float | np.ndarray, v: np.ndarray) -> float:
    """The SVM's primal objective ½|w|² + Σᵢ Cᵢ·max(0, 1 − zᵢ·v) at v = (w, b)."""
    return 0.5 * float(v[:-1] @ v[:-1]) + float((c * np.maximum(0.0, 1.0 - zh @ v)).sum())


def _active_set(
    f: np.ndarray,
    y: np.ndarray,
    c: float | np.ndarray,
    v: np.ndarray,
    alpha: np.ndarray,
    max_rounds: int,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Exact SVM on normalised features ``f`` [N, R] by a primal active-set method.

    Minimises F(v) = ½|w|² + C·Σᵢ max(0, 1 − zᵢ·v) over v = (w, b), zᵢ = yᵢ(xᵢ, 1), from
    the smoothed-primal start ``v`` [R+1], ``alpha`` [N] (its free points are held on their
    margins first, and v jumps to the solution of that partition). Every point is below its margin (αᵢ = C), above it (αᵢ = 0) or
    held on it (free). Each round solves the KKT conditions of that partition exactly
    (`_equality_solve`) and walks towards their solution until the first point reaches its
    margin, which is then held (the ratio test of a QP active-set method, so F never
    rises); at the solution, a held point whose αᵢ left [0, C] is released to that side.
    Returns (w [R], b, α [N]) when every held point has αᵢ in [0, C]; RuntimeError after
    ``max_rounds`` rounds. ``c`` is C, or [N] one Cᵢ per point (αᵢ in [0, Cᵢ]).

    Anti-cycling: a solution with more points on their margin than held (a degenerate
    point, e.g. w = 0 with a whole class on its margin) is certified or left by
    `_bounded_multipliers` and `_ray_minimum` (F strictly decreases, so it never comes
    back); after a step of length 0 the release goes to the point of smallest index whose
    αᵢ left its bounds, and the ratio test's ties to the smallest index (Bland's rule).
    """
    n = y.size
    c = np.broadcast_to(np.asarray(c, dtype=np.float64), (n,))
    zh = y[:, None] * np.hstack([f, np.ones((n, 1))])
    row_norms = np.linalg.norm(zh, axis=1)
    margins = zh @ v
    state = np.where(margins < 1.0, _AT_C, _AT_ZERO)
    free = np.flatnonzero((alpha > 1e-6 * c) & (alpha < c * (1.0 - 1e-6)))
    _hold_independent(zh, state, free)
    jumped = None
    if free.size:  # jump to the KKT solution of the start's partition, if it is lower
        target = _equality_solve(zh, c, state)[0]
        if _objective(zh, c, target) <= _objective(zh, c, v):
            jumped = target
    if jumped is not None:
        v, margins = jumped, zh @ jumped
        held = state == _FREE
        state = np.where(margins < 1.0, _AT_C, _AT_ZERO)
        state[held] = _FREE
    else:  # put the point nearest its margin on it
        v = v.copy()
        first = int(np.argmin(np.abs(margins - 1.0)))
        v[-1] += y[first] * (1.0 - margins[first])
        margins = zh @ v
        state = np.where(margins < 1.0, _AT_C, _AT_ZERO)
        state[first] = _FREE
    released = -1  # the point just released cannot block the next step (it moves away)
    degenerate = False  # the last ratio-test step had length 0
    for _ in range(max_rounds):
        if not np.any(state == _FREE):  # move b alone until a point reaches its margin
            slope = float((c * y)[state == _AT_C].sum())
            direction = np.zeros_like(v)
            direction[-1] = 1.0 if slope > 0 else -1.0
            target, condition = None, 1.0
        else:
            target, alpha_free, condition = _equality_solve(zh, c, state)
            direction = target - v
        rate = zh @ direction
        gap = 1.0 - margins
        # A solution of the held points' margins is known to ~eps·cond(Z_F) of its size, and
        # a margin zᵢ·v to that times |zᵢ| (dimensionless, so the same at any scale of X): a
        # gap below it is a point on its margin (its step has length 0), and a rate below
        # it is no motion at all (a point in the span of the held ones has zᵢ·(target − v)
        # = the rounding of their margins, amplified by the conditioning). Taken at face
        # value, that noise held dependent points at steps of random length and the
        # releases cycled at a degenerate point.
        noise = _ROUNDING * condition * row_norms * max(1.0, _norm(v))
        gap[np.abs(gap) <= noise] = 0.0
        if target is not None:
            noise = _ROUNDING * condition * row_norms * max(1.0, _norm(v), _norm(target))
        moving = np.abs(rate) > noise
        blocking = moving & (
            ((state == _AT_C) & (rate > 0.0)) | ((state == _AT_ZERO) & (rate < 0.0))
        )
        if released >= 0:
            blocking[released] = False
        steps = np.full(n, np.inf)
        steps[blocking] = np.clip(gap[blocking] / rate[blocking], 0.0, None)
        step = float(steps.min())
        if target is not None and step >= 1.0:
            v, margins = target, zh @ target
            alpha = np.where(state == _AT_C, c, 0.0)
            alpha[state == _FREE] = alpha_free
            excess = np.where(state == _FREE, np.maximum(alpha - c, -alpha), 0.0)
            outside = excess > 1e-9 * c
            if not outside.any():
                return v[:-1], float(v[-1]), np.clip(alpha, 0.0, c)
            gap = 1.0 - margins
            touching = (state != _FREE) & (np.abs(gap) <= noise)
            if touching.any():
                # A degenerate point: more points on their margin than held, e.g. w = 0 with
                # a whole class on it. Releasing one held point at a time walks its many
                # partitions with steps of length 0 (hundreds of rounds, or a cycle). The
                # multipliers of all of them at once, by bounded least squares, either
                # certify v or give a descent direction, and F's minimum along it leaves
                # the point for good (F only decreases).
                trial = np.where(touching, _FREE, state)
                # v is known to eps·cond (near-collinear float32 features: cond ~ 1e9), so
                # a residual at that level is v's rounding, not a direction to descend
                bounded, residual = _bounded_multipliers(zh, c, trial, v, condition)
                if bounded is not None:
                    alpha = np.where(trial == _AT_C, c, 0.0)
                    alpha[trial == _FREE] = bounded
                    return v[:-1], float(v[-1]), np.clip(alpha, 0.0, c)
                gap[np.abs(gap) <= noise] = 0.0
                t = _ray_minimum(zh, c, v, -residual, gap)
                moved = v - t * residual
                if t > 0.0 and _objective(zh, c, moved) < _objective(zh, c, v):
                    v, margins = moved, zh @ moved
                    state = np.where(margins < 1.0, _AT_C, _AT_ZERO)
                    near = _ROUNDING * row_norms * max(1.0, _norm(v))
                    _hold_independent(zh, state, np.flatnonzero(np.abs(1.0 - margins) <= near))
                    released, degenerate = -1, False
                    continue
            # the worst point, or after a step of length 0 the first one (Bland's rule)
            worst = int(np.argmax(outside)) if degenerate else int(np.argmax(excess))
            state[worst] = _AT_C if alpha[worst] > c[worst] else _AT_ZERO
            released = worst
            degenerate = False
            continue
        if not np.isfinite(step):
            raise RuntimeError("linear_svm: the active-set method found no blocking point")
        v = v + step * direction
        margins = zh @ v
        state[int(np.argmin(steps))] = _FREE  # argmin: the smallest index among ties
        released = -1
        degenerate = step <= 0.0
    raise RuntimeError(f"linear_svm: the active-set method did not settle in {max_rounds} rounds")


def _active_set_merged(
    f: np.ndarray, y: np.ndarray, c: float, v: np.ndarray, alpha: np.ndarray, max_rounds: int
) -> tuple[np.ndarray, float, np.ndarray]:
    """`_active_set` on the distinct (xᵢ, yᵢ) pairs, each weighted by its count mᵤ.

    m copies of one labelled point enter the primal as one point with Cᵤ = m·C, exactly; kept
    apart they reach their margins together, a degenerate vertex at every step (the VC
    data sets repeat features wherever the robot's history repeats). The solution's αᵤ in
    [0, mᵤC] is shared equally by the copies, αᵢ = αᵤ/mᵤ in [0, C]. Shapes as `_active_set`.
    """
    keys = np.hstack([f, y[:, None]])
    _, first, inverse, counts = np.unique(
        keys, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    inverse = inverse.reshape(-1)
    if first.size == y.size:
        return _active_set(f, y, c, v, alpha, max_rounds)
    merged_alpha = np.bincount(inverse, weights=alpha, minlength=first.size)
    w, b, alpha_u = _active_set(
        f[first], y[first], c * counts.astype(np.float64), v, merged_alpha, max_rounds
    )
    return w, b, alpha_u[inverse] / counts[inverse]


def _decomposition(
    f: np.ndarray,
    labels: np.ndarray,
    c: float,
    alpha: np.ndarray,
    v: np.ndarray,
    tol: float,
    band: float,
    batch: int,
    eps: float,
    max_rounds: int,
) -> tuple[np.ndarray, float, np.ndarray]:
    """The SVM dual on normalised features ``f`` [N, R] by decomposition with ProxQP.

    ``alpha`` [N] and ``v`` = (w, b) [R+1] are the smoothed-primal start. Returns
    (w [R], b, α [N]); raises RuntimeError when ProxQP fails or the rounds run out.
    """
    n = labels.size
    z = labels[:, None] * f
    tiny = 1e-8 * c
    min_work = min(n, 64)  # a working set needs room to move under Σαᵢyᵢ = 0
    # Snap to the bounds, then scale one class down so that Σαᵢyᵢ = 0: a feasible start.
    free = (alpha > tiny) & (alpha < c - tiny)
    alpha = _balance(np.where(free, alpha, np.where(alpha > 0.5 * c, c, 0.0)), labels)
    margins = labels * (f @ v[:-1] + v[-1])
    free = (alpha > tiny) & (alpha < c - tiny)
    near = free | (np.abs(margins - 1.0) < band)
    work = _at_least(np.flatnonzero(near), margins, labels, min_work)
    # Points outside the working set keep αᵢ fixed at 0 or at C.
    for _ in range(max_rounds):
        fixed = np.ones(n, dtype=bool)
        fixed[work] = False
        w_fixed = alpha[fixed] @ z[fixed]
        linear = z[work] @ w_fixed - 1.0
        rhs = -float(alpha[fixed] @ labels[fixed])
        alpha_work, multiplier = _solve_dual(
            z[work], labels[work], linear, rhs, c, alpha[work], eps
        )
        alpha[work] = alpha_work
        w = alpha @ z
        f0 = f @ w
        b = _bias(f0, labels, alpha, c, multiplier)
        margins = labels * (f0 + b)
        violation = _kkt_violation(alpha, margins, c)
        violators = np.flatnonzero(fixed & (violation > tol))
        if violators.size == 0:
            return w, b, alpha
        worst = violators[np.argsort(-violation[violators])[:batch]]
        # Keep free vectors and points near the margin; fix the others at their bound.
        a_w, m_w = alpha[work], margins[work]
        keep = ((a_w > tiny) & (a_w < c - tiny)) | (np.abs(m_w - 1.0) < band)
        leaving = work[~keep]
        alpha[leaving] = np.where(alpha[leaving] > 0.5 * c, c, 0.0)
        work = _at_least(np.concatenate([work[keep], worst]), margins, labels, min_work)
    raise RuntimeError(f"linear_svm did not converge in max_rounds={max_rounds} rounds")


def _ldexp_or_inf(value: float, exponent: int) -> float:
    """value·2^exponent, inf where that exceeds float64 (a margin wider than 1.8e308)."""
    try:
        return math.ldexp(value, exponent)
    except OverflowError:
        return math.inf


def _normalise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(x̃ [N, D], mean [D], k) with x = mean + 2ᵏ·x̃ and max_i |x̃ᵢ| in (1/2, 1].

    Overflow-safe and exact (:func:`centre_exactly`, then a second power of two for the
    spread), so x̃ holds the same problem as x. k = 0 and x̃ = 0 when all points coincide.
    """
    xc, mean_s, k0 = centre_exactly(x)
    spread = float(np.linalg.norm(xc, axis=1).max())
    if spread == 0.0:
        return xc, np.ldexp(mean_s, k0), 0
    k1 = math.frexp(spread)[1]
    return np.ldexp(xc, -k1), np.ldexp(mean_s, k0), k0 + k1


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
    """Soft-margin linear SVM on ``X`` [N, D] with labels ``y`` [N] in {−1, +1}, exact.

    The problem is solved as posed, for any scale of X (C is not rescaled with X): in the
    exactly rescaled units X = x̄ + 2ᵏ·X̃ (max|X̃ᵢ| <= 1) it is the SVM of penalty C̃ = C·4ᵏ,
    solved by ProxQP's dual decomposition (1 <= C̃ <= 1e4) or a primal active-set method
    seeded by a smoothed Newton solve (the module docstring says how), in the N
    coordinates of the points' span when D > N.

    Args:
        X: [N, D] finite real array or tensor, any units.
        y: [N] labels, each −1 or +1, both present.
        C: slack penalty (the paper uses C = 1), > 0.
        tol: KKT tolerance on the margins yᵢf(xᵢ) of the points at a bound (dimensionless).
        smoothing: final width h of the smoothed hinge whose Newton solution seeds the
            active set (points within h of the margin start as free support vectors).
        band: (dual decomposition) points with |yᵢf(xᵢ) − 1| < band stay in the working set.
        batch: (dual decomposition) at most this many violators join the working set per round.
        eps_abs: ProxQP's accuracy on the dual QP, in the dimensionless units
            αᵢ/C̃ and yᵢf(xᵢ), so the same for any scale of X.
        max_rounds: limit on decomposition rounds (the active-set method may take up to
            max(max_rounds, 4N)); a RuntimeError is raised beyond it.

    Returns:
        `SVMResult` with weights [D], bias, margin 1/|w|, support count and training error.

    Raises:
        ValueError: bad input, or an X whose scale puts C̃ = C·4ᵏ outside [1e-200, 1e200]
            (float64 cannot hold that problem's duals; rescale X or change C).

    >>> res = linear_svm([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 1.0]], [-1, -1, 1, 1])
    >>> (res.weights.round(6) + 0.0).tolist(), round(res.bias, 6), round(res.margin, 6), res.n_support
    ([1.0, 0.0], -2.0, 1.0, 2)
    """
    if isinstance(C, bool) or not isinstance(C, (int, float, np.floating)) or not 0 < C < np.inf:
        raise ValueError(f"C must be a finite number > 0, got {C!r}")
    for name, value in (("batch", batch), ("max_rounds", max_rounds)):
        if not (isinstance(value, (int, np.integer)) and value >= 1):
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    for name, value in (("tol", tol), ("smoothing", smoothing), ("band", band)):
        if not (isinstance(value, (int, float)) and 0.0 < value < 1.0):
            raise ValueError(f"{name} must be a float in (0, 1), got {value!r}")
    x = _as_matrix(X)
    labels = _as_signs("y", y, x.shape[0])
    n, dim = x.shape
    xn, mean, k = _normalise(x)
    log_c = math.log10(float(C)) + 2 * k * math.log10(2.0)
    if not math.log10(_C_RANGE[0]) <= log_c <= math.log10(_C_RANGE[1]):
        raise ValueError(
            f"X's scale is out of range for an SVM with C={C!r}: the points spread up to "
            f"~1e{k * math.log10(2.0):.0f} from their mean, so in unit-spread coordinates the "
            f"problem has the penalty C·spread² ~ 1e{log_c:.0f}, outside "
            f"[{_C_RANGE[0]:.0e}, {_C_RANGE[1]:.0e}] (float64 cannot hold its duals); "
            "rescale X or choose C accordingly"
        )
    c = math.ldexp(float(C), 2 * k)  # C̃ = C·4ᵏ, the penalty of the problem in X̃'s units
    basis = None
    if dim > n:  # w lies in the span of the points: solve in their N coordinates
        u, sing, basis = np.linalg.svd(xn, full_matrices=False)
        f = u * sing
    else:
        f = xn

    with threadpoolctl.threadpool_limits(1):
        xt = np.hstack([f, np.ones((n, 1))])
        v, alpha = _smoothed_primal(xt, labels, c, smoothing)
        solved = None
        if _DUAL_RANGE[0] <= c <= _DUAL_RANGE[1]:  # where the decomposition is fastest
            try:
                solved = _decomposition(
                    f, labels, c, alpha.copy(), v, tol, band, batch, eps_abs, max_rounds
                )
            except RuntimeError:
                solved = None  # ProxQP did not reach eps_abs: the active set decides
        if solved is None:
            try:
                solved = _active_set_merged(f, labels, c, v, alpha, max(max_rounds, 4 * n))
            except RuntimeError as err:
                raise RuntimeError(
                    f"{err}; in unit-spread coordinates the problem has the penalty "
                    f"C·spread² ~ {c:.1e}"
                    + (
                        ": it is nearly a linear program with a degenerate vertex, where the "
                        "dual cannot help (its αᵢ ~ C·spread² cancel in w); rescale X or use "
                        "a smaller C"
                        if c > _DUAL_RANGE[1]
                        else ""
                    )
                ) from err
        w, b, alpha = solved
    _certify(f, labels, c, w, b, alpha, tol)

    # αᵢ > 0 relative to the largest α (not to C̃: with a hard margin, α ≪ C̃), and on or
    # inside the margin: a point beyond it has αᵢ = 0 by complementary slackness, so an αᵢ
    # left there is the solver's residue (the free points' margins are certified to 1e-5).
    beyond = labels * (f @ w + b) > 1.0 + 1e-5
    support = np.flatnonzero((alpha > 1e-8 * float(alpha.max())) & ~beyond)
    w_norm = float(np.linalg.norm(w))
    if w_norm < 1e-7 * min(1.0, c * n):
        # w₀ = 0 up to the solver's accuracy (the bias alone classifies, e.g. no signal and
        # a small C): report it exactly, so the margin is inf and η_est = R²·|w₀|² = 0.
        w, w_norm = np.zeros_like(w), 0.0
    f_all = f @ w + b
    weights = np.ldexp(w if basis is None else w @ basis, -k)  # w = w̃ / 2ᵏ
    predicted = np.where(f_all > 0.0, 1.0, -1.0)
    return SVMResult(
        weights=weights,
        bias=float(b - weights @ mean),
        margin=_ldexp_or_inf(1.0 / w_norm, k) if w_norm > 0.0 else float("inf"),
        n_support=int(support.size),
        train_error=float(np.mean(predicted != labels)),
        support=support.astype(np.int64),
        dual_coef=np.ldexp(alpha[support], -2 * k),  # α = α̃ / 4ᵏ
    )


def _certify(
    f: np.ndarray, y: np.ndarray, c: float, w: np.ndarray, b: float, alpha: np.ndarray, tol: float
) -> None:
    """Raise RuntimeError unless (w, b, α) meets the KKT conditions of the normalised SVM.

    Checked: 0 <= α <= C̃, Σαᵢyᵢ = 0 (relative to Σαᵢ), every point's margin condition
    within ``tol`` (free points within 1e-5), and w = Σαᵢyᵢxᵢ within the rounding of that sum.
    """
    margins = y * (f @ w + b)
    violation = _kkt_violation(alpha, margins, c)
    free = (alpha > 1e-6 * c) & (alpha < c * (1.0 - 1e-6))
    worst_fixed = float(violation[~free].max(initial=0.0))
    worst_free = float(violation[free].max(initial=0.0))
    total = float(alpha.sum())
    balance = abs(float(alpha @ y))
    terms = float(alpha @ np.linalg.norm(f, axis=1))
    residual = float(np.linalg.norm(w - (alpha * y) @ f))
    if (
        worst_fixed > tol
        or worst_free > 1e-5
        or balance > 1e-6 * max(c, total)
        or residual > 1e-6 * max(1.0, float(np.linalg.norm(w))) + 1e-12 * terms
    ):
        raise RuntimeError(
            f"linear_svm: the solution violates the KKT conditions (margins of bound points "
            f"by {worst_fixed:.1e}, of free points by {worst_free:.1e}, |Σαy| = {balance:.1e}, "
            f"|w − Σαyx| = {residual:.1e}); try eps_abs smaller"
        )
