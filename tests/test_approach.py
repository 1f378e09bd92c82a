"""The goal's approach (``planners.approach``): the hand's straight retreat by inverse kinematics, its choice by the
field, and the reactive planner ending with it (``goal_approach``, the ``field-robust`` preset's ``hand-retreat``)."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.constraints import FieldEvaluator
from cdflow_drake.fields import Scene, make_field
from cdflow_drake.limits import MBM
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.planners import REACTIVE_PRESETS, plan
from cdflow_drake.planners.approach import HAND_DIRECTIONS, WAYPOINT_M, choose_approach, hand_pose, retreat
from motionbenchmaker_data import load_problem


@pytest.fixture(scope="module")
def grasp():
    """A shelf grasp (bookshelf_small 4): the fingers around a can, the goal read below the margin by cdflow."""
    problem = load_problem("bookshelf_small_panda", 4)
    return problem, make_field("cdflow", Scene.from_problem(problem))


def test_the_hand_retreats_along_its_line_with_its_orientation_held(grasp):
    problem, _ = grasp
    goal = MBM.clip(problem.goal)
    p0, R0 = hand_pose(goal)
    for name, v in HAND_DIRECTIONS.items():
        path, residual = retreat(goal, v, 0.05, MBM)
        assert path.shape == (11, 7) and np.array_equal(path[0], goal)
        if residual > 1e-3:  # a joint limit in the way: the choice skips it
            continue
        for k, q in enumerate(path):
            p, R = hand_pose(q)
            np.testing.assert_allclose(p, p0 + R0 @ np.asarray(v) * WAYPOINT_M * k, atol=1e-3, err_msg=name)
            np.testing.assert_allclose(R, R0, atol=1e-3, err_msg=name)
        assert np.all(MBM.contains(path, tol=1e-9)), name


def test_a_joint_at_its_limit_stays_inside_it():
    q = np.array([0.0, 0.3, 0.0, -2.0, 0.0, 2.2, MBM.upper[6]])  # joint 7 at its upper limit
    path, residual = retreat(q, HAND_DIRECTIONS["-z"], 0.05, MBM)
    assert np.all(path <= MBM.upper + 1e-12) and np.all(path >= MBM.lower - 1e-12)
    assert residual < 1e-3  # -z needs no joint 7 motion: it still tracks
    p0, _ = hand_pose(q)
    assert np.linalg.norm(hand_pose(path[-1])[0] - p0) == pytest.approx(0.05, abs=1e-4)


def test_the_choice_is_the_first_direction_within_the_tolerance_of_the_best(grasp):
    problem, field = grasp
    ev = FieldEvaluator(field)
    goal = MBM.clip(problem.goal)
    ends = {}
    for name, v in HAND_DIRECTIONS.items():
        path, residual = retreat(goal, v, 0.05, MBM)
        if residual < 1e-3:
            ends[name] = float(field.evaluate(path[-1]).value[0])
    best = max(ends, key=ends.get)
    strict = choose_approach(ev, goal, 0.05, MBM, tolerance=0.0)
    assert strict.direction == best and strict.value == pytest.approx(ends[best], abs=1e-6)
    assert strict.n_candidates == len(ends)
    loose = choose_approach(ev, goal, 0.05, MBM, tolerance=np.inf)
    assert loose.direction == next(iter(ends))  # the first tracked one in HAND_DIRECTIONS' order
    np.testing.assert_allclose(loose.pre_goal, retreat(goal, HAND_DIRECTIONS[loose.direction], 0.05, MBM)[0][-1])


def test_field_robust_ends_with_the_approach_and_drake_judges_the_whole_path(grasp):
    problem, field = grasp
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    assert field.evaluate(problem.goal).value[0] < 0.05  # below the preset's margin: the approach is used
    r = plan(problem, field, "osqp", "reactive", oracle=oracle, **REACTIVE_PRESETS["field-robust"])
    assert r.success and r.collision_free and r.extra["approach"] in HAND_DIRECTIONS
    approach = retreat(MBM.clip(problem.goal), HAND_DIRECTIONS[r.extra["approach"]], 0.05, MBM)[0]
    np.testing.assert_array_equal(r.path[-len(approach) :], approach[::-1])  # the hand's straight motion in
    off = plan(problem, field, "osqp", "reactive", oracle=oracle, **{**REACTIVE_PRESETS["field-robust"], "goal_approach": 0})
    assert "approach" not in off.extra and off.reached_goal


def test_a_goal_the_field_reads_free_gets_no_approach(grasp):
    problem, field = grasp
    start = np.asarray(problem.start)
    assert field.evaluate(start).value[0] > 0.05
    goal = start + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # the start's open neighbourhood
    r = plan((problem.start, goal), field, "osqp", "reactive", oracle=False, **REACTIVE_PRESETS["field-robust"])
    assert r.reached_goal and "approach" not in r.extra


@pytest.mark.parametrize("bad", [{"goal_approach": -0.01}, {"approach_tolerance": -1.0}])
def test_bad_approach_options_name_the_problem(grasp, bad):
    problem, field = grasp
    with pytest.raises(ValueError, match=r"goal_approach .* and approach_tolerance must be >= 0"):
        plan(problem, field, "osqp", "reactive", **bad)
