"""cdflow_drake.metrics: which runs each metric averages over, the orders, the per-set and step-time rows."""

from __future__ import annotations

import math

import pytest

from cdflow_drake import metrics


def _row(index, solver="osqp", field="cdflow", success=True, track=0.0, steps=10, **extra) -> dict:
    return {
        "set": "box_panda" if index <= 2 else "cage_panda",
        "index": index,
        "planner": "reactive",
        "solver": solver,
        "field": field,
        "success": success,
        "reached_goal": success or track < 0.1,
        "collision_free": success,
        "track_error_rad": track,
        "opt_steps": steps,
        "plan_time_s": 0.1 * index,
        "field_time_s": 0.01,
        "failure_reason": None if success else "stuck",
        **extra,
    }


def test_cell_stats_track_and_steps_over_all_runs_and_over_successes():
    rows = [_row(1, track=0.0, steps=10), _row(2, success=False, track=0.5, steps=30), _row(3, track=float("nan"))]
    s = metrics.cell_stats(rows)
    assert s["n"] == 3 and s["success_pct"] == pytest.approx(200 / 3)
    assert s["track_rad"] == pytest.approx(0.25)  # all runs; the NaN is skipped
    assert s["opt_steps"] == pytest.approx(50 / 3)  # all runs
    assert s["track_success_rad"] == 0.0 and s["steps_success"] == 10.0  # the successful runs only
    assert s["reached_pct"] == pytest.approx(200 / 3) and s["collision_free_pct"] == pytest.approx(200 / 3)
    assert s["plan_time_median_s"] == pytest.approx(0.2) and s["errors"] == 0
    empty = metrics.cell_stats([])
    assert empty["n"] == 0 and empty["success_pct"] is None and empty["track_rad"] is None


def test_orders_summary_and_per_set_rows():
    assert metrics.order({"zz", "cdflow", "none", "aa"}, metrics.FIELD_ORDER) == ["none", "cdflow", "aa", "zz"]
    rows = [_row(i, solver=s, field=f) for i in (1, 2, 3) for s in ("osqp", "ipopt") for f in ("cdflow", "sdf")]
    summ = metrics.summary(rows)
    assert [(r["solver"], r["field"]) for r in summ] == [
        ("ipopt", "sdf"),
        ("ipopt", "cdflow"),
        ("osqp", "sdf"),
        ("osqp", "cdflow"),
    ]
    per_set = metrics.per_set_stats(rows)
    assert [(r["field"], r["set"], r["solver"], r["n"]) for r in per_set[:4]] == [
        ("sdf", "box_panda", "ipopt", 2),
        ("sdf", "box_panda", "osqp", 2),
        ("sdf", "cage_panda", "ipopt", 1),
        ("sdf", "cage_panda", "osqp", 1),
    ]
    assert len(per_set) == 8


def test_step_times_leave_out_runs_without_solver_time_or_steps():
    rows = [_row(1, solver_time_s=0.2, steps=100), _row(2, solver_time_s=0.4, steps=100), _row(3, steps=50)]
    rows.append(_row(4, solver_time_s=1.0, steps=0))
    assert metrics.step_ms(rows[0]) == pytest.approx(2.0) and metrics.step_ms(rows[2]) is None
    (s,) = metrics.step_time_stats(rows)
    assert s["n"] == 2 and s["step_ms_median"] == pytest.approx(3.0) and s["step_ms_mean"] == pytest.approx(3.0)


def test_button_steps_over_successes_and_the_exact_reference():
    rows = [
        {"field": "cdflow", "trial": 0, "category": "regular", "success": True, "steps": 4, "query_time_ms": 1.0},
        {
            "field": "cdflow",
            "trial": 1,
            "category": "close",
            "success": False,
            "steps": 100,
            "query_time_ms": 3.0,
            "failure_reason": "timeout",
        },
    ]
    per_field, per_cat = metrics.button_summary(rows)
    (s,) = per_field
    assert s["success_pct"] == 50.0 and s["avg_steps"] == 4.0 and s["avg_steps_all"] == 52.0
    assert s["query_time_ms"] == 2.0 and s["timeouts"] == 1
    assert [(r["category"], r["n"]) for r in per_cat] == [("close", 1), ("regular", 1)]
    exact = [
        {
            "category": "regular",
            "d_exact": 2.0,
            "contact_mm_exact": 1.0,
            "self_collision_exact": False,
            "cdf_start": 0.5,
            "cdf_step1_contact": True,
        },
        {
            "category": "regular",
            "d_exact": 0.5,
            "contact_mm_exact": 9.0,
            "self_collision_exact": False,
            "cdf_start": 0.1,
            "cdf_step1_contact": False,
        },
    ]
    assert metrics.exact_success(exact[0], 0.005) and not metrics.exact_success(exact[1], 0.005)
    regular, total = metrics.exact_reference_stats(exact, ["cdf"], 0.005, 1.5)
    assert regular["category"] == "regular" and total["category"] == "all" and total["n"] == 2
    assert total["d* > 1 rad %"] == 50.0 and total["d* > 1.5 rad %"] == 50.0 and total["exact succ. %"] == 50.0
    assert total["exact steps (cap)"] == math.ceil(2.0 / 1.5) and total["cdf one-step succ. %"] == 50.0
