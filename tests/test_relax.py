"""Conflicting field rows (``planners.relax``): the LP's shortfall on problems with a known answer, and the
reactive step that lowers every row by it (``row_conflict="relax"``) against the one that drops the link rows."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.fields import Scene, make_field
from cdflow_drake.planners.leg import RunState
from cdflow_drake.planners.reactive import ReactivePlanner
from cdflow_drake.planners.relax import SLACK, joint_shortfall
from cdflow_drake.planners.rows import FieldSample, StepContext

BOX = (np.full(2, -1.0), np.full(2, 1.0))


def test_feasible_rows_have_no_shortfall():
    assert joint_shortfall(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([0.5, -0.2]), *BOX) == pytest.approx(0.0)


def test_opposed_rows_share_the_shortfall():
    # u1 >= 0.5 and -u1 >= 0.5: u1 = 0 misses both by 0.5
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert joint_shortfall(A, np.array([0.5, 0.5]), *BOX) == pytest.approx(0.5)
    # unequal needs: u1 = 0.25 misses both by 0.75
    assert joint_shortfall(A, np.array([1.0, 0.5]), *BOX) == pytest.approx(0.75)


def test_a_row_beyond_the_box_falls_short_by_what_the_box_cannot_reach():
    assert joint_shortfall(np.array([[2.0, 1.0]]), np.array([4.0]), *BOX) == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_rows_give_none(bad):
    assert joint_shortfall(np.array([[1.0, bad]]), np.array([0.1]), *BOX) is None
    assert joint_shortfall(np.array([[1.0, 0.0]]), np.array([bad]), *BOX) is None


def test_unknown_row_conflict_names_the_choices(box_problem):
    field = make_field("cdflow", Scene.from_problem(box_problem))
    with pytest.raises(ValueError, match="relax, drop"):
        ReactivePlanner(field, "osqp", row_conflict="shrink")


@pytest.mark.parametrize("solver", ["osqp", "qrqp", "qpoases"])
def test_conflicting_groups_are_lowered_together_not_dropped(box_problem, solver):
    """Two groups below the margin with opposed gradients (a narrow passage): ``relax`` meets both rows to the
    LP's common shortfall; ``drop`` meets the field row and leaves the other group's row short by far more."""
    field = make_field("cdflow", Scene.from_problem(box_problem))
    q = np.asarray(box_problem.start, dtype=np.float64)
    g = np.zeros((7, 7))
    g[:, 0] = 1.0  # every group's value rises with joint 1 ...
    g[5, 0], g[6, 0] = -1.0, 1.0  # ... but group 6's falls: groups 6 and 7 pull apart
    values = np.full(7, 0.9)
    values[5], values[6] = 0.0, -0.01  # both below the margin, group 7 holds the minimum
    sample = FieldSample(values, g)
    u_max = 1.0
    ctx = StepContext(dt=0.02, lb=np.full(7, -u_max), ub=np.full(7, u_max), goal=None, margin=0.05, floor=0.0,
                      field=sample)
    target = q + np.array([0.0, 0.3, 0, 0, 0, 0, 0])  # the goal pulls along joint 2, away from both rows
    out = {}
    for mode in ("relax", "drop"):
        planner = ReactivePlanner(field, solver, row_conflict=mode, escapes=1)
        st = RunState(path=[q.copy()], rng=np.random.default_rng(0))
        u, ok, _, _ = planner._step_velocity(q, target, ctx, st, np.zeros(7))
        assert ok
        out[mode] = (u, st)
    # each row's shortfall: need - dt grad . u (need = margin - value, at most 90 % of one step's reach)
    need7, need6 = min(0.06, 0.9 * 0.02), min(0.05, 0.9 * 0.02)
    delta = joint_shortfall(0.02 * g[[6, 5]], np.array([need7, need6]), ctx.lb, ctx.ub)
    assert delta == pytest.approx(need7 / 2 + need6 / 2, abs=1e-6)  # u1 balances the two rows

    def shortfalls(u):
        return np.array([need7 - 0.02 * g[6] @ u, need6 - 0.02 * g[5] @ u])

    u, st = out["relax"]
    assert st.n_link_relaxed == 1 and st.n_link_dropped == 0
    assert np.all(shortfalls(u) <= delta + SLACK + 1e-6)
    assert u[1] > 0.5 * u_max  # the goal's pull survives along the free joint
    u, st = out["drop"]
    assert st.n_link_dropped == 1 and st.n_link_relaxed == 0
    assert shortfalls(u)[0] <= 1e-6 and shortfalls(u)[1] > delta + 0.01  # group 6 is pushed in

