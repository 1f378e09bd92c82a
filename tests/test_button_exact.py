"""cdflow_drake.button.exact_projection (Algorithm 1 from the start), judged by Drake; benchmarks.button_exact, the
CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import button_exact
from cdflow_drake import button
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.torch_robot import default_panda


@pytest.fixture(scope="module")
def placements():
    return button.generate_placements(10, seed=3)


def test_exact_projection_touches_the_button_no_farther_than_the_placements_own_contact(placements):
    p = placements[0]
    scene = button.button_scene(p["center"], 16)
    d, qs = button.exact_projection(default_panda(), button.HOME_Q, np.asarray(scene.points), n_global=4)
    assert qs is not None and np.isfinite(d)
    assert abs(np.linalg.norm(qs - button.HOME_Q) - d) < 1e-9
    # Drake: q* touches the button (within the mirror's 1e-7 tolerance; the judge's contact tolerance is 5 mm)
    assert DrakeOracle(scene.obstacles).min_distance(qs, max_distance=1.0).distance[0] <= 1e-3
    # the placement's own target configuration touches the sphere: the nearest contact is no farther (the 16 points
    # are 4 mm apart on the sphere, hence the small allowance)
    assert d <= np.linalg.norm(p["target_q"] - button.HOME_Q) + 0.05


def test_button_exact_cli_run_resume_and_report(tmp_path, capsys):
    out = tmp_path / "ex"
    args = [
        "--trials",
        "1",
        "--fields",
        "cdflow",
        "--button-points",
        "8",
        "--n-global",
        "2",
        "--out",
        str(out),
        "--no-progress",
    ]
    assert button_exact.main(args) == 0
    lines = [json.loads(x) for x in (out / "exact.jsonl").read_text().splitlines()]
    assert len(lines) == 1 and set(button_exact.KEYS) <= set(lines[0])
    assert {"cdflow_start", "cdflow_step1_mm", "cdflow_step1_contact"} <= set(lines[0])
    assert "exact succ. %" in capsys.readouterr().out
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["n_global"] == 2
    assert {"benchmarks.button_exact", "cdflow_drake.sampling.core"} <= set(run["modules"])  # Algorithm 1's too
    assert button_exact.main(args) == 2  # exists: --resume or --overwrite
    assert button_exact.main([*args, "--resume", "--seed", "4"]) == 2  # other placements: refused
    assert "seed" in capsys.readouterr().err
    assert button_exact.main([*args, "--resume", "--quiet"]) == 0  # nothing left to run
    assert len((out / "exact.jsonl").read_text().splitlines()) == 1
    assert button_exact.main(["--report", "--out", str(tmp_path / "none"), "--fields", "cdflow"]) == 2
    assert button_exact.main([*args, "--resume", "--fields", "nope"]) == 2
    # the report reads the folder: its provenance and the table, generated
    from benchmarks import report

    doc = tmp_path / "doc.md"
    assert report.main([str(out), "--out", str(doc)]) == 0
    text = doc.read_text()
    assert "Table I reference, the exact CDF" in text and "| category | n | median d* rad |" in text
    assert "cdflow one-step succ. %" in text and "2 global seeds per link group" in text
    assert "project modules it loaded are unchanged" in text
