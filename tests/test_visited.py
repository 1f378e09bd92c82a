"""The planner-visited check: counts on known arrays, and one MBM problem planned, judged by Drake and resumed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cdflow_drake import visited


def test_body_group_maps_every_panda_body():
    assert [visited.body_group(f"panda_link{k}") for k in range(1, 7)] == [0, 1, 2, 3, 4, 5]
    for body in ("panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger"):
        assert visited.body_group(body) == 6
    assert visited.body_group("") == -1


def test_counts_and_summary_on_known_values():
    # 4 colliding (2 read free, 1 of them at the margin), 2 free (1 read free).
    value = np.array([0.05, 0.001, -0.1, -0.2, 0.3, -0.01])
    distance = np.array([-0.001, -0.02, -0.003, 0.0, 0.03, 0.004])
    group = np.array([6, 6, 2, 2, 6, 6])
    c = visited.counts(value, distance, group, margin=0.02)
    assert (c["n"], c["col"], c["free"], c["free_margin"]) == (6, 4, 2, 1)
    assert c["agree"] == 3  # the two colliding read inside, and the free one read free
    assert c["groups"][6] == [2, 1] and c["groups"][2] == [2, 0]
    assert sum(b[0] for b in c["bands"]) == 6
    s = visited.summarise([c, c])
    assert s["colliding"] == 8
    assert s["false_free"] == pytest.approx(0.5)
    assert s["false_free_at_margin"] == pytest.approx(0.25)
    assert s["colliding_value_q95_by_group"]["link3"] == pytest.approx(np.quantile([-0.1, -0.2] * 2, 0.95))
    assert s["colliding_value_q95_by_group"]["link1"] is None
    text = visited.markdown({"problems": 2, "successes": 1, "fields": {"f": {**s, "margin": 0.02}}}, "f", "p")
    assert "| f | 12 | 8 | 50.0 % | 25.0 % (margin 0.02) | 50.0 % |" in text


def test_one_problem_is_judged_by_drake_and_resumed(tmp_path):
    import motionbenchmaker_data as mbm
    from cdflow_drake.oracle import DrakeOracle

    out = tmp_path / "visited"
    s = visited.run(["box_panda"], [1], ["cdf-first-order"], out, plan_field="cdflow", progress=False)
    npz = out / "configurations" / "box_panda-1.npz"
    saved = np.load(npz)
    q, dist = saved["q"], saved["distance"]
    assert q.ndim == 2 and q.shape[1] == 7 and len(q) == s["fields"]["cdf-first-order"]["configurations"] > 10
    oracle = DrakeOracle.for_problem(mbm.load_problem("box_panda", 1))
    picks = np.linspace(0, len(q) - 1, 5).astype(int)
    assert np.allclose(oracle.min_distance(q[picks], max_distance=visited.CAP_M).distance, dist[picks])
    lines = (out / "visited.jsonl").read_text().splitlines()
    assert [json.loads(x)["field"] for x in lines] == ["cdf-first-order"]
    # A second field on the same problem: the plan is not run again (the configurations are reused).
    mtime = npz.stat().st_mtime_ns
    s2 = visited.run(["box_panda"], [1], ["cdf-first-order", "sdf-points"], out, plan_field="cdflow", progress=False)
    assert npz.stat().st_mtime_ns == mtime
    assert s2["fields"]["cdf-first-order"] == s["fields"]["cdf-first-order"]
    assert len((out / "visited.jsonl").read_text().splitlines()) == 2


def test_unknown_preset_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"unknown preset 'fast'.*field-robust"):
        visited.run(["box_panda"], [1], ["cdflow"], tmp_path, preset="fast", progress=False)


def test_weights_labels_put_two_weights_files_side_by_side(tmp_path, monkeypatch, capsys):
    """``--weights LABEL=PATH`` adds a field judged beside the shipped one: the same file reads the same values."""
    from cdflow_drake.fields.learned import weights_path
    from cdflow_drake.fields.registry import LABELLED_WEIGHTS_ENV

    monkeypatch.setenv(LABELLED_WEIGHTS_ENV, "{}")  # restored afterwards: the label does not leak
    out = tmp_path / "v"
    args = ["--sets", "box", "--problems", "1", "--fields", "cdflow", "cdflow-copy", "--out", str(out),
            "--weights", f"cdflow-copy={weights_path('cdflow')}", "--no-progress"]
    assert visited.main(args) == 0
    f = json.loads((out / "visited.json").read_text())["fields"]
    assert f["cdflow-copy"] == f["cdflow"] and f["cdflow"]["configurations"] > 10
    assert visited.main([*args[:-3], "--weights", "cdflow-copy=nowhere.pt"]) == 2
    assert "no such file" in capsys.readouterr().err
