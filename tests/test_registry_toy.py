"""Adding a planner is its module plus one registration line: a toy planner of the tests' own (``toy_planner``,
the straight line) registered with one ``register(PlannerSpec(...))`` is a planner of ``plan()``,
``benchmarks.mbm``, ``benchmarks.peers`` and ``benchmarks.report``, with no other edit anywhere."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cdflow_drake.planners import registry


@pytest.fixture(scope="module")
def toy():
    """The toy planner, registered for this module's tests only (taken out again afterwards)."""
    spec = registry.register(
        registry.PlannerSpec("toy", "toy_planner", "ToyPlanner", "ToyOptions", "the straight line")
    )
    yield spec
    registry.unregister("toy")
    assert "toy" not in registry.planner_names()


@pytest.fixture(scope="module")
def toy_run(toy, tmp_path_factory) -> Path:
    """``benchmarks.mbm --planner toy`` on box_panda problem 1 with the null field, in this process."""
    from benchmarks import mbm

    out = tmp_path_factory.mktemp("toy") / "toy-run"
    argv = [
        "--planner",
        "toy",
        "--field",
        "none",
        "--solver",
        "osqp",
        "--sets",
        "box",
        "--problems",
        "1",
        "--workers",
        "0",
        "--out",
        str(out),
        "--no-progress",
        "--quiet",
    ]
    assert mbm.main(argv) == 0
    return out


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_plan_runs_the_toy_planner_judged_by_drake(toy, box_problem):
    from cdflow_drake.planners import plan

    res = plan(box_problem, "none", solver="osqp", planner="toy", waypoints=8)
    assert res.planner == "toy" and res.verified_by == "drake" and res.collision_free is not None
    np.testing.assert_allclose(res.path, np.linspace(box_problem.start, box_problem.goal, 8))
    assert res.reached_goal and res.success == res.collision_free and res.status is not None
    with pytest.raises(ValueError, match=r"unknown toy option\(s\) \['dt'\]; valid: waypoints"):
        plan(box_problem, "none", planner="toy", dt=0.1)


def test_the_benchmark_runs_it_and_records_its_module(toy_run, capsys):
    from benchmarks import mbm

    (row,) = _lines(toy_run / "results.jsonl")
    assert tuple(row) == mbm.RESULT_KEYS
    assert (row["set"], row["index"], row["planner"], row["field"], row["solver"]) == (
        "box_panda",
        1,
        "toy",
        "none",
        "osqp",
    )
    assert row["opt_steps"] == 15 and row["success"] == (row["reached_goal"] and row["collision_free"] is True)
    modules = json.loads((toy_run / "run.json").read_text())["modules"]
    assert {"toy_planner", "cdflow_drake.fields.null", "benchmarks.mbm"} <= set(modules)
    with pytest.raises(SystemExit):
        mbm.main(["--help"])
    assert "  toy: the straight line (solvers " in capsys.readouterr().out


def test_peers_show_it_beside_a_field_less_planner(toy_run, tmp_path):
    from benchmarks import peers, report

    peer = tmp_path / "kto-run"  # the same problem as a drake-kto line, written by hand
    peer.mkdir()
    shutil.copy(toy_run / "run.json", peer / "run.json")
    (row,) = _lines(toy_run / "results.jsonl")
    row.update(planner="drake-kto", field="exact", solver="ipopt")
    (peer / "results.jsonl").write_text(json.dumps(row) + "\n")
    runs = [report.load_run(toy_run), report.load_run(peer)]
    n, rows = peers.side_by_side(runs, report.run_preset)
    assert n == 1 and [r[2] for r in rows] == ["drake-kto", "toy"]  # the field-less peer first
    (toy_row,) = [r for r in rows if r[2] == "toy"]
    assert toy_row[:5] == ["toy-run", "–", "toy", "none", "osqp"]  # no presets: no preset column value
    out = tmp_path / "results.md"
    assert report.main([str(toy_run), str(peer), "--out", str(out)]) == 0
    assert "| toy-run | – | toy | none | osqp |" in out.read_text()


def test_the_report_has_its_rows(toy_run, tmp_path):
    from benchmarks import report

    out = tmp_path / "results.md"
    assert report.main([str(toy_run), "--out", str(out)]) == 0
    md = out.read_text()
    (row,) = _lines(toy_run / "results.jsonl")
    assert "planner toy · fields none · solvers osqp" in md and "Per set, success % (toy planner):" in md
    assert f"| OSQP | {100.0 * row['success']:.1f} | {row['track_error_rad']:.2f} | 15 |" in md
    assert "Current: the " in md and "project modules it loaded are unchanged" in md and "STALE" not in md
