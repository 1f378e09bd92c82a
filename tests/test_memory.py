"""Field rows carried from the last steps (``ReactiveOptions.memory``, ``planners.rows.MemoryRows``) in the reactive
step: a link between two scene points whose minimum switched keeps the other point's row."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.fields import Scene, make_field
from cdflow_drake.planners.leg import RunState
from cdflow_drake.planners.reactive import ReactivePlanner
from cdflow_drake.planners.rows import FieldSample, StepContext

DT = 0.02


@pytest.fixture(scope="module")
def box_field(box_problem):
    return make_field("cdflow", Scene.from_problem(box_problem))


def test_negative_memory_is_refused(box_field):
    with pytest.raises(ValueError, match="memory must be >= 0"):
        ReactivePlanner(box_field, "osqp", memory=-1)


@pytest.mark.parametrize("solver", ["osqp", "qrqp", "qpoases"])
def test_the_switched_points_row_holds_with_memory_only(box_problem, box_field, solver):
    """Step k-1: the hand group's nearest point A (value rises with joint 1). Step k: its nearest point is B (value
    rises with joint 3), and the goal pulls along -joint 1, towards A. Without memory the step moves onto A by the
    full pull; with memory A's carried row c_A + g_A . (q - q_prev) + dt g_A . u >= m holds."""
    q_prev = np.asarray(box_problem.start, dtype=np.float64)
    q = q_prev + 0.001 * np.eye(7)[0]
    g_a, g_b = np.zeros((7, 7)), np.zeros((7, 7))
    g_a[:, 1] = g_b[:, 1] = 1.0  # the arm's groups: far and unremarkable
    g_a[6] = np.eye(7)[0]
    g_b[6] = np.eye(7)[2]
    values = np.full(7, 0.9)
    values[6] = 0.04
    prev = FieldSample(values.copy(), g_a)
    values_now = values.copy()
    values_now[6] = 0.05
    now = FieldSample(values_now, g_b)
    ctx = StepContext(dt=DT, lb=np.full(7, -1.0), ub=np.full(7, 1.0), goal=None, margin=0.05, floor=0.0, field=now)
    target = q - 0.5 * np.eye(7)[0]
    carried = 0.04 + g_a[6] @ (q - q_prev)  # A's value carried to q: 0.041
    out = {}
    for memory in (0, 1):
        planner = ReactivePlanner(box_field, solver, memory=memory, escapes=1)
        if memory:
            planner._memory.remember(q_prev, prev)
        st = RunState(path=[q.copy()], rng=np.random.default_rng(0))
        u, ok, _, _ = planner._step_velocity(q, target, ctx, st, np.zeros(7))
        assert ok
        out[memory] = carried + DT * g_a[6] @ u  # A's linearised value after the step
    assert out[1] >= 0.05 - 1e-4  # memory: A's row holds at the margin (within one step's reach)
    assert out[0] < 0.05 - 0.01  # without: the step moves towards A by the whole pull


def test_memory_is_forgotten_at_a_new_drive(box_field):
    planner = ReactivePlanner(box_field, "osqp", memory=2)
    planner._memory.remember(np.zeros(7), FieldSample(np.zeros(7), np.eye(7)))
    planner.begin_drive(RunState(path=[np.zeros(7)], rng=np.random.default_rng(0)))
    assert len(planner._memory._past) == 0
