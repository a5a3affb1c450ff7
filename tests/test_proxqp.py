"""The shared ProxQP call against closed-form answers."""

import numpy as np
import pytest
import qpsolvers

from memnav_rl.evaluation.generalization.proxqp import solve_dense


def test_equality_constrained_qp_matches_the_kkt_solution():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    p = a @ a.T + 6 * np.eye(6)
    q = rng.normal(size=6)
    e = np.ones((1, 6))
    # KKT system of min ½xᵀPx + qᵀx s.t. 1ᵀx = 1, solved directly.
    kkt = np.block([[p, e.T], [e, np.zeros((1, 1))]])
    expected = np.linalg.solve(kkt, np.concatenate([-q, [1.0]]))[:6]
    solution = solve_dense(qpsolvers.Problem(P=p, q=q, A=e, b=np.ones(1)), None, 1e-11, "kkt")
    np.testing.assert_allclose(solution.x, expected, atol=1e-8)


def test_infeasible_problem_raises_naming_it():
    problem = qpsolvers.Problem(
        P=np.eye(2),
        q=np.zeros(2),
        A=np.ones((1, 2)),
        b=np.array([5.0]),
        lb=np.zeros(2),
        ub=np.ones(2),
    )
    with pytest.raises(RuntimeError, match="the box"):
        solve_dense(problem, None, 1e-9, "the box")
