"""The OMPL peers (ompl-rrtconnect, ompl-bitstar, ompl-aorrtc) on real MBM problems, judged by Drake's dense check."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("ompl", reason="the OMPL peers need ompl: pip install -e '.[peers]'")

import motionbenchmaker_data as mbm_data
from benchmarks import mbm
from cdflow_drake import metrics
from cdflow_drake.limits import MBM
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.planners import (
    ALL_PLANNERS,
    PEER_PLANNERS,
    PlanResult,
    PlanStatus,
    check_planner_name,
    plan,
    registry,
)
from cdflow_drake.planners.ompl import (
    MISSING_OMPL,
    OMPL_FIELD,
    OMPL_PLANNERS,
    OMPL_SOLVER,
    OPTIMIZING_PLANNERS,
    OmplPlanner,
    coarse_to_fine,
    import_ompl,
)

LINE_FREE = ("table_pick_panda", 1)
"""The straight line start -> goal passes Drake's dense check: the known answer is that line."""
NEEDS_PLANNING = ("box_panda", 1)
"""The straight line collides (the arm has to come out of the box and go around)."""


@pytest.fixture(scope="module")
def line_free():
    problem = mbm_data.load_problem(*LINE_FREE)
    return problem, DrakeOracle.for_problem(problem, limits=MBM)


@pytest.fixture(scope="module")
def box():
    problem = mbm_data.load_problem(*NEEDS_PLANNING)
    return problem, DrakeOracle.for_problem(problem, limits=MBM)


def test_the_registry_lists_the_ompl_planners():
    assert set(OMPL_PLANNERS) == {"ompl-rrtconnect", "ompl-bitstar", "ompl-aorrtc"}
    assert PEER_PLANNERS == ("drake-kto", *OMPL_PLANNERS)
    assert set(PEER_PLANNERS) <= set(ALL_PLANNERS) == set(registry.planner_names())
    assert tuple(p for p in PEER_PLANNERS if registry.get_planner(p).module == ".ompl") == tuple(OMPL_PLANNERS)
    assert all(registry.fieldless_columns()[p] == (OMPL_FIELD, OMPL_SOLVER) for p in OMPL_PLANNERS)
    assert set(OMPL_PLANNERS) <= set(metrics.PLANNER_ORDER)
    with pytest.raises(ValueError, match="valid planners: reactive, trajopt, field-kto, drake-kto, ompl-rrtconnect, ompl-bitstar, ompl-aorrtc"):
        check_planner_name("rrt")


def test_straight_line_problem_gives_the_straight_line(line_free):
    problem, oracle = line_free
    assert oracle.check_path(np.stack([problem.start, problem.goal])).free  # the premise of the known answer
    res = plan(problem, None, planner="ompl-rrtconnect", oracle=oracle)
    assert isinstance(res, PlanResult) and res.success, res.failure_reason
    # RRTConnect's tree path, simplified by OMPL, collapses to the free straight line: exactly start and goal.
    assert res.path.shape == (2, 7)
    assert np.array_equal(res.path[0], problem.start) and np.array_equal(res.path[-1], problem.goal)
    assert (res.planner, res.solver, res.field_name) == ("ompl-rrtconnect", "ompl", "exact")
    assert res.steps == 2 and res.track_error_rad == 0.0 and res.verified_by == "drake"
    assert res.extra["length_rad"] == pytest.approx(np.linalg.norm(problem.goal - problem.start))
    assert res.plan_time_s > 0 and res.extra["n_motion_checks"] > 0


@pytest.mark.parametrize("planner", OPTIMIZING_PLANNERS)
def test_optimizing_planners_prove_the_straight_line_optimal(line_free, planner):
    problem, oracle = line_free
    res = plan(problem, None, planner=planner, oracle=oracle, improve_time_s=3.0)
    assert res.success, res.failure_reason
    # Their first solution is the line: its cost equals the heuristic's lower bound, so they stop at once
    # instead of spending the improvement budget.
    assert res.path.shape == (2, 7) and res.extra["solve_time_s"] < 3.0
    assert res.extra["first_solution_s"] == pytest.approx(res.extra["solve_time_s"], abs=0.5)


def test_rrtconnect_solves_a_box_problem_and_is_deterministic(box):
    problem, oracle = box
    assert not oracle.check_path(np.stack([problem.start, problem.goal])).free  # it needs planning
    a = plan(problem, None, planner="ompl-rrtconnect", oracle=oracle, seed=3, simplify_time_s=30.0)
    assert a.success, a.failure_reason
    assert a.extra["simplify_time_s"] < 30.0  # OMPL's simplification converged by itself (no clock cut it)
    assert a.collision_free is True and a.within_limits and len(a.path) > 2
    # The judge again, with a fresh oracle on the same scene: free at the dense-check resolution.
    judge = DrakeOracle.for_problem(problem, limits=MBM)
    assert judge.check_path(a.path).free
    assert a.extra["length_rad"] > np.linalg.norm(problem.goal - problem.start)
    assert a.extra["length_rad"] <= a.extra["raw_length_rad"] + 1e-9  # simplification never lengthens it
    b = plan(problem, None, planner="ompl-rrtconnect", oracle=oracle, seed=3, simplify_time_s=30.0)
    assert np.array_equal(a.path, b.path)  # same seed, same path (in one process, after other OMPL runs)


def test_a_time_limit_too_short_is_a_timeout(box):
    problem, oracle = box
    res = plan(problem, None, planner="ompl-rrtconnect", oracle=oracle, time_limit_s=0.05)
    assert not res.success and res.failure_reason.startswith("timeout after 0.05 s")
    assert res.status is PlanStatus.TIMEOUT
    assert res.path.shape == (1, 7) and res.plan_time_s < 1.0
    assert res.track_error_rad == pytest.approx(np.linalg.norm(problem.goal - problem.start))


def test_bad_input_raises_with_the_fix(line_free):
    problem, oracle = line_free
    with pytest.raises(ValueError, match="takes no field: pass field=None"):
        plan(problem, "sdf", planner="ompl-rrtconnect")
    with pytest.raises(ValueError, match="needs a DrakeOracle"):
        plan((problem.start, problem.goal), None, planner="ompl-bitstar")
    with pytest.raises(ValueError, match=r"unknown ompl-rrtconnect option\(s\) \['dt'\]; valid: time_limit_s"):
        plan(problem, None, planner="ompl-rrtconnect", oracle=oracle, dt=0.1)
    with pytest.raises(ValueError, match="seed must be a positive int"):
        OmplPlanner(oracle, "ompl-rrtconnect", seed=0)
    with pytest.raises(ValueError, match="valid: ompl-rrtconnect, ompl-bitstar, ompl-aorrtc"):
        OmplPlanner(oracle, "ompl-prm")
    with pytest.raises(ValueError, match="never stops"):
        OmplPlanner(oracle, "ompl-bitstar", time_limit_s=None, improve_time_s=None)


def test_missing_ompl_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ompl", None)  # what `import ompl` sees where it is not installed
    with pytest.raises(ImportError, match=r"the OMPL planners need ompl: pip install -e '\.\[peers\]'") as info:
        import_ompl()
    assert str(info.value) == MISSING_OMPL


def test_motion_checks_visit_every_dense_configuration_once():
    for n in (1, 2, 7, 64, 100):
        order = coarse_to_fine(n)
        assert order[0] == n and sorted(order.tolist()) == list(range(1, n + 1))
    assert coarse_to_fine(8).tolist()[:4] == [8, 4, 2, 6]


def test_benchmark_line_for_an_ompl_planner():
    units = mbm.build_units([LINE_FREE], ["ompl-rrtconnect"], ["sdf"], ["osqp", "ipopt"], {}, 300.0, 0, 60.0, {})
    assert [(u["field"], u["solvers"]) for u in units] == [("exact", ["ompl"])]  # whatever --field/--solver say
    (row,) = mbm.run_unit(units[0])
    extras = row.pop(mbm.EXTRA_KEY)
    assert tuple(row) == mbm.RESULT_KEYS
    assert (row["planner"], row["field"], row["solver"]) == ("ompl-rrtconnect", "exact", "ompl")
    assert row["success"] and row["opt_steps"] == 2 and row["failure_reason"] is None
    assert extras["length_rad"] > 0 and extras["n_motion_checks"] > 0
