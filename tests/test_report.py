"""benchmarks.report: a real tiny MBM run -> the results document, README marker blocks, staleness, bad input."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from benchmarks import report

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mbm_run(tmp_path_factory) -> Path:
    """One real benchmarks.mbm run: box_panda problem 1, fields none and sdf, OSQP, paper preset."""
    from benchmarks import mbm

    out = tmp_path_factory.mktemp("runs") / "t2-tiny"
    argv = ["--preset", "paper", "--field", "none", "sdf", "--solver", "osqp", "--problems", "1", "--sets", "box_panda",
            "--workers", "0", "--out", str(out), "--no-progress", "--quiet"]
    assert mbm.main(argv) == 0
    return out


def _button_run(path: Path) -> Path:
    """A hand-written benchmarks.button folder: 4 placements x fields sdf-ee and cdflow."""
    from benchmarks.button import TRIAL_KEYS

    path.mkdir(parents=True)
    trials = [
        ("sdf-ee", 0, "regular", True, 4, 0.72), ("sdf-ee", 1, "regular", True, 14, 3.77),
        ("sdf-ee", 2, "close", False, 100, 0.95), ("sdf-ee", 3, "singular", True, 9, 1.10),
        ("cdflow", 0, "regular", True, 2, 5.10), ("cdflow", 1, "regular", False, 100, 5.60),
        ("cdflow", 2, "close", True, 3, 5.02), ("cdflow", 3, "singular", True, 7, 5.31),
    ]
    reason = {"sdf-ee": "step cap", "cdflow": "timeout"}
    with open(path / "trials.jsonl", "w") as f:
        for field, trial, cat, ok, steps, ms in trials:
            row = dict.fromkeys(TRIAL_KEYS)
            row.update(field=field, trial=trial, category=cat, success=ok, steps=steps, query_time_ms=ms,
                       time_s=0.05 * steps, failure_reason=None if ok else f"{reason[field]}: no contact")
            f.write(json.dumps(row) + "\n")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    meta = {"start_time": "2026-12-17T20:38:25+00:00", "end_time": "2026-12-17T20:38:43+00:00", "wall_s": 18.0,
            "command": f"python -m benchmarks.button --trials 4 --fields sdf-ee cdflow --out {path}",
            "git": {"commit": head, "dirty": False}, "machine": {"cpu_model": "AMD EPYC", "cores": 2},
            "benchmark": "button", "status": "complete",
            "config": {"seed": 0, "trials": 4, "contact_tol": 0.005, "time_limit": 3.0, "self_margin": 0.0}}
    (path / "run.json").write_text(json.dumps(meta))
    return path


def _table_rows(md: str, first_cell: str) -> list[list[str]]:
    """The cells of every Markdown table row whose first cell is ``first_cell``."""
    out = []
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] == first_cell:
            out.append(cells)
    return out


def _copy(run: Path, dest: Path) -> Path:
    shutil.copytree(run, dest)
    return dest


def test_table2_numbers_from_results(mbm_run, tmp_path, capsys):
    out = tmp_path / "docs" / "results.md"
    assert report.main([str(mbm_run), "--out", str(out)]) == 0
    md = out.read_text()
    lines = [json.loads(x) for x in (mbm_run / "results.jsonl").read_text().splitlines()]
    assert {r["field"] for r in lines} == {"none", "sdf"} and len(lines) == 2
    expected = ["OSQP"]
    for field in ("none", "sdf"):  # metrics.FIELD_ORDER: the null field first
        (r,) = [x for x in lines if x["field"] == field]
        expected += [f"{100.0 * r['success']:.1f}", f"{r['track_error_rad']:.2f}", f"{r['opt_steps']:.0f}"]
    table2, outcomes = _table_rows(md, "OSQP")
    assert table2 == expected
    assert outcomes[1:] == [f"{100.0 * bool(r[k]):.1f}" for r in lines for k in ("reached_goal", "collision_free")]
    (per_set,) = _table_rows(md, "box_panda")
    assert per_set == ["box_panda", "1", *[f"{100.0 * r['success']:.0f}" for r in lines]]
    assert "None (null field) Succ. %" in md and "SDF Opt Steps" in md
    # provenance line: commit, problems, preset, command
    run = json.loads((mbm_run / "run.json").read_text())
    assert f"commit `{run['git']['commit'][:7]}`" in md
    assert "1 problems (1 set, problems 1), 2 lines · preset paper · planner reactive · fields none, sdf" in md
    assert run["command"] in md
    png = tmp_path / "docs" / "results" / "t2-tiny-table2.png"
    assert png.is_file() and png.stat().st_size > 10_000
    assert "![t2-tiny](results/t2-tiny-table2.png)" in md


def test_readme_markers_replaced_and_outside_kept(mbm_run, tmp_path, capsys):
    button = _button_run(tmp_path / "button")
    before = "# Title\r\n\nintro ü\n<!-- BEGIN report:table2 -->\nold table\n<!-- END report:table2 -->\nmiddle\n"
    between = "<!-- BEGIN report:table1 -->\n(placeholder)\n<!-- END report:table1 -->"
    readme = tmp_path / "README.md"
    readme.write_bytes((before + between + "\ntail without newline").encode())
    out = tmp_path / "docs" / "results.md"
    assert report.main([str(mbm_run), str(button), "--out", str(out), "--readme", str(readme)]) == 0
    new = readme.read_bytes().decode()
    head, rest = new.split("<!-- BEGIN report:table2 -->", 1)
    block2, rest = rest.split("<!-- END report:table2 -->", 1)
    mid, rest = rest.split("<!-- BEGIN report:table1 -->", 1)
    block1, tail = rest.split("<!-- END report:table1 -->", 1)
    assert head == "# Title\r\n\nintro ü\n" and mid == "\nmiddle\n" and tail == "\ntail without newline"
    assert "old table" not in block2 and "(placeholder)" not in block1
    (row,) = _table_rows(block2, "paper")
    assert row[1] == "OSQP" and len(row) == 2 + 2 * 3
    assert "`paper`: 1 problems, 2 runs, fields none, sdf" in block2 and "[docs/results.md](docs/results.md)" in block2
    # Table I: success over all trials, steps over the successful ones
    sdf_ee = _table_rows(block1, "SDF-based (EE only)")[0]
    assert sdf_ee[1:] == ["75.0 %", f"{(4 + 14 + 9) / 3:.2f}", f"{(0.72 + 3.77 + 0.95 + 1.10) / 4:.3f}", "4", "0"]
    cdflow = _table_rows(block1, "CDFlow")[0]
    assert cdflow[1:] == ["75.0 %", "4.00", f"{(5.10 + 5.60 + 5.02 + 5.31) / 4:.3f}", "4", "1"]
    assert "- 4 placements (provenance: [docs/results.md](docs/results.md))" in block1
    # No run folders, commits or stale marks in the README: they are the results document's
    assert "t2-tiny" not in block2 and "commit" not in block2 + block1 and "STALE" not in block2 + block1
    # a second run gives the same file (nothing accumulates between the markers)
    assert report.main([str(mbm_run), str(button), "--out", str(out), "--readme", str(readme)]) == 0
    assert readme.read_bytes().decode() == new


def test_readme_without_markers_is_left_untouched(mbm_run, tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_bytes(b"# A README\n<!-- BEGIN report:table2 -->\n<!-- END report:table2 -->\nno table1 markers\n")
    original = readme.read_bytes()
    out = tmp_path / "docs" / "results.md"
    assert report.main([str(mbm_run), "--out", str(out), "--readme", str(readme)]) == 2
    err = capsys.readouterr().err
    assert "<!-- BEGIN report:table1 -->" in err and "left untouched" in err and "Traceback" not in err
    assert readme.read_bytes() == original and not out.exists()


def test_a_fresh_run_is_current_and_a_changed_preset_is_stale(mbm_run, tmp_path, capsys):
    out = tmp_path / "results.md"
    assert report.main([str(mbm_run), "--out", str(out)]) == 0
    fresh = out.read_text()
    modules = json.loads((mbm_run / "run.json").read_text())["modules"]
    assert {"cdflow_drake.planners.reactive", "cdflow_drake.fields.sdf", "cdflow_drake.fields.null"} <= set(modules)
    n = len(set(modules) - set(report.RENDER_MODULES))
    assert "STALE" not in fresh and f"Current: the {n} project modules it loaded are unchanged" in fresh

    changed = _copy(mbm_run, tmp_path / "changed-preset")
    meta = json.loads((changed / "run.json").read_text())
    meta["config"]["options"] = {"reactive": {"safety": True}}  # not what the paper preset is today
    (changed / "run.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert report.main([str(changed), "--out", str(out)]) == 0
    md, err = out.read_text(), capsys.readouterr().err
    for text in (md, err):
        assert "STALE: reactive preset 'paper' safety: run True, now None" in text


def _with_meta(run: Path, dest: Path, edit) -> Path:
    """A copy of ``run`` whose run.json ``edit(meta)`` changed."""
    copy = _copy(run, dest)
    meta = json.loads((copy / "run.json").read_text())
    edit(meta)
    (copy / "run.json").write_text(json.dumps(meta))
    return copy


def test_a_changed_or_gone_module_makes_a_run_stale(mbm_run, tmp_path, capsys):
    out = tmp_path / "results.md"

    def fake_hash(meta):
        meta["modules"]["cdflow_drake.planners.reactive"] = "0" * 64  # as if the run had loaded other code
        meta["modules"]["cdflow_drake.planners.gone_since"] = "1" * 64  # a module that no longer exists
        meta["modules"]["benchmarks.tables"] = "2" * 64  # the report's own: recomputed, never stale

    stale = _with_meta(mbm_run, tmp_path / "stale", fake_hash)
    capsys.readouterr()
    assert report.main([str(stale), "--out", str(out)]) == 0
    md, err = out.read_text(), capsys.readouterr().err
    for text in (md, err):
        assert "STALE: 1 module(s) it loaded changed since: cdflow_drake.planners.reactive; " in text
        assert "1 module(s) it loaded are gone: cdflow_drake.planners.gone_since" in text  # 1: not benchmarks.tables
    assert f"- `{stale}`: STALE: 1 module(s) changed, 1 module(s) gone" in md

    # an earlier invocation (history) made with other code: its lines are stale too
    def old_invocation(meta):
        meta["history"] = [{"start_time": meta["start_time"], "modules": {"cdflow_drake.oracle": "3" * 64}}]

    earlier = _with_meta(mbm_run, tmp_path / "earlier", old_invocation)
    assert report.main([str(earlier), "--out", str(out)]) == 0
    assert "STALE: 1 module(s) it loaded changed since: cdflow_drake.oracle" in out.read_text()


def test_a_run_without_module_hashes_says_so(mbm_run, tmp_path, capsys):
    """Older runs (no ``modules`` in run.json, nor weights) cannot be checked: a clear line, not a crash."""

    def strip(meta):
        del meta["modules"], meta["weights"]
        meta["history"] = [{"start_time": meta["start_time"], "modules": None}]

    old = _with_meta(mbm_run, tmp_path / "old", strip)
    out = tmp_path / "results.md"
    assert report.main([str(old), "--out", str(out)]) == 0
    md = out.read_text()
    assert "STALE: module hashes not recorded (run.json has no `modules`): rerun to check staleness" in md
    assert f"- `{old}`: STALE: module hashes not recorded" in md

    def half(meta):  # one invocation with hashes, an earlier one without
        meta["history"] = [{"start_time": meta["start_time"], "modules": None}]

    mixed = _with_meta(mbm_run, tmp_path / "mixed", half)
    assert report.main([str(mixed), "--out", str(out)]) == 0
    assert "STALE: module hashes not recorded for 1 of its 2 invocations" in out.read_text()


def test_changed_weights_make_a_run_stale(tmp_path, capsys):
    """The weights a run's learned fields loaded are compared by hash: the shipped file, or a --weights file."""
    from cdflow_drake.provenance import run_metadata

    button = _button_run(tmp_path / "button")  # fields sdf-ee and cdflow
    meta = json.loads((button / "run.json").read_text())
    meta.update({k: v for k, v in run_metadata(["benchmarks.button"]).items() if k in ("weights", "modules")})
    (button / "run.json").write_text(json.dumps(meta))
    out = tmp_path / "results.md"
    assert report.main([str(button), "--out", str(out)]) == 0
    md = out.read_text()
    assert "shipped cdflow.pt hash" in md and "cdf.pt" not in md and "STALE" not in md  # cdf: not used

    meta["weights"]["cdflow"]["sha256"] = "f" * 64
    (button / "run.json").write_text(json.dumps(meta))
    assert report.main([str(button), "--out", str(out)]) == 0
    assert "STALE: shipped cdflow.pt changed: run ffffffffffff, now " in out.read_text()

    other = tmp_path / "other.pt"  # --weights cdflow=PATH: that file is compared, and its record must be of it
    other.write_bytes(b"weights")
    meta["command"] += f" --weights cdflow={other}"
    meta["argv"] = meta["command"].split()[2:]
    meta["weights"]["cdflow"] = {"path": str(other), "sha256": hashlib.sha256(b"weights").hexdigest()}
    (button / "run.json").write_text(json.dumps(meta))
    assert report.main([str(button), "--out", str(out)]) == 0
    assert f"cdflow: weights {other} (by --weights) hash " in out.read_text()
    other.write_bytes(b"retrained")
    assert report.main([str(button), "--out", str(out)]) == 0
    assert f"STALE: cdflow: weights {other} (by --weights) changed" in out.read_text()


def test_check_file_without_metadata_is_unverifiable_with_it_is_checked(tmp_path, capsys):
    by_set = {"box_panda": {"configurations": 120, "colliding": 30, "free_at_margin": 0.1, "sign_agreement": 0.9,
                            "false_alarm_1cm": 0.02}}
    doc = {"args": {"mbm": True, "problems": "1", "sets": ["box_panda"], "perturb": 4, "sigma": 0.15,
                    "density": 1500.0, "fields": ["cdflow"], "weights": []},
           "results": {"cdflow": {**by_set["box_panda"], "by_set": by_set}}}
    (tmp_path / "check").mkdir()
    (tmp_path / "check" / "p1.json").write_text(json.dumps(doc))
    out = tmp_path / "results.md"
    assert report.main([str(tmp_path / "check"), "--out", str(out)]) == 0
    md = out.read_text()
    assert "| cdflow | 120 | 30 | 10.0 % | 90.0 % | 2.0 % |" in md
    assert "STALE: no commit, date or machine recorded" in md and "--problems 1" in md
    # a check made at HEAD with its run metadata (evaluate --mbm writes "meta"): dated, current, its weights checked
    from cdflow_drake.provenance import run_metadata

    meta = run_metadata(["cdflow_drake.evaluate", "--mbm"])
    meta.update(end_time=meta["start_time"], wall_s=12.0)
    (tmp_path / "check" / "p1.json").write_text(json.dumps({**doc, "meta": meta}))
    assert report.main([str(tmp_path / "check"), "--out", str(out)]) == 0
    md = out.read_text()
    assert "no commit, date or machine recorded" not in md and f"commit `{meta['git']['commit'][:7]}`" in md
    assert "cdflow.pt hash" in md  # the recorded weights hash compared with the shipped file


def _error(argv: list[str], capsys) -> str:
    assert report.main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_bad_folders_give_clear_errors(mbm_run, tmp_path, capsys):
    out = str(tmp_path / "results.md")
    empty = tmp_path / "empty"
    empty.mkdir()
    err = _error([str(empty), "--out", out], capsys)
    assert f"{empty}: no results.jsonl (benchmarks.mbm), trials.jsonl (benchmarks.button)" in err

    err = _error([str(tmp_path / "nope"), "--out", out], capsys)
    assert "no such file or folder" in err

    no_meta = _copy(mbm_run, tmp_path / "no-meta")
    (no_meta / "run.json").unlink()
    err = _error([str(no_meta), "--out", out], capsys)
    assert f"{no_meta / 'run.json'} is missing" in err and "--resume" in err

    blank = _copy(mbm_run, tmp_path / "blank")
    (blank / "results.jsonl").write_text("")
    err = _error([str(blank), "--out", out], capsys)
    assert f"{blank / 'results.jsonl'} is empty" in err and "--resume" in err

    cut = _copy(mbm_run, tmp_path / "cut")
    text = (cut / "results.jsonl").read_text()
    (cut / "results.jsonl").write_text(text[: len(text) - 40])  # the last line cut short, as by a kill
    err = _error([str(cut), "--out", out], capsys)
    assert f"{cut / 'results.jsonl'} line 2 is truncated" in err and "--resume" in err

    partial = _copy(mbm_run, tmp_path / "partial")
    (partial / "results.jsonl").write_text(json.dumps({"set": "box_panda", "index": 1}) + "\n")
    err = _error([str(partial), "--out", out], capsys)
    assert "line 1 lacks the key(s) solver, field, planner" in err
    assert not Path(out).exists()


def test_planners_side_by_side_with_ompl(mbm_run, tmp_path):
    """``benchmarks.peers``: with an OMPL run beside a reactive one, the document gets the side-by-side table on
    their shared problem (success, median and 95th-percentile time, median length of the successes from
    ``extras.jsonl``); without an OMPL run it has none; the OMPL run records the OMPL planner's module."""
    pytest.importorskip("ompl", reason="the OMPL peers need ompl: pip install -e '.[peers]'")
    import numpy as np

    from benchmarks import mbm

    ompl_run = tmp_path / "ompl-tiny"
    assert mbm.main(["--planner", "ompl-rrtconnect", "--problems", "1", "--sets", "box_panda", "--workers", "0",
                     "--out", str(ompl_run), "--no-progress", "--quiet"]) == 0
    out = tmp_path / "results.md"
    assert report.main([str(mbm_run), str(ompl_run), "--out", str(out)]) == 0
    md = out.read_text()
    assert "## Planners side by side (benchmarks.peers)" in md and "On the 1 problems that every row" in md
    extras = {(e["planner"], e["field"]): e for e in map(json.loads, (mbm_run / "extras.jsonl").read_text().splitlines())}
    lines = {(r["planner"], r["field"]): r for r in map(json.loads, (mbm_run / "results.jsonl").read_text().splitlines())}
    for field in ("none", "sdf"):
        (row,) = [c for c in _table_rows(md, "t2-tiny") if c[3] == field]
        r, e = lines[("reactive", field)], extras[("reactive", field)]
        assert e["length_rad"] > 0
        length = f"{e['length_rad']:.2f}" if r["success"] else "–"
        assert row == ["t2-tiny", "paper", "reactive", field, "osqp", f"{100.0 * r['success']:.1f}",
                       f"{r['plan_time_s']:.3f}", f"{np.percentile([r['plan_time_s']], 95):.2f}", length]
    (orow,) = _table_rows(md, "ompl-tiny")
    assert orow[1:5] == ["–", "ompl-rrtconnect", "exact", "ompl"]
    # the same configuration in a second folder is merged into its row (a problem counted once)
    twin = _copy(mbm_run, tmp_path / "t2-tiny-twin")
    assert report.main([str(mbm_run), str(twin), str(ompl_run), "--out", str(out)]) == 0
    assert len([c for c in _table_rows(out.read_text(), "t2-tiny") if c[3] == "none"]) == 1
    assert report.main([str(mbm_run), "--out", str(out)]) == 0
    assert "Planners side by side" not in out.read_text()
    # --peers: the side-by-side table from other folders, without their own sections
    assert report.main([str(mbm_run), "--peers", str(mbm_run), str(ompl_run), "--out", str(out)]) == 0
    md = out.read_text()
    assert "Planners side by side" in md and _table_rows(md, "ompl-tiny") and "## ompl-tiny:" not in md
    modules = json.loads((ompl_run / "run.json").read_text())["modules"]
    assert {"cdflow_drake.planners.ompl", "cdflow_drake.oracle"} <= set(modules)


def test_headline_keeps_the_shipped_rows_of_a_run_with_labelled_weights():
    """``--weights cdflow-old=OLD`` adds a field beside the shipped ones: the headline keeps the shipped rows and
    leaves the label's out; ``--weights cdflow=NEW`` replaces the shipped field: the whole run is left out."""
    rows = [{"field": f, "set": "box_panda", "index": 1} for f in ("none", "cdflow", "cdflow-old")]
    side = report.Run(Path("results/side"), "mbm", rows, {"command": "python -m benchmarks.mbm --weights cdflow-old=O.pt"})
    repl = report.Run(Path("results/repl"), "mbm", rows[:2], {"command": "python -m benchmarks.mbm --weights cdflow=N.pt"})
    chosen, notes = report._headline_runs([side, repl], "mbm")
    assert [r.path.name for r in chosen] == ["side"] and [x["field"] for x in chosen[0].rows] == ["none", "cdflow"]
    assert "rows of cdflow-old left out" in notes[0] and "`results/repl` left out" in notes[1]
    assert len(side.rows) == 3  # the run itself is not changed


def test_a_run_of_several_solvers_gets_their_median_step_times(tmp_path):
    """Two solvers in one run: the results page has each one's median solver time per step from extras.jsonl."""
    from benchmarks import mbm

    run = tmp_path / "t2-two-solvers"
    argv = ["--preset", "paper", "--field", "none", "--solver", "osqp", "qp-daqp", "--problems", "1", "--sets",
            "box_panda", "--workers", "0", "--out", str(run), "--no-progress", "--quiet"]
    assert mbm.main(argv) == 0
    out = tmp_path / "docs" / "results.md"
    assert report.main([str(run), "--out", str(out)]) == 0
    md = out.read_text()
    assert "Step time (median over the runs of solver time / steps, ms" in md
    lines = {r["solver"]: r for r in map(json.loads, (run / "results.jsonl").read_text().splitlines())}
    extras = {r["solver"]: r for r in map(json.loads, (run / "extras.jsonl").read_text().splitlines())}
    for solver, label in (("osqp", "OSQP"), ("qp-daqp", "DAQP (qps)")):
        ms = 1000.0 * extras[solver]["solver_time_s"] / lines[solver]["opt_steps"]
        assert [f"{ms:.2f}"] in [cells[1:] for cells in _table_rows(md, label) if len(cells) == 2]
