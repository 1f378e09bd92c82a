"""Planners side by side on the same problems: success, plan time (median, 95th percentile) and path length.

The project's planners against their field-less peers (OMPL's, Drake's KTO: the registry's planners that take no
field; issue #21's table), from ``benchmarks.mbm`` result folders, never retyped:

    python -m benchmarks.report results/ompl-800 results/all800-robust results/all800-field --out docs/results.md

puts this table in the document whenever the folders hold a field-less planner and another planner (the peers'
rows first). A row is one configuration (preset, planner, field, solver); runs of one configuration on different problems (a benchmark split
by sets over two processes) are merged into its row, a problem in two runs counted once. Every row is measured on
the problems that all rows share (their count is in the sentence above the table), so a folder of problems 1-8 next
to one of all 800 compares problems 1-8. Path lengths (the executed path's joint-space length, rad: ``length_rad``
in ``extras.jsonl``) are the medians over each row's successes; a row with no ``length_rad`` recorded for its
successes shows "–".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.mbm import KEY_FIELDS as KEY
from cdflow_drake.planners.registry import planner_names, preset_planners
from cdflow_drake.result_log import latest_lines

COLUMNS = ("Runs", "Preset", "Planner", "Field", "Solver", "Succ. %", "Median time s", "p95 time s",
           "Median length rad")


def read_lengths(folder: Path) -> dict[tuple, float]:
    """``length_rad`` per result key from a run's ``extras.jsonl`` (the last line of a key counts); {} if none."""
    lines = latest_lines(Path(folder) / "extras.jsonl", KEY)
    return {k: float(d["length_rad"]) for k, d in lines.items() if d.get("length_rad") is not None}


def _groups(runs, preset_of) -> dict[tuple, list[dict]]:
    """Rows per configuration (preset, planner, field, solver), over all ``runs`` (runs of one configuration on
    different problems are one row; a problem in two runs counts once, the first given); the run names in each."""
    groups: dict[tuple, dict[tuple, dict]] = {}
    names: dict[tuple, list[str]] = {}
    with_presets = set(preset_planners())  # the planners --preset configures (the others' rows show none)
    for run in runs:
        lengths = read_lengths(run.path)
        for row in run.rows:
            preset = preset_of(run) if row["planner"] in with_presets else "–"
            g = (preset, row["planner"], row["field"], row["solver"])
            rows = groups.setdefault(g, {})
            if (row["set"], row["index"]) in rows:
                continue
            rows[(row["set"], row["index"])] = {**row, "length_rad": lengths.get(tuple(row[k] for k in KEY))}
            if run.name not in names.setdefault(g, []):
                names[g].append(run.name)
    return {(", ".join(names[g]), *g): list(rows.values()) for g, rows in groups.items()}


def side_by_side(runs, preset_of) -> tuple[int, list[list[str]]] | None:
    """(number of shared problems, table rows) for the ``mbm`` ``runs``; None unless they hold a field-less planner
    (``planner_names(takes_field=False)``) and another one. ``preset_of(run)``: the run's preset name."""
    groups = _groups([r for r in runs if r.kind == "mbm"], preset_of)
    planners = {g[2] for g in groups}
    peers = set(planner_names(takes_field=False))
    if not planners & peers or len(planners) < 2:
        return None
    shared = set.intersection(*({(r["set"], r["index"]) for r in rows} for rows in groups.values()))
    table = []
    peers_first = sorted(groups, key=lambda g: (g[2] not in peers, g[1:], g))
    for g in peers_first:
        rows = [r for r in groups[g] if (r["set"], r["index"]) in shared]
        if not rows:
            continue
        t = np.array([r["plan_time_s"] for r in rows if r["plan_time_s"] is not None], dtype=np.float64)
        lengths = [r["length_rad"] for r in rows if r["success"] and r["length_rad"] is not None]
        succ = 100.0 * np.mean([bool(r["success"]) for r in rows])
        table.append([
            *g,
            f"{succ:.1f}",
            f"{np.median(t):.3f}" if len(t) else "–",
            f"{np.percentile(t, 95):.2f}" if len(t) else "–",
            f"{np.median(lengths):.2f}" if lengths else "–",
        ])
    return len(shared), table
