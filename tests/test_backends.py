"""The step-solver backends (``planners.backends``): one list of solver names, every backend on a step with a
known answer, QRQP's false success caught and retried, qpOASES rebuilt after a failed solve."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.constraints import FieldEvaluator
from cdflow_drake.fields import JointSpaceBallField
from cdflow_drake.planners import registry
from cdflow_drake.planners.backends import FieldRowValue, StepProblem, get_solver, load_backend, solver_names
from cdflow_drake.planners.solvers import make_step

BOX = (np.full(7, -10.0), np.full(7, 10.0))


def _problem(target, a, b, rows_a=None, rows_b=None, q=None) -> StepProblem:
    """min ||u - target||^2 (dt 1, Q I, R 0, q 0) s.t. a . u >= b, the rows and a loose box."""
    q = np.zeros(7) if q is None else q
    A = np.zeros((0, 7)) if rows_a is None else np.atleast_2d(rows_a)
    bb = np.zeros(0) if rows_b is None else np.atleast_1d(rows_b)
    return StepProblem(q, np.asarray(target), *BOX, np.zeros(7), FieldRowValue(0.0, b, np.asarray(a)), A, bb, 0.02)


def _qp_step(solver: str, n_rows: int = 2):
    return make_step(solver, Q=np.eye(7), R=np.zeros((7, 7)), dt=1.0, n_rows=n_rows, options={}, evaluator=None,
                     should_stop=lambda: False, hessian="limited-memory", shortcut=False)


def test_the_registry_reads_the_one_list_of_solver_names():
    assert registry.SOLVERS == solver_names() == registry.CASADI_SOLVERS + registry.QPSOLVERS_SOLVERS
    assert registry.CASADI_SOLVERS == solver_names(group="casadi") == ("ipopt", "qrqp", "osqp", "qpoases")
    assert registry.QP_SOLVERS == solver_names("qp") and solver_names("nlp") == ("ipopt",)
    assert {get_solver(n).family for n in registry.QP_SOLVERS} == {"qp"}
    with pytest.raises(ValueError, match="unknown solver 'gurobi'; valid solvers: ipopt, qrqp, osqp, qpoases, qp-daqp"):
        load_backend("gurobi")


@pytest.mark.parametrize("solver", ["qrqp", "osqp", "qpoases"])
def test_qp_step_known_answer(solver):
    """The projection of the target onto a half-space, then onto the intersection of two orthogonal ones."""
    step = _qp_step(solver)
    rng = np.random.default_rng(1)
    t = rng.normal(size=7)
    a = rng.normal(size=7)
    b = float(a @ t) + 0.7  # the target violates the row by 0.7
    u, ok, _, _ = step.solve(_problem(t, a, b))
    assert ok
    np.testing.assert_allclose(u, t + 0.7 * a / (a @ a), atol=1e-5)
    e = np.zeros(7)
    e[0] = 1.0
    a2 = a - (a @ e) * e  # orthogonal to e
    u, ok, _, _ = step.solve(_problem(t, a2, float(a2 @ t) + 0.3, rows_a=e, rows_b=t[0] + 0.2))
    assert ok
    np.testing.assert_allclose(u, t + 0.3 * a2 / (a2 @ a2) + 0.2 * e, atol=1e-5)
    u, ok, _, _ = step.solve(_problem(t, a, -np.inf))  # no field row, no rows: the target
    assert ok
    np.testing.assert_allclose(u, t, atol=1e-5)


def test_qp_step_grows_for_more_rows():
    step = _qp_step("osqp", n_rows=1)
    E = np.eye(7)[:4]
    t = np.zeros(7)
    u, ok, _, _ = step.solve(_problem(t, np.eye(7)[6], 0.1, rows_a=E, rows_b=np.full(4, 0.2)))
    assert ok and step.n_rows >= 5
    np.testing.assert_allclose(u, [0.2, 0.2, 0.2, 0.2, 0, 0, 0.1], atol=1e-5)


def test_qrqp_false_success_is_caught_and_retried():
    """QRQP from a wrong active-set guess reports success at a point that violates the row (CasADi #3141); the
    step checks the answer and retries with other guesses until one meets the row and the box. (The step checks
    feasibility only: here the retried answer is feasible but costs more than OSQP's optimum.)"""
    import casadi as ca

    raw = load_backend("qrqp").make_conic(ca.Sparsity.dense(7, 7), ca.Sparsity.dense(1, 7))
    rng = np.random.default_rng(0)
    for _ in range(200):
        scale = rng.uniform(0.5, 2.0, 7)
        t = rng.normal(size=7) * 2.0
        a = rng.normal(size=(1, 7))
        b = rng.normal(size=1)
        lb, ub = -np.ones(7), np.ones(7)
        bad = {"lam_a0": np.zeros(1), "lam_x0": np.zeros(7)}
        H, g = 2.0 * np.diag(scale), -2.0 * scale * t
        sol = raw(h=H, g=g, a=a, lba=b, uba=np.inf, lbx=lb, ubx=ub, **bad)
        u_raw = np.asarray(sol["x"]).ravel()
        if raw.stats()["success"] and float(b[0] - a[0] @ u_raw) > 1e-3:
            break
    else:
        pytest.fail("no false success of QRQP found in 200 seeded problems")
    step = make_step("qrqp", Q=np.diag(scale), R=np.zeros((7, 7)), dt=1.0, n_rows=0, options={}, evaluator=None,
                     should_stop=lambda: False, hessian="limited-memory", shortcut=False)
    step.warm = bad  # the previous step's (here: wrong) active set is tried first
    p = StepProblem(np.zeros(7), t, lb, ub, np.zeros(7), FieldRowValue(0.0, float(b[0]), a[0]), np.zeros((0, 7)),
                    np.zeros(0), 0.02)
    u, ok, _, its = step.solve(p)
    assert ok and its > 1
    assert float(a[0] @ u) >= float(b[0]) - 1e-6 and np.all(u >= lb - 1e-9) and np.all(u <= ub + 1e-9)


def test_qpoases_is_rebuilt_after_a_failed_solve():
    step = _qp_step("qpoases")
    e = np.eye(7)[0]
    first = step.qp
    u, ok, _, _ = step.solve(_problem(np.zeros(7), e, 11.0))  # u_0 >= 11 outside the box: infeasible
    assert not ok and step.qp is not first
    u, ok, _, _ = step.solve(_problem(np.zeros(7), e, 0.5))
    assert ok
    np.testing.assert_allclose(u, 0.5 * e, atol=1e-6)


def test_ipopt_step_known_answer_under_the_true_field():
    """The next configuration is the target projected out of a joint-space ball (radius r + margin)."""
    center, r, m = np.zeros(7), 0.3, 0.02
    field = JointSpaceBallField([center], [r])
    ev = FieldEvaluator(field)
    step = make_step("ipopt", Q=np.eye(7), R=np.zeros((7, 7)), dt=1.0, n_rows=1, options={}, evaluator=ev,
                     should_stop=lambda: False, hessian="limited-memory", shortcut=False)
    q = np.full(7, 0.25)  # outside the ball
    t = np.array([0.1, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0])  # inside
    (c,), (g,) = ev(q[None])
    p = StepProblem(q, t, *BOX, np.zeros(7), FieldRowValue(float(c), m - float(c), g), np.zeros((1, 7)),
                    np.array([-np.inf]), m)
    u, ok, _, _ = step.solve(p)
    assert ok
    want = center + (r + m) * t / np.linalg.norm(t)
    np.testing.assert_allclose(q + u, want, atol=1e-4)
    with pytest.raises(ValueError, match="built for 1 linear rows, got 2"):
        step.solve(StepProblem(q, t, *BOX, np.zeros(7), p.field, np.zeros((2, 7)), np.zeros(2), m))


def test_trajopt_solvers_take_their_options_from_the_backends():
    from cdflow_drake.planners.solvers import ipopt_options, qp_options, sqp_options

    assert sqp_options("osqp")["qpsol_options"] == qp_options("osqp") == load_backend("osqp").options()
    assert ipopt_options("exact")["ipopt.hessian_approximation"] == "exact"
    with pytest.raises(ValueError, match="unknown QP solver 'ipopt'; valid QP solvers: qrqp, osqp, qpoases"):
        qp_options("ipopt")
