"""The field's own backtracking (``planners.field_backtrack``): known answers on a joint-space ball, and a plan
whose linearised steps cut below the margin between two obstacles without it and never do with it."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.constraints.evaluator import as_evaluator
from cdflow_drake.fields import JointSpaceBallField
from cdflow_drake.limits import MBM
from cdflow_drake.planners import REACTIVE_PRESETS, plan
from cdflow_drake.planners.field_backtrack import FRACTIONS, FieldBacktrack
from cdflow_drake.planners.rows import FieldSample, StepContext

CENTRE = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
DT = 0.02
MARGIN = 0.05


def context(field, q, goal=None) -> StepContext:
    v = field.evaluate(q)
    return StepContext(dt=DT, lb=-np.full(7, 10.0), ub=np.full(7, 10.0), goal=goal, margin=MARGIN,
                       field=FieldSample(v.value[:1], v.grad[:1]))


@pytest.fixture
def ball():
    return JointSpaceBallField([CENTRE], [0.5])


def test_a_step_that_holds_is_kept_and_one_that_falls_short_is_halved(ball):
    fb = FieldBacktrack(as_evaluator(ball), MBM.clip)
    e = np.eye(7)[0]
    q = CENTRE + 0.6 * e  # C = 0.1
    ctx = context(ball, q)
    tangent = np.eye(7)[1] * 1.0
    assert fb.apply(q, tangent, ctx) is tangent  # ends at C ~ 0.1: holds
    toward = -4.0 * e  # 0.08 rad towards the centre: C = 0.02 at the end, 0.06 halfway
    np.testing.assert_allclose(fb.apply(q, toward, ctx), FRACTIONS[0] * toward)
    deeper = -8.0 * e  # 0.16 rad: C = -0.06; half 0.02; a quarter 0.06 holds
    np.testing.assert_allclose(fb.apply(q, deeper, ctx), FRACTIONS[1] * deeper)
    assert (fb.n_shortened, fb.n_stayed) == (2, 0)


def test_inside_the_margin_a_step_may_not_lower_the_field_and_else_stays(ball):
    fb = FieldBacktrack(as_evaluator(ball), MBM.clip)
    e = np.eye(7)[0]
    q = CENTRE + 0.53 * e  # C = 0.03 < margin: a step may keep or raise C, not lower it
    ctx = context(ball, q)
    out = 1.0 * e
    assert fb.apply(q, out, ctx) is out
    u = fb.apply(q, -1.0 * e, ctx)  # every fraction lowers C
    np.testing.assert_array_equal(u, 0.0)
    assert fb.n_stayed == 1
    np.testing.assert_array_equal(fb.apply(q, np.zeros(7), ctx), 0.0)  # a zero step costs no field call


def test_near_the_goal_the_required_value_shrinks_with_the_margin(ball):
    fb = FieldBacktrack(as_evaluator(ball), MBM.clip)
    e = np.eye(7)[0]
    q = CENTRE + 0.56 * e  # C = 0.06
    goal = CENTRE + 0.51 * e  # C = 0.01 at the goal, 0.05 rad away: the margin is 1/4 of 0.05 there
    ctx = context(ball, q, goal=goal)
    toward = -2.0 * e  # 0.04 rad: ends 0.01 rad from the goal at C = 0.02 >= (0.01 / 0.2) * 0.05
    assert fb.apply(q, toward, ctx) is toward


def test_plan_keeps_the_margin_at_every_executed_step_where_the_linearised_step_does_not():
    """Two balls 0.07 rad apart across the straight line: the scene minimum switches between them, and the
    linearised step of the nearer one takes the path between them at C ~ 0.017 < 0.05; with the field's
    backtracking every step keeps min(margin, C(q)) and the run reports the passage it cannot take."""
    start = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
    goal = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
    f = JointSpaceBallField([[0.0, -0.32, 0, -1.5, 0, 1.5, 0], [0.0, 0.35, 0, -1.5, 0, 1.5, 0]], [0.3, 0.3])

    def violations(path):
        c = f.evaluate(path).value
        far = np.linalg.norm(path[:-1] - goal, axis=1) > 0.2  # outside the goal's relaxed margin
        return int(np.sum(far & (c[1:] < np.minimum(MARGIN, c[:-1]) - 1e-6)))

    kw = dict(solver="osqp", planner="reactive", oracle=False, margin=MARGIN)
    plain = plan((start, goal), f, field_backtrack=False, **kw)
    assert plain.reached_goal and violations(plain.path) > 0
    guarded = plan((start, goal), f, field_backtrack=True, **kw)
    assert violations(guarded.path) == 0 and not guarded.reached_goal
    assert guarded.status.name == "STUCK" and guarded.extra["field_stays"] > 0
    assert not any(p.get("field_backtrack") for p in REACTIVE_PRESETS.values())  # an option, in no preset
