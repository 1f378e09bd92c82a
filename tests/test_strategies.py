"""The reactive planner's leg and the drive strategies that wrap it (``planners.leg``, ``planners.escapes``,
``planners.connect``): each leg end, escapes out of local minima (a user field's wall, a real MBM scene under
Drake's exact geometry), the connect's joined path, seeding, and ``plan`` as their composition."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from cdflow_drake.fields import JointSpaceBallField
from cdflow_drake.fields.base import FieldResult, Scene, SceneField
from cdflow_drake.planners import (
    ESCAPE_CANDIDATES,
    Connect,
    Escapes,
    FieldOracle,
    LegEnd,
    PlanStatus,
    ReactivePlanner,
    RunState,
    plan,
)
from cdflow_drake.planners.leg import STEP_CAP
from cdflow_drake.planners.safety import SafetyFilter
from cdflow_drake.planners.status import Failure

START = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
STEP = 0.04
"""The default velocity bound per step and joint, rad (2 rad/s * 0.02 s)."""


class Wall(SceneField):
    """A user field: a box across the straight line START -> GOAL in the (q0, q1) plane, its signed distance.

    The goal-directed step has no sideways component in front of its face, so a single drive sticks there."""

    name = "wall"

    def __init__(self, half=(0.1, 0.4)) -> None:
        super().__init__(Scene())
        self.half = np.asarray(half, dtype=np.float64)

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        rel = q[:, :2]
        d = np.abs(rel) - self.half
        out = np.maximum(d, 0.0)
        n = np.linalg.norm(out, axis=1)
        value = n + np.minimum(d.max(axis=1), 0.0)
        s = np.where(rel < 0, -1.0, 1.0)
        grad = np.zeros_like(q)
        o = n > 0
        grad[o, :2] = s[o] * out[o] / n[o, None]
        b = np.flatnonzero(~o)
        ax = np.argmax(d[b], axis=1)
        grad[b, ax] = s[b, ax]
        return FieldResult(value, grad)


def new_state(start=START, goal=GOAL, seed=0, safety=None) -> RunState:
    return RunState(path=[np.array(start, dtype=np.float64)], rng=np.random.default_rng(seed), goal=goal,
                    safety=safety)


def test_a_leg_ends_at_its_stop_target_budget_or_step_cap():
    free = JointSpaceBallField([START + 3.0], [0.1])  # far away: free space
    planner = ReactivePlanner(free, "osqp", max_steps=30)
    st = new_state()
    planner.begin_drive(st)
    leg = planner.drive_leg(st, GOAL, GOAL, budget=5)
    assert leg.end is LegEnd.BUDGET and leg.failure is None and len(st.path) == 6 and st.k == 5
    near = st.path[-1] + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    leg = planner.drive_leg(st, near, GOAL)
    assert leg.end is LegEnd.TARGET and np.linalg.norm(st.path[-1] - near) <= 0.01
    leg = planner.drive_leg(st, GOAL, GOAL)  # 2 rad at 0.04 rad per step: the 30-step cap comes first
    assert leg.end is LegEnd.MAX_STEPS and leg.failure is STEP_CAP and st.k == 30 and len(st.path) == 31
    st = new_state()
    leg = ReactivePlanner(free, "osqp").drive_leg(st, GOAL, GOAL)
    assert leg.end is LegEnd.STOP and np.linalg.norm(st.path[-1] - GOAL) <= 0.01
    assert np.abs(np.diff(st.path, axis=0)).max() <= STEP + 1e-9


def test_a_leg_is_stuck_only_when_it_watches_for_it():
    wall = Wall()
    planner = ReactivePlanner(wall, "osqp", max_steps=300)
    st = new_state()
    leg = planner.drive_leg(st, GOAL, GOAL, watch_stuck=True)
    assert leg.end is LegEnd.STUCK and leg.failure.status is PlanStatus.STUCK
    assert leg.failure.reason.startswith("stuck: no progress towards the goal in 40 steps (local minimum)")
    st = new_state()
    leg = planner.drive_leg(st, GOAL, GOAL, budget=120)  # not watched: it stays in front of the wall
    assert leg.end is LegEnd.BUDGET and st.k == 120 and wall(np.asarray(st.path)).min() > 0.0


def test_escapes_get_a_drive_out_of_a_user_fields_local_minimum():
    wall = Wall()
    planner = ReactivePlanner(wall, "osqp", max_steps=1500)
    single = new_state()
    why = Escapes(n=0).drive(planner, single, GOAL)
    assert why.status is PlanStatus.STUCK and "escapes" not in why.reason and single.n_escapes == 0
    # The paper's single drive is plan() without escapes: the same path, the same reason.
    paper = plan((START, GOAL), wall, solver="osqp", oracle=FieldOracle(wall), max_steps=1500)
    np.testing.assert_array_equal(np.asarray(single.path), paper.path)
    assert paper.failure_reason == why.reason and paper.status is PlanStatus.STUCK

    st = new_state()
    escapes = Escapes(n=5, radius=0.5, steps=25, growth=1.0)
    assert escapes.drive(planner, st, GOAL) is None
    path = np.asarray(st.path)
    assert 1 <= st.n_escapes <= 5 and np.linalg.norm(path[-1] - GOAL) <= 0.01
    assert wall(path).min() > 0.0 and np.abs(np.diff(path, axis=0)).max() <= STEP + 1e-9
    assert np.abs(path[:, 1]).max() > 0.4  # around the wall's edge, not through it
    again = new_state()
    assert escapes.drive(planner, again, GOAL) is None
    np.testing.assert_array_equal(np.asarray(again.path), path)  # the same seed, the same path

    short = new_state()
    why = Escapes(n=1, radius=0.1).drive(planner, short, GOAL)  # one short escape is not enough
    assert why.status is PlanStatus.STUCK and why.reason.endswith(", after 1 escapes") and short.n_escapes == 1


def test_an_escape_waypoint_is_the_best_candidate_by_field_value():
    wall = Wall()
    planner = ReactivePlanner(wall, "osqp")
    q = np.array([-0.13, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])  # in front of the wall
    esc = Escapes(n=1, radius=0.5)
    w = esc.waypoint(planner.evaluator, planner.limits, q, np.random.default_rng(7), scale=2.0)
    dirs = np.random.default_rng(7).standard_normal((ESCAPE_CANDIDATES, 7))
    cand = planner.limits.clip(q + 1.0 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    np.testing.assert_array_equal(w, cand[np.argmax(wall(cand))])
    assert wall(w[None])[0] == wall(cand).max() > wall(q[None])[0]


def test_strategies_reject_bad_input_naming_the_fix():
    with pytest.raises(ValueError, match="Escapes: need n >= 0"):
        Escapes(n=-1)
    with pytest.raises(ValueError, match=r"Connect: rounds must be >= 0 \(0: off\)"):
        Connect(rounds=-2)
    with pytest.raises(ValueError, match=r"connect must be >= 0 \(0: off\)"):
        ReactivePlanner(Wall(), "osqp", connect=-1)
    with pytest.raises(ValueError, match=r"Connect: plain must be >= 0"):
        Connect(rounds=2, plain=-1)
    with pytest.raises(ValueError, match=r"plain_drives must be >= 0 \(drives without escapes\)"):
        ReactivePlanner(Wall(), "osqp", plain_drives=-1)


def straight_drive(limit: int):
    """A user ``Drive``: straight towards the aim at ``STEP`` rad per joint and step, stuck after ``limit`` steps."""

    def drive(state: RunState, aim: np.ndarray) -> Failure | None:
        for _ in range(limit):
            q = state.path[-1]
            if np.linalg.norm(q - aim) <= 0.01:
                return None
            state.path.append(q + np.clip(aim - q, -STEP, STEP))
            state.k += 1
        return None if np.linalg.norm(state.path[-1] - aim) <= 0.01 else Failure(PlanStatus.STUCK, "stuck: test")

    return drive


def test_connect_alternates_drives_and_joins_at_the_nearest_node():
    """Each drive covers 10 steps of the 50 between start and goal: from the goal (round 1), from the start's end
    to the goal path's nearest node (round 2), ... until one meets its node; the join is continuous."""
    st = new_state()
    why = Connect(rounds=4).drive(straight_drive(10), st, GOAL)
    assert why is None and st.n_connect_rounds == 4
    path = np.asarray(st.path)
    np.testing.assert_array_equal(path[0], START)
    np.testing.assert_array_equal(path[-1], GOAL)
    assert np.abs(np.diff(path, axis=0)).max() <= STEP + 1e-9
    # 31 configurations from the start (3 drives), 21 from the goal (2): the join is the start's end within
    # goal_tol of the goal path's nearest node, every other step one full step forward (no doubling back).
    steps = np.diff(path[:, 0])
    assert len(path) == 52 and np.sum(np.abs(steps) < 0.01) == 1
    np.testing.assert_allclose(steps[np.abs(steps) >= 0.01], STEP)
    assert st.k == 50  # the step counter is shared by all drives
    st = new_state()
    why = Connect(rounds=3).drive(straight_drive(10), st, GOAL)  # 40 of 50 steps: not enough
    assert why.status is PlanStatus.STUCK and st.n_connect_rounds == 3 and len(st.path) == 21
    st = new_state()
    assert Connect(rounds=0).drive(straight_drive(10), st, GOAL).status is PlanStatus.STUCK
    assert st.n_connect_rounds == 0 and len(st.path) == 11


class RefuseEverySegment:
    """A segment checker (the safety filter's or ``FieldGuard``'s ``segment_free``) that accepts nothing."""

    def segment_free(self, q0, q1) -> bool:
        return False


def test_a_meeting_at_a_fixed_end_needs_no_segment_check_any_other_does():
    """A drive that ends within goal_tol of the other path's node 0 (the goal, or the start) has reached it, as the
    forward drive reaches the goal; a meeting at any other node needs the checker's answer (here: refused)."""

    calls = []

    def drive(state: RunState, aim: np.ndarray) -> Failure | None:  # the first two drives are stuck at once
        calls.append(len(calls))
        return Failure(PlanStatus.STUCK, "stuck: test") if len(calls) <= 2 else straight_drive(100)(state, aim)

    st = new_state()
    st.guard = RefuseEverySegment()
    why = Connect(rounds=2).drive(drive, st, GOAL)  # round 2: from the start to the goal path's node 0, the goal
    assert why is None and len(calls) == 3
    assert np.linalg.norm(st.path[-1] - GOAL) <= 0.01 and np.array_equal(st.path[0], START)
    st = new_state()
    st.guard = RefuseEverySegment()
    why = Connect(rounds=4).drive(straight_drive(10), st, GOAL)  # the meeting of the first test: mid-way
    assert why.status is PlanStatus.GOAL_NOT_REACHED and why.reason == "the two ends met but the joining segment collides"


def test_connect_makes_its_first_plain_drives_with_the_plain_drive():
    """``plain=2``: the forward drive and round 1 use ``plain_drive`` (5 steps each), the later rounds the full
    drive (10 steps each): 5 + 5 + 10 + 10 + 10 = 40 of the 50 steps in 4 rounds (stuck), 50 in 5 (joined)."""
    calls = []

    def tagged(tag, limit):
        inner = straight_drive(limit)

        def drive(state, aim):
            calls.append(tag)
            return inner(state, aim)

        return drive

    st = new_state()
    why = Connect(rounds=4, plain=2).drive(tagged("full", 10), st, GOAL, plain_drive=tagged("plain", 5))
    assert why.status is PlanStatus.STUCK and calls == ["plain", "plain", "full", "full", "full"] and st.k == 40
    calls.clear()
    st = new_state()
    assert Connect(rounds=5, plain=2).drive(tagged("full", 10), st, GOAL, plain_drive=tagged("plain", 5)) is None
    assert calls == ["plain", "plain", "full", "full", "full", "full"] and st.k == 50
    path = np.asarray(st.path)
    np.testing.assert_array_equal(path[0], START)
    np.testing.assert_array_equal(path[-1], GOAL)
    assert np.abs(np.diff(path, axis=0)).max() <= STEP + 1e-9
    # without a plain drive (or with plain=0) every drive is the full one, as before
    for connect, plain_drive in ((Connect(rounds=4, plain=2), None), (Connect(rounds=4), tagged("plain", 5))):
        calls.clear()
        st = new_state()
        assert connect.drive(tagged("full", 10), st, GOAL, plain_drive=plain_drive) is None
        assert calls == ["full"] * 5 and st.k == 50


def test_plain_drives_start_the_connect_at_the_first_stuck(bars1):
    """table_bars_panda/0001 (null field, Drake filter): with ``plain_drives=2`` the forward drive sticks with no
    escape and the connect starts at once; ``plain_drives=0`` escapes first. Both paths pass Drake's check."""
    problem, oracle, field = bars1
    common = dict(solver="osqp", oracle=oracle, safety=True, escapes=5, escape_growth=1.0, connect=6, max_steps=3000)
    plain = plan(problem, field, plain_drives=2, **common)
    escaping = plan(problem, field, **common)
    assert escaping.extra["n_escapes"] >= 1 and escaping.extra["connect_rounds"] == 0
    assert plain.extra["connect_rounds"] >= 1
    for res in (plain, escaping):
        assert res.success and oracle.check_path(res.path).free


def mbm_case(set_name: str, index: int, field_name: str):
    """(problem, its Drake oracle with the MBM limits, the named field on its scene)."""
    from cdflow_drake.fields import Scene as FieldScene
    from cdflow_drake.fields import make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from motionbenchmaker_data import load_problem

    problem = load_problem(set_name, index)
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    return problem, oracle, make_field(field_name, FieldScene.from_problem(problem))


@pytest.fixture(scope="module")
def box1():
    return mbm_case("box_panda", 1, "sdf")


def test_connect_joins_the_goals_drive_on_a_real_scene(box1):
    """box_panda/0001 (the goal inside the box) with the Drake safety filter: the drive from the start sticks on
    the box; ``Connect`` drives from the goal out to the start and joins; the joined path passes Drake's check."""
    problem, oracle, field = box1
    planner = ReactivePlanner(field, "osqp", safety=True, max_steps=600)
    goal = planner.limits.clip(problem.goal)
    st = new_state(problem.start, goal, safety=SafetyFilter(oracle, max_rows=8))
    why = Connect(rounds=4).drive(partial(Escapes(n=0).drive, planner), st, goal)
    assert why is None and st.n_connect_rounds == 1
    path = np.asarray(st.path)
    np.testing.assert_array_equal(path[0], problem.start)
    np.testing.assert_array_equal(path[-1], goal)
    assert np.abs(np.diff(path, axis=0)).max() <= STEP + 1e-9  # the join is within goal_tol, under one step
    assert oracle.check_path(path).free


@pytest.fixture(scope="module")
def bars1():
    return mbm_case("table_bars_panda", 1, "none")


def test_escapes_get_a_drive_out_of_a_real_local_minimum(bars1):
    """table_bars_panda/0001 with the null field and the Drake safety filter (exact geometry the only constraint):
    the single drive sticks between the bars, as ``plan`` with the filter alone; seeded escapes get through."""
    problem, oracle, field = bars1
    planner = ReactivePlanner(field, "osqp", safety=True, max_steps=1500)
    goal = planner.limits.clip(problem.goal)
    single = new_state(problem.start, goal, safety=SafetyFilter(oracle, max_rows=8))
    why = Escapes(n=0).drive(planner, single, goal)
    assert why.status is PlanStatus.STUCK
    paper = plan(problem, field, solver="osqp", oracle=oracle, safety=True, max_steps=1500)
    np.testing.assert_array_equal(np.asarray(single.path), paper.path)
    assert paper.failure_reason == why.reason and paper.status is PlanStatus.STUCK

    st = new_state(problem.start, goal, safety=SafetyFilter(oracle, max_rows=8))
    assert Escapes(n=5, radius=0.5, steps=25, growth=1.0).drive(planner, st, goal) is None
    path = np.asarray(st.path)
    assert st.n_escapes >= 1 and np.linalg.norm(path[-1] - goal) <= 0.01
    assert oracle.check_path(path).free and np.abs(np.diff(path, axis=0)).max() <= STEP + 1e-9


def test_plan_is_the_composition_of_the_strategies(bars1):
    """``plan`` with escapes and connect is ``Connect(...).drive(partial(Escapes(...).drive, planner), ...)``: the
    same path and counters (here both connect rounds run, escapes in the drives from either end)."""
    problem, oracle, field = bars1
    opts = {"safety": True, "escapes": 2, "escape_growth": 1.0, "connect": 2, "max_steps": 800, "seed": 3}
    res = plan(problem, field, solver="osqp", oracle=oracle, **opts)
    planner = ReactivePlanner(field, "osqp", **opts)
    goal = planner.limits.clip(problem.goal)
    st = new_state(problem.start, goal, seed=3, safety=SafetyFilter(oracle, max_rows=8))
    escapes, connect = Escapes(n=2, radius=0.5, steps=25, growth=1.0), Connect(rounds=2, seed=3)
    why = connect.drive(partial(escapes.drive, planner), st, goal)
    np.testing.assert_array_equal(np.asarray(st.path), res.path)
    assert why.status is res.status is PlanStatus.STUCK and why.reason == res.failure_reason
    assert res.extra["n_escapes"] == st.n_escapes > 2 and res.extra["connect_rounds"] == st.n_connect_rounds == 2
