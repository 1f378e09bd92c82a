"""research.tools.profile and research.tools.scaling on real parts: one short plan profiled, a few field queries timed."""

from __future__ import annotations

import numpy as np
import pytest

import motionbenchmaker_data as mbm
from cdflow_drake.fields import Scene, make_field
from cdflow_drake.limits import MBM
from cdflow_drake.oracle import DrakeOracle
from research.tools import profile, scaling


@pytest.fixture(scope="module")
def box():
    problem = mbm.load_problem("box_panda", 1)
    field = make_field("cdflow", Scene.from_problem(problem))
    field.evaluate(problem.start)
    if field.has_per_link:
        field.evaluate(problem.start, per_link=True)
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    oracle.check_path(np.stack([problem.start, problem.start]))
    return problem, field, oracle


def test_profile_of_a_reactive_plan_adds_up_and_matches_its_timers(box):
    problem, field, oracle = box
    p = profile.profile_case("reactive", "paper", problem, field, "cdflow", oracle, "osqp", unprofiled=False, top=15)
    cats = p.categories_s
    assert set(cats) == set(profile.CATEGORIES) and all(v >= 0 for v in cats.values())
    # the categories are the profiled run's whole wall time
    assert abs(p.profile_total_s - p.profiled_wall_s) <= 0.1 * p.profiled_wall_s
    # ... and agree with the plan's own timers, measured in the same run
    assert p.field_time_s > 0 and abs(cats["field"] - p.field_time_s) <= 0.25 * p.field_time_s + 0.005
    assert abs(cats["check"] - p.check_time_s) <= 0.2 * p.check_time_s + 0.002
    assert cats["solve"] > 0 and cats["build"] > 0
    assert cats["field"] > cats["drake"]  # the paper preset has no Drake rows: only the field guides it
    assert len(p.top) == 15 and [r["self_ms"] for r in p.top] == sorted((r["self_ms"] for r in p.top), reverse=True)
    assert p.calls["FieldEvaluator.links"]["calls"] > 0 and p.calls["verify"]["calls"] == 1
    md = profile.markdown_tables([p], "header")
    assert "| reactive | paper |" in md and "dense check" in md


def test_profile_of_ompl_is_drake_not_field(box):
    pytest.importorskip("ompl")
    problem, _, oracle = box
    p = profile.profile_case(
        "ompl-rrtconnect",
        profile.NO_PRESET,
        problem,
        None,
        "cdflow",
        oracle,
        "osqp",
        time_limit=10.0,
        unprofiled=False,
        top=5,
    )
    assert p.field == "exact" and p.categories_s["field"] == 0.0
    assert p.share("drake") > 0.5  # OMPL's time is Drake's validity checks
    assert abs(p.categories_s["check"] - p.check_time_s) <= 0.2 * p.check_time_s + 0.002


def test_cases_take_presets_only_where_the_planner_has_them():
    assert profile.cases(["reactive", "drake-kto"], ["paper", "robust"]) == [
        ("reactive", "paper"),
        ("reactive", "robust"),
        ("drake-kto", profile.NO_PRESET),
    ]
    with pytest.raises(ValueError, match="valid presets: paper, robust"):
        profile.cases(["trajopt"], ["fast"])


def test_profile_cli_names_the_valid_planners(capsys):
    assert profile.main(["--planner", "rrt", "--out", "unused"]) == 2
    assert "valid planners: reactive, trajopt, drake-kto" in capsys.readouterr().err


def test_scaling_samples_the_point_counts_asked_for_and_times_every_batch(box, tmp_path):
    problem = mbm.load_problem("bookshelf_tall_panda", 1)
    targets = [300, 1000, 3000]
    rows = scaling.query_rows("cdflow", problem, targets, [1, 8], repeats=2, log=lambda *_: None)
    counts = [r.points for r in rows if r.batch == 1]
    assert counts == sorted(counts) and len(set(counts)) == 3  # monotone in the target
    for n, t in zip(counts, targets, strict=True):
        assert abs(n - t) <= 0.05 * t + 10
    for r in rows:
        assert r.median_ms > 0 and r.per_config_us == pytest.approx(1e3 * r.median_ms / r.batch)
    exact = scaling.query_rows("sdf", problem, targets, [1], repeats=2, log=lambda *_: None)
    assert [r.points for r in exact] == [None]  # no points: timed once
    png = scaling.plot_queries(rows + exact, tmp_path / "q.png")
    if png is not None:
        assert png.stat().st_size > 5000
    md = scaling.markdown(
        rows + exact,
        [],
        {
            "scene": "s",
            "machine": "m",
            "load_before": "1",
            "load_after": "1",
            "plan_field": "cdflow",
            "plan_solver": "osqp",
        },
    )
    assert "| sdf | exact |" in md and "| cdflow | " in md


def test_density_for_rejects_a_count_below_one():
    with pytest.raises(ValueError, match="point count must be >= 1"):
        scaling.density_for(mbm.load_problem("box_panda", 1), 0)
