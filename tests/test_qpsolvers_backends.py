"""The qpsolvers step backends (``planners.backends.qpsolvers_qp``): registered beside CasADi's, each optional,
the same QP as CasADi's step (analytic answers; qpOASES's u to 1e-6, OSQP's to its own accuracy), an infeasible
step reported as not ok, the reactive planner on a real MBM problem judged by Drake as OSQP's run is, trajopt
refusing them, and ``benchmarks.mbm``'s ``--solver qpsolvers`` and step-time table."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.planners import registry
from cdflow_drake.planners.backends import FieldRowValue, StepProblem, get_solver, load_backend, solver_names
from cdflow_drake.planners.solvers import make_step

QPSOLVERS = registry.QPSOLVERS_SOLVERS
INSTALLED = solver_names(group="qpsolvers", installed=True)
BOX = (np.full(7, -10.0), np.full(7, 10.0))


def _installed(name: str):
    """``name`` as a parameter, skipped where its package is missing (``.[qp]`` installs them all)."""
    spec = get_solver(name)
    return pytest.param(name, marks=pytest.mark.skipif(not spec.installed(), reason=f"pip install {spec.requires}"))


ALL = [_installed(n) for n in QPSOLVERS]


def _step(solver: str, Q=None, R=None, dt: float = 1.0, n_rows: int = 2):
    Q = np.eye(7) if Q is None else Q
    R = np.zeros((7, 7)) if R is None else R
    return make_step(solver, Q=Q, R=R, dt=dt, n_rows=n_rows, options={}, evaluator=None, should_stop=lambda: False,
                     hessian="limited-memory", shortcut=False)


def _problem(target, a, b, rows_a=None, rows_b=None, box=BOX, q=None) -> StepProblem:
    """min ||q + u - target||^2 (dt 1, Q I, R 0) s.t. a . u >= b, the rows and the box."""
    q = np.zeros(7) if q is None else q
    A = np.zeros((0, 7)) if rows_a is None else np.atleast_2d(rows_a)
    bb = np.zeros(0) if rows_b is None else np.atleast_1d(rows_b)
    return StepProblem(q, np.asarray(target, dtype=np.float64), *box, np.zeros(7), FieldRowValue(0.0, b, np.asarray(a)),
                       A, bb, 0.02)


def test_the_qpsolvers_backends_are_in_the_one_list():
    assert registry.SOLVERS == solver_names() == registry.CASADI_SOLVERS + QPSOLVERS
    assert registry.CASADI_SOLVERS == ("ipopt", "qrqp", "osqp", "qpoases")
    assert QPSOLVERS == ("qp-daqp", "qp-proxqp", "qp-quadprog", "qp-piqp", "qp-clarabel", "qp-highs")
    assert set(QPSOLVERS) <= set(registry.QP_SOLVERS)  # the linearised step: lookahead rows apply
    assert {get_solver(n).group for n in QPSOLVERS} == {"qpsolvers"}
    # trajopt takes CasADi's solvers only; the reactive planner every one
    assert registry.get_planner("trajopt").solvers == registry.CASADI_SOLVERS
    assert registry.get_planner("reactive").solvers == registry.SOLVERS
    with pytest.raises(ValueError, match=r"unknown solver 'qp-gurobi'; valid solvers: ipopt, qrqp, osqp, qpoases, "
                                         r"qp-daqp, qp-proxqp, qp-quadprog, qp-piqp, qp-clarabel, qp-highs"):
        load_backend("qp-gurobi")


def test_a_missing_solver_package_says_what_to_install(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "daqp" else real(name, *a))
    assert not get_solver("qp-daqp").installed()
    assert "qp-daqp" not in solver_names(group="qpsolvers", installed=True)
    with pytest.raises(ImportError, match=r"needs the 'daqp' package: pip install daqp \(or pip install -e '\.\[qp\]'"):
        load_backend("qp-daqp")


def test_qpsolvers_not_finding_a_solver_says_what_to_install(monkeypatch):
    qpsolvers = pytest.importorskip("qpsolvers")
    from cdflow_drake.planners.backends import qpsolvers_qp

    monkeypatch.setattr(qpsolvers, "available_solvers", [s for s in qpsolvers.available_solvers if s != "highs"])
    with pytest.raises(ImportError, match=r"qpsolvers finds no 'highs' solver here: pip install highspy"):
        qpsolvers_qp.backend("highs")


@pytest.mark.parametrize("solver", ALL)
def test_known_answers(solver):
    """A half-space projection, two orthogonal ones, no rows (the target), and the box clipping a far target."""
    step = _step(solver)
    rng = np.random.default_rng(1)
    t = rng.normal(size=7)
    a = rng.normal(size=7)
    b = float(a @ t) + 0.7  # the target violates the row by 0.7
    u, ok, _, its = step.solve(_problem(t, a, b))
    assert ok and its >= 1
    np.testing.assert_allclose(u, t + 0.7 * a / (a @ a), atol=1e-6)
    e = np.eye(7)[0]
    a2 = a - (a @ e) * e  # orthogonal to e
    u, ok, _, _ = step.solve(_problem(t, a2, float(a2 @ t) + 0.3, rows_a=e, rows_b=t[0] + 0.2))
    assert ok
    np.testing.assert_allclose(u, t + 0.3 * a2 / (a2 @ a2) + 0.2 * e, atol=1e-6)
    u, ok, _, _ = step.solve(_problem(t, a, -np.inf))  # no field row, no rows: the target
    assert ok
    np.testing.assert_allclose(u, t, atol=1e-6)
    box = (np.full(7, -0.5), np.full(7, 0.5))
    u, ok, _, _ = step.solve(_problem(3.0 * t, a, -np.inf, box=box))  # separable: the target clipped to the box
    assert ok
    np.testing.assert_allclose(u, np.clip(3.0 * t, -0.5, 0.5), atol=1e-6)
    assert step.n_solves == 4 and step.solve_time_s > 0.0


def _random_steps(n: int):
    """Steps shaped like the planner's: its Q (the CDF authors' diagonal) and R (0.01), dt 0.02 s, the velocity
    box 2 rad/s, targets ~1 rad away, one to four rows of norm 0.01-1 (the field row first), feasible at u = 0."""
    from cdflow_drake.planners.reactive import CDF_Q

    rng = np.random.default_rng(7)
    Q = np.diag(CDF_Q)
    R = 0.01 * np.eye(7)
    out = []
    for _ in range(n):
        q = rng.uniform(-1, 1, 7)
        target = q + rng.normal(size=7)
        k = int(rng.integers(1, 5))
        A = rng.normal(size=(k, 7)) * rng.uniform(0.01, 1.0, (k, 1))
        b = -np.abs(rng.normal(size=k)) * 0.01 * np.linalg.norm(A, axis=1)
        fr = FieldRowValue(0.0, float(b[0]), A[0] / 0.02)
        out.append(StepProblem(q, target, np.full(7, -2.0), np.full(7, 2.0), np.zeros(7), fr, A[1:], b[1:], 0.02))
    return Q, R, out


@pytest.mark.parametrize("solver", ALL)
def test_the_same_step_as_casadis(solver):
    """Random planner-shaped steps: each backend's u equals CasADi qpOASES's (an exact active-set solve) to 1e-6,
    and CasADi OSQP's to 1e-4: OSQP stops at eps 1e-6 on its residuals, which leaves u up to ~6e-5 from the
    exact step here (DAQP, quadprog and qpOASES agree to 1e-13)."""
    Q, R, steps = _random_steps(25)
    mine = _step(solver, Q, R, dt=0.02, n_rows=4)
    exact, osqp = _step("qpoases", Q, R, dt=0.02, n_rows=4), _step("osqp", Q, R, dt=0.02, n_rows=4)
    n_active = 0
    for p in steps:
        u, ok, status, _ = mine.solve(p)
        u_exact, ok_exact, _, _ = exact.solve(p)
        u_osqp, ok_osqp, _, _ = osqp.solve(p)
        assert ok and ok_exact and ok_osqp, status
        np.testing.assert_allclose(u, u_exact, atol=1e-6)
        np.testing.assert_allclose(u, u_osqp, atol=1e-4)
        n_active += bool(0.02 * p.field.grad @ u < p.field.need + 1e-6)
    assert n_active >= 5  # the field row binds in some of them


@pytest.mark.parametrize("solver", ALL)
def test_an_infeasible_step_is_not_ok(solver):
    """u_0 >= 11 outside the box |u| <= 10: not ok, no exception; the next (feasible) step solves."""
    step = _step(solver)
    e = np.eye(7)[0]
    u, ok, status, _ = step.solve(_problem(np.zeros(7), e, 11.0))
    assert not ok and u.shape == (7,) and status
    u, ok, _, _ = step.solve(_problem(np.zeros(7), e, 0.5))
    assert ok
    np.testing.assert_allclose(u, 0.5 * e, atol=1e-6)


def test_no_sqp_for_trajectory_optimisation():
    from cdflow_drake.planners import TrajoptPlanner, plan
    from cdflow_drake.planners.solvers import qp_options

    with pytest.raises(ValueError, match="trajopt runs with ipopt, qrqp, osqp, qpoases, not 'qp-daqp'"):
        plan((np.zeros(7), np.ones(7)), lambda q: q, solver="qp-daqp", planner="trajopt")
    with pytest.raises(ValueError, match=r"trajopt runs with .*not 'qp-daqp', a step backend"):
        TrajoptPlanner(None, "qp-daqp")
    with pytest.raises(ValueError, match=r"'qp-daqp' \(a qpsolvers step backend, not a CasADi conic\)"):
        qp_options("qp-daqp")


@pytest.mark.parametrize("solver", ALL)
def test_reactive_goes_around_the_ball(solver):
    from cdflow_drake.fields import JointSpaceBallField
    from cdflow_drake.planners import FieldOracle, plan

    start, goal = np.array([-1.0, 0, 0, -1.5, 0, 1.5, 0]), np.array([1.0, 0, 0, -1.5, 0, 1.5, 0])
    field = JointSpaceBallField([np.array([0.0, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])], [0.4])
    r = plan((start, goal), field, solver=solver, planner="reactive", oracle=FieldOracle(field))
    assert r.success, r.failure_reason
    assert r.solver == solver and field(r.path).min() > 0.0
    assert r.extra["n_qp_solves"] >= r.steps and 0.0 < r.extra["qp_solve_time_s"] <= r.solver_time_s


# ------------------------------------------------------------------------------------------ real MBM
MBM_CASE = ("box_panda", 4)
"""The paper preset with cdflow succeeds here with OSQP (64 steps) and with every qpsolvers backend."""


@pytest.fixture(scope="module")
def mbm_case():
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from cdflow_drake.planners import REACTIVE_PRESETS, plan
    from motionbenchmaker_data import load_problem

    problem = load_problem(*MBM_CASE)
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    field = make_field("cdflow", Scene.from_problem(problem))
    osqp = plan(problem, field, solver="osqp", planner="reactive", oracle=oracle, **REACTIVE_PRESETS["paper"])
    return problem, oracle, field, osqp


@pytest.mark.parametrize("solver", ALL)
def test_mbm_reactive_outcome_equals_osqps(mbm_case, solver):
    """The same Drake-judged outcome as OSQP's. The paths are not the same to 1e-6: OSQP's steps differ from the
    exact ones by ~1e-7, and the reactive loop carries such differences forward (here up to ~0.1 rad by the
    goal), so a run that passes close to an obstacle could end differently; on this problem it does not."""
    from cdflow_drake.planners import REACTIVE_PRESETS, plan

    problem, oracle, field, osqp = mbm_case
    r = plan(problem, field, solver=solver, planner="reactive", oracle=oracle, **REACTIVE_PRESETS["paper"])
    assert osqp.success and osqp.verified_by == "drake"
    assert (r.success, r.status, r.collision_free, r.reached_goal) == (
        osqp.success, osqp.status, osqp.collision_free, osqp.reached_goal)
    assert r.verified_by == "drake" and abs(r.steps - osqp.steps) <= 2
    np.testing.assert_allclose(r.path[:5], osqp.path[:5], atol=1e-5)  # the first steps agree closely


# ------------------------------------------------------------------------------------------ benchmarks.mbm
def test_mbm_solver_groups(capsys, monkeypatch):
    from benchmarks import mbm
    from benchmarks.common import UsageError

    assert mbm.choose_solvers(None) == mbm.choose_solvers(["all"]) == list(registry.CASADI_SOLVERS)
    if INSTALLED:
        assert mbm.choose_solvers(["osqp", "qpsolvers"]) == ["osqp", *INSTALLED]
    else:
        with pytest.raises(UsageError, match=r"pip install -e '\.\[qp\]'"):
            mbm.choose_solvers(["qpsolvers"])
    if "qp-daqp" in INSTALLED:
        assert mbm.choose_solvers(["qp-daqp,osqp", "all"]) == ["qp-daqp", "osqp", "ipopt", "qrqp", "qpoases"]
    with pytest.raises(UsageError, match="unknown solver 'qp-nope'"):
        mbm.choose_solvers(["qp-nope"])
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "highspy" else real(name, *a))
    if set(INSTALLED) - {"qp-highs"}:
        assert "qp-highs" not in mbm.choose_solvers(["qpsolvers"])
        assert "qp-highs not installed" in capsys.readouterr().err
    with pytest.raises(UsageError, match="pip install highspy"):
        mbm.choose_solvers(["qp-highs"])
    packages = {get_solver(n).requires for n in QPSOLVERS}
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name in packages else real(name, *a))
    with pytest.raises(UsageError, match=r"--solver qpsolvers: none of qp-daqp, .* is installed: pip install -e"):
        mbm.choose_solvers(["qpsolvers"])
    # trajopt's units leave the qpsolvers names out; the reactive planner's keep them
    units = mbm.build_units([("box_panda", 1)], ["reactive", "trajopt"], ["sdf"], ["osqp", "qp-daqp"], set(), 300.0,
                            0, 60.0, {})
    assert {u["planner"]: u["solvers"] for u in units} == {"reactive": ["osqp", "qp-daqp"], "trajopt": ["osqp"]}


def test_step_times_table_and_labels():
    from benchmarks import tables
    from cdflow_drake import metrics

    rows = [
        {"set": "box_panda", "index": i, "planner": "reactive", "field": "cdflow", "solver": s, "opt_steps": 100,
         "solver_time_s": t * i}
        for i in (1, 2, 3)
        for s, t in (("osqp", 0.1), ("qp-daqp", 0.05))
    ]
    rows.append({**rows[0], "index": 4, "opt_steps": 0})  # no steps: left out
    text, csv_rows = tables.step_times(rows)
    assert "DAQP (qps)" in text and "OSQP" in text and "CDFlow" in text
    by = {r["solver"]: r for r in csv_rows}
    assert by["osqp"]["step_ms_median"] == pytest.approx(2.0) and by["qp-daqp"]["step_ms_median"] == pytest.approx(1.0)
    assert by["osqp"]["n"] == 3
    assert set(QPSOLVERS) <= set(tables.SOLVER_LABEL) and set(QPSOLVERS) <= set(metrics.SOLVER_ORDER)
    t2, _ = tables.table2(rows)
    assert "DAQP (qps)" in t2
