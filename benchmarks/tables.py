"""The paper's tables from result rows: Table II (MBM) with a per-set breakdown, and Table I (button task).

Metric definitions (the paper does not say over which runs it averages; here, all runs of a cell):

- ``Succ. %``: 100 * mean(success) (success: goal reached and the dense Drake check free).
- ``Track. rad``: mean ``||q_final - q_goal||`` over all runs of the cell (the paper's note: "average L2 norm of
  the joint-space error"); ``track_success_rad`` in the CSVs averages the successful runs only.
- ``Opt Steps``: mean ``opt_steps`` over all runs (reactive: control steps; trajopt and drake-kto: solver
  iterations; ompl-*: waypoints of the simplified path); ``steps_success`` in the CSVs averages the successful
  runs only.

Table I (button): success rate over all trials, average steps over the successful trials (the paper: "upon
successful contact, the number of steps is recorded"), query time = mean wall time of one field evaluation.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from cdflow_drake.planners.registry import SOLVERS, get_planner, planner_names
from cdflow_drake.planners.status import PlanStatus, row_status

SOLVER_ORDER = tuple(dict.fromkeys([*SOLVERS, *(s for p in planner_names() for s in get_planner(p).solvers)]))
"""The registry's solvers, then the field-less planners' solver columns (``ompl``)."""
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
FIELD_ORDER = ("none", "sdf", "sdf-points", "sdf-ee", "cdf", "cdflow", "cdflow-mc", "cdf-first-order", "exact")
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
PLANNER_ORDER = planner_names()
"""The registered planners, in registration order (``cdflow_drake.planners.registry``)."""
BUTTON_FIELD_LABEL = {
    "sdf-ee": "SDF-based (EE only)",
    "sdf": "SDF (whole body)",
    "sdf-points": "SDF points (whole body)",
    "cdf": "CDF (Li et al.)",
    "cdflow": "CDFlow",
    "cdflow-mc": "CDFlow (MC gradient)",
}


def _order(values: Iterable[str], order: Sequence[str]) -> list[str]:
    vals = set(values)
    return [v for v in order if v in vals] + sorted(vals - set(order))


def _mean(xs) -> float | None:
    xs = [float(x) for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def _median(xs) -> float | None:
    xs = [float(x) for x in xs if x is not None and np.isfinite(x)]
    return float(np.median(xs)) if xs else None


def cell_stats(rows: Sequence[dict]) -> dict:
    """Aggregates of MBM result rows (one cell of Table II)."""
    n = len(rows)
    ok = [r for r in rows if r.get("success")]
    return {
        "n": n,
        "success_pct": 100.0 * len(ok) / n if n else None,
        "track_rad": _mean(r.get("track_error_rad") for r in rows),
        "opt_steps": _mean(r.get("opt_steps") for r in rows),
        "track_success_rad": _mean(r.get("track_error_rad") for r in ok),
        "steps_success": _mean(r.get("opt_steps") for r in ok),
        "reached_pct": 100.0 * sum(bool(r.get("reached_goal")) for r in rows) / n if n else None,
        "collision_free_pct": 100.0 * sum(r.get("collision_free") is True for r in rows) / n if n else None,
        "plan_time_median_s": _median(r.get("plan_time_s") for r in rows),
        "plan_time_mean_s": _mean(r.get("plan_time_s") for r in rows),
        "field_time_mean_s": _mean(r.get("field_time_s") for r in rows),
        "errors": sum(row_status(r) is PlanStatus.ERROR for r in rows),
    }


def _fmt(x, spec: str, width: int) -> str:
    return f"{'-':>{width}s}" if x is None else f"{x:{width}{spec}}"


def _group(rows: Sequence[dict], keys: Sequence[str]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return out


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
    fields = _order({r["field"] for r in rows}, FIELD_ORDER)
    planners = _order({r["planner"] for r in rows}, PLANNER_ORDER)
    groups = _group(rows, ("planner", "solver", "field"))
    problems = {(r["set"], r["index"]) for r in rows}
    one_planner = len(planners) == 1
    method_w = 18 if one_planner else 28
    cw = 7 * len(columns) + 1
    head1 = f"{'':{method_w}s}" + "".join(f"| {FIELD_LABEL.get(f, f):^{cw - 2}s}" for f in fields)
    head2 = f"{'Method':{method_w}s}" + "".join("| " + " ".join(f"{h:>6s}" for h, *_ in columns) + " " for _ in fields)
    lines = [title.format(n=len(problems)), head1, head2, "-" * len(head2)]
    csv_rows = []
    ns = set()
    for planner in planners:
        solvers = _order({r["solver"] for r in rows if r["planner"] == planner}, SOLVER_ORDER)
        for solver in solvers:
            label = SOLVER_LABEL.get(solver, solver)
            method = label if one_planner else f"{planner} / {label}"
            line = f"{method:{method_w}s}"
            crow: dict = {"method": method, "planner": planner, "solver": solver}
            for f in fields:
                cell = groups.get((planner, solver, f))
                if not cell:
                    line += f"| {'':{cw - 2}s}"
                    crow.update({f"{f}_{suffix}": None for _, _, suffix, _ in columns})
                    crow[f"{f}_n"] = None
                    continue
                s = cell_stats(cell)
                ns.add(s["n"])
                line += "| " + " ".join(_fmt(s[key], fmt, 6) for _, key, _, fmt in columns) + " "
                crow.update({f"{f}_{suffix}": s[key] for _, key, suffix, _ in columns})
                crow[f"{f}_n"] = s["n"]
            lines.append(line)
            csv_rows.append(crow)
    if len(ns) > 1:
        lines.append(f"(cells have different numbers of runs: {min(ns)}..{max(ns)}; the run is incomplete)")
    return "\n".join(lines), csv_rows


def step_times(rows: Sequence[dict]) -> tuple[str, list[dict]]:
    """Per-step solver time: rows = (planner,) solver; for each field, the median over runs of
    ``solver_time_s / opt_steps`` in ms (the solver alone: field calls inside it excluded; reactive: all solves
    of a control step; trajopt: per iteration). Rows need ``solver_time_s`` (``extras.jsonl``); runs without it
    or without steps are left out.

    Returns (printable text, CSV rows: one per (planner, solver, field) with ``step_ms_median``, ``step_ms_mean``
    and ``n`` runs).
    """
    timed = [
        {**r, "step_ms": 1e3 * float(r["solver_time_s"]) / r["opt_steps"]}
        for r in rows
        if r.get("solver_time_s") is not None and (r.get("opt_steps") or 0) > 0
    ]
    if not timed:
        return "(no step times)", []
    fields = _order({r["field"] for r in timed}, FIELD_ORDER)
    planners = _order({r["planner"] for r in timed}, PLANNER_ORDER)
    groups = _group(timed, ("planner", "solver", "field"))
    method_w = 18 if len(planners) == 1 else 28
    head = f"{'Method':{method_w}s}" + "".join(f"| {FIELD_LABEL.get(f, f)[:14]:>14s} " for f in fields)
    lines = ["Step time (median ms of solver time / steps over the runs; field calls excluded)", head, "-" * len(head)]
    csv_rows = []
    for planner in planners:
        for solver in _order({r["solver"] for r in timed if r["planner"] == planner}, SOLVER_ORDER):
            label = SOLVER_LABEL.get(solver, solver)
            line = f"{(label if len(planners) == 1 else f'{planner} / {label}'):{method_w}s}"
            for f in fields:
                cell = groups.get((planner, solver, f))
                med = _median(r["step_ms"] for r in cell) if cell else None
                line += f"| {_fmt(med, '.3f', 14)} "
                if cell:
                    csv_rows.append({"planner": planner, "solver": solver, "field": f, "n": len(cell),
                                     "step_ms_median": med, "step_ms_mean": _mean(r["step_ms"] for r in cell)})
            lines.append(line)
    return "\n".join(lines), csv_rows


def summary(rows: Sequence[dict]) -> list[dict]:
    """Long form: one row per (planner, solver, field) with every aggregate of ``cell_stats``."""
    out = []
    groups = _group(rows, ("planner", "solver", "field"))
    for planner in _order({k[0] for k in groups}, PLANNER_ORDER):
        for solver in _order({k[1] for k in groups if k[0] == planner}, SOLVER_ORDER):
            for f in _order({k[2] for k in groups if k[:2] == (planner, solver)}, FIELD_ORDER):
                out.append(
                    {"planner": planner, "solver": solver, "field": f, **cell_stats(groups[(planner, solver, f)])}
                )
    return out


def per_set(rows: Sequence[dict]) -> tuple[str, list[dict]]:
    """Per-set breakdown: for each (planner, field), rows = sets, columns = solvers, cell = Succ. %.

    Returns (printable text, long CSV rows: set, planner, solver, field and the ``cell_stats`` aggregates).
    """
    if not rows:
        return "(no results)", []
    groups = _group(rows, ("set", "planner", "solver", "field"))
    sets = sorted({r["set"] for r in rows})
    csv_rows = []
    blocks = []
    for planner in _order({r["planner"] for r in rows}, PLANNER_ORDER):
        for f in _order({r["field"] for r in rows if r["planner"] == planner}, FIELD_ORDER):
            solvers = _order({r["solver"] for r in rows if r["planner"] == planner and r["field"] == f}, SOLVER_ORDER)
            labels = [SOLVER_LABEL.get(s, s) for s in solvers]
            widths = [max(8, len(label)) for label in labels]
            head = f"{'set':26s} {'n':>4s}" + "".join(f" {label:>{w}s}" for label, w in zip(labels, widths))
            lines = [f"Per set, success % ({planner}, field {FIELD_LABEL.get(f, f)}):", head, "-" * len(head)]
            for st in [*sets, None]:
                line = f"{st or 'all':26s}"
                n_shown = False
                cells = ""
                for s, w in zip(solvers, widths):
                    cell = (
                        groups.get((st, planner, s, f), [])
                        if st is not None
                        else [r for r in rows if (r["planner"], r["solver"], r["field"]) == (planner, s, f)]
                    )
                    if not cell:
                        cells += f" {'-':>{w}s}"
                        continue
                    stt = cell_stats(cell)
                    if not n_shown:
                        line += f" {stt['n']:4d}"
                        n_shown = True
                    cells += f" {stt['success_pct']:{w}.1f}"
                    if st is not None:
                        csv_rows.append({"set": st, "planner": planner, "solver": s, "field": f, **stt})
                if not n_shown:
                    line += f" {'-':>4s}"
                lines.append(line + cells)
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
def button_stats(rows: Sequence[dict]) -> dict:
    n = len(rows)
    ok = [r for r in rows if r.get("success")]
    return {
        "n": n,
        "success_pct": 100.0 * len(ok) / n if n else None,
        "avg_steps": _mean(r.get("steps") for r in ok),
        "avg_steps_all": _mean(r.get("steps") for r in rows),
        "query_time_ms": _mean(r.get("query_time_ms") for r in rows),
        "trial_time_mean_s": _mean(r.get("time_s") for r in rows),
        "timeouts": sum(row_status(r) is PlanStatus.TIMEOUT for r in rows),
        "errors": sum(row_status(r) is PlanStatus.ERROR for r in rows),
    }


def table1(rows: Sequence[dict], settings: str = "") -> tuple[str, list[dict], str, list[dict]]:
    """Table I: rows = fields: Success Rate, Avg. Steps (successful trials), Query Time (ms).

    ``settings``: the run's non-default options, shown in the title. Returns (text, CSV rows, per-category text,
    per-category CSV rows).
    """
    if not rows:
        return "(no results)", [], "", []
    fields = _order({r["field"] for r in rows}, ("sdf-ee", "sdf", "cdf", "cdflow", "cdflow-mc"))
    n_trials = len({r["trial"] for r in rows})
    head = f"{'Method':24s} {'Success Rate':>12s} {'Avg. Steps':>10s} {'Query Time (ms)':>15s} {'n':>5s}"
    title = f"Table I: whole-body button task ({n_trials} placements{', ' + settings if settings else ''})"
    lines = [title, head, "-" * len(head)]
    out = []
    by_field = _group(rows, ("field",))
    for f in fields:
        s = button_stats(by_field[(f,)])
        out.append({"field": f, "method": BUTTON_FIELD_LABEL.get(f, f), **s})
        lines.append(
            f"{BUTTON_FIELD_LABEL.get(f, f):24s} {_fmt(s['success_pct'], '.1f', 11)}% {_fmt(s['avg_steps'], '.2f', 10)} "
            f"{_fmt(s['query_time_ms'], '.3f', 15)} {s['n']:5d}"
        )
    cats = sorted({r.get("category", "") for r in rows})
    chead = f"{'Method':24s}" + "".join(f" {c:>22s}" for c in cats)
    clines = ["By placement category: success % (avg. steps)", chead, "-" * len(chead)]
    cout = []
    by_fc = _group(rows, ("field", "category"))
    for f in fields:
        line = f"{BUTTON_FIELD_LABEL.get(f, f):24s}"
        for c in cats:
            cell = by_fc.get((f, c), [])
            if not cell:
                line += f" {'-':>22s}"
                continue
            s = button_stats(cell)
            cout.append({"field": f, "category": c, **s})
            steps = "-" if s["avg_steps"] is None else f"{s['avg_steps']:.2f}"
            text = f"{s['success_pct']:.1f} ({steps}) n={s['n']}"
            line += f" {text:>22s}"
        clines.append(line)
    return "\n".join(lines), out, "\n".join(clines), cout
