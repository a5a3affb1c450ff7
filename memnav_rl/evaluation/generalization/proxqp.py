"""One dense ProxQP solve through qpsolvers, shared by the enclosing ball and the SVM (§VI),
and the exact rescaling that both apply to their points first.

Both quadratic programs of the VC estimate are small and dense once restricted to a working
set, so they go through the same call with the same settings: ProxSuite's dense backend, an
absolute tolerance, no relative one, and a check of ProxQP's own status that names the
problem.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # imported where a QP is solved: see solve_dense
    import qpsolvers


def centre_exactly(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(x̃ [N, D], mean [D], k) with x = 2ᵏ·(mean + x̃), the mean of x̃ 0 and max_i |xᵢ|·2⁻ᵏ < 1.

    x [N, D] is first scaled by a power of two to |x| < 1, so that no sum or squared norm
    overflows whatever the magnitude (finite features up to float64's largest work); powers
    of two scale exactly, so the scaled points hold the same problem. Then they are centred
    on their mean: both QPs are translation invariant. k = 0 when x is all zeros.
    """
    peak = float(np.abs(x).max())
    k = math.frexp(peak)[1] if peak > 0.0 else 0
    xs = np.ldexp(x, -k)
    mean = xs.mean(axis=0)
    return xs - mean, mean, k


def solve_dense(
    problem: qpsolvers.Problem, initvals: np.ndarray | None, eps: float, what: str
) -> qpsolvers.Solution:
    """Solve ``problem`` with ProxQP (dense backend) to absolute tolerance ``eps``.

    Args:
        problem: the QP (``P`` [M, M], ``q`` [M] and its constraints).
        initvals: [M] warm start, or ``None``.
        eps: absolute primal/dual residual tolerance.
        what: the problem's name for the error message.

    Returns:
        The qpsolvers ``Solution`` whose ``x`` [M] is finite.

    Raises:
        RuntimeError: ProxQP found no solution (infeasible, or out of iterations) or a
            non-finite one.

    >>> import numpy as np, qpsolvers
    >>> qp = qpsolvers.Problem(P=np.eye(2), q=-np.ones(2), lb=np.zeros(2), ub=np.full(2, 0.5))
    >>> solve_dense(qp, None, 1e-9, "a box QP").x.round(6).tolist()
    [0.5, 0.5]
    """
    # imported here, not at the top: qpsolvers (and the SciPy it loads) would cost every
    # `import memnav_rl` a few tenths of a CPU second, and training never solves a QP
    import qpsolvers

    solution = qpsolvers.solve_problem(
        problem,
        solver="proxqp",
        initvals=initvals,
        backend="dense",
        eps_abs=eps,
        eps_rel=0.0,
        max_iter=100_000,
    )
    if not solution.found or solution.x is None or not np.all(np.isfinite(solution.x)):
        m = problem.P.shape[0]
        raise RuntimeError(f"ProxQP returned no solution for {what} on {m} points")
    return solution
