"""The robust preset's join (``ReactiveOptions.join_radius``): a leg stuck near its aim ends with the straight
segment to it when Drake's check passes that segment's steps, never when they collide, never without the filter."""

from __future__ import annotations

import numpy as np
import pytest
from ball_oracle import BallOracle

from cdflow_drake.fields import JointSpaceBallField, Scene, make_field
from cdflow_drake.limits import MBM
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.planners import DENSE_STEP_RAD, REACTIVE_PRESETS, ReactivePlanner, plan
from cdflow_drake.planners.leg import RunState
from cdflow_drake.planners.safety import SafetyFilter
from motionbenchmaker_data import load_problem

Q0 = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
SINGLE_DRIVE = {"connect": 0, "escapes": 0, "shortcut": False}


@pytest.fixture(scope="module")
def cage38():
    problem = load_problem("cage_panda", 38)
    return problem, DrakeOracle.for_problem(problem, limits=MBM), make_field("cdflow", Scene.from_problem(problem))


def test_a_drive_stuck_behind_the_learned_field_near_the_goal_joins_it(cage38):
    """Cage 38, one drive: the learned field is below its margin along the last 0.03 rad (Drake: 8-14 mm of
    clearance), so the drive is stuck there; with the join the same drive ends at the goal and the judge passes."""
    problem, oracle, field = cage38
    robust = REACTIVE_PRESETS["robust"]
    assert robust["join_radius"] == 0.2
    joined = plan(problem, field, solver="osqp", oracle=oracle, **{**robust, **SINGLE_DRIVE})
    stuck = plan(problem, field, solver="osqp", oracle=oracle, **{**robust, **SINGLE_DRIVE, "join_radius": 0.0})
    assert not stuck.reached_goal and stuck.failure_reason.startswith("stuck")
    assert 0.02 < stuck.track_error_rad < 0.2
    assert joined.success and joined.extra["n_joins"] == 1 and stuck.extra["n_joins"] == 0
    assert oracle.check_path(joined.path, max_step=DENSE_STEP_RAD).free
    # the stuck drive's path is the joined one's up to the join
    np.testing.assert_array_equal(joined.path[: len(stuck.path)], stuck.path)
    np.testing.assert_array_equal(joined.path[-1], problem.goal)


def _planner_and_state(oracle, join_radius: float = 1.0):
    field = JointSpaceBallField([Q0 + 5.0], [0.1])
    planner = ReactivePlanner(field, "osqp", **{**REACTIVE_PRESETS["robust"], "join_radius": join_radius})
    state = RunState(path=[Q0.copy()], rng=np.random.default_rng(0), goal=None, safety=SafetyFilter(oracle))
    return planner, state


def test_the_join_takes_admissible_steps_and_refuses_a_segment_that_collides():
    """A C-space ball at the segment's middle: no join, the path is left
    as it was; a free segment is joined in steps of at most ``u_max dt`` per joint, ending at the aim."""
    aim = Q0 + np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.0, 0.0])
    d = float(np.linalg.norm(aim - Q0))
    blocked = BallOracle(JointSpaceBallField([0.5 * (Q0 + aim)], [0.01]))
    planner, state = _planner_and_state(blocked)
    assert not planner._join(state, aim, d)
    assert len(state.path) == 1 and state.k == 0 and state.n_joins == 0

    free = BallOracle(JointSpaceBallField([Q0 + 5.0], [0.1]))
    planner, state = _planner_and_state(free)
    assert planner._join(state, aim, d)
    path = np.asarray(state.path)
    np.testing.assert_array_equal(path[-1], aim)
    steps = np.abs(np.diff(path, axis=0))
    assert np.all(steps <= planner.opt.dt * planner.u_max + 1e-12)
    assert state.k == len(path) - 1 == int(np.ceil(0.3 / (planner.opt.dt * planner.u_max[0]) - 1e-9))
    assert state.n_joins == 1

    # farther than join_radius, or beyond the step cap: no join
    planner, state = _planner_and_state(free, join_radius=0.1)
    assert not planner._join(state, aim, d)
    planner, state = _planner_and_state(free)
    state.k = planner.opt.max_steps - 1
    assert not planner._join(state, aim, d)


def test_bad_join_radius_is_refused_by_name():
    field = JointSpaceBallField([Q0 + 1], [0.1])
    with pytest.raises(ValueError, match="join_radius must be >= 0"):
        ReactivePlanner(field, "osqp", safety=True, join_radius=-0.1)
    with pytest.raises(ValueError, match=r"needs a segment check of the joining steps: the Drake safety filter \(safety=True\)"):
        ReactivePlanner(field, "osqp", join_radius=0.2)
    with pytest.raises(ValueError, match="join_radius must be >= 0"):
        ReactivePlanner(field, "osqp", safety=True, join_radius=float("nan"))
