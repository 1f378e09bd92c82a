"""benchmarks.mbm / runner / tables: CLI errors, result lines, tables, resume after SIGKILL, Ray, drake-kto."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import motionbenchmaker_data as mbm_data
from benchmarks import mbm, tables
from benchmarks.common import choose_names
from cdflow_drake import metrics
from cdflow_drake.executors import ProcessExecutor, SerialExecutor, execute, probe_task
from cdflow_drake.fields.base import DEFAULT_DENSITY
from cdflow_drake.planners.status import PlanStatus, row_status, status_from_reason
from cdflow_drake.result_log import ResultLog

ROOT = Path(__file__).resolve().parent.parent
EASY = ("table_pick_panda", 1)  # the reactive planner with sdf/osqp and drake-kto both solve it quickly


def _run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "benchmarks.mbm", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ----------------------------------------------------------------------------------------------- CLI errors
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--solver", "gurobi"], "valid solvers: ipopt, qrqp, osqp, qpoases"),
        (["--field", "nerf"], "valid fields: sdf, sdf-ee, cdf, cdflow, cdflow-mc"),
        (["--planner", "rrt"], "valid planners: reactive, trajopt, field-kto, drake-kto"),
        (["--sets", "attic"], "valid sets: bookshelf_small_panda"),
        (["--executor", "dask"], "valid executors: process, ray"),
        (["--problems", "1-x"], "bad --problems"),
        (["--problems", "79-200"], "not installed"),
        (["--opt", "warp=9"], "unknown option 'warp'"),
        (["--problems", "5-1"], "the range 5-1 is empty (write it low-high: 1-5)"),
        (["--opt", "ipopt_shortcut=maybe"], "expected a bool"),
        (["--opt", "dt=fast"], "--opt dt='fast': expected float"),
        (["--opt", "max_steps=2.5"], "expected int"),
        (["--preset", "fast"], "valid presets: paper, field, field-robust, robust"),
        (["--planner", "trajopt", "--preset", "field"], "valid presets for trajopt: paper, field-robust, robust"),
        (["--weights", "cdflow"], "use cdf=PATH, cdflow=PATH or LABEL=PATH"),
        (["--weights", "sdf=/no/such/cdflow.pt"], "'sdf' is a built-in field; use cdf=, cdflow= or a new label"),
        (["--weights", "cdflow=/no/such/cdflow.pt"], "no such file"),
    ],
)
def test_cli_rejects_unknown_names(args, needle, tmp_path, capsys):
    rc = mbm.main([*args, "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err
    assert "Traceback" not in err
    assert not (tmp_path / "r" / "results.jsonl").exists()


def test_opt_values_are_typed():
    opts = mbm.parse_options(
        ["ipopt_shortcut=false", "safety=True", "margin=None", "u_max=(2, 2, 2, 2, 2, 2, 2)", "ipopt_hessian=exact"],
        ["reactive"],
    )["reactive"]
    assert opts == {
        "ipopt_shortcut": False,
        "safety": True,
        "margin": None,
        "u_max": (2, 2, 2, 2, 2, 2, 2),
        "ipopt_hessian": "exact",
    }


def test_the_registry_types_option_values():
    """``registry.coerce_options`` (what ``--opt`` uses): strings read as literals, checked against the dataclass."""
    from cdflow_drake.planners import registry

    opts = registry.coerce_options("reactive", {"dt": "0.05", "safety": "yes", "margin": None, "max_steps": 9})
    assert opts == {"dt": 0.05, "safety": True, "margin": None, "max_steps": 9}
    with pytest.raises(ValueError, match=r"^dt='fast': expected float"):
        registry.coerce_options("reactive", {"dt": "fast"})
    with pytest.raises(ValueError, match=r"unknown reactive option\(s\) \['warp'\]; valid: "):
        registry.coerce_options("reactive", {"warp": 9})


def test_the_preset_a_planner_runs():
    """``registry.preset_of`` (mbm's --preset and the report's preset check): the one given, else the default
    preset where the planner has it, else its paper preset."""
    from cdflow_drake.planners import registry

    assert registry.preset_of("reactive", None) == registry.DEFAULT_PRESET
    assert registry.preset_of("trajopt", None) == registry.DEFAULT_PRESET  # trajopt has the field-robust preset
    assert registry.preset_of("trajopt", "robust") == "robust"
    assert registry.preset_of("drake-kto", None) == "paper"  # a planner without the default preset runs its paper one


def test_plot_message_says_why_there_is_no_plot():
    from benchmarks.common import plot_message

    assert plot_message("r/table2.png", 3) == "Plot: r/table2.png"
    assert plot_message(None, 0) == "(no plot: no results)"
    assert "pip install matplotlib" in plot_message(None, 3)


def test_weights_option_points_the_fields_at_other_files(tmp_path, monkeypatch):
    import shutil

    from benchmarks.common import use_weights
    from cdflow_drake.fields.learned import WEIGHTS_ENV, load_network, weights_path

    for env in WEIGHTS_ENV.values():
        monkeypatch.setenv(env, "")  # restored (unset) after the test
    shipped = weights_path("cdf")
    copy = tmp_path / "cdf.pt"
    shutil.copy(shipped, copy)
    use_weights([f"cdf={copy}"])
    assert weights_path("cdf") == copy.resolve() and weights_path("cdflow").parent == shipped.parent
    assert load_network("cdf") is not load_network("cdf", str(shipped))  # cached per file


def test_labelled_weights_run_beside_the_shipped_ones_in_worker_processes(tmp_path, monkeypatch):
    """``--field cdflow cdflow-copy --weights cdflow-copy=...``: both fields in one run, in a worker process; the
    same weights under a label plan exactly as the shipped name does."""
    import json

    from cdflow_drake.fields.learned import weights_path
    from cdflow_drake.fields.registry import LABELLED_WEIGHTS_ENV

    monkeypatch.delenv(LABELLED_WEIGHTS_ENV, raising=False)
    out = tmp_path / "r"
    args = ["--field", "cdflow", "cdflow-copy", "--weights", f"cdflow-copy={weights_path('cdflow')}", "--solver", "osqp"]
    rc = mbm.main([*args, "--sets", EASY[0], "--problems", str(EASY[1]), "--workers", "1", "--no-progress", "--quiet",
                   "--out", str(out)])
    assert rc == 0
    rows = {r["field"]: r for r in map(json.loads, (out / "results.jsonl").read_text().splitlines())}
    assert set(rows) == {"cdflow", "cdflow-copy"}
    same = [k for k in rows["cdflow"] if k not in ("field", "plan_time_s", "field_time_s")]
    assert {k: rows["cdflow"][k] for k in same} == {k: rows["cdflow-copy"][k] for k in same}
    meta = json.loads((out / "run.json").read_text())
    assert meta["weights"]["cdflow-copy"]["sha256"] == meta["weights"]["cdflow"]["sha256"]


def test_cli_error_has_no_traceback_in_a_subprocess(tmp_path):
    p = _run_cli("--solver", "ipopt", "bogus", "--out", str(tmp_path), timeout=60)
    assert p.returncode == 2
    assert "unknown solver 'bogus'" in p.stderr and "Traceback" not in p.stderr


def test_unavailable_field_is_a_clean_error(tmp_path, capsys, monkeypatch):
    import cdflow_drake.fields as fields

    real = fields.make_field

    def fake(name, scene, **kw):
        if name == "cdflow":
            raise FileNotFoundError("no weights for field 'cdflow'")
        return real(name, scene, **kw)

    monkeypatch.setattr(fields, "make_field", fake)
    args = ["--field", "sdf", "cdflow", "--solver", "osqp", "--sets", EASY[0], "--problems", "1"]
    rc = mbm.main([*args, "--out", str(tmp_path), "--workers", "0", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "field 'cdflow' is not available: FileNotFoundError: no weights" in err
    assert not (tmp_path / "results.jsonl").exists()


def test_existing_results_need_resume_or_overwrite(tmp_path, capsys):
    (tmp_path / "results.jsonl").write_text("")
    rc = mbm.main(["--field", "sdf", "--solver", "osqp", "--sets", "box", "--problems", "1", "--out", str(tmp_path)])
    assert rc == 2 and "--resume" in capsys.readouterr().err


def test_set_shorthand_and_all():
    avail = mbm_data.list_sets()
    assert mbm.resolve_sets(["box", "cage_panda"], avail) == ["box_panda", "cage_panda"]
    assert mbm.resolve_sets(None, avail) == avail and len(avail) == 10
    assert choose_names(["all"], mbm.SOLVERS, "solver", ()) == list(mbm.SOLVERS)
    assert choose_names(["ipopt,osqp", "ipopt"], mbm.SOLVERS, "solver", ()) == ["ipopt", "osqp"]


def test_units_group_solvers_per_problem_and_skip_done():
    problems = [("box_panda", 1), ("box_panda", 2)]
    done = {("box_panda", 1, "ipopt", "sdf", "reactive")}
    units = mbm.build_units(
        problems, ["reactive", "drake-kto"], ["sdf", "cdf"], ["ipopt", "osqp"], done, 300.0, 0, 60.0, {}
    )
    keyed = {(u["set"], u["index"], u["planner"], u["field"]): u["solvers"] for u in units}
    assert keyed[("box_panda", 1, "reactive", "sdf")] == ["osqp"]
    assert keyed[("box_panda", 1, "reactive", "cdf")] == ["ipopt", "osqp"]
    assert keyed[("box_panda", 2, "drake-kto", "exact")] == ["ipopt"]  # one row per problem, whatever --solver says
    assert len(units) == 6


# ----------------------------------------------------------------------------------------------- result lines
def test_results_jsonl_keys_and_run_json(tmp_path, capsys):
    args = ["--field", "sdf", "--solver", "osqp", "--sets", EASY[0], "--problems", "1", "--limit-time", "30"]
    rc = mbm.main([*args, "--out", str(tmp_path), "--workers", "0", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    (row,) = _lines(tmp_path / "results.jsonl")
    assert tuple(row) == mbm.RESULT_KEYS
    assert (row["set"], row["index"], row["solver"], row["field"], row["planner"]) == (*EASY, "osqp", "sdf", "reactive")
    assert isinstance(row["success"], bool) and isinstance(row["opt_steps"], int) and row["opt_steps"] > 0
    assert row["success"] == (row["reached_goal"] and row["collision_free"] is True)
    assert (row["failure_reason"] is None) == row["success"]
    (extra,) = _lines(tmp_path / mbm.EXTRAS_FILE)
    assert extra["status"] == ("succeeded" if row["success"] else row_status({**row, "status": None}).value)
    run = json.loads((tmp_path / "run.json").read_text())
    assert {"drake", "torch", "casadi", "numpy"} <= set(run["versions"])
    assert run["machine"]["cores"] >= 1 and run["machine"]["cpu_model"]
    assert "git" in run and "commit" in run["git"]
    assert run["command"].startswith("python") and "benchmarks.mbm" in run["command"]
    assert run["start_time"] and run["end_time"] and run["config"]["density"] == DEFAULT_DENSITY
    assert "Table II" in out and "OSQP" in out
    for name in ("table2.csv", "per_set.csv", "summary.csv"):
        assert (tmp_path / name).is_file()
    (extra,) = _lines(tmp_path / mbm.EXTRAS_FILE)  # the same line's diagnostics, keyed like results.jsonl
    assert (extra["set"], extra["index"], extra["solver"], extra["field"], extra["planner"]) == (
        *EASY,
        "osqp",
        "sdf",
        "reactive",
    )
    assert extra["iterations"] >= 1 and extra["solver_time_s"] >= 0 and "n_escapes" in extra


def test_failures_inside_a_problem_become_lines(monkeypatch):
    import cdflow_drake.fields as fields
    import cdflow_drake.planners as planners

    unit = {
        "set": EASY[0],
        "index": EASY[1],
        "planner": "reactive",
        "field": "sdf",
        "solvers": ["osqp", "qrqp"],
        "density": 50.0,
        "seed": 0,
        "limit_time": 5.0,
        "options": {},
    }

    def boom(*a, **k):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(planners, "plan", boom)
    rows = mbm.run_unit(unit)
    assert [r["solver"] for r in rows] == ["osqp", "qrqp"]
    extras = [r.pop(mbm.EXTRA_KEY) for r in rows]
    assert all(r["failure_reason"] == "error: RuntimeError: solver exploded" and not r["success"] for r in rows)
    assert all(tuple(r) == mbm.RESULT_KEYS and r["track_error_rad"] > 0 for r in rows)
    assert all(e["status"] == "error" and e["error"] == "RuntimeError: solver exploded" for e in extras)
    assert all(" in boom" in e["error_at"] and "test_benchmarks.py:" in e["error_at"] for e in extras)

    monkeypatch.setattr(fields, "make_field", boom)
    rows = mbm.run_unit(unit)
    assert all("field 'sdf' could not be built" in r["failure_reason"] for r in rows)


# ----------------------------------------------------------------------------------------------- tables
def _synthetic_rows() -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for s in ("box_panda", "cage_panda"):
        for i in (1, 2, 3, 4):
            for f, p_ok in (("sdf", 0.25), ("cdf", 0.5), ("cdflow", 1.0)):
                for solver in mbm.SOLVER_GROUPS["all"]:  # a Table II run (--solver all)
                    ok = i <= 4 * p_ok
                    rows.append(
                        mbm._row(
                            {"set": s, "index": i, "field": f, "planner": "reactive"},
                            solver,
                            success=ok,
                            collision_free=ok,
                            reached_goal=True,
                            track_error_rad=0.01 if ok else 0.3,
                            opt_steps=80 if ok else 200,
                            plan_time_s=float(rng.uniform(0.1, 1)),
                            field_time_s=0.05,
                            min_clearance_m=0.01,
                            failure_reason=None if ok else "path collides",
                        )
                    )
            rows.append(
                mbm._row(
                    {"set": s, "index": i, "field": "exact", "planner": "drake-kto"},
                    "ipopt",
                    success=i == 1,
                    track_error_rad=0.0,
                    opt_steps=50,
                )
            )
    return rows


def test_statuses_of_old_lines_are_read_from_their_reasons():
    """Lines written before statuses existed (no ``status``) get theirs from the reason text, in one place."""
    cases = {
        "error: RuntimeError: boom": PlanStatus.ERROR,
        "timeout after 60 s (120 steps)": PlanStatus.TIMEOUT,
        "stuck: no progress towards the goal in 40 steps (local minimum), 0.3 rad away": PlanStatus.STUCK,
        "field evaluation failed in step 3: RuntimeError: x": PlanStatus.FIELD_ERROR,
        "step cap of 300 reached, 0.2 rad from the goal": PlanStatus.GOAL_NOT_REACHED,
        "path collides (segment 4, dense check)": PlanStatus.COLLIDES,
        "path not verified (no oracle)": PlanStatus.UNVERIFIED,
        "osqp failed in step 7: primal infeasible": PlanStatus.SOLVER_FAILED,
    }
    for reason, status in cases.items():
        assert status_from_reason(reason, False) is status, reason
        assert row_status({"success": False, "failure_reason": reason}) is status
    assert row_status({"success": True, "failure_reason": None}) is PlanStatus.SUCCEEDED
    # a recorded status wins over the text
    assert row_status({"success": False, "failure_reason": "error: x", "status": "timeout"}) is PlanStatus.TIMEOUT


def test_tables_count_errors_by_status(tmp_path):
    rows = _synthetic_rows()[:3]
    rows[0] = {**rows[0], "success": False, "failure_reason": "error: RuntimeError: boom"}  # an old line
    assert metrics.cell_stats(rows)["errors"] == 1
    rows[1] = {**rows[1], "success": False, "status": "error", "failure_reason": "error: TypeError: bug"}
    assert metrics.cell_stats(rows)["errors"] == 2
    # mbm's report reads the statuses from extras.jsonl (last line of a key counts)
    key = {k: rows[2][k] for k in mbm.KEY_FIELDS}
    (tmp_path / mbm.EXTRAS_FILE).write_text(
        json.dumps({**key, "status": "succeeded"}) + "\n" + json.dumps({**key, "status": "error"}) + "\n"
    )
    merged = mbm.with_extras(rows, tmp_path / mbm.EXTRAS_FILE, ("status",))
    assert merged[2]["status"] == "error" and "status" not in rows[2] and metrics.cell_stats(merged)["errors"] == 3


def test_table2_layout_from_synthetic_rows():
    text, csv_rows = tables.table2(_synthetic_rows())
    lines = text.splitlines()
    assert "8 problems" in lines[0]
    assert lines[1].index("SDF") < lines[1].index("CDF ") < lines[1].index("CDFlow") < lines[1].index("Exact")
    assert lines[2].count("Succ.%") == 4 and lines[2].count("Track.") == 4 and lines[2].count("Steps") == 4
    body = lines[4:]
    labels = [ln.split("|")[0].strip() for ln in body]
    assert labels == [
        "reactive / IPOPT",
        "reactive / QRQP",
        "reactive / OSQP",
        "reactive / qpOASES",
        "drake-kto / IPOPT",
    ]
    cells = body[0].split("|")
    # sdf: 2 of 8 succeed; track (2*0.01+6*0.3)/8, steps (2*80+6*200)/8
    assert cells[1].split() == ["25", "0.23", "170"]
    assert cells[2].split() == ["50", "0.15", "140"]
    assert cells[3].split() == ["100", "0.01", "80"]
    assert cells[4].strip() == ""  # reactive rows have no exact-geometry cell
    assert body[4].split("|")[4].split() == ["25", "0.00", "50"]
    row = csv_rows[0]
    assert row["sdf_succ_pct"] == 25 and row["cdflow_opt_steps"] == 80 and row["sdf_n"] == 8
    assert csv_rows[4]["exact_succ_pct"] == 25 and csv_rows[4]["sdf_succ_pct"] is None


def test_per_set_breakdown_and_report(tmp_path, capsys):
    rows = _synthetic_rows()
    text, csv_rows = tables.per_set(rows)
    assert "Per set, success % (reactive, field CDFlow)" in text
    block = text.split("\n\n")[0].splitlines()  # reactive / SDF
    assert block[1].split() == ["set", "n", "IPOPT", "QRQP", "OSQP", "qpOASES"]
    assert block[3].split() == ["box_panda", "4", "25.0", "25.0", "25.0", "25.0"]
    assert block[-1].split()[0] == "all"
    assert {r["set"] for r in csv_rows} == {"box_panda", "cage_panda"}
    # --report on a synthetic results file
    log = ResultLog(tmp_path / "results.jsonl", mbm.KEY_FIELDS, mbm.RESULT_KEYS)
    with log:
        for r in rows:
            log.write(r)
    args = ["--report", "--sets", "box", "cage", "--problems", "1-4", "--field", "sdf", "cdf", "cdflow"]
    rc = mbm.main([*args, "--planner", "reactive", "drake-kto", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0 and "Table II" in out and "drake-kto / IPOPT" in out
    header = (tmp_path / "table2.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["method", "planner", "solver"] and "cdflow_succ_pct" in header
    assert (tmp_path / "table2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "Plot:" in out


# ----------------------------------------------------------------------------------------------- result log
def test_result_log_truncated_tail_and_duplicates(tmp_path):
    keys = ("a", "b")
    path = tmp_path / "r.jsonl"
    good = [{"a": 1, "b": "x", "v": 1}, {"a": 2, "b": "x", "v": 2}]
    path.write_text("\n".join(json.dumps(r) for r in good) + "\n" + json.dumps(good[0]) + "\n" + '{"a": 3, "b"')
    log = ResultLog(path, keys)
    rows = log.load()
    assert set(rows) == {(1, "x"), (2, "x")} and log.n_duplicates == 1 and log.truncated_bytes > 0
    assert path.read_text().endswith("\n")
    with log:
        assert log.write({"a": 3, "b": "x", "v": float("nan")})
        assert not log.write({"a": 1, "b": "x", "v": 9})  # present already
    again = ResultLog(path, keys)
    again.load()
    assert set(again.rows) == {(1, "x"), (2, "x"), (3, "x")} and again.rows[(3, "x")]["v"] is None
    # a complete last line that only lacks its newline is kept
    path.write_text(json.dumps(good[0]) + "\n" + json.dumps(good[1]))
    log = ResultLog(path, keys)
    assert set(log.load()) == {(1, "x"), (2, "x")} and path.read_text().endswith("}\n")


# ----------------------------------------------------------------------------------------------- executors
def _run_probes(tasks: list[str]) -> dict:
    """``probe_task`` over ``tasks`` on a 2-worker process pool: task -> its rows (or an ``error`` row)."""
    ex = ProcessExecutor(2)
    got: dict = {}
    try:
        execute(
            tasks,
            probe_task,
            ex,
            on_rows=lambda t, rows: got.setdefault(t, rows),
            on_error=lambda t, why: [{"task": t, "error": why}],
        )
    finally:
        ex.shutdown()
    return got


def test_process_executor_survives_exceptions_and_crashes():
    got = _run_probes(["a", "raise", "crash", "b", "c"])
    assert set(got) == {"a", "raise", "crash", "b", "c"}
    assert got["raise"][0]["error"] == "error: RuntimeError: probe task raised"
    assert "worker died 2 times" in got["crash"][0]["error"]
    assert got["c"][0]["task"] == "c" and "error" not in got["c"][0]


def test_a_crash_blames_its_culprit_not_the_task_beside_it():
    """``slow`` is in flight on the other worker when ``crash`` breaks the pool: the tasks in flight are retried,
    each alone, so ``slow`` succeeds and only ``crash`` is recorded as failed, whenever the pool sees the crash."""
    got = _run_probes(["slow", "crash", "d"])
    assert "error" not in got["slow"][0]
    assert "worker died 2 times" in got["crash"][0]["error"]
    assert "error" not in got["d"][0]


def test_serial_executor():
    got = []
    execute(["x", "raise"], probe_task, SerialExecutor(), lambda t, r: got.extend(r), lambda t, w: [{"err": w}])
    assert got[0]["task"] == "x" and got[1]["err"].startswith("error: RuntimeError")


def test_a_failed_drake_assertion_ends_its_task_not_the_run():
    """pydrake raises SystemExit for a failed DRAKE_DEMAND (a B-spline evaluated at NaN): in a worker it comes back
    through the pool as that exception, and in the serial executor it is raised in this process; either way it
    is the task's error row and the tasks after it run."""
    got = _run_probes(["a", "drake-assert", "b"])
    assert set(got) == {"a", "drake-assert", "b"}
    assert got["drake-assert"][0]["error"].startswith("error: SystemExit: Failure at ")
    assert "bspline_basis" in got["drake-assert"][0]["error"] and "error" not in got["b"][0]
    serial: list = []
    execute(["drake-assert", "x"], probe_task, SerialExecutor(), lambda t, r: serial.extend(r),
            lambda t, w: [{"err": w}])
    assert serial[0]["err"].startswith("error: SystemExit") and serial[1]["task"] == "x"


def test_a_worker_reports_the_modules_it_loaded_once_per_run():
    """``reporting_modules``: a worker's first rows of a run carry the project modules it loaded (name -> the
    hash of its source), later rows only those it loaded since; a task without rows marks nothing as sent."""
    from benchmarks.runner import MODULES_KEY, reporting_modules
    from cdflow_drake.source_hashes import file_hash

    (first,) = reporting_modules(probe_task, "run-a", "x")
    sent = first[MODULES_KEY]
    assert {"benchmarks.runner", "cdflow_drake.source_hashes"} <= set(sent)
    assert sent["benchmarks.runner"] == file_hash(sys.modules["benchmarks.runner"].__file__)
    assert MODULES_KEY not in reporting_modules(probe_task, "run-a", "y")[0]  # nothing new since
    assert reporting_modules(lambda task: [], "run-b", "z") == []
    assert set(reporting_modules(probe_task, "run-b", "x")[0][MODULES_KEY]) >= set(sent)  # another run: all again


def test_a_run_records_the_modules_its_worker_processes_loaded(tmp_path):
    """A reactive run on the sdf field with one worker process: run.json's ``modules`` has the planner's, the
    field's and the step solver's modules, the last loaded only in the worker (never in the main process)."""
    from cdflow_drake.source_hashes import current_hash

    code = (
        "import json, sys\n"
        "from benchmarks import mbm\n"
        f"argv = ['--planner', 'reactive', '--preset', 'paper', '--field', 'sdf', '--solver', 'osqp', '--sets', 'box', "
        f"'--problems', '1', '--workers', '1', '--out', {str(tmp_path)!r}, '--no-progress', '--quiet']\n"
        "assert mbm.main(argv) == 0\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('cdflow_drake'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    in_main = set(json.loads(out.stdout.strip().splitlines()[-1]))
    modules = json.loads((tmp_path / "run.json").read_text())["modules"]
    worker_only = "cdflow_drake.planners.backends.osqp"
    assert worker_only in modules and worker_only not in in_main
    for name in ("cdflow_drake.planners.reactive", "cdflow_drake.fields.sdf", worker_only, "benchmarks.mbm"):
        assert modules[name] == current_hash(name)


def test_ray_executor_runs_the_benchmark(tmp_path, capsys):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[ray]')")
    ray.init(num_cpus=1, include_dashboard=False, configure_logging=False, log_to_driver=False)
    try:
        args = ["--field", "sdf", "--solver", "osqp", "qrqp", "--sets", EASY[0], "--problems", "1"]
        rc = mbm.main([*args, "--executor", "ray", "--out", str(tmp_path), "--no-progress", "--quiet"])
    finally:
        ray.shutdown()
    assert rc == 0
    rows = _lines(tmp_path / "results.jsonl")
    assert sorted((r["index"], r["solver"]) for r in rows) == [(1, "osqp"), (1, "qrqp")]
    assert all(tuple(r) == mbm.RESULT_KEYS for r in rows)
    assert json.loads((tmp_path / "run.json").read_text())["executor"] == "ray"


@pytest.mark.slow
def test_ray_executor_from_the_command_line(tmp_path):
    """``python -m benchmarks.mbm --executor ray`` starts its own local Ray and ships an importable task."""
    pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[ray]')")
    args = ["--field", "sdf", "--solver", "osqp", "--sets", EASY[0], "--problems", "1", "--executor", "ray"]
    p = _run_cli(*args, "--workers", "1", "--out", str(tmp_path), "--no-progress", "--quiet", timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    (row,) = _lines(tmp_path / "results.jsonl")
    assert row["success"] and row["failure_reason"] is None, row


# ----------------------------------------------------------------------------------------------- SIGKILL
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purpose
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def test_sigkill_then_resume_loses_and_duplicates_nothing(tmp_path):
    out = tmp_path / "run"
    args = [
        sys.executable, "-m", "benchmarks.mbm", "--field", "sdf", "--solver", "osqp", "--planner", "reactive",
        "--sets", "table_pick", "--problems", "1-6", "--density", "50", "--workers", "1", "--limit-time", "30",
        "--out", str(out), "--no-progress", "--quiet",
    ]  # fmt: skip
    results = out / "results.jsonl"
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            workers = workers or [c for c in _children(proc.pid) if c != proc.pid]
            if results.exists() and len(results.read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)  # the main process only, as a scheduler or OOM killer would
        proc.wait(10)
        first = _lines(results)
        assert 2 <= len(first) < 6
        # the orphaned workers notice and exit by themselves
        t_end = time.monotonic() + 15
        while time.monotonic() < t_end and any(_pid_alive(w) for w in workers):
            time.sleep(0.2)
        assert not any(_pid_alive(w) for w in workers), "worker processes outlived the killed run"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    with open(results, "a") as f:  # a write cut short by the kill
        f.write('{"set": "table_pick_panda", "index": 6, "sol')
    p2 = subprocess.run([*args, "--resume"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p2.returncode == 0, p2.stderr[-3000:]
    assert "truncated last line" in p2.stderr
    rows = _lines(results)  # every line parses
    keys = [(r["set"], r["index"], r["solver"], r["field"], r["planner"]) for r in rows]
    assert len(keys) == len(set(keys)), "duplicate lines"
    assert sorted(keys) == [("table_pick_panda", i, "osqp", "sdf", "reactive") for i in range(1, 7)]
    assert rows[: len(first)] == first  # what was written before the kill is kept as it was
    run = json.loads((out / "run.json").read_text())
    assert run["lines_before"] == len(first) and len(run["history"]) == 1
    # the killed invocation still records the modules its worker loaded (run.json is updated as they come in)
    assert "cdflow_drake.planners.backends.osqp" in run["history"][0]["modules"]


def test_retry_failed_reruns_only_the_failed_lines_with_a_raised_step_cap(tmp_path, capsys):
    out = tmp_path / "run"
    base = ["--preset", "paper", "--field", "sdf", "--solver", "osqp", "--sets", EASY[0], "--problems", "1,4", "--density", "50"]
    base += ["--out", str(out), "--workers", "0", "--no-progress", "--quiet"]
    assert mbm.main([*base, "--opt", "max_steps=60"]) == 0  # problem 4 needs 57 steps, problem 1 needs 67
    first = {r["index"]: r for r in _lines(out / "results.jsonl")}
    assert first[4]["success"] and first[4]["opt_steps"] == 57
    assert not first[1]["success"] and first[1]["failure_reason"].startswith("step cap of 60")
    capsys.readouterr()
    # a reason filter: no failure was a timeout, so nothing moves and nothing runs
    assert mbm.main([*base, "--opt", "max_steps=60", "--resume", "--retry-failed", "timeout"]) == 0
    err = capsys.readouterr().err
    assert "--retry-failed: 0 failed line(s) with 'timeout' in the failure reason" in err and "0 to run" in err
    assert not list(out.glob("results.retried-*.jsonl"))
    assert mbm.main([*base, "--opt", "max_steps=300", "--resume", "--retry-failed", "step cap"]) == 0
    err = capsys.readouterr().err
    assert "1 failed line(s) with 'step cap' in the failure reason moved to" in err
    assert "raised reactive.max_steps 60 -> 300" in err
    assert "1 lines done, 1 to run" in err
    rows = _lines(out / "results.jsonl")
    assert rows[0] == first[4]  # the success is kept as it was
    assert rows[1]["index"] == 1 and rows[1]["success"] and rows[1]["opt_steps"] == 67
    (backup,) = out.glob("results.retried-*.jsonl")
    assert _lines(backup) == [first[1]]
    run = json.loads((out / "run.json").read_text())
    assert run["retried_failed"]["lines"] == 1 and run["config"]["options"]["reactive"]["max_steps"] == 300
    assert run["retried_failed"]["reason"] == "step cap"
    # A plain --resume now compares against the raised cap; nothing failed, so a retry moves nothing.
    assert mbm.main([*base, "--opt", "max_steps=300", "--resume"]) == 0
    assert mbm.main([*base, "--opt", "max_steps=300", "--resume", "--retry-failed"]) == 0
    assert "--retry-failed: 0 failed line(s)" in capsys.readouterr().err
    assert len(list(out.glob("results.retried-*.jsonl"))) == 1


@pytest.mark.parametrize(
    ("opt", "needle"),
    [
        ("max_steps=200", "reactive.max_steps: 400 before, now 200 (only a raise keeps the successes valid)"),
        ("margin=0.03", "reactive.margin: None before, now 0.03"),
    ],
)
def test_retry_failed_refuses_settings_that_could_change_a_success(tmp_path, capsys, opt, needle):
    out = tmp_path / "run"
    (out).mkdir()
    (out / "results.jsonl").write_text("")
    config = {"density": 300.0, "seed": 0, "limit_time": 60.0, "options": {"reactive": {"max_steps": 400}}}
    (out / "run.json").write_text(json.dumps({"config": config}))
    args = ["--field", "sdf", "--solver", "osqp", "--sets", "box", "--problems", "1", "--out", str(out)]
    assert mbm.main([*args, "--opt", opt, "--resume", "--retry-failed"]) == 2
    assert needle in capsys.readouterr().err
    assert mbm.main([*args, "--retry-failed"]) == 2  # without --resume
    assert "pass --resume" in capsys.readouterr().err
    assert mbm.main([*args, "--retry-failed", "--overwrite"]) == 2  # refused before --overwrite deletes anything
    assert "pass --resume" in capsys.readouterr().err and (out / "results.jsonl").is_file()


def test_retry_config_diffs():
    old = {"density": 300.0, "seed": 0, "limit_time": 60.0, "options": {"reactive": {"max_steps": 1500, "connect": 4}}}
    new = {"density": 300.0, "seed": 0, "limit_time": None, "options": {"reactive": {"max_steps": 4000, "connect": 4}}}
    assert mbm.retry_config_diffs(old, new) == (["limit_time 60.0 -> None", "reactive.max_steps 1500 -> 4000"], [])
    _, other = mbm.retry_config_diffs(old, {**new, "seed": 1, "limit_time": 30.0})
    assert other == [
        "seed: 0 before, now 1",
        "limit_time: 60.0 before, now 30.0 (only a longer limit keeps the successes valid)",
    ]
    new["options"]["reactive"]["escapes"] = 9  # from the default (0)
    assert "reactive.escapes 0 -> 9" in mbm.retry_config_diffs(old, new)[0]


def test_result_log_remove_keeps_a_backup(tmp_path):
    log = ResultLog(tmp_path / "r.jsonl", ("k",))
    with log:
        for k in range(4):
            log.write({"k": k, "v": k * k})
    removed = log.remove([(1,), (3,), (7,)], tmp_path / "b.jsonl")
    assert [r["k"] for r in removed] == [1, 3]
    assert [r["k"] for r in _lines(tmp_path / "r.jsonl")] == [0, 2] and list(log.rows) == [(0,), (2,)]
    assert _lines(tmp_path / "b.jsonl") == [{"k": 1, "v": 1}, {"k": 3, "v": 9}]
    assert log.write({"k": 1, "v": 2})  # a removed key can be written again
    assert ResultLog(tmp_path / "r.jsonl", ("k",)).load().keys() == {(0,), (2,), (1,)}


# ----------------------------------------------------------------------------------------------- drake-kto
def test_drake_kto_on_an_easy_problem():
    from cdflow_drake.planners import PlanResult
    from cdflow_drake.planners.kto import KtoPlanner, plan_kto

    problem = mbm_data.load_problem(*EASY)
    res = plan_kto(problem, time_limit_s=60)
    assert isinstance(res, PlanResult)
    assert (res.planner, res.solver, res.field_name) == ("drake-kto", "ipopt", "exact")
    assert res.success and res.collision_free and res.reached_goal, res
    assert res.verified_by == "drake" and res.steps > 0 and res.track_error_rad < 1e-6
    assert np.allclose(res.path[0], problem.start) and np.abs(np.diff(res.path, axis=0)).max() <= 0.0101
    with pytest.raises(ValueError, match="unknown drake-kto option"):
        plan_kto(problem, warp=1)
    assert KtoPlanner.planner_name == "drake-kto"


def test_drake_kto_row_in_the_benchmark():
    unit = {
        "set": EASY[0],
        "index": EASY[1],
        "planner": "drake-kto",
        "field": "exact",
        "solvers": ["ipopt"],
        "density": 300.0,
        "seed": 0,
        "limit_time": 0.05,  # too short to converge: still a line, with a reason
        "options": {},
    }
    (row,) = mbm.run_unit(unit)
    extra = row.pop(mbm.EXTRA_KEY)
    assert {"iterations", "solver_time_s", "solver_status"} <= set(extra)
    assert (row["planner"], row["field"], row["solver"]) == ("drake-kto", "exact", "ipopt")
    assert tuple(row) == mbm.RESULT_KEYS
    assert row["success"] or row["failure_reason"]


def test_outcomes_table_splits_success_into_reached_and_collision_free():
    rows = _synthetic_rows()
    text, csv_rows = tables.outcomes(rows)
    lines = text.splitlines()
    assert lines[0].startswith("Outcomes (8 problems") and lines[2].count("Reach%") == 4
    for crow in csv_rows:
        for f in ("sdf", "cdf", "cdflow", "exact"):
            cell = [r for r in rows if (r["planner"], r["solver"], r["field"]) == (crow["planner"], crow["solver"], f)]
            if not cell:
                assert crow[f"{f}_reached_pct"] is None
                continue
            assert crow[f"{f}_reached_pct"] == pytest.approx(100 * np.mean([r["reached_goal"] for r in cell]))
            free = [r["collision_free"] for r in cell if r["collision_free"] is not None]
            if free:
                assert crow[f"{f}_free_pct"] == pytest.approx(100 * np.mean(free))


def test_warm_up_evaluates_once_per_field_name():
    """The benchmarks' untimed first query runs once per field name and process, at the given configuration."""
    from benchmarks import common
    from cdflow_drake.button import HOME_Q, button_scene
    from cdflow_drake.fields import make_field

    field = make_field("sdf-ee", button_scene(np.array([0.5, 0.0, 0.4]), 8))
    seen = []

    class Counting:
        def evaluate(self, q):
            seen.append(np.array(q))
            return field.evaluate(q)

    name = "sdf-ee (warm-up test)"
    common._WARM.discard(name)
    common.warm_up(name, Counting(), HOME_Q)
    common.warm_up(name, Counting(), HOME_Q)
    assert len(seen) == 1 and np.array_equal(seen[0], HOME_Q)


def test_query_benchmark_prints_query_and_build_times(capsys):
    from benchmarks import query

    assert query.main(["--fields", "cdflow", "--repeats", "3", "--batch", "2"]) == 0
    out = capsys.readouterr().out
    assert "build ms" in out and "cdflow single-query median:" in out
    cols = next(line for line in out.splitlines() if line.startswith("cdflow ")).split()
    assert len(cols) == 5 and all(float(c) > 0 for c in cols[1:])


def test_the_cli_reads_the_planner_registry(capsys):
    """--planner choices, field-less columns, raisable budgets, table order and --help come from one registry."""
    from cdflow_drake.planners import ALL_PLANNERS, registry

    names = registry.planner_names()
    assert names == metrics.PLANNER_ORDER == ALL_PLANNERS
    assert registry.fieldless_columns() == {p: (registry.get_planner(p).field_column, registry.get_planner(p).solvers[0])
                                            for p in names if not registry.get_planner(p).takes_field}
    assert registry.raisable_options() == {"reactive": ("max_steps", "escapes", "connect")}
    assert mbm.raisable_text() == "reactive.max_steps, reactive.escapes, reactive.connect"
    with pytest.raises(SystemExit):
        mbm.main(["--help"])
    text = capsys.readouterr().out
    for p in names:
        spec = registry.get_planner(p)
        assert f"  {p}: {spec.summary}" in text
        assert f"{spec.options}: " in text
    assert "max_steps=300" in text and "n_knots=24" in text and "refine_rounds=3" in text
    with pytest.raises(ValueError, match=r"unknown trajopt option\(s\) \['dt'\]; valid: n_knots"):
        registry.get_planner("trajopt").make_options({"dt": 0.1})
