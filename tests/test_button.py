"""cdflow_drake.button (placements, the projection rule, Drake contact) and benchmarks.button (the CLI on a handful
of trials)."""

from __future__ import annotations

import json
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

from benchmarks import button as cli
from benchmarks import tables
from cdflow_drake import button
from cdflow_drake.fields import JointSpaceBallField, make_field
from cdflow_drake.oracle import DrakeOracle


@pytest.fixture(scope="module")
def placements():
    return button.generate_placements(20, seed=3)


@pytest.fixture(scope="module")
def alone():
    return DrakeOracle(())


def test_placements_are_seeded_proportioned_and_touchable(placements, alone):
    again = button.generate_placements(20, seed=3)
    assert [p["center"].tolist() for p in placements] == [p["center"].tolist() for p in again]
    assert Counter(p["category"] for p in placements) == {"regular": 12, "close": 4, "singular": 4}
    assert sorted(p["trial"] for p in placements) == list(range(20))
    for p in placements:
        c = p["center"]
        assert button.in_region(c, p["category"])
        # Drake, the button as obstacle: touching at the target configuration, > 2 cm away at the start
        oracle = DrakeOracle(button.button_scene(c, 0).obstacles)
        at_target = oracle.min_distance(p["target_q"], max_distance=1.0)
        assert abs(at_target.distance[0]) < 1e-3
        assert at_target.robot_body[0] == p["target_body"]
        assert oracle.min_distance(button.HOME_Q, max_distance=1.0).distance[0] > 0.02
        if p["category"] == "close":
            assert p["target_body"] in button.ARM_BODIES
        else:
            assert p["target_body"] in button.EE_BODIES
        if p["category"] == "singular":
            assert np.linalg.norm(c - button.SHOULDER) >= button.SINGULAR_REACH
    # the sphere-obstacle distance equals the point distance to the robot less the radius (panda_link0 aside:
    # it is welded to the world, so Drake never pairs it with an anchored obstacle; it never moves either)
    w = button.Witness(alone)
    moving = tuple(b for b in set(w.body_of.values()) if b != "panda_link0")
    for p in placements[:5]:
        oracle = DrakeOracle(button.button_scene(p["center"], 0).obstacles)
        d_sphere = oracle.min_distance(button.HOME_Q, max_distance=2.0).distance[0]
        d_point = w.nearest(button.HOME_Q, p["center"], moving)[0] - button.BUTTON_RADIUS
        assert d_sphere == pytest.approx(d_point, abs=1e-5)


def test_button_scene_points_on_the_sphere():
    c = np.array([0.5, 0.1, 0.4])
    scene = button.button_scene(c, 32)
    assert scene.points.shape == (32, 3)
    assert np.allclose(np.linalg.norm(scene.points - c, axis=1), button.BUTTON_RADIUS)
    assert np.allclose(scene.points.mean(axis=0), c, atol=2e-3)
    assert np.allclose(button.button_scene(c, 0).points, c[None])
    (sphere,) = scene.obstacles
    assert sphere.radius == button.BUTTON_RADIUS


class _BallOracle:
    """Contact judged by an analytic field instead of Drake: distance = field value (for the projection tests)."""

    def __init__(self, field):
        self.field = field

    def min_distance(self, q, max_distance=1.0):
        v = np.minimum(self.field.evaluate(q).value, max_distance)
        return SimpleNamespace(distance=v, robot_body=["ball"] * len(v))

    def in_collision(self, q):
        return np.zeros(len(np.atleast_2d(q)), dtype=bool)


class _Scaled(JointSpaceBallField):
    """``k * (||q - c|| - r)``: the same zero set, gradient norm ``k`` (``value_too=False``: the true distance
    with a gradient ``k`` times too long, a learned head whose gradient norm is off)."""

    def __init__(self, centers, radii, k, value_too=True):
        super().__init__(centers, radii)
        self.k, self.value_too = k, value_too

    def _evaluate(self, q, per_point):
        r = super()._evaluate(q, per_point)
        r.value, r.grad = (self.k if self.value_too else 1.0) * r.value, self.k * r.grad
        return r


def test_projection_rules_on_analytic_fields():
    center = button.HOME_Q + np.array([0.5, -0.3, 0.2, 0.1, 0.0, 0.2, -0.4])
    ball = JointSpaceBallField([center], [0.2])
    judge = _BallOracle(ball)
    kw = {"contact_tol": 1e-6, "time_limit": 3.0, "max_steps": 50, "max_step": 10.0}
    # a true distance field (unit gradient): one Newton step = one gradient step = exactly onto the zero set
    for rule in ("newton", "gradient"):
        res = button.run_trial(ball, judge, judge, step_rule=rule, **kw)
        assert res["success"] and res["steps"] == 1, (rule, res)
        assert abs(np.linalg.norm(res["q"] - center) - 0.2) < 1e-9
    # gradient norm 0.5: Newton still lands in one step; the plain gradient step contracts by 1 - k^2 per step
    scaled = _Scaled([center], [0.2], 0.5)
    assert button.run_trial(scaled, judge, judge, step_rule="newton", **kw)["steps"] == 1
    slow = button.run_trial(scaled, judge, judge, step_rule="gradient", **kw)
    d0 = np.linalg.norm(button.HOME_Q - center) - 0.2
    expected = int(np.ceil(np.log(1e-6 / d0) / np.log(0.75)))
    assert slow["success"] and abs(slow["steps"] - expected) <= 1
    # the step cap: a 0.1 rad cap needs ceil(d0 / 0.1) steps
    capped = button.run_trial(ball, judge, judge, **{**kw, "max_step": 0.1})
    assert capped["success"] and capped["steps"] == int(np.ceil(d0 / 0.1 - 1e-9))
    # a field that never reaches the set: the step cap ends the trial with a reason
    flat = button.run_trial(ball, judge, judge, **{**kw, "max_step": 1e-3, "max_steps": 5})
    assert not flat["success"] and flat["failure_reason"].startswith("step cap") and flat["steps"] == 5


def test_search_step_picks_the_multiple_nearest_the_zero_level():
    center = button.HOME_Q + np.array([0.5, -0.3, 0.2, 0.1, 0.0, 0.2, -0.4])
    judge = _BallOracle(JointSpaceBallField([center], [0.2]))
    kw = {"contact_tol": 1e-6, "time_limit": 3.0, "max_steps": 60, "max_step": 10.0}
    # gradient 2x too long: each Newton step covers half the distance (about 20 steps to 1e-6); the search tries
    # twice the Newton step too, which lands on the zero set: one step
    steep = _Scaled([center], [0.2], 2.0, value_too=False)
    newton = button.run_trial(steep, judge, judge, step_rule="newton", **kw)
    assert newton["success"] and newton["steps"] >= 15
    found = button.run_trial(steep, judge, judge, step_rule="search", **kw)
    assert found["success"] and found["steps"] == 1, found
    assert abs(np.linalg.norm(found["q"] - center) - 0.2) < 1e-9
    # a true distance field: the Newton step itself (scale 1) is exact
    ball = JointSpaceBallField([center], [0.2])
    assert button.run_trial(ball, judge, judge, step_rule="search", **kw)["steps"] == 1
    # non-finite values are never chosen; all non-finite: the Newton step
    from cdflow_drake.limits import DATASHEET

    class _NanBeyond(JointSpaceBallField):
        def _evaluate(self, q, per_point):
            r = super()._evaluate(q, per_point)
            r.value = np.where(np.linalg.norm(q - button.HOME_Q, axis=1) > 0.3, np.nan, r.value)
            return r

    q, dq = button.HOME_Q.copy(), np.full(7, 0.1)  # scales 0.25..2: |s dq| = 0.066..0.53 rad
    step, t = button.search_step(_NanBeyond([center], [0.2]), q, dq, 0.0, DATASHEET)
    assert np.linalg.norm(step) <= 0.3 and t >= 0
    dq = np.full(7, 1.0)
    step, _ = button.search_step(_NanBeyond([center], [0.2]), q, dq, 0.0, DATASHEET)
    np.testing.assert_array_equal(step, dq)
    assert cli.describe_options({"step": "search", "zero_level": "field"}) == "--step search --zero-level field"
    assert cli.describe_options({"step": "newton", "zero_level": "0"}) == ""


def test_creep_reaches_contact_a_conservative_field_stops_short_of():
    """A field whose zero set is 0.1 rad short of the true contact (a conservative learned field): the paper's
    projection converges onto it and never touches; the guarded approach steps on along -grad (0.02 rad
    each) and touches after about 0.1 / 0.02 more steps."""
    center = button.HOME_Q + np.array([0.5, -0.3, 0.2, 0.1, 0.0, 0.2, -0.4])
    truth = JointSpaceBallField([center], [0.2])
    short = JointSpaceBallField([center], [0.3])
    judge = _BallOracle(truth)
    kw = {"contact_tol": 1e-3, "time_limit": 3.0, "max_steps": 30, "max_step": 10.0}
    plain = button.run_trial(short, judge, judge, **kw)
    assert not plain["success"] and plain["failure_reason"].startswith("step cap")
    guarded = button.run_trial(short, judge, judge, creep=0.02, **kw)
    assert guarded["success"], guarded["failure_reason"]
    assert 1 + 4 <= guarded["steps"] <= 1 + 6
    # its calibrated zero level (the value it takes on the true zero set, -0.1 rad): one step onto contact
    aimed = button.run_trial(short, judge, judge, zero_level=-0.1, **kw)
    assert aimed["success"] and aimed["steps"] == 1, aimed


class _Proposing(JointSpaceBallField):
    """A ball field that also returns fixed candidate configurations, as a Monte-Carlo field returns its samples."""

    def __init__(self, centers, radii, candidates):
        super().__init__(centers, radii)
        self.candidates = np.asarray(candidates, dtype=np.float64)

    def _evaluate(self, q, per_point):
        r = super()._evaluate(q, per_point)
        r.samples = np.broadcast_to(self.candidates, (len(q), *self.candidates.shape))
        return r


def test_verify_samples_jumps_to_the_nearest_touching_candidate():
    """Sample-and-verify: of three candidates, one misses, one touches far away, one touches near; the trial goes
    to the near one in one step (the field alone, a gradient field stopping short, never gets there)."""
    center = button.HOME_Q + np.array([0.5, -0.3, 0.2, 0.1, 0.0, 0.2, -0.4])
    truth = JointSpaceBallField([center], [0.2])
    u = (button.HOME_Q - center) / np.linalg.norm(button.HOME_Q - center)
    v = np.roll(u, 1) - (np.roll(u, 1) @ u) * u
    v /= np.linalg.norm(v)
    near, far, miss = center + 0.2 * u, center + 0.2 * v, center + 0.5 * u
    short = _Proposing([center], [0.3], [miss, far, near])
    judge = _BallOracle(truth)
    kw = {"contact_tol": 1e-3, "time_limit": 3.0, "max_steps": 30, "max_step": 10.0}
    assert not button.run_trial(short, judge, judge, **kw)["success"]
    res = button.run_trial(short, judge, judge, verify_samples=True, **kw)
    assert res["success"] and res["steps"] == 1
    np.testing.assert_array_equal(res["q"], near)
    assert button.touching_sample(judge, judge, button.HOME_Q, np.array([miss]), 1e-3) is None


def test_verify_samples_with_cdflow_mc_on_a_real_placement(placements, alone):
    """The shipped CDFlow's samples, checked by Drake: regular placements touched free of self-collision.

    (Of the first four regular placements at least one must succeed in 20 steps, and every success must hold up;
    the step cap decides, not the wall clock.)"""
    n_ok = 0
    for p in [p for p in placements if p["category"] == "regular"][:4]:
        scene = button.button_scene(p["center"])
        oracle = DrakeOracle(scene.obstacles)
        res = button.run_trial(
            make_field("cdflow-mc", scene), oracle, alone, verify_samples=True, max_steps=20, time_limit=600.0
        )
        if res["success"]:
            n_ok += 1
            d = oracle.min_distance(res["q"], max_distance=1.0).distance[0]
            assert d <= 0.005 and not alone.in_collision(res["q"])[0]
    assert n_ok >= 1


def test_sdf_ee_trials_make_contact_verified_by_drake(placements, alone):
    chosen = [p for p in placements if p["category"] == "regular"][:4]
    n_ok = 0
    for p in chosen:
        scene = button.button_scene(p["center"])
        oracle = DrakeOracle(scene.obstacles)
        res = button.run_trial(make_field("sdf-ee", scene), oracle, alone)
        if res["success"]:
            n_ok += 1
            d = oracle.min_distance(res["q"], max_distance=1.0).distance[0]
            assert d <= 0.005 and d == pytest.approx(res["contact_distance_m"])
            assert res["steps"] >= 1 and res["query_time_ms"] > 0 and not res["self_collision"]
        else:
            assert res["failure_reason"]
    assert n_ok >= 3  # regular placements are easy for the end effector
    # a 1 ms time limit stops a trial before contact
    p = chosen[0]
    scene = button.button_scene(p["center"])
    res = button.run_trial(make_field("sdf-ee", scene), DrakeOracle(scene.obstacles), alone, time_limit=1e-9)
    assert not res["success"] and res["failure_reason"].startswith("timeout")


def test_self_margin_turns_a_self_colliding_contact_into_a_success(alone):
    """A close placement (trial 7 of the 1000, seed 0) that sdf-ee touches with its hand folded into the arm: the
    paper's projection ends in self-collision (a failure); with the self-distance correction of every step the
    contact is made free of self-collision, as Drake checks."""
    scene = button.button_scene(np.array([0.05933184289884718, -0.01917598261812066, 0.41798077667195765]))
    oracle, field = DrakeOracle(scene.obstacles), make_field("sdf-ee", scene)
    plain = button.run_trial(field, oracle, alone)
    assert not plain["success"] and plain["self_collision"] and "self-collision" in plain["failure_reason"]
    safe = button.run_trial(field, oracle, alone, self_margin=0.005)
    assert safe["success"] and not safe["self_collision"] and safe["steps"] <= 10
    assert not alone.in_collision(safe["q"])[0] and oracle.min_distance(safe["q"]).distance[0] <= 0.005


def test_self_safe_step_keeps_the_margin_and_leaves_free_steps_alone(alone):
    from cdflow_drake.limits import DATASHEET

    free = np.array([0.01, -0.02, 0.0, 0.01, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(button.self_safe_step(alone, button.HOME_Q, free, 0.005, DATASHEET), free)
    # a random step (seeded) that ends in self-collision
    rng = np.random.default_rng(0)
    q0 = button.HOME_Q.copy()
    bad = None
    for _ in range(500):
        dq = rng.uniform(-1.5, 1.5, 7)
        if alone.in_collision(DATASHEET.clip(q0 + dq))[0]:
            bad = dq
            break
    assert bad is not None
    u = button.self_safe_step(alone, q0, bad, 0.005, DATASHEET)
    assert not alone.in_collision(DATASHEET.clip(q0 + u))[0]
    assert np.linalg.norm(u) > 0


def test_self_safe_step_rows_keep_the_linearised_margin(alone):
    """The correction is the planners' step over the safety filter's rows: at the corrected step every self pair's
    linearised distance (at ``q``) keeps the margin, and the change is the least one (no pair active: none)."""
    from cdflow_drake.limits import DATASHEET
    from cdflow_drake.planners.rows import StepContext
    from cdflow_drake.planners.safety import SafetyFilter

    rng = np.random.default_rng(0)
    for _ in range(200):
        q = DATASHEET.clip(button.HOME_Q + rng.uniform(-1.0, 1.0, 7))
        d, _ = alone.pair_distances(q, 0.05, include_self=True)
        if len(d) and not alone.in_collision(q)[0]:
            break
    else:
        pytest.fail("no configuration with a self pair within 5 cm")
    ctx = StepContext(dt=1.0, lb=DATASHEET.lower - q, ub=DATASHEET.upper - q, relax_fraction=None)
    A, b = SafetyFilter(alone, margin=0.005, activation=0.05, max_rows=None).rows(q, ctx)
    dq = -(d[0] + 0.02) * A[0] / float(A[0] @ A[0])  # into the closest pair: linearised distance -2 cm
    assert A[0] @ dq < b[0] - 0.01
    u = button.self_safe_step(alone, q, dq, 0.005, DATASHEET, halvings=0)
    assert np.all(A @ u >= b - 1e-5)


def test_button_cli_refuses_a_self_margin_beyond_the_activation(capsys):
    assert cli.main(["--fields", "sdf-ee", "--trials", "1", "--self-margin", "0.05", "--no-progress"]) == 2
    assert "--self-margin must be below 0.05 m" in capsys.readouterr().err


def test_button_cli_small_run_and_resume(tmp_path, capsys):
    out = tmp_path / "b"
    args = ["--fields", "sdf-ee", "--trials", "6", "--seed", "3", "--out", str(out), "--workers", "0", "--no-progress"]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    rows = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    assert sorted(r["trial"] for r in rows) == list(range(6))
    assert all(tuple(r) == cli.TRIAL_KEYS and r["field"] == "sdf-ee" for r in rows)
    assert "Table I" in printed and "SDF-based (EE only)" in printed and "Query Time (ms)" in printed
    assert "(6 placements, --zero-level field)" in printed  # the default options only: the calibrated zero level
    assert cli.describe_options({"self_margin": 0.005, "mc_samples": 512, "verify_samples": True, "creep": 0}) == (
        "--self-margin 0.005 --mc-samples 512 --verify-samples"
    )
    for name in ("table1.csv", "table1_by_category.csv", "placements.csv", "run.json", "table1.png"):
        assert (out / name).is_file()
    assert {"benchmarks.button", "cdflow_drake.fields.sdf"} <= set(
        json.loads((out / "run.json").read_text())["modules"]
    )
    assert (out / "table1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len((out / "placements.csv").read_text().splitlines()) == 7
    # resume: nothing left to run, no new lines
    assert cli.main([*args, "--resume", "--quiet"]) == 0
    assert len((out / "trials.jsonl").read_text().splitlines()) == 6
    err = capsys.readouterr().err
    assert "6 trials done, 0 to run" in err
    # a different placement seed cannot resume this run
    assert cli.main([*args[:-5], "--seed", "4", "--out", str(out), "--resume", "--workers", "0"]) == 2
    assert "differ" in capsys.readouterr().err
    # nor can sample-and-verify or another sample count
    assert cli.main([*args, "--resume", "--verify-samples"]) == 2
    assert "verify_samples: False" in capsys.readouterr().err
    assert cli.main([*args, "--resume", "--mc-samples", "64"]) == 2
    assert "mc_samples: None" in capsys.readouterr().err
    # a run made before these options existed (no key in run.json) resumes as it was made
    doc = json.loads((out / "run.json").read_text())
    del doc["config"]["verify_samples"], doc["config"]["mc_samples"]
    (out / "run.json").write_text(json.dumps(doc))
    assert cli.main([*args, "--resume", "--quiet"]) == 0
    assert cli.main([*args, "--resume", "--verify-samples"]) == 2


def test_button_cli_errors(tmp_path, capsys):
    assert cli.main(["--fields", "nerf", "--out", str(tmp_path)]) == 2
    assert "valid fields: sdf, sdf-ee, cdf, cdflow, cdflow-mc" in capsys.readouterr().err
    assert cli.main(["--step", "leap", "--out", str(tmp_path)]) == 2
    assert "valid: newton, gradient" in capsys.readouterr().err
    assert cli.main(["--mc-samples", "0", "--out", str(tmp_path)]) == 2
    assert "--mc-samples must be >= 1" in capsys.readouterr().err


def test_table1_from_synthetic_rows():
    rows = []
    for t in range(10):
        for f, ok in (("sdf-ee", t < 4), ("cdflow", t < 9)):
            rows.append({"field": f, "trial": t, "category": "close" if t < 5 else "regular", "success": ok,
                         "steps": 2 if ok else 0, "query_time_ms": 1.0 if f == "cdflow" else 2.0, "time_s": 0.1,
                         "failure_reason": None if ok else "timeout: no contact"})  # fmt: skip
    text, out, ctext, cat = tables.table1(rows)
    lines = text.splitlines()
    assert "10 placements" in lines[0]
    assert lines[3].split()[-4:] == ["40.0%", "2.00", "2.000", "10"]
    assert lines[4].startswith("CDFlow") and lines[4].split()[-4:] == ["90.0%", "2.00", "1.000", "10"]
    assert out[0]["field"] == "sdf-ee" and out[0]["timeouts"] == 6
    assert {(c["field"], c["category"]) for c in cat} == {
        (f, c) for f in ("sdf-ee", "cdflow") for c in ("close", "regular")
    }
    assert "close" in ctext
