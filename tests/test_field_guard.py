"""The field's own segment check (``planners.field_guard.FieldGuard``) and the ``field-robust`` preset built on it:
the Lipschitz certificate against a joint-space ball's analytic answer, the step check, and plans with the field
alone (a ball with a known way around; a real MBM problem judged by Drake)."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.constraints import FieldEvaluator
from cdflow_drake.fields import JointSpaceBallField, Scene, make_field
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.planners import REACTIVE_PRESETS, FieldOracle, ReactivePlanner, plan
from cdflow_drake.planners.field_guard import MIN_INTERVAL_RAD, FieldGuard
from motionbenchmaker_data import load_problem

CENTER = np.array([0.0, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])
RADIUS = 0.4
START = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])


def ball() -> JointSpaceBallField:
    return JointSpaceBallField([CENTER], [RADIUS])


def guard(field=None, margin=0.1, fraction=0.5, **kw) -> FieldGuard:
    return FieldGuard(FieldEvaluator(field or ball()), margin, fraction, **kw)


def first_crossing(a: np.ndarray, b: np.ndarray, level: float) -> float:
    """Where ``a -> b`` first reaches ``||q - CENTER|| = RADIUS + level`` (fraction of the segment; 1: never)."""
    d = b - a
    r = RADIUS + level
    A, B, C = d @ d, 2 * d @ (a - CENTER), (a - CENTER) @ (a - CENTER) - r * r
    disc = B * B - 4 * A * C
    if disc < 0:
        return 1.0
    t = (-B - np.sqrt(disc)) / (2 * A)
    return float(t) if 0 <= t <= 1 else 1.0


def test_certificate_matches_the_analytic_crossing():
    g = guard()  # requirement 0.05 everywhere (no goal)
    rng = np.random.default_rng(0)
    a = START + rng.normal(0, 0.05, (64, 7))
    b = GOAL + rng.normal(0, 0.4, (64, 7))
    t = g.certified(a, b)
    exact = np.array([first_crossing(x, y, 0.05) for x, y in zip(a, b)])
    length = np.linalg.norm(b - a, axis=1)
    # Never beyond the true crossing (sound), and short of it by at most the smallest interval (tight).
    assert np.all(t <= exact + 1e-9)
    assert np.all((exact - t) * length <= 2 * MIN_INTERVAL_RAD + 1e-9)
    assert np.any(exact < 1) and np.any(exact == 1)
    np.testing.assert_array_equal(t[exact == 1], 1.0)


def test_far_from_contact_a_segment_costs_its_two_ends():
    g = guard()
    far = np.array([0.0, 2.0, 0.0, -1.5, 0.0, 1.5, 0.0])  # 1.5 rad from the ball's surface
    t = g.certified(far[None], (far + 0.3)[None])
    assert t[0] == 1.0 and g.n_samples == 2


def test_a_lipschitz_bound_below_the_fields_is_refused_where_it_matters():
    # With L = 2 the same samples cover half as much: never more certified than with L = 1.
    rng = np.random.default_rng(1)
    a, b = START + rng.normal(0, 0.05, (16, 7)), GOAL + rng.normal(0, 0.4, (16, 7))
    assert np.all(guard(lipschitz=2.0).certified(a, b) <= guard(lipschitz=1.0).certified(a, b) + 1e-12)


def test_requirement_shrinks_to_the_floor_at_the_goal():
    g = guard(margin=0.1, fraction=0.5, goal=GOAL, relax_radius=0.2, floor=-0.01)
    np.testing.assert_allclose(g.required(np.stack([GOAL, GOAL + 0.1 / np.sqrt(7), START])), [-0.01, 0.02, 0.05])


def test_backtrack_keeps_the_longest_certified_halving():
    g = guard()
    q = np.array([-0.6, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])  # 0.6 rad from the centre: C = 0.2
    u = np.array([10.0, 0, 0, 0, 0, 0, 0])  # 0.5 rad towards the centre in dt = 0.05
    out = g.backtrack(q, u, 0.05, lambda x: x, c0=0.2)
    # C stays >= 0.05 for the first 0.15 rad: 0.5 / 4 = 0.125 rad is the longest halving inside.
    np.testing.assert_allclose(out, u / 4)
    assert g.n_refused == 1 and g.n_halvings == 2
    away = g.backtrack(q, -u, 0.05, lambda x: x, c0=0.2)
    np.testing.assert_array_equal(away, -u)


def test_a_step_from_below_the_requirement_may_dip_a_little():
    g = guard()  # margin 0.1: requirement 0.05, a dip of 0.01 allowed below it
    q = np.array([-0.42, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])  # C = 0.02 < 0.05
    out_way = np.array([-1.0, 0, 0, 0, 0, 0, 0])  # straight away from the ball: C rises
    np.testing.assert_array_equal(g.backtrack(q, out_way, 0.05, lambda x: x, c0=0.02), out_way)
    inwards = -out_way  # C falls 1:1: 0.05 rad would take it to -0.03; 0.05 / 8 = 0.00625 stays within the dip
    np.testing.assert_allclose(g.backtrack(q, inwards, 0.05, lambda x: x, c0=0.02), inwards / 8)
    assert g.n_uncertified == 2


def test_path_checks_and_free_prefix():
    g = guard()
    path = np.stack([START, START + np.array([0.2, 0, 0, 0, 0, 0, 0]), GOAL])
    assert g.path_free(path[:2]) and not g.path_free(path)
    np.testing.assert_array_equal(g.free_prefix(path), path[:2])
    assert g.path_free(path, np.array([True, False]))


def test_bad_guard_options_are_refused():
    with pytest.raises(ValueError, match="fraction"):
        guard(fraction=1.5)
    with pytest.raises(ValueError, match="lipschitz"):
        guard(lipschitz=0.0)
    with pytest.raises(ValueError, match="exclude each other"):
        ReactivePlanner(ball(), "osqp", safety=True, field_guard=True)
    with pytest.raises(ValueError, match="field_guard=True"):
        ReactivePlanner(ball(), "osqp", join_radius=0.2)
    with pytest.raises(ValueError, match="lipschitz"):
        ReactivePlanner(ball(), "osqp", field_guard=True, lipschitz=-1.0)


def test_field_robust_goes_around_the_ball_without_an_oracle():
    field = ball()
    r = plan((START, GOAL), field, solver="osqp", planner="reactive", **REACTIVE_PRESETS["field-robust"])
    assert r.reached_goal and r.verified_by is None
    chk = FieldOracle(field, threshold=0.0).check_path(r.path)
    assert chk.free and chk.min_clearance > 0.0
    # Every segment of the returned path is certified at the guard's level away from the goal.
    assert r.extra["guard_checks"] > 0 and r.extra["length_before_shortcut_rad"] >= np.sum(np.linalg.norm(np.diff(r.path, axis=0), axis=1)) - 1e-9


def test_field_robust_on_mbm_is_judged_by_drake_and_uses_no_drake_query(monkeypatch):
    problem = load_problem("box_panda", 1)
    field = make_field("cdflow", Scene.from_problem(problem))
    oracle = DrakeOracle.for_problem(problem)
    calls = {"n": 0}
    for name in ("min_distance", "pair_distances", "in_collision", "scene_pairs"):
        real = getattr(oracle, name)

        def counted(*a, _real=real, **k):
            calls["n"] += 1
            return _real(*a, **k)

        monkeypatch.setattr(oracle, name, counted)
    planner = ReactivePlanner(field, "osqp", **REACTIVE_PRESETS["field-robust"])
    r = planner.plan(problem.start, problem.goal)  # no oracle: the planner cannot reach Drake
    assert r.reached_goal and calls["n"] == 0
    judged = planner.plan(problem.start, problem.goal, oracle)
    assert judged.success, judged.failure_reason
    np.testing.assert_allclose(judged.path, r.path, atol=1e-9)
