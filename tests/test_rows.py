"""The step's row providers (``planners.rows`` and the Drake safety filter), on a real MBM scene: each row is
the linearisation it claims (gradients against central differences), margins and relaxation as documented."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.constraints import FieldEvaluator
from cdflow_drake.fields import Scene, make_field
from cdflow_drake.planners.rows import (
    N_LINK_ROWS,
    FieldRow,
    LinkRows,
    LookaheadRow,
    StepContext,
    no_rows,
    read_field,
    stack_rows,
)
from cdflow_drake.planners.safety import SafetyFilter

DT = 0.02
H = 1e-4


def _fd(f, q: np.ndarray, h: float = H) -> np.ndarray:
    """Central differences of the scalar ``f`` at (7,) ``q``."""
    out = np.zeros(7)
    for i in range(7):
        e = np.zeros(7)
        e[i] = h
        out[i] = (f(q + e) - f(q - e)) / (2 * h)
    return out


def _ctx(sample=None, goal=None, margin=0.01, floor=0.0, u=1.0) -> StepContext:
    return StepContext(dt=DT, lb=np.full(7, -u), ub=np.full(7, u), goal=goal, margin=margin, floor=floor,
                       field=sample)


@pytest.fixture(scope="module")
def sdf(box_problem):
    return make_field("sdf", Scene.from_problem(box_problem))


@pytest.fixture(scope="module")
def q_near(box_problem):
    """The start of box_panda 1 (about 2-3 cm from the box)."""
    return np.asarray(box_problem.start, dtype=np.float64)


def test_field_row_is_the_linearised_field(sdf, q_near):
    ev = FieldEvaluator(sdf)
    sample = read_field(ev, q_near, per_link=False)
    ctx = _ctx(sample, margin=0.05)  # far from any goal: the full margin
    A, b = FieldRow().rows(q_near, ctx)
    value = float(sdf.evaluate(q_near).value[0])
    assert A.shape == (1, 7) and sample.c == pytest.approx(value)
    np.testing.assert_allclose(A[0] / DT, _fd(lambda x: float(sdf.evaluate(x).value[0]), q_near), atol=1e-3)
    assert b[0] == pytest.approx(0.05 - value)
    # the margin shrinks to the floor at the goal
    at_goal = _ctx(sample, goal=q_near, margin=0.05, floor=-0.002)
    fr, relaxed = FieldRow().value(q_near, at_goal)
    assert fr.need == pytest.approx(-0.002 - value) and relaxed == 0


def test_rows_one_step_cannot_reach_are_relaxed(sdf, q_near):
    sample = read_field(FieldEvaluator(sdf), q_near, per_link=False)
    ctx = _ctx(sample, margin=10.0, u=0.5)  # 10 m clearance: out of reach in one step
    fr, relaxed = FieldRow().value(q_near, ctx)
    reach = DT * float(np.sum(np.abs(sample.grad) * 0.5))
    assert relaxed == 1 and fr.need == pytest.approx(0.9 * reach)
    assert StepContext(dt=DT, lb=ctx.lb, ub=ctx.ub, relax_fraction=None).within_reach(5.0, sample.grad) == (5.0, 0)


def test_link_rows_are_the_other_groups_linearised(box_problem):
    field = make_field("cdflow", Scene.from_problem(box_problem))
    ev = FieldEvaluator(field)
    q = np.asarray(box_problem.start, dtype=np.float64)
    sample = read_field(ev, q, per_link=True)
    vals = sample.values
    assert sample.c == pytest.approx(float(vals.min()))
    ctx = _ctx(sample, margin=0.02)
    A, b = LinkRows(activation=10.0).rows(q, ctx)  # every other group is near enough
    order = np.argsort(vals)[1 : N_LINK_ROWS + 1]
    assert len(b) == len(order) == N_LINK_ROWS
    np.testing.assert_allclose(b, 0.02 - vals[order])
    j = int(order[0])

    def group(x):
        return float(field.evaluate(x[None], per_link=True).links[0, j])

    np.testing.assert_allclose(A[0] / DT, _fd(group, q, 1e-3), atol=2e-2)
    none = LinkRows(activation=-1.0).rows(q, ctx)  # no group within the activation band
    assert none[0].shape == (0, 7)


def test_lookahead_row_only_where_the_next_configuration_falls_short(sdf, q_near):
    ev = FieldEvaluator(sdf)
    u = np.zeros(7)
    value = float(sdf.evaluate(q_near).value[0])
    short = LookaheadRow(ev).rows_at(q_near, u, _ctx(margin=value + 0.01))
    assert short[0].shape == (1, 7) and short[1][0] == pytest.approx(0.01)
    assert len(LookaheadRow(ev).rows_at(q_near, u, _ctx(margin=value - 0.01))[1]) == 0


def test_safety_rows_are_the_linearised_exact_distances(box_oracle, q_near):
    safety = SafetyFilter(box_oracle, margin=0.005, activation=0.1, max_rows=3)
    ctx = _ctx()
    A, b = safety.rows(q_near, ctx)
    d, _ = box_oracle.pair_distances(q_near, 0.1, include_self=True)
    assert 1 <= len(b) <= 3 and len(b) == min(3, len(d))
    np.testing.assert_allclose(b, 0.005 - d[: len(b)])
    dmin = _fd(lambda x: float(box_oracle.min_distance(x).distance[0]), q_near)
    np.testing.assert_allclose(A[0] / DT, dmin, atol=2e-3)
    # at the tentative configuration the rows are linearised about the step that reaches it
    u = np.full(7, 0.1)
    qn = q_near + DT * u
    An, bn = safety.rows_at(qn, u, ctx)
    dn, _ = box_oracle.pair_distances(qn, 0.1, include_self=True)
    np.testing.assert_allclose(bn, 0.005 - dn[: len(bn)] + An @ u)
    assert len(SafetyFilter(box_oracle, activation=0.1, max_rows=None).rows(q_near, ctx)[1]) == len(d)


def test_stack_rows_keeps_the_order():
    a = (np.ones((1, 7)), np.array([1.0]))
    b = (2 * np.ones((2, 7)), np.array([2.0, 3.0]))
    A, bb = stack_rows(a, no_rows(), b)
    assert A.shape == (3, 7) and list(bb) == [1.0, 2.0, 3.0]
    assert stack_rows()[0].shape == (0, 7)
