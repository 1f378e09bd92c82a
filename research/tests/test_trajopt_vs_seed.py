"""``research.tools.trajopt_vs_seed`` on a hand-made result folder: the counts and medians it reports."""

from __future__ import annotations

import json

from research.tools.trajopt_vs_seed import summarise


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_counts_and_medians(tmp_path):
    base = {"set": "box_panda", "field": "cdflow"}
    res, ext = [], []
    # problem 1: both succeed, trajopt 0.8 of the seed; 2: the seed succeeds, trajopt fails; 3: the seed fails,
    # trajopt succeeds with a blend at 0.9
    for i, (seed_ok, ok, length, blend, kept) in enumerate([(True, True, 8.0, 1.0, False),
                                                          (True, False, 10.0, 0.0, True),
                                                          (False, True, 9.0, 0.5, False)], start=1):
        res.append({**base, "index": i, "solver": "osqp", "planner": "reactive", "success": seed_ok,
                    "plan_time_s": 0.5, "opt_steps": 100})
        res.append({**base, "index": i, "solver": "osqp", "planner": "trajopt", "success": ok,
                    "plan_time_s": 1.0 + i, "opt_steps": 10})
        ext.append({**base, "index": i, "solver": "osqp", "planner": "trajopt", "length_rad": length,
                    "seed_length_rad": 10.0, "seed_time_s": 0.5, "kept_seed": kept, "blend": blend,
                    "within_dynamic_limits": ok})
    _write(tmp_path / "results.jsonl", res)
    _write(tmp_path / "extras.jsonl", ext)
    (r,) = summarise(tmp_path)
    assert (r["problems"], r["seed_success"], r["success"], r["lost"]) == (3, 2, 2, 1)
    assert abs(r["length_ratio"] - 0.85) < 1e-12  # median of 0.8 and 0.9 (the successes)
    assert (r["kept_seed"], r["blended"], r["within_limits"]) == (1, 1, 2)
    assert r["plan_s"] == 3.0 and r["optimiser_s"] == 2.5 and r["iterations"] == 10
