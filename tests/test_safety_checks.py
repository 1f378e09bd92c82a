"""The Drake safety filter's sparse step checks (``safety_check_every``) and its reused distances, on real MBM
scenes: the sparse check sees only every k-th sample, the final path is checked at all of them, and a plan whose
final path fails that is made again with every sample checked."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from ball_oracle import BallOracle

from cdflow_drake.fields import JointSpaceBallField, Scene, make_field
from cdflow_drake.limits import MBM
from cdflow_drake.oracle import DrakeOracle, densify
from cdflow_drake.planners import DENSE_STEP_RAD, REACTIVE_PRESETS, ReactiveOptions, plan
from cdflow_drake.planners.refine import coarse_samples, segment_free
from cdflow_drake.planners.safety import SafetyFilter
from motionbenchmaker_data import load_problem

Q0 = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])


def test_coarse_samples_are_every_kth_and_the_end():
    np.testing.assert_array_equal(coarse_samples(10, 4), [0, 4, 8, 9])
    np.testing.assert_array_equal(coarse_samples(9, 4), [0, 4, 8])
    np.testing.assert_array_equal(coarse_samples(5, 1), np.arange(5))
    np.testing.assert_array_equal(coarse_samples(1, 4), [0])
    with pytest.raises(ValueError, match="every must be >= 1"):
        coarse_samples(5, 0)


def test_a_sparse_check_misses_what_lies_between_its_samples_and_the_path_check_does_not():
    """A ball around the judge's sample 2 of a 32-sample segment: every=4 checks samples 0, 4, 8, ... and passes
    the segment; every sample (``every`` = 1, ``SafetyFilter.path_free``) finds it; ``free_prefix`` cuts the
    path before that segment."""
    q1 = Q0 + np.array([32 * DENSE_STEP_RAD, 0, 0, 0, 0, 0, 0])
    dense, _ = densify(np.stack([Q0, q1]), DENSE_STEP_RAD)
    assert len(dense) == 33
    oracle = BallOracle(JointSpaceBallField([dense[2]], [0.2 * DENSE_STEP_RAD]))
    assert segment_free(oracle, Q0, q1, DENSE_STEP_RAD, every=4)
    assert not segment_free(oracle, Q0, q1, DENSE_STEP_RAD)
    f = SafetyFilter(oracle, check_every=4)
    assert f.segment_free(Q0, q1)
    path = np.stack([Q0 - 0.1, Q0, q1])
    assert not f.path_free(path) and f.path_free(path, np.array([True, False]))
    np.testing.assert_array_equal(f.free_prefix(path), path[:2])
    np.testing.assert_array_equal(SafetyFilter(oracle).free_prefix(path[:2]), path[:2])
    with pytest.raises(ValueError, match="check_every must be an integer >= 1"):
        SafetyFilter(oracle, check_every=0)


def test_pair_distances_keep_the_closest_pairs_with_the_same_gradients(box_problem, box_oracle):
    q = 0.5 * (box_problem.start + box_problem.goal)
    d, g = box_oracle.pair_distances(q, 0.2)
    assert len(d) >= 3
    d2, g2 = box_oracle.pair_distances(q, 0.2, keep=2)
    np.testing.assert_array_equal(d2, d[:2])
    np.testing.assert_array_equal(g2, g[:2])
    assert len(box_oracle.pair_distances(q, 0.2, keep=10_000)[0]) == len(d)
    with pytest.raises(ValueError, match="keep must be >= 1"):
        box_oracle.pair_distances(q, 0.2, keep=0)


def test_the_filter_gives_its_last_distances_again_only_for_the_same_q(box_problem, box_oracle):
    f = SafetyFilter(box_oracle, activation=0.2, max_rows=3)
    q = 0.5 * (box_problem.start + box_problem.goal)
    d, g = f.distances(q)
    d_ref, g_ref = box_oracle.pair_distances(q, 0.2, keep=3)
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(g, g_ref)
    assert f.distances(q.copy())[0] is d and f.n_reused == 1
    moved = q + 1e-9
    assert f.distances(moved)[0] is not d and f.n_reused == 1
    np.testing.assert_array_equal(f.distances(moved)[0], box_oracle.pair_distances(moved, 0.2, keep=3)[0])
    f.reset()
    assert f.n_reused == 0 and f.distances(moved)[0] is not d


@pytest.fixture(scope="module")
def kitchen1():
    problem = load_problem("kitchen_panda", 1)
    return problem, DrakeOracle.for_problem(problem, limits=MBM), make_field("cdflow", Scene.from_problem(problem))


def test_the_robust_preset_checks_sparsely_and_its_path_passes_every_sample(kitchen1):
    """The robust preset (every 4th sample while driving) on a plan that needs the connect: the same path as with
    every sample checked, and that path passes the judge's dense check."""
    problem, oracle, field = kitchen1
    assert REACTIVE_PRESETS["robust"]["safety_check_every"] == 4
    sparse = plan(problem, field, solver="osqp", oracle=oracle, **REACTIVE_PRESETS["robust"])
    full = plan(problem, field, solver="osqp", oracle=oracle, **{**REACTIVE_PRESETS["robust"], "safety_check_every": 1})
    assert sparse.success and full.success
    assert sparse.extra["safety_replanned"] is False and "safety_replanned" not in full.extra
    assert sparse.extra["connect_rounds"] >= 1
    np.testing.assert_array_equal(sparse.path, full.path)
    assert oracle.check_path(sparse.path, max_step=DENSE_STEP_RAD).free


def test_a_final_path_that_fails_every_sample_is_planned_again_with_every_sample(kitchen1, monkeypatch):
    """If the final path's steps fail the check at every sample, the plan is made again with ``check_every`` = 1
    (the same planner, so its QP solver's adaptive state carries over and the path is not bit-identical to a fresh
    plan's); the flag says so, and the new path passes every sample."""
    problem, oracle, field = kitchen1
    calls = []
    real = SafetyFilter.path_free

    def first_fails(self, path, which=None):
        calls.append(self.check_every)
        return False if len(calls) == 1 else real(self, path, which)

    monkeypatch.setattr(SafetyFilter, "path_free", first_fails)
    again = plan(problem, field, solver="osqp", oracle=oracle, **REACTIVE_PRESETS["robust"])
    monkeypatch.undo()
    assert calls == [4]  # the replan checks every sample while driving: no second path check
    assert again.extra["safety_replanned"] is True and again.success
    assert oracle.check_path(again.path, max_step=DENSE_STEP_RAD).free


def test_bad_check_every_is_refused_by_name():
    with pytest.raises(ValueError, match="safety_check_every must be an integer >= 1"):
        plan((Q0, Q0 + 0.1), JointSpaceBallField([Q0 + 1], [0.1]), solver="osqp", safety_check_every=0)
    ReactiveOptions(safety_check_every=2)


def _corner_path() -> np.ndarray:
    """An L of ten 0.04 rad steps (joint 1, then joint 2) from ``Q0``: its shortcut cuts the corner."""
    e1, e2 = np.eye(7)[0], np.eye(7)[1]
    leg1 = [Q0 + 0.04 * k * e1 for k in range(6)]
    return np.array(leg1 + [leg1[-1] + 0.04 * k * e2 for k in range(1, 6)])


def test_the_sparse_shortcut_search_checks_its_pick_at_every_sample():
    """A ball on the corner-cutting diagonal at one of the judge's samples that every=4 skips: the sparse search
    picks the diagonal, the check of the pick at every sample refuses it, and the search made again with every
    sample gives the reference's shortcut. Without the ball both give the diagonal, the sparse one with fewer
    samples checked."""
    from cdflow_drake.planners.refine import shortcut_path

    path = _corner_path()
    diagonal, _ = densify(path[[0, -1]], DENSE_STEP_RAD)
    seen = []

    class Counting(BallOracle):
        def in_collision(self, q):
            seen.append(len(np.atleast_2d(q)))
            return super().in_collision(q)

    ball = Counting(JointSpaceBallField([diagonal[2]], [0.2 * DENSE_STEP_RAD]))
    assert not ball.in_collision(densify(path, DENSE_STEP_RAD)[0]).any()
    ref = shortcut_path(path, ball, DENSE_STEP_RAD)
    sparse = shortcut_path(path, ball, DENSE_STEP_RAD, every=4)
    np.testing.assert_array_equal(sparse, ref)
    assert len(ref) > 2 and all(segment_free(ball, a, b, DENSE_STEP_RAD) for a, b in itertools.pairwise(ref))
    far = Counting(JointSpaceBallField([Q0 + 5.0], [0.1]))
    seen.clear()
    full = shortcut_path(path, far, DENSE_STEP_RAD)
    n_full = sum(seen)
    seen.clear()
    np.testing.assert_array_equal(shortcut_path(path, far, DENSE_STEP_RAD, every=4), full)
    assert len(full) == 2 and sum(seen) < n_full


def test_densify_of_one_segment_gives_the_samples_of_the_general_path():
    """``densify``'s one-segment shortcut (the planners' step checks) gives the same samples, bit for bit, as the
    same segment inside a longer path."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        path = Q0 + rng.uniform(-0.3, 0.3, (3, 7))
        step = rng.uniform(0.002, 0.05)
        one, owner_one = densify(path[:2], step)
        many, owner = densify(path, step)
        first = many[owner == 0]
        np.testing.assert_array_equal(one[:-1], first)
        np.testing.assert_array_equal(one[-1], path[1])
        np.testing.assert_array_equal(owner_one, np.append(np.zeros(len(first), dtype=np.int64), 1))
