"""field-kto: Drake's KinematicTrajectoryOptimization with the scene field as its only collision constraint.

On box_panda 1 (the straight line collides under Drake's dense check): the exact SDF field pushes the path out
(Drake's check then says free), the null field gives the unconstrained KTO (the straight line: collides), a
learned field plans without any Drake query (Drake only judges afterwards). On a joint-space ball: the refinement
rounds are driven by the field alone. Registration, options and the benchmark's planner choices.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import mbm
from cdflow_drake.fields import JointSpaceBallField, Scene, make_field
from cdflow_drake.planners import FieldOracle, PlanStatus, plan, registry
from cdflow_drake.planners.field_kto import FieldKtoOptions, FieldKtoPlanner

START = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
CENTER = np.array([0.0, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])

DRAKE_QUERIES = ("query_object", "body_pose", "pair_distances", "scene_pairs", "min_distance", "point_distances",
                 "in_collision")


@pytest.fixture(scope="module")
def scene(box_problem):
    return Scene.from_problem(box_problem)


def counting(oracle, monkeypatch) -> dict:
    """Count the oracle's distance queries made outside its dense check, and the dense checks."""
    calls = {"planning": 0, "check_path": 0, "judging": False}
    for name in DRAKE_QUERIES:
        real = getattr(oracle, name)

        def counted(*a, _real=real, **k):
            calls["planning"] += not calls["judging"]
            return _real(*a, **k)

        monkeypatch.setattr(oracle, name, counted)
    real_check = oracle.check_path

    def check_path(*a, **k):
        calls["check_path"] += 1
        calls["judging"] = True
        try:
            return real_check(*a, **k)
        finally:
            calls["judging"] = False

    monkeypatch.setattr(oracle, "check_path", check_path)
    return calls


def test_registered_beside_drake_kto_and_in_the_benchmark(capsys):
    spec = registry.get_planner("field-kto")
    assert spec.takes_field and spec.solvers == ("ipopt",) and spec.load() is FieldKtoPlanner
    assert spec.options_class() is FieldKtoOptions and "field-kto" in registry.planner_names(takes_field=True)
    assert {"margin", "refine_below", "tol", "refine_rounds", "n_collision_samples"} <= set(spec.option_names())
    with pytest.raises(ValueError, match=r"unknown field-kto option\(s\) \['margin_m'\]; valid: num_control_points"):
        spec.make_options({"margin_m": 0.002})  # drake-kto's bound (m), not this planner's
    with pytest.raises(SystemExit):
        mbm.main(["--help"])
    assert f"  field-kto: {spec.summary}" in capsys.readouterr().out
    units = mbm.build_units([("box_panda", 1)], ["drake-kto", "field-kto"], ["cdflow", "sdf"], ["ipopt", "osqp"],
                            set(), 300.0, 0, 60.0, {})
    assert [(u["planner"], u["field"], u["solvers"]) for u in units] == [
        ("drake-kto", "exact", ["ipopt"]), ("field-kto", "cdflow", ["ipopt"]), ("field-kto", "sdf", ["ipopt"])]


def test_options_and_margin_by_field_units(scene):
    sdf, none = make_field("sdf", scene), make_field("none", scene)
    assert FieldKtoPlanner(sdf).margin == 0.01 and FieldKtoPlanner(none).margin == 0.02  # m / rad defaults
    assert FieldKtoPlanner(sdf, margin={"m": 0.004, "rad": 0.05}).margin == 0.004
    with pytest.raises(ValueError, match="no entry for the field's units 'm'"):
        FieldKtoPlanner(sdf, margin={"rad": 0.05})
    with pytest.raises(ValueError, match="refine_below must lie in"):
        FieldKtoPlanner(sdf, refine_below=2.0)
    with pytest.raises(ValueError, match="takes a field"):
        FieldKtoPlanner(None)
    with pytest.raises(ValueError, match="field-kto runs with ipopt, not 'osqp'"):
        plan((START, GOAL), none, solver="osqp", planner="field-kto")


def test_sdf_field_pushes_the_path_out_with_no_drake_query(box_problem, box_oracle, scene, monkeypatch):
    """box_panda 1: the straight line collides; the exact SDF as the constraint gives a path Drake calls free."""
    assert not box_oracle.check_path(np.stack([box_problem.start, box_problem.goal])).free  # the premise
    calls = counting(box_oracle, monkeypatch)
    res = plan(box_problem, make_field("sdf", scene), solver="ipopt", planner="field-kto", oracle=box_oracle)
    assert res.success and res.status is PlanStatus.SUCCEEDED, res.failure_reason
    assert calls["planning"] == 0 and calls["check_path"] == 1  # Drake only judged
    assert (res.planner, res.field_name, res.solver, res.verified_by) == ("field-kto", "sdf", "ipopt", "drake")
    assert res.steps == res.iterations > 0 and res.n_field_calls > 0 and res.field_time_s > 0
    assert res.field_time_s + res.solver_time_s <= res.plan_time_s + 1e-9 and res.other_time_s >= -1e-9
    assert np.allclose(res.path[0], box_problem.start) and res.track_error_rad < 1e-6
    assert np.abs(np.diff(res.path, axis=0)).max() <= 0.0101  # the spline sampled as densely as the check


def test_null_field_is_the_kto_without_a_collision_constraint(box_problem, box_oracle, scene):
    res = plan(box_problem, make_field("none", scene), solver="ipopt", planner="field-kto", oracle=box_oracle)
    assert res.field_name == "none" and res.reached_goal and res.extra["refine_rounds"] == 0
    assert res.status is PlanStatus.COLLIDES  # the straight line, which collides
    line = box_problem.goal - box_problem.start
    off = (res.path - box_problem.start) - np.outer((res.path - box_problem.start) @ line / (line @ line), line)
    assert np.abs(off).max() < 0.01 * np.linalg.norm(line)  # to IPOPT's tolerance (``tol``)


def test_learned_field_plans_without_drake_and_drake_judges(box_problem, box_oracle, scene, monkeypatch):
    field = make_field("cdflow", scene)
    planner = FieldKtoPlanner(field)
    assert planner.margin == 0.02 and planner.oracle is None  # rad; the planner holds no oracle
    calls = counting(box_oracle, monkeypatch)
    res = planner.plan(box_problem.start, box_problem.goal, box_oracle)
    assert calls["planning"] == 0 and calls["check_path"] == 1
    assert res.field_name == "cdflow" and res.reached_goal and res.field_time_s > 0
    assert res.success, res.failure_reason
    free = planner.plan(box_problem.start, box_problem.goal)  # no judge: the same plan, unchecked
    assert free.collision_free is None and free.verified_by is None and not free.success
    np.testing.assert_allclose(free.path, res.path, atol=1e-9)


def test_refinement_is_driven_by_the_field():
    """Two collision samples (s = 1/3, 2/3) leave the spline free to cut through the ball between them: the
    field's dense samples add constraints there until the ball's own check passes."""
    field = JointSpaceBallField([CENTER], [0.4])
    few = {"n_collision_samples": 2, "num_control_points": 8}
    once = plan((START, GOAL), field, solver="ipopt", planner="field-kto", oracle=FieldOracle(field),
                refine_rounds=0, **few)
    assert once.reached_goal and once.status is PlanStatus.COLLIDES  # free at its 2 samples only
    res = plan((START, GOAL), field, solver="ipopt", planner="field-kto", oracle=FieldOracle(field), **few)
    assert res.success and res.extra["refine_rounds"] >= 1, res
    assert field.evaluate(res.path).value.min() > 0.0


def test_a_kto_iterate_with_non_finite_times_samples_as_nan_not_an_abort():
    """A NaN duration scales the spline's knots to NaN; Drake's BsplineBasis aborts the process when such a
    trajectory is evaluated, so sample_spline returns NaN samples (the planner's non-finite branch) instead."""
    from pydrake.math import BsplineBasis
    from pydrake.trajectories import BsplineTrajectory

    from cdflow_drake.oracle import DENSE_STEP_RAD
    from cdflow_drake.planners.kto import sample_spline

    controls = [np.full((7, 1), float(i)) for i in range(4)]
    bad = BsplineTrajectory(BsplineBasis(4, [np.nan] * 8), controls)
    out = sample_spline(bad)
    assert out.shape == (2, 7) and not np.isfinite(out).any()
    good = BsplineTrajectory(BsplineBasis(4, [0.0] * 4 + [1.0] * 4), controls)
    pts = sample_spline(good)
    np.testing.assert_allclose(pts[0], 0.0)
    np.testing.assert_allclose(pts[-1], 3.0)
    assert np.abs(np.diff(pts, axis=0)).max() <= DENSE_STEP_RAD + 1e-12
