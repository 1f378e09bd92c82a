"""Trajectory optimisation from the field-alone reactive seed (``TRAJOPT_PRESETS["field-robust"]``): never longer or
rougher than its seed, the seed itself when the optimisation fails, the default preset of ``benchmarks.mbm``."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.fields import JointSpaceBallField
from cdflow_drake.planners import CASADI_SOLVERS, REACTIVE_PRESETS, TRAJOPT_PRESETS, FieldOracle, plan
from cdflow_drake.planners.registry import DEFAULT_PRESET, get_planner
from cdflow_drake.planners.trajopt import sharpest_turn_rad

START = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
CENTER = np.array([0.0, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])  # a ball across the straight line
RADIUS = 0.4


def _length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def ball():
    field = JointSpaceBallField([CENTER], [RADIUS])
    seed = plan((START, GOAL), field, "osqp", "reactive", oracle=FieldOracle(field), **REACTIVE_PRESETS["field-robust"])
    assert seed.success, seed.failure_reason
    return field, seed


def test_field_robust_is_the_default_preset_of_trajopt():
    spec = get_planner("trajopt")
    assert DEFAULT_PRESET in spec.preset_names()  # so benchmarks.mbm runs it when --preset is not given
    assert spec.preset(DEFAULT_PRESET)["init_path"] == "field-reactive"
    assert "paper" in spec.preset_names() and spec.preset("paper") == {}  # the straight-line row stays


@pytest.mark.parametrize("solver", CASADI_SOLVERS)
def test_never_longer_or_rougher_than_its_seed(ball, solver):
    field, seed = ball
    r = plan((START, GOAL), field, solver, "trajopt", oracle=FieldOracle(field), **TRAJOPT_PRESETS["field-robust"])
    assert r.success, r.failure_reason
    e = r.extra
    assert e["seed_length_rad"] == pytest.approx(_length(seed.path))  # the same seed (deterministic)
    assert _length(r.path) <= _length(seed.path) + 1e-9
    assert sharpest_turn_rad(r.path) <= sharpest_turn_rad(seed.path) + 1e-9
    if e["kept_seed"]:
        np.testing.assert_array_equal(r.path, seed.path)
    else:
        assert _length(r.path) < _length(seed.path) and len(r.path) == TRAJOPT_PRESETS["field-robust"].get(
            "n_knots", 24
        )
    # no Drake query: the seed and the optimisation use the field alone (a FieldOracle has no Drake geometry)
    assert r.verified_by == "field"


def test_the_optimiser_shortens_the_way_around_the_ball(ball):
    field, seed = ball
    r = plan((START, GOAL), field, "osqp", "trajopt", oracle=FieldOracle(field), **TRAJOPT_PRESETS["field-robust"])
    assert r.success and not r.extra["kept_seed"], r.extra.get("seed_kept_because")
    assert _length(r.path) < _length(seed.path)


def test_with_no_iterations_the_seed_is_returned(ball):
    field, seed = ball
    opts = {**TRAJOPT_PRESETS["field-robust"], "max_iter": 0}
    r = plan((START, GOAL), field, "osqp", "trajopt", oracle=FieldOracle(field), **opts)
    assert r.success, r.failure_reason
    assert r.extra["kept_seed"] and r.extra["seed_kept_because"]
    np.testing.assert_array_equal(r.path, seed.path)


def test_a_solver_failure_returns_the_seed(ball, monkeypatch):
    from cdflow_drake.planners import trajopt
    from cdflow_drake.planners.status import Failure, PlanStatus

    field, seed = ball

    def failing(self, X0, *args, **kwargs):
        return trajopt._Solve(X=X0.copy(), failure=Failure(PlanStatus.SOLVER_FAILED, "forced failure"))

    monkeypatch.setattr(trajopt.TrajoptPlanner, "_solve", failing)
    r = plan((START, GOAL), field, "osqp", "trajopt", oracle=FieldOracle(field), **TRAJOPT_PRESETS["field-robust"])
    assert r.success and r.extra["kept_seed"] and "forced failure" in r.extra["seed_kept_because"]
    np.testing.assert_array_equal(r.path, seed.path)


def test_the_seed_time_counts_in_the_plan_time(ball):
    field, _ = ball
    r = plan((START, GOAL), field, "osqp", "trajopt", oracle=FieldOracle(field), **TRAJOPT_PRESETS["field-robust"])
    assert r.plan_time_s >= r.extra["seed_time_s"] > 0
