"""Every notebook in notebooks/ runs top to bottom on small inputs (nbclient), and is committed without outputs.

Each notebook reads its parameters from environment variables (see its first code cell); the values here keep
each run to seconds. The kernel inherits this process's environment, and runs in the repository root.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
EXPECTED = {"mbm_analysis.ipynb", "field_analysis.ipynb", "quickstart.ipynb"}


def _synthetic_rows() -> list[dict]:
    """Rows of other sets, solvers, fields and planners (incl. failures and missing values)."""
    rows = []
    for index in (1, 2, 3):
        for solver, field in (("qrqp", "cdf"), ("qrqp", "sdf"), ("ipopt", "cdflow")):
            ok = (index + len(field)) % 2 == 0
            rows.append(
                {
                    "set": "table_pick_panda",
                    "index": index,
                    "solver": solver,
                    "field": field,
                    "planner": "reactive",
                    "success": ok,
                    "collision_free": ok or index == 3,
                    "reached_goal": ok,
                    "track_error_rad": 0.004 if ok else 0.7,
                    "opt_steps": 40 + 7 * index,
                    "plan_time_s": 0.05 * index,
                    "field_time_s": 0.02 * index,
                    "min_clearance_m": 0.01 if ok else -0.002,
                    "failure_reason": None if ok else f"qrqp failed in step {index}: infeasible",
                }
            )
        rows.append(
            {
                "set": "table_pick_panda",
                "index": index,
                "solver": "ipopt",
                "field": "exact",
                "planner": "drake-kto",
                "success": index == 1,
                "collision_free": None,
                "reached_goal": index == 1,
                "track_error_rad": None,
                "opt_steps": None,
                "plan_time_s": 1.5,
                "field_time_s": 0.0,
                "min_clearance_m": None,
                "failure_reason": None if index == 1 else "error: RuntimeError: boom",
            }
        )
    return rows


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory) -> Path:
    """A real two-problem benchmark run (box, sdf, OSQP) plus synthetic lines and one broken line."""
    out = tmp_path_factory.mktemp("mbm")
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.mbm",
        "--field",
        "sdf",
        "--solver",
        "osqp",
        "--sets",
        "box",
        "--problems",
        "1-2",
        "--workers",
        "0",
        "--no-progress",
        "--quiet",
        "--out",
        str(out),
    ]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=120)
    with open(out / "results.jsonl", "a", encoding="utf-8") as f:
        for row in _synthetic_rows():
            f.write(json.dumps(row) + "\n")
        f.write('{"set": "box_panda", "index": 9, "trunc')  # a line cut short by a killed run
    return out


NOTEBOOK_ENV = {
    "mbm_analysis.ipynb": {},
    "field_analysis.ipynb": {
        "FIELD_GRID": "9",
        "FIELD_PROJ": "12",
        "FIELD_SAMPLES": "48",
        "FIELD_MC": "4",
        "FIELD_DENSITY": "60",
        "FIELD_REF_SEEDS": "1",
    },
    "quickstart.ipynb": {"QS_DENSITY": "60", "QS_BATCH": "2", "QS_MESHCAT": "0"},
}


def test_notebooks_present():
    assert EXPECTED <= {p.name for p in NOTEBOOKS}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        assert cell.get("outputs", []) == [], f"{path.name} cell {i} has outputs: clear them before committing"
        assert cell.get("execution_count") is None, f"{path.name} cell {i} has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, results_dir, monkeypatch, tmp_path):
    env = {"MBM_RESULTS": str(results_dir), "OMP_NUM_THREADS": "1", **NOTEBOOK_ENV.get(path.name, {})}
    if path.name == "mbm_analysis.ipynb":
        env["MBM_SAVE_FIGS"] = str(tmp_path / "figs")
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}, allow_errors=False
    )
    client.execute()  # raises CellExecutionError with the cell's traceback on any error
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    text = "".join(
        o.get("text", "")
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.output_type == "stream"
    )
    if path.name == "mbm_analysis.ipynb":
        assert "Table II" in text and "box_panda" in text and "table_pick_panda" in text
        assert "1 unreadable line(s) skipped" in text
        assert len(list((tmp_path / "figs").glob("*.png"))) >= 4
    n_images = sum(
        "image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert n_images >= 1, f"{path.name} showed no figure"
