"""The trajectory optimiser's robust mode: reactive seed, exact rows at the dense check's collisions (real MBM
scenes, Drake-verified), and its pieces (path resampling, colliding stretches, the exact clearance field)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cdflow_drake.fields import JointSpaceBallField
from cdflow_drake.planners import TRAJOPT_PRESETS, FieldOracle, TrajoptOptions, TrajoptPlanner, plan
from cdflow_drake.planners.refine import (
    ExactClearance,
    coarse_to_fine,
    colliding_samples,
    knots_on_polyline,
    resample_path,
    resample_steps,
    segment_free,
    shortcut_path,
)


def _case(set_name: str, index: int, field_name: str | None = None):
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from motionbenchmaker_data import load_problem

    problem = load_problem(set_name, index)
    field = None if field_name is None else make_field(field_name, Scene.from_problem(problem))
    return problem, DrakeOracle.for_problem(problem, limits=MBM), field


@pytest.fixture(scope="module")
def box4():
    return _case("box_panda", 4)


def blind_field() -> JointSpaceBallField:
    """A field that knows nothing of the scene: one tiny ball far from every path here."""
    return JointSpaceBallField([[2.8, 1.7, 2.8, -0.1, 2.8, 3.7, 2.8]], [0.01])


# ----------------------------------------------------------------------------------------------- pieces
def test_resample_path_spaces_knots_evenly_by_arc_length():
    e0, e1 = np.eye(7)[0], np.eye(7)[1]
    path = np.stack([np.zeros(7), e0, e0, e0 + e1])  # an L of two unit legs, with a repeated point
    out = resample_path(path, 5)
    np.testing.assert_allclose(out, np.stack([0 * e0, 0.5 * e0, e0, e0 + 0.5 * e1, e0 + e1]), atol=1e-12)
    np.testing.assert_allclose(resample_path(path[:1].repeat(3, 0), 4), np.zeros((4, 7)))
    with pytest.raises(ValueError, match="need n >= 2 knots"):
        resample_path(path, 1)


def test_knots_on_polyline_keep_every_vertex():
    e0, e1 = np.eye(7)[0], np.eye(7)[1]
    poly = np.stack([np.zeros(7), e0, e0 + 3 * e1])  # legs of length 1 and 3: 8 segments split 2 + 6
    knots = knots_on_polyline(poly, 9)
    assert knots.shape == (9, 7)
    np.testing.assert_allclose(knots[[0, 2, 8]], poly)
    np.testing.assert_allclose(np.linalg.norm(np.diff(knots, axis=0), axis=1), [0.5] * 8)
    with pytest.raises(ValueError, match="cannot hold"):
        knots_on_polyline(poly, 2)


def test_resample_steps_cuts_each_segment_into_the_fewest_admissible_steps():
    e0, e1 = np.eye(7)[0], np.eye(7)[1]
    poly = np.stack([np.zeros(7), 0.1 * e0, 0.1 * e0 + 0.25 * e1])
    out = resample_steps(poly, 0.04)  # 0.1 rad: 3 steps; 0.25 rad: 7 steps
    assert out.shape == (11, 7)
    np.testing.assert_allclose(out[[0, 3, 10]], poly, atol=1e-15)
    assert np.max(np.abs(np.diff(out, axis=0))) <= 0.04 + 1e-12
    np.testing.assert_allclose(resample_steps(poly, 1.0), poly)  # every segment within one step: unchanged
    per_joint = np.full(7, 0.04)
    per_joint[0] = 0.1
    assert len(resample_steps(poly, per_joint)) == 1 + 1 + 7
    with pytest.raises(ValueError, match="must be > 0"):
        resample_steps(poly, 0.0)


def test_reactive_shortcut_shortens_a_robust_plan_and_stays_drake_free(box4):
    """The robust preset with ``shortcut``: the same drive, then Drake-checked shortcuts; shorter, still free under
    the judge's dense check, admissible steps; without an oracle a clear error. (Escapes first, ``plain_drives=0``:
    the drive wanders, so there is much to cut; the preset's connect-first path is already within 5 %.)"""
    from cdflow_drake.planners import REACTIVE_PRESETS
    from cdflow_drake.planners.reactive import ReactivePlanner

    problem, oracle, _ = box4
    field = blind_field()
    out = {}
    for shortcut in (False, True):
        planner = ReactivePlanner(field, "osqp", **{**REACTIVE_PRESETS["robust"], "shortcut": shortcut, "plain_drives": 0})
        out[shortcut] = planner.plan(problem.start, problem.goal, oracle=oracle)
    plain, short = out[False], out[True]
    assert plain.success and short.success

    def length(path):
        return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())

    assert short.extra["length_before_shortcut_rad"] == pytest.approx(length(plain.path), rel=1e-9)
    assert length(short.path) < 0.95 * length(plain.path)
    np.testing.assert_allclose(short.path[[0, -1]], plain.path[[0, -1]])
    assert short.steps == plain.steps > len(short.path) - 1  # Opt Steps: the control steps solved, not the vertices
    assert np.max(np.abs(np.diff(short.path, axis=0))) <= planner.opt.dt * 2.0 + 1e-9  # dt u_max per joint
    from cdflow_drake.planners.result import DENSE_STEP_RAD

    assert oracle.check_path(short.path, max_step=DENSE_STEP_RAD).free  # at the judge's own samples
    with pytest.raises(ValueError, match="shortcut=True checks the shortcuts with Drake"):
        ReactivePlanner(field, "osqp", shortcut=True).plan(problem.start, problem.goal)


def test_segment_checks_go_coarse_to_fine_and_give_the_in_order_answer(box4):
    """``coarse_to_fine`` covers 1..n-1 once, the stride first; ``segment_free`` answers as the in-order check of every
    sample (Drake, box_panda/0004) and finds a collision after a fraction of the samples."""
    from cdflow_drake.oracle import densify

    for n in (1, 2, 3, 33, 34, 601):
        batches = coarse_to_fine(n, 32)
        flat = np.concatenate(batches) if batches else np.array([], dtype=int)
        assert sorted(flat.tolist()) == list(range(1, n))
    assert coarse_to_fine(601, 32)[0].tolist() == [*range(32, 601, 32), 600]
    problem, oracle, _ = box4

    class Counting:
        def __init__(self):
            self.n = 0

        def in_collision(self, q):
            self.n += len(q)
            return oracle.in_collision(q)

    rng = np.random.default_rng(3)
    ends = [(problem.start, problem.goal)] + [(problem.start, problem.start + rng.uniform(-1, 1, 7)) for _ in range(6)]
    colliding = 0
    for q0, q1 in ends:
        dense, _ = densify(np.stack([q0, q1]), 0.005)
        in_order = not oracle.in_collision(dense[1:]).any()
        counter = Counting()
        assert segment_free(counter, q0, q1, 0.005) == in_order
        if in_order:
            assert counter.n == len(dense) - 1  # a free segment: every sample, once
        else:
            colliding += 1
            assert counter.n < 0.25 * len(dense)
    assert colliding >= 2


def test_shortcut_steps_are_checked_at_the_judges_samples(box4):
    """``shortcut_steps`` accepts a shortcut only if its cut steps pass at the samples the judge takes of them: a
    counting oracle sees every sample of the returned shortcut steps, and the result passes the judge's check."""
    from cdflow_drake.oracle import densify
    from cdflow_drake.planners.refine import shortcut_steps
    from cdflow_drake.planners.result import DENSE_STEP_RAD

    problem, oracle, _ = box4
    seen = []

    class Recording:
        def in_collision(self, q):
            seen.append(np.array(q, copy=True))
            return oracle.in_collision(q)

    rng = np.random.default_rng(1)
    path = problem.start + np.cumsum(rng.uniform(-0.03, 0.03, (40, 7)), axis=0)
    path[0] = problem.start
    assert not oracle.in_collision(densify(path, DENSE_STEP_RAD)[0]).any()
    out = shortcut_steps(path, Recording(), 0.16, DENSE_STEP_RAD)
    assert len(out) < len(path) and np.max(np.abs(np.diff(out, axis=0))) <= 0.16 + 1e-9
    np.testing.assert_allclose(out[[0, -1]], path[[0, -1]])
    judged = densify(out, DENSE_STEP_RAD)[0]
    checked = np.vstack(seen)
    # every judge sample of the output was checked (or is an input vertex, free by assumption)
    missing = [q for q in judged if not (np.abs(checked - q).max(axis=1) < 1e-12).any()
               and not (np.abs(path - q).max(axis=1) < 1e-12).any()]
    assert not missing
    assert oracle.check_path(out, max_step=DENSE_STEP_RAD).free


def test_shortcut_path_keeps_the_ends_and_checks_every_segment(box4):
    problem, oracle, _ = box4
    rng = np.random.default_rng(0)
    # a free zigzag near the start: 30 small steps
    path = problem.start + np.cumsum(rng.uniform(-0.01, 0.01, (30, 7)), axis=0)
    path[0] = problem.start
    assert not oracle.in_collision(path).any()
    out = shortcut_path(path, oracle)
    assert 2 <= len(out) < len(path)
    np.testing.assert_allclose(out[[0, -1]], path[[0, -1]])
    assert all(segment_free(oracle, a, b) for a, b in itertools.pairwise(out))
    line = np.linspace(problem.start, problem.goal, 3)  # the straight line collides: kept vertex by vertex
    assert not segment_free(oracle, problem.start, problem.goal)
    np.testing.assert_allclose(shortcut_path(line, oracle), line)


def test_colliding_samples_are_in_collision_and_on_their_segments(box4):
    problem, oracle, _ = box4
    path = np.linspace(problem.start, problem.goal, 8)
    col = colliding_samples(path, oracle)
    assert col.n_colliding > 0 and len(col.weights) >= 1
    np.testing.assert_allclose(col.weights.sum(axis=1), 1.0)
    for w in col.weights:  # weight on one segment's two knots only
        nz = np.flatnonzero(w)
        assert len(nz) <= 2 and (len(nz) == 1 or nz[1] == nz[0] + 1)
    q = col.weights @ path
    assert oracle.in_collision(q).all()
    assert np.all(np.diff(col.tau) >= 0) and col.tau.min() >= 0 and col.tau.max() <= 1
    free = colliding_samples(np.stack([problem.start, problem.start + 0.01]), oracle)
    assert free.n_colliding == 0 and free.weights.shape == (0, 2)


def test_exact_clearance_matches_the_oracle_and_finite_differences(box4):
    problem, oracle, _ = box4
    field = ExactClearance(oracle)
    q = np.stack([problem.start, 0.5 * (problem.start + problem.goal)])
    r = field.evaluate(q)
    ref = oracle.min_distance(q, max_distance=0.1, include_self=True)
    np.testing.assert_allclose(r.value, ref.distance)
    h = 1e-6
    q0 = problem.start
    fd = np.array([(field(q0 + h * e)[0] - field(q0 - h * e)[0]) / (2 * h) for e in np.eye(7)])
    np.testing.assert_allclose(r.grad[0], fd, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="DrakeOracle"):
        ExactClearance(FieldOracle(blind_field()))


# ----------------------------------------------------------------------------------------------- planner
@pytest.mark.parametrize("solver", ["osqp", "ipopt"])
def test_exact_rows_alone_clear_the_collisions_drake_verified(box4, solver):
    """box_panda/0004 with a field that knows nothing of the box: the knots stay on the straight line, which
    collides; the exact rows placed where the dense check collides move the path out, Drake-verified."""
    problem, oracle, _ = box4
    kw = dict(n_knots=12, tol_du=1e-2, max_iter=50)
    blind = plan(problem, blind_field(), solver=solver, planner="trajopt", oracle=oracle, **kw)
    assert not blind.collision_free and blind.extra["n_exact_rows"] == 0
    r = plan(problem, blind_field(), solver=solver, planner="trajopt", oracle=oracle, exact_rounds=8, **kw)
    assert r.success, (r.failure_reason, r.extra["rounds"])
    assert r.verified_by == "drake" and r.collision_free and r.track_error_rad == 0.0
    assert r.extra["n_exact_rows"] > 0 and r.extra["exact_time_s"] > 0
    assert r.extra["rounds"][-1][1] == 0  # the last check found no collision
    assert r.field_time_s >= r.extra["exact_time_s"]


def test_robust_trajopt_with_cdflow_and_a_shared_seed():
    """box_panda/0001 with the shipped CDFlow: seeded by the robust reactive planner; a second solver given the same
    seed cache (as the benchmark gives the solvers of one problem) reuses that seed run and reports its time."""
    problem, oracle, field = _case("box_panda", 1, "cdflow")
    seeds: dict = {}
    a = plan(problem, field, solver="osqp", planner="trajopt", oracle=oracle, seed_cache=seeds,
             **TRAJOPT_PRESETS["robust"])
    assert a.success, (a.failure_reason, a.extra)
    assert a.verified_by == "drake" and a.extra["seed_success"] and not a.extra["seed_reused"]
    assert a.plan_time_s >= a.extra["seed_time_s"] > 0
    assert 2 <= a.extra["seed_shortcut_vertices"] <= a.extra["seed_steps"] + 1  # the seed's vertices, shortcut
    assert a.extra["seed_knots_free"] and 2 <= a.extra["seed_shortcut_vertices"] <= len(a.path)
    assert a.extra["trust_accepted"] >= 1 and a.extra["length_rad"] <= a.extra["init_length_rad"] + 1e-9
    b = plan(problem, field, solver="qpoases", planner="trajopt", oracle=oracle, seed_cache=seeds,
             **TRAJOPT_PRESETS["robust"])
    assert b.extra["seed_reused"] and b.extra["seed_time_s"] == a.extra["seed_time_s"]
    assert b.plan_time_s >= b.extra["seed_time_s"]
    assert len(seeds) == 1
    c = plan(problem, field, solver="qpoases", planner="trajopt", oracle=oracle, **TRAJOPT_PRESETS["robust"])
    assert not c.extra["seed_reused"]  # no cache: no module-wide reuse


def test_trajopt_takes_its_seed_from_a_planner_passed_in():
    """Any planner can seed the knots: here the paper-preset reactive planner (the field alone, no safety filter),
    which gets stuck on box_panda/0001; its path's end and the straight line to the goal become the knots."""
    from cdflow_drake.planners import ReactivePlanner

    problem, oracle, field = _case("box_panda", 1, "cdflow")
    seed = ReactivePlanner(field, "osqp")
    alone = seed.plan(problem.start, problem.goal, oracle)
    opts = {**TRAJOPT_PRESETS["robust"], "max_iter": 2, "exact_rounds": 0}
    r = TrajoptPlanner(field, "osqp", TrajoptOptions(**opts), seed_planner=seed).plan(problem.start, problem.goal, oracle)
    assert not alone.success
    assert r.extra["seed_steps"] == alone.steps and not r.extra["seed_success"]
    assert r.extra["seed_shortcut_vertices"] == 0  # an unverified seed is resampled, not shortcut


def test_trust_region_is_anytime_at_the_time_limit():
    """One iteration per solve and endless rounds: the optimiser runs into the time limit and, with a verified
    seed, returns the last accepted knots (which pass the dense check) within the limit, not a timeout."""
    problem, oracle, field = _case("box_panda", 1, "cdflow")
    opts = {**TRAJOPT_PRESETS["robust"], "max_iter": 1, "tol_du": 1e-14, "exact_rounds": 100_000, "time_limit_s": 15.0}
    r = plan(problem, field, solver="ipopt", planner="trajopt", oracle=oracle, **opts)
    assert r.success, (r.failure_reason, r.extra.get("rounds"))
    assert r.extra["stopped_by_time"] and r.extra["seed_knots_free"]
    assert r.plan_time_s <= 15.0
    assert len(r.extra["rounds"]) > 1


def test_robust_options_need_a_drake_oracle_and_valid_names():
    field = blind_field()
    start, goal = np.zeros(7), np.full(7, 0.1)
    for kw in ({"init_path": "reactive"}, {"exact_rounds": 2}):
        with pytest.raises(ValueError, match="need a DrakeOracle"):
            TrajoptPlanner(field, "osqp", **kw).plan(start, goal, oracle=FieldOracle(field))
    with pytest.raises(ValueError, match="valid: line, reactive"):
        TrajoptPlanner(field, "osqp", init_path="rrt")
    with pytest.raises(ValueError, match="valid solvers"):
        TrajoptPlanner(field, "osqp", seed_solver="gurobi")
    with pytest.raises(ValueError, match="exact_rounds must be >= 0"):
        TrajoptPlanner(field, "osqp", exact_rounds=-1)
    assert TRAJOPT_PRESETS["paper"] == {}
    for opts in TRAJOPT_PRESETS.values():
        TrajoptOptions(**opts)


def test_tol_du_stops_earlier_with_the_same_answer():
    """The known-answer ball problem of test_planners: a looser stationarity tolerance ends sooner, still around."""
    from test_planners import AROUND, GOAL, START, ball_field, deviation_from_line

    field = ball_field()
    tight = plan((START, GOAL), field, solver="osqp", planner="trajopt", oracle=FieldOracle(field))
    loose = plan((START, GOAL), field, solver="osqp", planner="trajopt", oracle=FieldOracle(field), tol_du=1e-2)
    assert tight.success and loose.success
    assert loose.steps <= tight.steps
    assert deviation_from_line(loose.path) > AROUND
    np.testing.assert_allclose(loose.path, tight.path, atol=0.05)


def test_the_benchmark_gives_each_unit_a_fresh_seed_cache():
    from benchmarks.mbm import shared_options

    a, b = shared_options("trajopt"), shared_options("trajopt")
    assert a == {"seed_cache": {}} and a["seed_cache"] is not b["seed_cache"]
    assert shared_options("reactive") == {} and shared_options("drake-kto") == {}
