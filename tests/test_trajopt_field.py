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


@pytest.mark.parametrize("solver", CASADI_SOLVERS)
def test_held_knots_stay_exactly_where_they_start(solver):
    """Held knots are parameters of the NLP (not bounds lb = ub, which make QRQP cycle): every solver returns them
    bit for bit, and moves the others."""
    from cdflow_drake.planners.trajopt import TrajoptPlanner

    field = JointSpaceBallField([CENTER], [RADIUS])
    tp = TrajoptPlanner(field, solver, n_knots=8, margin=0.02, max_iter=20)
    X0 = np.linspace(START, GOAL, 8)[1:-1] + np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # bent off the line
    fixed = np.array([True, False, False, False, False, True])
    s = tp._solve(X0, START, GOAL, np.zeros((0, 8)), np.zeros(0), fixed=fixed)
    assert s.failure is None, s.failure
    np.testing.assert_array_equal(s.X[fixed], X0[fixed])
    assert np.abs(s.X[~fixed] - X0[~fixed]).max() > 1e-2  # the free knots leave the ball
    clearance = np.linalg.norm(s.X - CENTER, axis=1) - RADIUS
    assert clearance.min() >= 0.02 - 1e-5  # the margin, at every knot (all farther than 0.2 rad from the ends)


def test_a_refused_optimum_falls_back_to_a_certified_blend(ball, monkeypatch):
    """Where the guard refuses the optimised knots, the half-way blend with the seed's knots is tried (shorter than
    the seed by convexity) and kept if the real check passes it."""
    from cdflow_drake.planners import trajopt

    field, seed = ball
    real = trajopt.TrajoptPlanner._better_than_seed
    calls = []

    def refuse_first(self, path, *args):
        calls.append(path.copy())
        return "not certified by the field guard" if len(calls) == 1 else real(self, path, *args)

    monkeypatch.setattr(trajopt.TrajoptPlanner, "_better_than_seed", refuse_first)
    r = plan((START, GOAL), field, "osqp", "trajopt", oracle=FieldOracle(field), **TRAJOPT_PRESETS["field-robust"])
    assert r.success and not r.extra["kept_seed"], r.extra.get("seed_kept_because")
    assert r.extra["blend"] == 0.5 and len(calls) == 2
    np.testing.assert_allclose(r.path, calls[1])
    assert _length(r.path) < _length(seed.path)
    assert r.extra["length_rad"] > r.extra["optimised_length_rad"]  # between the optimum and the seed

    calls.clear()
    r0 = plan((START, GOAL), field, "osqp", "trajopt", oracle=FieldOracle(field),
              **{**TRAJOPT_PRESETS["field-robust"], "blend_halvings": 0})
    assert r0.extra["kept_seed"] and r0.extra["blend"] == 0.0 and len(calls) == 1
    np.testing.assert_array_equal(r0.path, seed.path)
