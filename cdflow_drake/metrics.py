"""The benchmarks' metrics, computed from result rows (plain dicts, one per run); no formatting.

Light on purpose (numpy only, no Drake, CasADi or torch): ``benchmarks.tables`` (the text and CSV tables) and
the notebooks read it. A *cell* is the rows of one (planner, solver, field) of Table II; the aggregates take
all runs of the cell unless their name says ``success`` (the paper does not say over which runs it averages).
A mean or median skips the values that are None or not finite, and is None when no value is left.

MotionBenchMaker (Table II; rows of ``benchmarks.mbm``, keys ``RESULT_KEYS``), ``cell_stats``:

- ``success_pct`` (Succ. %): 100 * mean(success); success = goal reached and the dense Drake check free.
- ``track_rad`` (Track., rad): mean ``track_error_rad`` = ``||q_final - q_goal||`` over all runs (the paper:
  "average L2 norm of the joint-space error"); ``track_success_rad``: over the successful runs only.
- ``opt_steps`` (Opt Steps): mean ``opt_steps`` over all runs (reactive: control steps; trajopt and drake-kto:
  solver iterations; ompl-*: waypoints of the simplified path); ``steps_success``: over the successful runs.
- ``reached_pct`` / ``collision_free_pct``: % of runs that reached the goal / whose executed path passed the
  dense check (success needs both); ``plan_time_median_s``, ``plan_time_mean_s``, ``field_time_mean_s`` (s);
  ``errors``: runs whose status is ``PlanStatus.ERROR``.
- Step time (``step_time_stats``): ``solver_time_s / opt_steps`` per run in ms (the solver alone, field calls
  excluded; reactive: all solves of a control step; trajopt: one iteration), median and mean over a cell.

Button task (Table I; rows of ``benchmarks.button``), ``button_stats``: ``success_pct`` over all trials,
``avg_steps`` over the successful trials (the paper: "upon successful contact, the number of steps is
recorded"), ``query_time_ms`` = mean over trials of the mean wall time of one step's field evaluations (ms).

The exact-projection reference (rows of ``benchmarks.button_exact``): ``exact_reference_stats``.

Orders: cells come in ``PLANNER_ORDER``, ``SOLVER_ORDER``, ``FIELD_ORDER`` (names outside an order follow it,
sorted); the tables keep that order.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from cdflow_drake.button.placements import CATEGORIES
from cdflow_drake.planners.registry import SOLVERS, get_planner, planner_names
from cdflow_drake.planners.status import PlanStatus, row_status

SOLVER_ORDER = tuple(dict.fromkeys([*SOLVERS, *(s for p in planner_names() for s in get_planner(p).solvers)]))
"""The registry's solvers, then the field-less planners' solver columns (``ompl``)."""
FIELD_ORDER = ("none", "sdf", "sdf-points", "sdf-ee", "cdf", "cdflow", "cdflow-mc", "cdf-first-order", "exact")
PLANNER_ORDER = planner_names()
"""The registered planners, in registration order (``cdflow_drake.planners.registry``)."""
BUTTON_FIELD_ORDER = ("sdf-ee", "sdf", "cdf", "cdflow", "cdflow-mc")
"""Table I's rows."""
TRUNCATION = 1.0
"""rad: the learned fields' labels are clipped here (``sampling.zero_set.ZeroSetConfig.truncate``)."""


def order(values: Iterable[str], order: Sequence[str]) -> list[str]:
    """The distinct ``values`` in ``order``, then those not in it, sorted."""
    vals = set(values)
    return [v for v in order if v in vals] + sorted(vals - set(order))


def group(rows: Sequence[dict], keys: Sequence[str]) -> dict[tuple, list[dict]]:
    """Rows by the tuple of their ``keys`` values (first-seen order of the tuples)."""
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return out


def _mean(xs) -> float | None:
    xs = [float(x) for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def _median(xs) -> float | None:
    xs = [float(x) for x in xs if x is not None and np.isfinite(x)]
    return float(np.median(xs)) if xs else None


# ----------------------------------------------------------------------------------------------- Table II
def cell_stats(rows: Sequence[dict]) -> dict:
    """The aggregates of MBM result rows (one cell of Table II): ``n`` runs and the keys of the module doc."""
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


def _per_cell(rows: Sequence[dict], stats) -> list[dict]:
    """One dict per (planner, solver, field) present, in the orders: the keys, then ``stats(cell rows)``."""
    out = []
    groups = group(rows, ("planner", "solver", "field"))
    for planner in order({k[0] for k in groups}, PLANNER_ORDER):
        for solver in order({k[1] for k in groups if k[0] == planner}, SOLVER_ORDER):
            for f in order({k[2] for k in groups if k[:2] == (planner, solver)}, FIELD_ORDER):
                out.append({"planner": planner, "solver": solver, "field": f, **stats(groups[(planner, solver, f)])})
    return out


def summary(rows: Sequence[dict]) -> list[dict]:
    """Long form: one dict per (planner, solver, field) with every aggregate of ``cell_stats``."""
    return _per_cell(rows, cell_stats)


def per_set_stats(rows: Sequence[dict]) -> list[dict]:
    """One dict per (set, planner, solver, field) present: those keys and ``cell_stats`` of its rows.

    Order: planner, then field, then set (sorted), then solver (the per-set tables' reading order).
    """
    groups = group(rows, ("set", "planner", "solver", "field"))
    sets = sorted({r["set"] for r in rows})
    out = []
    for planner in order({r["planner"] for r in rows}, PLANNER_ORDER):
        for f in order({r["field"] for r in rows if r["planner"] == planner}, FIELD_ORDER):
            solvers = order({r["solver"] for r in rows if r["planner"] == planner and r["field"] == f}, SOLVER_ORDER)
            for st in sets:
                for s in solvers:
                    cell = groups.get((st, planner, s, f))
                    if cell:
                        out.append({"set": st, "planner": planner, "solver": s, "field": f, **cell_stats(cell)})
    return out


def step_ms(row: dict) -> float | None:
    """Solver time per step of one run, ms: ``1e3 * solver_time_s / opt_steps``; None without either."""
    if row.get("solver_time_s") is None or not (row.get("opt_steps") or 0) > 0:
        return None
    return 1e3 * float(row["solver_time_s"]) / row["opt_steps"]


def step_time_stats(rows: Sequence[dict]) -> list[dict]:
    """One dict per (planner, solver, field) with a timed run: ``n`` timed runs, ``step_ms_median``,
    ``step_ms_mean`` (``step_ms`` over them). Rows need ``solver_time_s`` (``extras.jsonl``)."""
    timed = [{**r, "step_ms": step_ms(r)} for r in rows if step_ms(r) is not None]

    def stats(cell):
        ms = [r["step_ms"] for r in cell]
        return {"n": len(cell), "step_ms_median": _median(ms), "step_ms_mean": _mean(ms)}

    return _per_cell(timed, stats)


# ----------------------------------------------------------------------------------------------- Table I
def button_stats(rows: Sequence[dict]) -> dict:
    """The aggregates of button trial rows: ``n``, ``success_pct``, ``avg_steps`` (successful trials),
    ``avg_steps_all``, ``query_time_ms``, ``trial_time_mean_s`` (s), ``timeouts`` and ``errors`` (statuses)."""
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


def button_summary(rows: Sequence[dict]) -> tuple[list[dict], list[dict]]:
    """Table I's numbers: (one dict per field, ``{"field", **button_stats}``, in ``BUTTON_FIELD_ORDER``; one per
    (field, placement category) present, ``{"field", "category", **button_stats}``, categories sorted)."""
    fields = order({r["field"] for r in rows}, BUTTON_FIELD_ORDER)
    by_field = group(rows, ("field",))
    by_cat = group(rows, ("field", "category"))
    cats = sorted({r.get("category", "") for r in rows})
    per_field = [{"field": f, **button_stats(by_field[(f,)])} for f in fields]
    per_cat = [
        {"field": f, "category": c, **button_stats(by_cat[(f, c)])} for f in fields for c in cats if (f, c) in by_cat
    ]
    return per_field, per_cat


def exact_success(row: dict, contact_tol: float) -> bool:
    """Whether the exact CDF's contact configuration ``q*`` presses the button: Drake's robot-button distance
    ``contact_mm_exact`` <= ``contact_tol`` (m) and no self-collision."""
    return bool(
        row["contact_mm_exact"] is not None
        and row["contact_mm_exact"] <= 1000.0 * contact_tol
        and not row["self_collision_exact"]
    )


def exact_reference_stats(
    rows: Sequence[dict], fields: Sequence[str], contact_tol: float, max_step: float
) -> list[dict]:
    """The exact-projection reference, one dict per placement category present and one for ``all``:

    ``n``; the median of ``d* = d_exact`` (rad); the % of placements with ``d*`` beyond ``TRUNCATION`` and beyond
    ``max_step``; ``exact succ. %`` (``exact_success``); the exact CDF's mean steps over its successes, with the
    step cap (``ceil(d* / max_step)``) and without it (1); per learned field in ``fields``: the median of its value
    at the start (``<field>_start``, rad) and its % of one-step contacts (``<field>_step1_contact``).
    """
    out = []
    for cat in (*CATEGORIES, "all"):
        rs = [r for r in rows if cat == "all" or r["category"] == cat]
        if not rs:
            continue
        d = np.array([r["d_exact"] if r["d_exact"] is not None else np.nan for r in rs], dtype=np.float64)
        ok = [exact_success(r, contact_tol) for r in rs]
        steps = [math.ceil(r["d_exact"] / max_step) for r, s in zip(rs, ok, strict=True) if s]
        line = {
            "category": cat,
            "n": len(rs),
            "median d* rad": float(np.nanmedian(d)) if np.isfinite(d).any() else None,
            "d* > 1 rad %": 100.0 * float(np.mean(d > TRUNCATION)),
            f"d* > {max_step:g} rad %": 100.0 * float(np.mean(d > max_step)),
            "exact succ. %": 100.0 * float(np.mean(ok)),
            "exact steps (cap)": float(np.mean(steps)) if steps else None,
            "exact steps (no cap)": 1.0 if steps else None,
        }
        for name in fields:
            v = np.array([r[f"{name}_start"] for r in rs], dtype=np.float64)
            line[f"{name} C(start) median rad"] = float(np.median(v))
            line[f"{name} one-step succ. %"] = 100.0 * float(np.mean([r[f"{name}_step1_contact"] for r in rs]))
        out.append(line)
    return out
