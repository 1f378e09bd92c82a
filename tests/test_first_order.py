"""fields.first_order (``cdf-first-order``): the CDF to first order from Drake's pairs, per link group; a plan with it."""

from __future__ import annotations

import numpy as np
import pytest

import motionbenchmaker_data as mbm_data
from cdflow_drake.fields import REFERENCE_FIELDS, Scene, field_names, make_field
from cdflow_drake.fields.first_order import FAR
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.planners import REACTIVE_PRESETS, plan


@pytest.fixture(scope="module")
def problem():
    return mbm_data.load_problem("box_panda", 1)


@pytest.fixture(scope="module")
def field(problem):
    return make_field("cdf-first-order", Scene.from_problem(problem, density=50.0))


@pytest.fixture(scope="module")
def configs(problem):
    """Along the straight line through the box: free, near and inside."""
    return np.linspace(problem.start, problem.goal, 7)


def test_registered_as_a_reference_beside_the_fields():
    assert REFERENCE_FIELDS == ("cdf-first-order",) and "cdf-first-order" in field_names()


def test_value_is_the_smallest_pair_distance_over_its_gradient_norm(problem, field, configs):
    oracle = DrakeOracle(problem.obstacles)
    r = field.evaluate(configs, per_link=True)
    for q, v in zip(configs, r.value, strict=True):
        d, g = oracle.pair_distances(q, field.max_distance, include_self=False)
        n = np.linalg.norm(g, axis=1)
        expected = min(FAR, float(np.min(d[n > 1e-9] / n[n > 1e-9]))) if np.any(n > 1e-9) else FAR
        assert v == pytest.approx(expected, abs=1e-12)
    np.testing.assert_array_equal(r.value, r.links.min(axis=1))
    assert np.any(r.value < 0) and np.any(r.value > 0)  # the line enters the box and leaves it
    unit = np.linalg.norm(r.grad, axis=1)
    np.testing.assert_allclose(unit[r.value < FAR], 1.0, atol=1e-12)  # the first-order CDF's unit gradient


def test_one_step_along_the_gradient_reaches_contact_to_first_order(problem, field, configs):
    """From configurations within 0.1 rad of contact, q - C grad C lands (nearly) on Drake's zero distance."""
    oracle = DrakeOracle(problem.obstacles)
    rng = np.random.default_rng(0)
    qs = configs[:, None, :] + 0.05 * rng.standard_normal((len(configs), 6, 7))
    qs = qs.reshape(-1, 7)
    r = field.evaluate(qs)
    near = np.abs(r.value) < 0.1
    assert near.sum() >= 5
    s0 = oracle.min_distance(qs[near]).distance
    s1 = oracle.min_distance(qs[near] - r.value[near, None] * r.grad[near]).distance
    assert np.median(np.abs(s1) / np.abs(s0)) < 0.2, (s0, s1)


def test_batch_is_the_single_calls_and_bad_input_is_a_clear_error(field, configs):
    b = field.evaluate(configs)
    single = [field.evaluate(q) for q in configs]
    np.testing.assert_array_equal(b.value, [s.value[0] for s in single])
    np.testing.assert_array_equal(b.grad, np.concatenate([s.grad for s in single]))
    with pytest.raises(ValueError, match="no per-point values"):
        field.evaluate(configs, per_point=True)
    bad = configs.copy()
    bad[0, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        field.evaluate(bad)
    with pytest.raises(ValueError, match="obstacles"):
        make_field("cdf-first-order", Scene())
    with pytest.raises(ValueError, match="max_distance"):
        make_field("cdf-first-order", Scene.from_problem(mbm_data.load_problem("box_panda", 1), density=50.0),
                   max_distance=0.0)


def test_the_paper_planner_with_it_succeeds_where_its_single_drive_is_free():
    """box_panda_flipped 1: the paper preset's one drive with this field reaches the goal, judged by Drake."""
    problem = mbm_data.load_problem("box_panda_flipped", 1)
    res = plan(problem, "cdf-first-order", solver="osqp", **REACTIVE_PRESETS["paper"])
    assert res.success and res.collision_free, res.failure_reason
