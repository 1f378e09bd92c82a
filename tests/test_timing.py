"""Executable output (``cdflow_drake.timing``): a joint path time-parameterised within the Panda's datasheet velocity
and acceleration limits, checked on samples; closed-form durations on known paths; bad inputs; an MBM plan."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cdflow_drake.limits import ACCELERATION_LIMITS, VELOCITY_LIMITS
from cdflow_drake.timing import (
    MIN_BLEND_RAD,
    TimedPath,
    _blended,
    _grid,
    corners,
    rest_to_rest_time,
    time_parameterize,
    toppra_time_scaling,
)

Q0 = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
E = np.eye(7)


class FreeOracle:
    """Stands in for ``DrakeOracle.in_collision``: nothing collides; counts the configurations asked about."""

    def __init__(self) -> None:
        self.n = 0

    def in_collision(self, q):
        q = np.atleast_2d(q)
        self.n += len(q)
        return np.zeros(len(q), dtype=bool)


class PolylineOracle:
    """Everything off the given polyline (farther than 1e-9 rad from every segment) collides: a blend never passes."""

    def __init__(self, poly: np.ndarray) -> None:
        self.poly = poly

    def in_collision(self, q):
        q = np.atleast_2d(q)
        return _distance_to_polyline(q, self.poly) > 1e-9


def _distance_to_polyline(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(B,) distance of each row of ``q`` from the polyline ``poly`` (V, 7)."""
    out = np.full(len(q), np.inf)
    for a, b in itertools.pairwise(poly):
        d = b - a
        t = np.clip((q - a) @ d / (d @ d), 0.0, 1.0)
        out = np.minimum(out, np.linalg.norm(q - (a + t[:, None] * d), axis=1))
    return out


def _numeric_peaks(tp: TimedPath, dt: float = 2e-4) -> tuple[float, float]:
    """Peak velocity and acceleration ratios by finite differences of the positions (independent of the
    trajectory's own derivatives)."""
    t, q = tp.sample(dt)
    t, q = t[:-1], q[:-1]  # equal spacing
    v = np.diff(q, axis=0) / dt
    a = np.diff(q, 2, axis=0) / dt**2
    return float(np.max(np.abs(v) / VELOCITY_LIMITS)), float(np.max(np.abs(a) / ACCELERATION_LIMITS))


# ----------------------------------------------------------------------------------------------- closed form
def test_straight_segment_takes_the_closed_form_minimum_time():
    d = 1.0  # joint 2 (index 1): the slowest to accelerate, 2.175 rad/s and 7.5 rad/s^2
    v, a = VELOCITY_LIMITS[1], ACCELERATION_LIMITS[1]
    expected = d / v + v / a  # trapezoid: v^2 / a = 0.63 rad < 1 rad
    tp = time_parameterize(np.stack([Q0, Q0 + d * E[1]]))
    assert tp.duration_s == pytest.approx(expected, rel=1e-9)
    assert tp.within_dynamic_limits and tp.method == "stops" and tp.n_corners == 0
    assert tp.peak_velocity == pytest.approx(1.0, abs=1e-6) and tp.peak_acceleration == pytest.approx(1.0, abs=1e-6)
    short = 0.2  # triangular: never reaches the velocity limit
    assert rest_to_rest_time(short * E[1], VELOCITY_LIMITS, ACCELERATION_LIMITS)[0] == pytest.approx(
        2 * np.sqrt(short / a)
    )


def test_toppra_on_a_straight_segment_matches_the_closed_form():
    d = 0.6 * E[0] + 0.8 * E[4]  # two joints: joint 1 binds the velocity, joint 5's share the acceleration
    expected = rest_to_rest_time(d, VELOCITY_LIMITS, ACCELERATION_LIMITS)[0]
    bl = _blended(np.stack([Q0, Q0 + d]), np.zeros(0))
    s = toppra_time_scaling(bl.curve(), VELOCITY_LIMITS, ACCELERATION_LIMITS, _grid(bl, 0.02, 10))
    assert s is not None
    assert s.end_time() == pytest.approx(expected, rel=0.03)


def test_two_segments_without_an_oracle_stop_at_the_corner():
    path = np.stack([Q0, Q0 + 0.8 * E[0], Q0 + 0.8 * E[0] + 0.5 * E[2]])
    expected = sum(
        rest_to_rest_time(b - a, VELOCITY_LIMITS, ACCELERATION_LIMITS)[0] for a, b in itertools.pairwise(path)
    )
    tp = time_parameterize(path)
    assert tp.method == "stops" and tp.n_corners == 1 and tp.n_stops == 1 and tp.collision_free is None
    assert tp.duration_s == pytest.approx(expected, rel=1e-9)
    _t, q = tp.sample(1e-3)
    assert np.max(_distance_to_polyline(q, path)) < 1e-9  # exactly the polyline
    np.testing.assert_allclose(q[[0, -1]], path[[0, -1]], atol=1e-12)
    pv, pa = _numeric_peaks(tp)
    assert pv <= 1.0 + 1e-3 and pa <= 1.0 + 1e-2


def test_a_checked_blend_is_faster_and_stays_within_the_limits_on_samples():
    path = np.stack([Q0, Q0 + 0.8 * E[0], Q0 + 0.8 * E[0] + 0.5 * E[2]])
    stops = time_parameterize(path)
    oracle = FreeOracle()
    tp = time_parameterize(path, oracle=oracle)
    assert tp.method == "blends" and tp.n_stops == 0 and tp.collision_free is True and oracle.n > 0
    assert tp.duration_s < stops.duration_s
    assert tp.within_dynamic_limits and tp.peak_velocity <= 1 + 1e-6 and tp.peak_acceleration <= 1 + 1e-6
    pv, pa = _numeric_peaks(tp)  # independent of the trajectory's own derivatives
    assert pv <= 1.0 + 1e-3 and pa <= 1.0 + 2e-2
    _t, q = tp.sample(1e-3)
    assert np.max(_distance_to_polyline(q, path)) <= tp.max_deviation_rad + 1e-9
    assert tp.max_deviation_rad > 0
    np.testing.assert_allclose(q[[0, -1]], path[[0, -1]], atol=1e-9)
    # the polyline declared free by the judge: only the blend is checked
    cheap = FreeOracle()
    time_parameterize(path, oracle=cheap, polyline_free=True)
    assert 0 < cheap.n < oracle.n


def test_a_colliding_blend_becomes_a_stop():
    path = np.stack([Q0, Q0 + 0.8 * E[0], Q0 + 0.8 * E[0] + 0.5 * E[2], Q0 + 0.3 * E[0] + 0.5 * E[2]])
    tp = time_parameterize(path, oracle=PolylineOracle(path))
    assert tp.n_corners == 2 and tp.n_stops == 2 and tp.method == "stops"
    assert tp.collision_free is True and tp.within_dynamic_limits
    assert tp.duration_s == pytest.approx(time_parameterize(path).duration_s, rel=1e-9)


def test_corners_drop_repeats_and_collinear_points():
    path = np.stack([Q0, Q0 + 0.1 * E[0], Q0 + 0.1 * E[0], Q0 + 0.3 * E[0], Q0 + 0.3 * E[0] + 0.2 * E[1]])
    np.testing.assert_allclose(corners(path), path[[0, 3, 4]])
    assert len(corners(np.stack([Q0, Q0 + 1e-10 * E[0]]))) == 1
    one = time_parameterize(Q0[None])
    assert one.duration_s == 0.0 and one.within_dynamic_limits


def test_tiny_segments_get_stops_not_tiny_blends():
    path = np.stack([Q0, Q0 + 0.5 * E[0], Q0 + 0.5 * E[0] + 0.5 * MIN_BLEND_RAD * E[1], Q0 + E[0] + E[1]])
    tp = time_parameterize(path, oracle=FreeOracle())
    assert tp.n_stops == 2 and tp.within_dynamic_limits


@pytest.mark.parametrize(
    ("path", "kwargs", "match"),
    [
        (np.full((3, 7), np.nan), {}, "non-finite"),
        (np.zeros((3, 6)), {}, r"shape \(K, 7\)"),
        (np.zeros((0, 7)), {}, r"shape \(K, 7\)"),
        (np.zeros((2, 7)), {"vel_limits": np.zeros(7)}, "vel_limits must be finite and > 0"),
        (np.zeros((2, 7)), {"acc_limits": -1.0}, "acc_limits must be finite and > 0"),
        (np.zeros((2, 7)), {"acc_limits": np.ones(6)}, r"acc_limits must be a scalar or have shape \(7,\)"),
        (np.zeros((2, 7)), {"blend": -0.1}, "blend must be >= 0"),
        (np.zeros((2, 7)), {"check_dt": 0.0}, "grid_step and check_dt must be > 0"),
    ],
)
def test_bad_input_raises_a_clear_value_error(path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        time_parameterize(path, **kwargs)


# ----------------------------------------------------------------------------------------------- an MBM plan
@pytest.fixture(scope="module")
def mbm_plan():
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from cdflow_drake.planners import plan
    from motionbenchmaker_data import load_problem

    problem = load_problem("table_pick_panda", 4)
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    res = plan(problem, make_field("sdf", Scene.from_problem(problem)), "osqp", "reactive", oracle=oracle, timing=True)
    return problem, oracle, res


def test_an_mbm_plan_is_time_parameterised_and_checked(mbm_plan):
    _problem, oracle, res = mbm_plan
    assert res.success, res.failure_reason
    assert res.within_dynamic_limits is True and res.duration_s > 0
    assert res.peak_velocity <= 1 + 1e-6 and res.peak_acceleration <= 1 + 1e-6
    assert res.extra["timing"]["timing_collision_free"] is True
    tp = res.trajectory(oracle)
    assert tp.duration_s == pytest.approx(res.duration_s)
    _t, q = tp.sample(2e-3)
    np.testing.assert_allclose(q[0], res.path[0], atol=1e-9)
    np.testing.assert_allclose(q[-1], res.path[-1], atol=1e-9)
    # the trajectory's own path passes Drake's dense check (the blends were checked, the rest is the judged path)
    assert oracle.check_path(q, max_step=0.005).free
    pv, pa = _numeric_peaks(tp)
    assert pv <= 1.0 + 1e-3 and pa <= 1.0 + 2e-2


def test_a_plan_without_timing_leaves_the_fields_unset():
    from cdflow_drake.fields import JointSpaceBallField
    from cdflow_drake.planners import FieldOracle, plan

    field = JointSpaceBallField([[2.8, 1.7, 2.8, -0.1, 2.8, 3.7, 2.8]], [0.01])
    goal = Q0 + 0.3 * E[0]
    res = plan((Q0, goal), field, "osqp", "reactive", oracle=FieldOracle(field))
    assert res.success and res.duration_s is None and res.within_dynamic_limits is None
    tp = res.trajectory(FieldOracle(field))  # a field oracle checks no blends: stops at every corner
    assert tp.method == "stops" and res.within_dynamic_limits is True and res.duration_s == tp.duration_s
