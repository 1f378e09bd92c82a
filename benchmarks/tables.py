"""The paper's tables as text and CSV rows: Table II (MBM) with its outcomes, step times and per-set breakdown,
and Table I (button task).

The numbers come from ``cdflow_drake.metrics`` (its module doc defines each metric: Succ. %, Track., Opt Steps
and over which runs each averages); this module lays them out: display labels, columns, the wide CSV rows of
Table II, ``write_csv``. The orders and ``summary`` are the metrics module's (``tables.summary`` is
``metrics.summary``).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

from cdflow_drake import metrics
from cdflow_drake.metrics import FIELD_ORDER, PLANNER_ORDER, SOLVER_ORDER, summary
from cdflow_drake.metrics import order as _order

SOLVER_LABEL = {
    "ipopt": "IPOPT",
    "qrqp": "QRQP",
    "osqp": "OSQP",
    "qpoases": "qpOASES",
    "ompl": "OMPL",
    "qp-daqp": "DAQP (qps)",
    "qp-proxqp": "ProxQP (qps)",
    "qp-quadprog": "quadprog (qps)",
    "qp-piqp": "PIQP (qps)",
    "qp-clarabel": "Clarabel (qps)",
    "qp-highs": "HiGHS (qps)",
}
"""Display names; ``(qps)``: the step QP through qpsolvers (``planners.backends.qpsolvers_qp``)."""
FIELD_LABEL = {
    "none": "None (null field)",
    "sdf": "SDF",
    "sdf-points": "SDF (points)",
    "sdf-ee": "SDF-EE",
    "cdf": "CDF",
    "cdflow": "CDFlow",
    "cdflow-mc": "CDFlow-MC",
    "cdf-first-order": "CDF to 1st order (Drake)",
    "exact": "Exact (Drake)",
}
BUTTON_FIELD_LABEL = {
    "sdf-ee": "SDF-based (EE only)",
    "sdf": "SDF (whole body)",
    "sdf-points": "SDF points (whole body)",
    "cdf": "CDF (Li et al.)",
    "cdflow": "CDFlow",
    "cdflow-mc": "CDFlow (MC gradient)",
}


def _fmt(x, spec: str, width: int) -> str:
    return f"{'-':>{width}s}" if x is None else f"{x:{width}{spec}}"


def _method(planner: str, solver: str, one_planner: bool) -> str:
    label = SOLVER_LABEL.get(solver, solver)
    return label if one_planner else f"{planner} / {label}"


TABLE2_COLUMNS = (
    ("Succ.%", "success_pct", "succ_pct", ".0f"),
    ("Track.", "track_rad", "track_rad", ".2f"),
    ("Steps", "opt_steps", "opt_steps", ".0f"),
)
OUTCOME_COLUMNS = (("Reach%", "reached_pct", "reached_pct", ".0f"), ("Free%", "collision_free_pct", "free_pct", ".0f"))


def table2(rows: Sequence[dict]) -> tuple[str, list[dict]]:
    """The paper's Table II: rows = (planner,) solver; for each field: Succ. %, Track. rad, Opt Steps.

    Returns (printable text, CSV rows: one per table row, wide, ``<field>_succ_pct`` etc. plus ``<field>_n``).
    """
    title = (
        "Table II: MotionBenchMaker ({n} problems; Succ. % | Track. = mean ||q_final - q_goal|| rad | "
        "Opt Steps = mean steps, all runs)"
    )
    return _wide_table(rows, title, TABLE2_COLUMNS)


def outcomes(rows: Sequence[dict]) -> tuple[str, list[dict]]:
    """Where success is lost, same layout as Table II: for each field, the % of runs that reached the goal and
    the % whose executed path passed Drake's dense check (success needs both)."""
    title = (
        "Outcomes ({n} problems; Reach% = final configuration within the goal tolerance | Free% = executed "
        "path collision-free under Drake's dense check)"
    )
    return _wide_table(rows, title, OUTCOME_COLUMNS)


def _wide_table(rows: Sequence[dict], title: str, columns) -> tuple[str, list[dict]]:
    """Rows = (planner,) solver; a group of ``columns`` (header, stat key, CSV suffix, format) per field."""
    if not rows:
        return "(no results)", []
    stats = {(s["planner"], s["solver"], s["field"]): s for s in summary(rows)}
    fields = _order({k[2] for k in stats}, FIELD_ORDER)
    planners = _order({k[0] for k in stats}, PLANNER_ORDER)
    one_planner = len(planners) == 1
    method_w = 18 if one_planner else 28
    cw = 7 * len(columns) + 1
    head1 = f"{'':{method_w}s}" + "".join(f"| {FIELD_LABEL.get(f, f):^{cw - 2}s}" for f in fields)
    head2 = f"{'Method':{method_w}s}" + "".join("| " + " ".join(f"{h:>6s}" for h, *_ in columns) + " " for _ in fields)
    n_problems = len({(r["set"], r["index"]) for r in rows})
    lines = [title.format(n=n_problems), head1, head2, "-" * len(head2)]
    csv_rows = []
    for planner in planners:
        for solver in _order({k[1] for k in stats if k[0] == planner}, SOLVER_ORDER):
            method = _method(planner, solver, one_planner)
            line = f"{method:{method_w}s}"
            crow: dict = {"method": method, "planner": planner, "solver": solver}
            for f in fields:
                s = stats.get((planner, solver, f))
                if s is None:
                    line += f"| {'':{cw - 2}s}"
                    crow.update({f"{f}_{suffix}": None for _, _, suffix, _ in columns})
                    crow[f"{f}_n"] = None
                    continue
                line += "| " + " ".join(_fmt(s[key], fmt, 6) for _, key, _, fmt in columns) + " "
                crow.update({f"{f}_{suffix}": s[key] for _, key, suffix, _ in columns})
                crow[f"{f}_n"] = s["n"]
            lines.append(line)
            csv_rows.append(crow)
    ns = {s["n"] for s in stats.values()}
    if len(ns) > 1:
        lines.append(f"(cells have different numbers of runs: {min(ns)}..{max(ns)}; the run is incomplete)")
    return "\n".join(lines), csv_rows


def step_times(rows: Sequence[dict]) -> tuple[str, list[dict]]:
    """Per-step solver time (``metrics.step_time_stats``): rows = (planner,) solver; for each field, the median
    over runs of ``solver_time_s / opt_steps`` in ms. Rows need ``solver_time_s`` (``extras.jsonl``); runs
    without it or without steps are left out.

    Returns (printable text, CSV rows: one per (planner, solver, field) with ``n`` runs, ``step_ms_median`` and
    ``step_ms_mean``).
    """
    csv_rows = metrics.step_time_stats(rows)
    if not csv_rows:
        return "(no step times)", []
    stats = {(s["planner"], s["solver"], s["field"]): s for s in csv_rows}
    fields = _order({k[2] for k in stats}, FIELD_ORDER)
    planners = _order({k[0] for k in stats}, PLANNER_ORDER)
    method_w = 18 if len(planners) == 1 else 28
    head = f"{'Method':{method_w}s}" + "".join(f"| {FIELD_LABEL.get(f, f)[:14]:>14s} " for f in fields)
    lines = ["Step time (median ms of solver time / steps over the runs; field calls excluded)", head, "-" * len(head)]
    for planner in planners:
        for solver in _order({k[1] for k in stats if k[0] == planner}, SOLVER_ORDER):
            line = f"{_method(planner, solver, len(planners) == 1):{method_w}s}"
            for f in fields:
                s = stats.get((planner, solver, f))
                line += f"| {_fmt(None if s is None else s['step_ms_median'], '.3f', 14)} "
            lines.append(line)
    return "\n".join(lines), csv_rows


def per_set(rows: Sequence[dict]) -> tuple[str, list[dict]]:
    """Per-set breakdown: for each (planner, field), rows = sets (and all), columns = solvers, cell = Succ. %.

    Returns (printable text, long CSV rows: ``metrics.per_set_stats``).
    """
    if not rows:
        return "(no results)", []
    csv_rows = metrics.per_set_stats(rows)
    by_set = {(r["set"], r["planner"], r["solver"], r["field"]): r for r in csv_rows}
    overall = {(s["planner"], s["solver"], s["field"]): s for s in summary(rows)}
    sets = sorted({r["set"] for r in rows})
    blocks = []
    for planner in _order({r["planner"] for r in rows}, PLANNER_ORDER):
        for f in _order({r["field"] for r in rows if r["planner"] == planner}, FIELD_ORDER):
            solvers = _order({r["solver"] for r in rows if r["planner"] == planner and r["field"] == f}, SOLVER_ORDER)
            labels = [SOLVER_LABEL.get(s, s) for s in solvers]
            widths = [max(8, len(label)) for label in labels]
            head = f"{'set':26s} {'n':>4s}" + "".join(f" {label:>{w}s}" for label, w in zip(labels, widths))
            lines = [f"Per set, success % ({planner}, field {FIELD_LABEL.get(f, f)}):", head, "-" * len(head)]
            for st in [*sets, None]:
                cells = [
                    by_set.get((st, planner, s, f)) if st is not None else overall.get((planner, s, f)) for s in solvers
                ]
                first = next((c for c in cells if c), None)
                line = f"{st or 'all':26s}" + (f" {'-':>4s}" if first is None else f" {first['n']:4d}")
                line += "".join(
                    f" {'-':>{w}s}" if c is None else f" {c['success_pct']:{w}.1f}" for c, w in zip(cells, widths)
                )
                lines.append(line)
            blocks.append("\n".join(lines))
    return "\n\n".join(blocks), csv_rows


def write_csv(path: Path, rows: Sequence[dict]) -> None:
    """Rows (dicts) as CSV; the header is the union of the keys in first-seen order."""
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})


# ----------------------------------------------------------------------------------------------- Table I
def table1(rows: Sequence[dict], settings: str = "") -> tuple[str, list[dict], str, list[dict]]:
    """Table I: rows = fields: Success Rate, Avg. Steps (successful trials), Query Time (ms).

    ``settings``: the run's non-default options, shown in the title. Returns (text, CSV rows: per field, the
    ``metrics.button_summary`` aggregates with the ``method`` label, per-category text, per-category CSV rows).
    """
    if not rows:
        return "(no results)", [], "", []
    per_field, cout = metrics.button_summary(rows)
    out = [{"field": s["field"], "method": BUTTON_FIELD_LABEL.get(s["field"], s["field"]), **s} for s in per_field]
    n_trials = len({r["trial"] for r in rows})
    head = f"{'Method':24s} {'Success Rate':>12s} {'Avg. Steps':>10s} {'Query Time (ms)':>15s} {'n':>5s}"
    title = f"Table I: whole-body button task ({n_trials} placements{', ' + settings if settings else ''})"
    lines = [title, head, "-" * len(head)]
    for s in out:
        lines.append(
            f"{s['method']:24s} {_fmt(s['success_pct'], '.1f', 11)}% {_fmt(s['avg_steps'], '.2f', 10)} "
            f"{_fmt(s['query_time_ms'], '.3f', 15)} {s['n']:5d}"
        )
    cats = sorted({r.get("category", "") for r in rows})
    by_cat = {(s["field"], s["category"]): s for s in cout}
    chead = f"{'Method':24s}" + "".join(f" {c:>22s}" for c in cats)
    clines = ["By placement category: success % (avg. steps)", chead, "-" * len(chead)]
    for f in (s["field"] for s in per_field):
        line = f"{BUTTON_FIELD_LABEL.get(f, f):24s}"
        for c in cats:
            s = by_cat.get((f, c))
            if s is None:
                line += f" {'-':>22s}"
                continue
            steps = "-" if s["avg_steps"] is None else f"{s['avg_steps']:.2f}"
            text = f"{s['success_pct']:.1f} ({steps}) n={s['n']}"
            line += f" {text:>22s}"
        clines.append(line)
    return "\n".join(lines), out, "\n".join(clines), cout
