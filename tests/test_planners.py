"""Planners with the field as the collision constraint: reactive step planner and trajectory optimisation,
each CasADi solver (ipopt, qrqp, osqp, qpoases; the qpsolvers step backends: tests/test_qpsolvers_backends.py),
on a joint-space ball with a known answer and on a real MBM problem
(Drake-verified)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cdflow_drake.constraints import FieldEvaluator
from cdflow_drake.fields import FIELD_NAMES, JointSpaceBallField
from cdflow_drake.planners import (
    CASADI_SOLVERS,
    PLANNERS,
    REACTIVE_PRESETS,
    FieldOracle,
    PlanResult,
    PlanStatus,
    ReactivePlanner,
    TrajoptPlanner,
    get_planner,
    plan,
)
from cdflow_drake.planners.backends.base import FieldRowValue, StepProblem
from cdflow_drake.planners.backends.ipopt import IpoptStep

START = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
# A ball across the straight line (slightly off its axis, so the way around is unique).
CENTER = np.array([0.0, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])
RADIUS = 0.4
AROUND = RADIUS - float(np.hypot(0.1, 0.05))
"""Any path that avoids the ball leaves the straight line by at least this much (the line passes 0.11 from the centre)."""


def ball_field() -> JointSpaceBallField:
    return JointSpaceBallField([CENTER], [RADIUS])


def deviation_from_line(path: np.ndarray) -> float:
    d = (GOAL - START) / np.linalg.norm(GOAL - START)
    rel = path - START
    return float(np.max(np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)))


def test_straight_line_crosses_the_ball():
    chk = FieldOracle(ball_field()).check_path(np.stack([START, GOAL]))
    assert not chk.free and chk.min_clearance < -0.25


@pytest.mark.parametrize("solver", CASADI_SOLVERS)
def test_reactive_goes_around_the_ball(solver):
    field = ball_field()
    r = plan((START, GOAL), field, solver=solver, planner="reactive", oracle=FieldOracle(field))
    assert r.success, r.failure_reason
    assert r.reached_goal and r.collision_free and r.verified_by == "field"
    assert r.track_error_rad <= 0.01 and r.failure_reason is None and r.status is PlanStatus.SUCCEEDED
    assert np.allclose(r.path[0], START)
    assert 20 < r.steps < 300 and len(r.path) == r.steps + 1
    assert deviation_from_line(r.path) > AROUND  # it went around, not through
    assert field(r.path).min() > 0.0
    # every step respects the velocity bound (2 rad/s * 0.02 s per joint)
    assert np.abs(np.diff(r.path, axis=0)).max() <= 0.04 + 1e-9
    assert r.iterations >= (0 if solver == "qpoases" else r.steps)  # qpOASES counts working-set changes
    assert r.plan_time_s == pytest.approx(r.field_time_s + r.solver_time_s + r.other_time_s, abs=1e-9)
    assert r.n_field_calls >= r.steps


@pytest.mark.parametrize("solver", CASADI_SOLVERS)
def test_trajopt_goes_around_the_ball(solver):
    field = ball_field()
    r = plan((START, GOAL), field, solver=solver, planner="trajopt", oracle=FieldOracle(field), n_knots=12)
    assert r.success, r.failure_reason
    assert r.path.shape == (12, 7) and np.allclose(r.path[[0, -1]], [START, GOAL])
    assert deviation_from_line(r.path) > AROUND
    # constraint at knots and midpoints, so the dense check (field > 0 everywhere) passes
    assert r.min_clearance_m > 0.0
    assert r.steps == r.iterations > 0


def test_trajopt_knots_are_the_shortest_way_around():
    """With C >= m at knots and between them, the optimum hugs the sphere of radius RADIUS + m."""
    field = ball_field()
    p = TrajoptPlanner(field, "qpoases", n_knots=16, between=2, margin=0.05)
    r = p.plan(START, GOAL, FieldOracle(field))
    assert r.success
    v = field(p.sample_weights @ r.path)  # the constrained samples: interior knots and 2 points per segment
    assert len(v) == 14 + 15 * 2
    assert v.min() >= 0.05 - 1e-6
    assert np.isclose(v, 0.05, atol=1e-4).sum() >= 2  # active on the sphere


def test_reactive_margin_is_relaxed_near_the_goal():
    """A goal 1 mm outside the ball (less than the 0.02 rad margin) is still reached."""
    d = np.array([1.0, 0.3, 0.0, 0.0, 0.2, 0.0, 0.0])
    goal = CENTER + (RADIUS + 0.001) * d / np.linalg.norm(d)
    start = CENTER + (RADIUS + 0.6) * d / np.linalg.norm(d)
    field = ball_field()
    r = ReactivePlanner(field, "qpoases").plan(start, goal, FieldOracle(field))
    assert r.success, r.failure_reason
    # without relaxation (radius -> 0) it stalls at the margin
    r2 = ReactivePlanner(field, "qpoases", goal_relax_radius=1e-9, max_steps=100).plan(start, goal)
    assert not r2.reached_goal


def test_reactive_reaches_a_goal_a_conservative_field_puts_inside():
    """The field's ball is 1 cm larger than the true one (a conservative field): the goal, 5 mm outside the true
    ball, reads C(goal) = -5 mm. The margin floor min(0, C(goal)) keeps it admissible; the path is judged by
    the true ball."""
    d = np.array([1.0, 0.3, 0.0, 0.0, 0.2, 0.0, 0.0])
    d /= np.linalg.norm(d)
    goal = CENTER + (RADIUS + 0.005) * d
    start = CENTER + (RADIUS + 0.6) * d
    conservative = JointSpaceBallField([CENTER], [RADIUS + 0.01])
    assert conservative(goal[None])[0] == pytest.approx(-0.005)
    r = ReactivePlanner(conservative, "qpoases").plan(start, goal, FieldOracle(ball_field()))
    assert r.success, r.failure_reason
    assert np.all(conservative(r.path) >= -0.005 - 1e-6)  # never deeper than the goal itself


def test_reactive_lookahead_option():
    field = ball_field()
    r = ReactivePlanner(field, "osqp", lookahead=2).plan(START, GOAL, FieldOracle(field))
    assert r.success, r.failure_reason


def test_reactive_planner_is_reusable():
    field = ball_field()
    p = ReactivePlanner(field, "osqp")
    a = p.plan(START, GOAL, FieldOracle(field))
    b = p.plan(START, GOAL, FieldOracle(field))
    assert a.success and b.success and np.allclose(a.path, b.path)
    p.set_field(JointSpaceBallField([CENTER + 5.0], [0.1]))  # the ball moved away: straight to the goal
    c = p.plan(START, GOAL)
    assert c.reached_goal and deviation_from_line(c.path) < 1e-4


def test_unknown_names_raise_with_the_valid_choices():
    field = ball_field()
    with pytest.raises(ValueError, match="valid solvers: ipopt, qrqp, osqp, qpoases"):
        plan((START, GOAL), field, solver="cplex")
    with pytest.raises(ValueError, match="valid planners: " + ", ".join(PLANNERS)):
        plan((START, GOAL), field, planner="rrt")
    with pytest.raises(ValueError, match="valid fields: " + ", ".join(FIELD_NAMES)):
        plan((START, GOAL), "nope")
    with pytest.raises(ValueError, match="unknown reactive option"):
        plan((START, GOAL), field, n_knots=5)
    with pytest.raises(ValueError, match="valid solvers"):
        ReactivePlanner(field, "gurobi")


class BrokenField(JointSpaceBallField):
    """Raises after ``ok_calls`` evaluations."""

    def __init__(self, ok_calls: int = 3) -> None:
        super().__init__([CENTER], [RADIUS])
        self.ok_calls = ok_calls
        self.calls = 0

    def _evaluate(self, q, per_point):
        self.calls += 1
        if self.calls > self.ok_calls:
            raise RuntimeError("network exploded")
        return super()._evaluate(q, per_point)


@pytest.mark.parametrize(
    ("planner", "solver"),
    [(p, s) for s in ("ipopt", "osqp") for p in PLANNERS if s in get_planner(p).solvers],  # field-kto: ipopt only
)
def test_field_exception_gives_a_failed_result(planner, solver):
    r = plan((START, GOAL), BrokenField(), solver=solver, planner=planner, oracle=False)
    assert isinstance(r, PlanResult) and not r.success
    assert "network exploded" in r.failure_reason and r.status is PlanStatus.FIELD_ERROR


def test_solver_exception_gives_a_failed_result():
    p = ReactivePlanner(ball_field(), "qpoases")

    def boom(**kwargs):
        raise RuntimeError("solver crashed")

    p._step.qp = boom
    r = p.plan(START, GOAL)
    assert not r.success and "solver crashed" in r.failure_reason and r.status is PlanStatus.SOLVER_FAILED


def test_a_bug_inside_the_planner_raises():
    """Only the solvers' own errors become failed runs; a bug (here a TypeError) is raised, not hidden in a row."""
    p = ReactivePlanner(ball_field(), "osqp")

    def bug(**kwargs):
        raise TypeError("a bug")

    p._step.qp = bug
    with pytest.raises(TypeError, match="a bug"):
        p.plan(START, GOAL)


def test_solver_failure_is_reported():
    """An infeasible QP (a ball around the start that cannot be left) is a failed step, not an exception."""
    field = JointSpaceBallField([START + 0.01], [5.0])  # C(start) ~ -5 rad: unreachable margin even with relaxation
    p = ReactivePlanner(field, "qpoases", margin=0.0)
    p.relax_fraction = 2.0  # disable the feasibility relaxation: the QP is then infeasible
    r = p.plan(START, GOAL)
    assert not r.success and "qpoases failed in step 0" in r.failure_reason
    assert r.status is PlanStatus.SOLVER_FAILED


def test_with_escapes_a_failed_step_is_a_zero_step():
    """The same infeasible step with escapes (the field preset): the robot stays, the stuck test and the escapes take
    over, and the run ends stuck instead of at the first failed solve."""
    field = JointSpaceBallField([START + 0.01], [5.0])
    p = ReactivePlanner(field, "qpoases", margin=0.0, escapes=1, stuck_window=5, escape_steps=3)
    p.relax_fraction = 2.0
    r = p.plan(START, GOAL)
    assert r.status is PlanStatus.STUCK and "after 1 escapes" in r.failure_reason
    assert r.extra["failed_steps"] == r.steps > 0
    assert np.allclose(r.path, START)


class SlowField(JointSpaceBallField):
    def _evaluate(self, q, per_point):
        time.sleep(0.02)
        return super()._evaluate(q, per_point)


@pytest.mark.parametrize(("planner", "solver"), [("reactive", "osqp"), ("reactive", "ipopt"), ("trajopt", "qpoases")])
def test_timeout_gives_a_failed_result(planner, solver):
    field = SlowField([CENTER], [RADIUS])
    r = plan((START, GOAL), field, solver=solver, planner=planner, oracle=False, time_limit_s=0.15)
    assert not r.success and r.failure_reason.startswith("timeout") and r.status is PlanStatus.TIMEOUT
    assert r.plan_time_s < 2.0


def test_no_oracle_means_not_verified():
    r = plan((START, GOAL), ball_field(), solver="osqp", oracle=False)
    assert r.reached_goal and r.collision_free is None and not r.success
    assert r.failure_reason == "path not verified (no oracle)" and r.status is PlanStatus.UNVERIFIED
    d = r.to_dict()
    assert d["path"] is None and d["success"] is False


# ------------------------------------------------------------------------------------------ real MBM


MBM_PROBLEM = ("table_pick_panda", 4)
"""Straight line start -> goal collides (Drake); the reactive planner with ``sdf`` goes around (all four solvers,
dt = 0.02 s, 57 steps). Found by scanning the first 5 problems of 6 sets: of 29 whose straight line collides, the
paper-preset planner (docs/design.md, "The reactive step (paper preset)") with sdf solved 5 (others stall in local minima, or collide where the minimum switches between
obstacles within one step)."""


@pytest.fixture(scope="module")
def mbm_case():
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from motionbenchmaker_data import load_problem

    problem = load_problem(*MBM_PROBLEM)
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    field = make_field("sdf", Scene.from_problem(problem))
    return problem, oracle, field


def test_mbm_straight_line_collides(mbm_case):
    problem, oracle, _ = mbm_case
    chk = oracle.check_path(np.stack([problem.start, problem.goal]))
    assert not chk.free


@pytest.mark.parametrize("solver", ["osqp", "qpoases", "qrqp", "ipopt"])
def test_mbm_reactive_sdf_goes_around_drake_verified(mbm_case, solver):
    problem, oracle, field = mbm_case
    r = plan(problem, field, solver=solver, planner="reactive", oracle=oracle)
    assert r.success, r.failure_reason
    assert r.verified_by == "drake" and r.collision_free and r.within_limits
    assert r.track_error_rad <= 0.01
    assert r.min_clearance_m > 0.0
    # it left the straight line (which collides) by a clear distance
    line = np.linspace(problem.start, problem.goal, len(r.path))
    assert np.max(np.linalg.norm(r.path - line, axis=1)) > 0.1


@pytest.fixture(scope="module")
def box4_case():
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from motionbenchmaker_data import load_problem

    problem = load_problem("box_panda", 4)
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    return problem, oracle, make_field("sdf", Scene.from_problem(problem))


@pytest.mark.parametrize("solver", ["qpoases", "osqp", "qrqp"])
def test_mbm_trajopt_sqp_sdf_goes_around_drake_verified(box4_case, solver):
    """box_panda/0004: the straight line collides; 16 knots, SQP (exact cost Hessian) with each QP solver.
    (IPOPT also solves it, in ~10 s here, so it is not in the fast suite.)"""
    problem, oracle, field = box4_case
    assert not oracle.check_path(np.stack([problem.start, problem.goal])).free
    r = plan(problem, field, solver=solver, planner="trajopt", oracle=oracle, n_knots=16)
    assert r.success, r.failure_reason
    assert r.verified_by == "drake" and r.min_clearance_m > 0.0 and r.track_error_rad == 0.0


def test_ipopt_falls_back_to_the_linearised_step():
    """An IPOPT step that cannot converge (1 iteration allowed) is replaced by the linearised step, also solved
    by IPOPT: the planner still goes around the ball."""
    field = ball_field()
    r = plan(
        (START, GOAL),
        field,
        solver="ipopt",
        oracle=FieldOracle(field),
        solver_options={"ipopt.max_iter": 1},
        ipopt_shortcut=False,  # every step goes through the nonlinear solve
    )
    assert r.success, r.failure_reason
    assert r.extra["n_ipopt_fallback"] > 0
    assert deviation_from_line(r.path) > AROUND


def _ipopt_step(shortcut: bool) -> IpoptStep:
    ev = FieldEvaluator(ball_field())
    return IpoptStep(ev, np.eye(7), 0.01 * np.eye(7), 0.02, 0, "limited-memory", {}, lambda: False, shortcut=shortcut)


@pytest.mark.parametrize(
    ("q", "goal", "shortcut_taken"),
    [
        (START, GOAL, True),  # far from the ball: the field row is inactive, the true constraint holds
        (CENTER + np.array([-RADIUS - 0.015, 0, 0, 0, 0, 0, 0]), GOAL, False),  # at the margin, heading in
    ],
)
def test_ipopt_shortcut_returns_the_nlp_optimum(q, goal, shortcut_taken):
    """The skipped nonlinear solve could not have changed the answer: with and without the shortcut the step is
    the same, and the shortcut is taken only where the field row is inactive."""
    lb, ub = np.full(7, -2.0), np.full(7, 2.0)
    answers = []
    for shortcut in (True, False):
        step = _ipopt_step(shortcut)
        c, grad = step.evaluator(q[None])
        need = 0.02 - float(c[0])  # the next configuration must be 0.02 rad outside the ball
        problem = StepProblem(q, goal, lb, ub, np.zeros(7), FieldRowValue(float(c[0]), need, grad[0]),
                              np.zeros((0, 7)), np.zeros(0), 0.02)
        u, ok, _, _ = step.solve(problem)
        assert ok
        assert step.n_shortcut == (1 if shortcut and shortcut_taken else 0)
        assert ball_field()(q[None] + 0.02 * u[None])[0] >= 0.02 - 1e-6
        answers.append(u)
    np.testing.assert_allclose(answers[0], answers[1], atol=1e-5)


def test_ipopt_shortcut_keeps_the_plan():
    """The whole plan is the same with and without the shortcut, with fewer field calls."""
    field = ball_field()
    runs = [
        plan((START, GOAL), field, solver="ipopt", oracle=FieldOracle(field), ipopt_shortcut=flag)
        for flag in (True, False)
    ]
    assert all(r.success for r in runs)
    assert runs[0].extra["n_ipopt_shortcut"] > 0 and runs[1].extra["n_ipopt_shortcut"] == 0
    assert runs[0].steps == pytest.approx(runs[1].steps, abs=2)
    n = min(len(runs[0].path), len(runs[1].path))
    np.testing.assert_allclose(runs[0].path[:n], runs[1].path[:n], atol=1e-3)
    assert runs[0].n_field_calls < runs[1].n_field_calls


def test_safety_filter_needs_a_drake_oracle():
    """A wrong oracle is bad input: a clear error, not a failed run."""
    field = ball_field()
    with pytest.raises(ValueError, match=r"pass oracle=DrakeOracle\.for_problem"):
        plan((START, GOAL), field, solver="osqp", oracle=FieldOracle(field), safety=True)


@pytest.fixture(scope="module")
def cage3_case():
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from motionbenchmaker_data import load_problem

    problem = load_problem("cage_panda", 3)
    return problem, DrakeOracle.for_problem(problem, limits=MBM), make_field("cdflow", Scene.from_problem(problem))


@pytest.mark.parametrize("solver", ["osqp", "qpoases"])
def test_safety_filter_keeps_a_learned_field_out_of_collision(cage3_case, solver):
    """cage_panda/0003 with the shipped cdflow: the field alone does not make it (it stops short of the goal, or a
    path that reaches it through a cage bar is caught by the dense check); with the Drake safety filter in the
    robust preset (with the escapes and the connect, since the filtered single drive can stick in a local minimum)
    the same planner reaches the goal collision-free, with the filter's rows in use."""
    problem, oracle, field = cage3_case
    alone = plan(problem, field, solver=solver, oracle=oracle)
    assert not alone.success
    if alone.reached_goal:
        assert alone.collision_free is False
    safe = plan(problem, field, solver=solver, oracle=oracle, **REACTIVE_PRESETS["robust"])
    assert safe.success, safe.failure_reason
    assert safe.verified_by == "drake" and safe.min_clearance_m > 0.0
    assert safe.extra["safety_rows_added"] > 0


def test_escapes_leave_a_local_minimum():
    """A ball centred on the straight line: the goal-directed step has no sideways component, so the plain
    planner stops in front of the ball; random escapes (seeded) find the way around."""
    center = 0.5 * (START + GOAL)
    field = JointSpaceBallField([center], [RADIUS])
    stuck = plan((START, GOAL), field, solver="osqp", oracle=FieldOracle(field))
    assert not stuck.success and stuck.failure_reason.startswith("stuck") and stuck.status is PlanStatus.STUCK
    r = plan((START, GOAL), field, solver="osqp", oracle=FieldOracle(field), escapes=5, max_steps=600)
    assert r.success, r.failure_reason
    assert r.extra["n_escapes"] >= 1 and field(r.path).min() > 0.0
    again = plan((START, GOAL), field, solver="osqp", oracle=FieldOracle(field), escapes=5, max_steps=600)
    np.testing.assert_array_equal(again.path, r.path)  # seeded


@pytest.fixture(scope="module")
def box1_case():
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from motionbenchmaker_data import load_problem

    problem = load_problem("box_panda", 1)
    return problem, DrakeOracle.for_problem(problem, limits=MBM), make_field("sdf", Scene.from_problem(problem))


def test_connect_solves_the_reverse_problem(box1_case):
    """box_panda/0001 (the goal inside the box): from the start the step planner stalls on the box; driving from
    the goal out to the start works, and the plan is that run reversed, Drake-verified."""
    problem, oracle, field = box1_case
    alone = plan(problem, field, solver="osqp", oracle=oracle, safety=True)
    assert alone.failure_reason.startswith("stuck")
    r = plan(problem, field, solver="osqp", oracle=oracle, safety=True, connect=1, max_steps=600)
    assert r.success, r.failure_reason
    assert r.extra["connect_rounds"] == 1 and r.collision_free and r.track_error_rad == 0.0
    np.testing.assert_allclose(r.path[0], problem.start)
    assert np.abs(np.diff(r.path, axis=0)).max() <= 0.04 + 1e-9  # still the velocity bound per step


def test_raising_a_budget_leaves_a_success_unchanged(box1_case):
    """``benchmarks.mbm --retry-failed`` relies on this: max_steps, escapes and connect only act once a run has
    used up the old value, so a run that succeeded is the same run with larger budgets."""
    center = 0.5 * (START + GOAL)
    field = JointSpaceBallField([center], [RADIUS])
    a = plan((START, GOAL), field, solver="osqp", oracle=FieldOracle(field), escapes=5, max_steps=600)
    b = plan((START, GOAL), field, solver="osqp", oracle=FieldOracle(field), escapes=9, max_steps=1500)
    assert a.success and a.extra["n_escapes"] >= 1
    np.testing.assert_array_equal(a.path, b.path)
    problem, oracle, sdf = box1_case
    a = plan(problem, sdf, solver="osqp", oracle=oracle, safety=True, connect=1, max_steps=600)
    b = plan(problem, sdf, solver="osqp", oracle=oracle, safety=True, connect=4, max_steps=4000)
    assert a.success and a.extra["connect_rounds"] == b.extra["connect_rounds"] == 1
    np.testing.assert_array_equal(a.path, b.path)


def test_reactive_presets_are_valid_options():
    from cdflow_drake.planners import ReactiveOptions

    assert REACTIVE_PRESETS["paper"] == {}
    for opts in REACTIVE_PRESETS.values():
        ReactiveOptions(**opts)


def test_the_judge_checks_finer_than_the_planners_own_filter():
    """A C-space obstacle between the guard's samples: the planners' segment check (GUARD_STEP_RAD) passes the
    segment, the judge (verify, DENSE_STEP_RAD) finds the collision. No planner passes by construction."""
    from cdflow_drake.limits import DATASHEET
    from cdflow_drake.planners import DENSE_STEP_RAD, GUARD_STEP_RAD, FieldOracle, PlanResult, verify
    from cdflow_drake.planners.refine import segment_free

    assert GUARD_STEP_RAD >= 2 * DENSE_STEP_RAD
    q0 = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
    q1 = q0 + np.array([2 * GUARD_STEP_RAD, 0, 0, 0, 0, 0, 0])
    ball = JointSpaceBallField([q0 + np.array([1.5 * GUARD_STEP_RAD, 0, 0, 0, 0, 0, 0])], [0.2 * DENSE_STEP_RAD])

    class _Guarded(FieldOracle):
        def in_collision(self, q):
            return self.field.evaluate(np.atleast_2d(q)).value <= 0

    oracle = _Guarded(ball)
    assert segment_free(oracle, q0, q1)  # the guard's samples 0, 0.01, 0.02 all miss the ball
    res = verify(PlanResult.unverified(np.stack([q0, q1]), q1, 0.01, plan_time_s=0.0, steps=1), oracle, DATASHEET)
    assert res.collision_free is False and not res.success and "dense check" in res.failure_reason
    assert res.status is PlanStatus.COLLIDES
