"""MotionBenchMaker benchmark: the paper's Table II (planners x solvers x fields), resumable and parallel.

    python -m benchmarks.mbm --solver ipopt --field cdflow
    python -m benchmarks.mbm --solver all --field sdf cdf cdflow --planner reactive trajopt drake-kto \\
        --sets box table_pick --problems 1-20 --workers 2 --out results/mbm --resume

One line of ``results.jsonl`` per (set, index, solver, field, planner) with exactly the keys ``RESULT_KEYS``;
each line is flushed and fsync'ed as soon as its problem finishes, so a killed run loses only the problems in
flight, and ``--resume`` runs only the missing lines (a truncated last line is cut off). ``run.json`` records
versions, git commit, machine, command line and start/end time (earlier invocations under ``history``).
``extras.jsonl`` has each line's diagnostics (time split, solver status, the planner's ``extra``: e.g.
trajopt's seed time and path lengths), keyed the same way. At the end Table II (rows: solvers; for each field: Succ. %, Track. rad, Opt Steps), the
outcomes, the step times (median solver time per step) and a per-set breakdown are printed and saved as
``table2.csv``, ``outcomes.csv``, ``step_times.csv``, ``per_set.csv`` and ``summary.csv`` (every aggregate,
incl. times).

Solvers (``--solver``): ``all`` (the default) is CasADi's four, Table II's (IPOPT, QRQP, OSQP, qpOASES);
``qpsolvers`` is the reactive step QP through qpsolvers with each solver installed here (``qp-daqp``,
``qp-proxqp``, ...; ``pip install -e '.[qp]'``); names may be mixed, e.g. ``--solver osqp qrqp qpoases
qpsolvers`` measures them all in one run. Trajopt takes CasADi's only (its lines for a qpsolvers name are not
made).

Work unit: one problem with one (planner, field): the worker loads the problem, builds its Drake oracle (the
judge), its surface points (``--density`` points/m^2, ``--seed``) and the field once, and runs every requested
solver on it. ``--planner drake-kto`` (Drake's KinematicTrajectoryOptimization on the exact geometry,
``cdflow_drake.planners.kto``) has no field and one solver: its lines have ``field="exact"``,
``solver="ipopt"``, whatever ``--field``/``--solver`` say. So do the sampling-based peers ``--planner
ompl-rrtconnect ompl-bitstar ompl-aorrtc`` (OMPL's RRTConnect, BIT* and AORRTC with Drake's exact geometry as the
collision checker,
``cdflow_drake.planners.ompl``; need ``pip install -e '.[peers]'``): ``field="exact"``, ``solver="ompl"``.
``--planner field-kto`` is the same KTO with the field as its only collision constraint
(``cdflow_drake.planners.field_kto``): one line per field, solver ``ipopt`` only.

Failures never end the run: an exception inside a problem becomes a line whose ``failure_reason`` starts with
``error:`` (its ``extras.jsonl`` line: ``status`` ``error`` and where it was raised); every line's ``status`` (a
``PlanStatus``) is in ``extras.jsonl`` (the keys of ``results.jsonl`` stay as they are); a field that cannot be built at all (e.g. ``cdflow`` before its weights exist) is found before
any work starts and reported as a clean error (exit code 2, nothing written). ``--report`` prints and saves
the tables of an existing ``results.jsonl`` without running anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import sys
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

import motionbenchmaker_data as mbm
from benchmarks import plots, tables
from benchmarks.common import (
    UsageError,
    add_execution_options,
    add_output_options,
    choose_names,
    plot_message,
    preflight_fields,
    run_cli,
    use_weights,
    warm_up,
)
from benchmarks.runner import (
    EXECUTORS,
    EXTRA_KEY,
    check_config,
    check_executor,
    check_resume,
    error_extras,
    finish_run_json,
    load_config,
    run_and_log,
    update_run_json,
)
from cdflow_drake.fields import field_names
from cdflow_drake.fields.base import DEFAULT_DENSITY
from cdflow_drake.planners import registry
from cdflow_drake.planners.registry import DEFAULT_PRESET
from cdflow_drake.provenance import run_metadata
from cdflow_drake.result_log import ResultLog, latest_lines
from motionbenchmaker_data import parse_indices

EXTRAS_FILE = "extras.jsonl"
"""Per-line diagnostics beside ``results.jsonl`` (``result_extras``; the last line of a key is the current one)."""

RESULT_KEYS: tuple[str, ...] = (
    "set",
    "index",
    "solver",
    "field",
    "planner",
    "success",
    "collision_free",
    "reached_goal",
    "track_error_rad",
    "opt_steps",
    "plan_time_s",
    "field_time_s",
    "min_clearance_m",
    "failure_reason",
)
KEY_FIELDS: tuple[str, ...] = ("set", "index", "solver", "field", "planner")
SOLVERS: tuple[str, ...] = registry.SOLVERS
SOLVER_GROUPS: dict[str, tuple[str, ...]] = {"all": registry.CASADI_SOLVERS, "qpsolvers": registry.QPSOLVERS_SOLVERS}
"""``--solver`` shorthands: ``all`` is CasADi's four (Table II's solvers, the default), ``qpsolvers`` the
qpsolvers step backends whose packages are installed here (``pip install -e '.[qp]'``)."""
DEFAULT_FIELDS: tuple[str, ...] = ("none", "sdf", "cdf", "cdflow")


# ----------------------------------------------------------------------------------------------- names
def resolve_sets(values: list[str] | None, available: list[str]) -> list[str]:
    """Set names; ``box`` is accepted for ``box_panda``. Unknown names: a ``UsageError`` listing the valid ones."""
    return choose_names(values, available, "set", available, alias=lambda part: f"{part}_panda")


def parse_options(items: list[str] | None, planners: list[str]) -> dict[str, dict]:
    """``--opt KEY=VALUE`` (repeatable; ``PLANNER.KEY=VALUE`` for one planner) -> planner -> options, typed by
    ``registry.coerce_options``."""
    out: dict[str, dict] = {p: {} for p in planners}
    names = {p: registry.get_planner(p).option_names() for p in planners} if items else {}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"bad --opt {item!r}: use KEY=VALUE, e.g. --opt dt=0.02 or --opt reactive.margin=0.03")
        key, raw = item.split("=", 1)
        key = key.strip()
        only = None
        if "." in key:
            only, key = key.split(".", 1)
            if only not in planners:
                raise UsageError(f"--opt {item!r}: planner {only!r} is not selected ({', '.join(planners)})")
        targets = [p for p in planners if (only is None or p == only) and key in names[p]]
        if key in ("time_limit_s",):
            raise UsageError("use --limit-time for the per-problem time limit")
        if not targets:
            valid = sorted({n for p in planners for n in names[p]} - {"time_limit_s"})
            raise UsageError(f"unknown option {key!r} for planner(s) {', '.join(planners)}; valid: {', '.join(valid)}")
        for p in targets:
            try:
                out[p].update(registry.coerce_options(p, {key: raw}))
            except ValueError as exc:
                raise UsageError(f"--opt {exc}") from None
    return out


def raisable_text() -> str:
    """The budgets ``--retry-failed`` may raise (``registry.raisable_options``: options that act only once a run
    has used up the old value, e.g. the reactive planner's step cap; raising one cannot change a line that
    succeeded, as the planners are deterministic), as ``planner.option, ...``."""
    return ", ".join(f"{p}.{k}" for p, keys in registry.raisable_options().items() for k in keys)


def retry_config_diffs(old: dict, new: dict) -> tuple[list[str], list[str]]:
    """``(raised, other)``: the budgets of ``registry.raisable_options`` (and ``limit_time``) that ``new`` raises over
    ``old`` (run configs, as in ``run.json``), and every other difference in ``density``, ``seed``,
    ``limit_time`` or the planner options, which ``--retry-failed`` refuses."""
    raised, other = [], []
    for k in ("density", "seed"):
        if k in old and old[k] != new.get(k):
            other.append(f"{k}: {old[k]!r} before, now {new.get(k)!r}")
    if "limit_time" in old:
        a, b = old["limit_time"], new.get("limit_time")
        if a != b:
            if b is None or (a is not None and b > a):
                raised.append(f"limit_time {a} -> {b}")
            else:
                other.append(f"limit_time: {a!r} before, now {b!r} (only a longer limit keeps the successes valid)")
    old_opts, new_opts = old.get("options", {}) or {}, new.get("options", {}) or {}
    raisable = registry.raisable_options()
    for planner in sorted(set(old_opts) | set(new_opts)):
        defaults = {f.name: f.default for f in dataclasses.fields(registry.get_planner(planner).options_class())}
        a_opts, b_opts = old_opts.get(planner, {}), new_opts.get(planner, {})
        for key in sorted(set(a_opts) | set(b_opts)):
            a, b = a_opts.get(key, defaults.get(key)), b_opts.get(key, defaults.get(key))
            if a == b:
                continue
            if key in raisable.get(planner, ()) and b > a:
                raised.append(f"{planner}.{key} {a} -> {b}")
            elif key in raisable.get(planner, ()):
                other.append(f"{planner}.{key}: {a!r} before, now {b!r} (only a raise keeps the successes valid)")
            else:
                other.append(f"{planner}.{key}: {a!r} before, now {b!r}")
    return raised, other


# ----------------------------------------------------------------------------------------------- worker
@lru_cache(maxsize=2)
def _problem_and_oracle(set_name: str, index: int):
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle

    problem = mbm.load_problem(set_name, index)
    return problem, DrakeOracle.for_problem(problem, limits=MBM)


@lru_cache(maxsize=2)
def _scene(set_name: str, index: int, density: float, seed: int):
    from cdflow_drake.fields import Scene

    return Scene.from_problem(mbm.load_problem(set_name, index), density=density, seed=seed)


def _row(unit: dict, solver: str, **values) -> dict:
    row = {
        "set": unit["set"],
        "index": int(unit["index"]),
        "solver": solver,
        "field": unit["field"],
        "planner": unit["planner"],
        "success": False,
        "collision_free": None,
        "reached_goal": False,
        "track_error_rad": None,
        "opt_steps": 0,
        "plan_time_s": 0.0,
        "field_time_s": 0.0,
        "min_clearance_m": None,
        "failure_reason": None,
    }
    row.update(values)
    return {k: row[k] for k in RESULT_KEYS}


def result_row(unit: dict, solver: str, res) -> dict:
    """A ``results.jsonl`` line from a ``PlanResult``."""

    def num(x):
        return None if x is None or not np.isfinite(x) else float(x)

    return _row(
        unit,
        solver,
        success=bool(res.success),
        collision_free=None if res.collision_free is None else bool(res.collision_free),
        reached_goal=bool(res.reached_goal),
        track_error_rad=num(res.track_error_rad),
        opt_steps=int(res.steps),
        plan_time_s=num(res.plan_time_s),
        field_time_s=num(res.field_time_s),
        min_clearance_m=num(res.min_clearance_m),
        failure_reason=None if res.success else (res.failure_reason or "failed (no reason given)"),
    )


TIMING_KEYS: tuple[str, ...] = ("duration_s", "peak_velocity", "peak_acceleration", "within_dynamic_limits")
"""``PlanResult``'s time-parameterisation numbers, in ``extras.jsonl`` where they were computed."""


def result_extras(res) -> dict:
    """A run's diagnostics beyond the result keys (for ``extras.jsonl``): the time split, solver iterations and
    status, field calls, the executed path's length ``length_rad`` (the sum of its segments' joint-space norms,
    rad; None without a path), the planner's ``extra`` (e.g. trajopt's seed time, exact rounds) and, where the path
    was time-parameterised (``--opt timing=True``), ``duration_s``, ``peak_velocity``, ``peak_acceleration`` and
    ``within_dynamic_limits`` (``PlanResult.trajectory``)."""
    path = getattr(res, "path", None)
    length = None
    if path is not None and len(path) > 1:
        length = float(np.linalg.norm(np.diff(np.asarray(path, dtype=np.float64), axis=0), axis=1).sum())
    return {
        "length_rad": length,
        "status": None if res.status is None else str(res.status),
        "iterations": int(res.iterations),
        "solver_time_s": res.solver_time_s,
        "other_time_s": res.other_time_s,
        "check_time_s": res.check_time_s,
        "n_field_calls": int(res.n_field_calls),
        "n_field_configs": int(res.n_field_configs),
        "solver_status": res.solver_status,
        **res.extra,
        **{k: getattr(res, k) for k in TIMING_KEYS if getattr(res, k, None) is not None},
    }


def _with_extras(row: dict, res) -> dict:
    row[EXTRA_KEY] = result_extras(res)
    return row


def failure_rows(
    unit: dict, reason: str, track: float | None = None, exc: BaseException | None = None, solvers=None
) -> list[dict]:
    """One failed line per solver of ``unit`` (or of ``solvers``), status ``error`` (with where ``exc`` was
    raised) in its extras. ``reason`` starts with ``error:``."""
    if track is None:
        try:
            p = mbm.load_problem(unit["set"], unit["index"])
            track = float(np.linalg.norm(np.asarray(p.start) - np.asarray(p.goal)))
        except Exception:
            track = None
    return [
        {**_row(unit, s, track_error_rad=track, failure_reason=reason), EXTRA_KEY: error_extras(exc)}
        for s in (unit["solvers"] if solvers is None else solvers)
    ]


def run_unit(unit: dict) -> list[dict]:
    """Run one problem with one (planner, field) and every solver of ``unit``; never raises (the benchmark's
    boundary: an exception becomes an ``error`` line)."""
    try:
        problem, oracle = _problem_and_oracle(unit["set"], unit["index"])
    except Exception as exc:
        return failure_rows(
            unit, f"error: loading the problem or its Drake scene: {type(exc).__name__}: {exc}", exc=exc
        )
    track0 = float(np.linalg.norm(np.asarray(problem.start) - np.asarray(problem.goal)))
    opts = dict(unit.get("options") or {})
    if unit.get("limit_time") is not None:
        opts["time_limit_s"] = float(unit["limit_time"])
    rows = []
    fieldless = registry.fieldless_columns()
    if unit["planner"] in fieldless:  # Drake's exact geometry, one solver column
        from cdflow_drake.planners import plan

        solver = fieldless[unit["planner"]][1]
        try:
            res = plan(problem, None, solver=solver, planner=unit["planner"], oracle=oracle, **opts)
            rows.append(_with_extras(result_row(unit, solver, res), res))
        except Exception as exc:
            rows.extend(failure_rows(unit, f"error: {unit['planner']}: {type(exc).__name__}: {exc}", track0, exc))
        return rows
    try:
        from cdflow_drake.fields import make_field

        field = make_field(unit["field"], _scene(unit["set"], unit["index"], unit["density"], unit["seed"]))
        warm_up(unit["field"], field, problem.start)
    except Exception as exc:
        return failure_rows(
            unit, f"error: field {unit['field']!r} could not be built: {type(exc).__name__}: {exc}", track0, exc
        )
    from cdflow_drake.planners import plan

    opts.update(shared_options(unit["planner"]))
    for solver in unit["solvers"]:
        try:
            res = plan(problem, field, solver=solver, planner=unit["planner"], oracle=oracle, **opts)
            rows.append(_with_extras(result_row(unit, solver, res), res))
        except Exception as exc:
            rows.extend(failure_rows(unit, f"error: {type(exc).__name__}: {exc}", track0, exc, [solver]))
    return rows


def shared_options(planner: str) -> dict:
    """What the solvers of one unit (one problem, one field) share: a planner with a ``seed_cache`` option
    (trajopt) gets one fresh dict, so its seed run is made once for all of them and each plan reports its time."""
    return {"seed_cache": {}} if "seed_cache" in registry.get_planner(planner).option_names() else {}


# ----------------------------------------------------------------------------------------------- main
def build_units(
    problems: list[tuple[str, int]],
    planners: list[str],
    fields: list[str],
    solvers: list[str],
    done,
    density: float,
    seed: int,
    limit_time: float | None,
    options: dict[str, dict],
) -> list[dict]:
    """The work still to do: one unit per (problem, planner, field) with its missing solvers."""
    units = []
    fieldless = registry.fieldless_columns()
    for set_name, index in problems:
        for planner in planners:
            if planner in fieldless:
                combos = [(fieldless[planner][0], [fieldless[planner][1]])]
            else:  # the planner's own solvers (trajopt takes no qpsolvers step backend)
                takes = registry.get_planner(planner).solvers
                combos = [(f, [s for s in solvers if s in takes]) for f in fields]
            for field, sols in combos:
                missing = [s for s in sols if (set_name, index, s, field, planner) not in done]
                if missing:
                    units.append(
                        {
                            "set": set_name,
                            "index": index,
                            "planner": planner,
                            "field": field,
                            "solvers": missing,
                            "density": density,
                            "seed": seed,
                            "limit_time": limit_time,
                            "options": options.get(planner, {}),
                        }
                    )
    return units


def choose_solvers(values: list[str] | None) -> list[str]:
    """The ``--solver`` names: registered names, ``all`` (CasADi's four, also the default) and ``qpsolvers`` (the
    qpsolvers step backends installed here; the missing ones are named on stderr). A named solver whose package
    is missing raises ``UsageError`` saying what to install."""
    from cdflow_drake.planners.backends import get_solver

    expanded: list[str] = []
    for v in values or ["all"]:
        for part in v.split(","):
            part = part.strip()
            if part == "qpsolvers":
                have = [s for s in SOLVER_GROUPS["qpsolvers"] if get_solver(s).installed()]
                missing = [s for s in SOLVER_GROUPS["qpsolvers"] if s not in have]
                if not have:
                    raise UsageError(f"--solver qpsolvers: none of {', '.join(missing)} is installed: "
                                     "pip install -e '.[qp]'")
                if missing:
                    print(f"--solver qpsolvers: {', '.join(missing)} not installed (pip install -e '.[qp]'); "
                          f"running {', '.join(have)}", file=sys.stderr)
                expanded += have
            elif part == "all":
                expanded += SOLVER_GROUPS["all"]
            elif part:
                expanded.append(part)
    solvers = choose_names(expanded, SOLVERS, "solver", SOLVER_GROUPS["all"])
    for name in solvers:
        spec = get_solver(name)
        if spec.group == "qpsolvers":
            try:
                spec.load()
            except ImportError as exc:
                raise UsageError(str(exc)) from None
    return solvers


def selected_rows(rows, problems, planners, fields, solvers) -> list[dict]:
    ps = set(problems)
    fieldless = registry.fieldless_columns()
    out = []
    for r in rows:
        if (r["set"], r["index"]) not in ps or r["planner"] not in planners:
            continue
        if r["planner"] in fieldless or (r["field"] in fields and r["solver"] in solvers):
            out.append(r)
    return out


def with_extras(rows: list[dict], extras: Path, keys: tuple[str, ...]) -> list[dict]:
    """``rows`` with the values of ``keys`` recorded in ``extras`` (copies; the last line of a key counts; a
    missing value is None)."""
    found = latest_lines(extras, KEY_FIELDS)
    out = []
    for r in rows:
        extra = found.get(tuple(r[f] for f in KEY_FIELDS), {})
        out.append({**r, **{k: extra.get(k) for k in keys}})
    return out


def report(rows: list[dict], out: Path, quiet: bool = False) -> None:
    """Print Table II, the outcomes, the step times and the per-set breakdown; save them and every aggregate as
    table2.csv, outcomes.csv, step_times.csv, per_set.csv and summary.csv in ``out``, and plot them (table2.png)."""
    rows = with_extras(rows, out / EXTRAS_FILE, ("status", "solver_time_s"))
    made = {name: getattr(tables, name)(rows) for name in ("table2", "outcomes", "step_times", "per_set")}
    summ = tables.summary(rows)
    csvs = {**{name: csv_rows for name, (_, csv_rows) in made.items()}, "summary": summ}
    for name, csv_rows in csvs.items():
        tables.write_csv(out / f"{name}.csv", csv_rows)
    if not quiet:
        print("\n\n".join(text for text, _ in made.values()))
        print("\nCSV: " + ", ".join(str(out / f"{name}.csv") for name in csvs))
    ps = made["per_set"][1]
    n_problems = {
        p: len({(r["set"], r["index"]) for r in rows if r["planner"] == p}) for p in {r["planner"] for r in rows}
    }
    png = plots.save_table2_plot(summ, ps, n_problems, out / "table2.png")
    if not quiet:
        print(plot_message(png, len(rows)))


def planners_help() -> str:
    """The registered planners, their solvers and options with defaults (``--help``; imports the planners)."""
    import textwrap

    lines = ["", "planners (--planner; options: --opt KEY=VALUE or --opt PLANNER.KEY=VALUE):"]
    for name in registry.planner_names():
        spec = registry.get_planner(name)
        cols = f"field {spec.field_column}, solver {spec.solvers[0]}" if not spec.takes_field else (
            f"solvers {' '.join(spec.solvers)}")
        lines.append(f"  {name}: {spec.summary} ({cols})")
        try:
            opts = f"{spec.options}: {spec.describe_options()}"
        except ImportError as exc:
            opts = f"{spec.options}: (not importable here: {exc})"
        lines += textwrap.wrap(opts, 116, initial_indent="      ", subsequent_indent="        ")
    return "\n".join(lines) + "\n"


class _Parser(argparse.ArgumentParser):
    """``--help`` ends with the planners' options, read from the registry only when help is printed."""

    def format_help(self) -> str:
        return super().format_help() + planners_help()


def make_parser() -> argparse.ArgumentParser:
    """The command line (the planners, solvers and fields as registered now)."""
    planners = registry.planner_names()
    ap = _Parser(
        prog="python -m benchmarks.mbm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--solver", "--solvers", nargs="+", default=None,
        help=f"{' '.join(SOLVERS)}; all (CasADi's {' '.join(SOLVER_GROUPS['all'])}: Table II's; the default) or "
        "qpsolvers (the qpsolvers step backends installed here: pip install -e '.[qp]'; reactive only)",
    )
    ap.add_argument(
        "--field", "--fields", nargs="+", default=None, help=f"field names (default: {' '.join(DEFAULT_FIELDS)})"
    )
    ap.add_argument(
        "--planner", "--planners", nargs="+", default=None, help=f"{' '.join(planners)} or all (default: reactive)"
    )
    ap.add_argument("--sets", nargs="+", default=None, help="MBM sets (default: all 10; 'box' means box_panda)")
    ap.add_argument("--problems", default=None, help="problem indices per set, e.g. 1-20 or 1,5,7 (default: all)")
    ap.add_argument("--density", type=float, default=DEFAULT_DENSITY,
                    help=f"surface points per m^2 (default {DEFAULT_DENSITY:g}; the paper's is 300)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the surface point sampling (default 0)")
    ap.add_argument(
        "--limit-time", type=float, default=60.0, help="wall-time limit per planning run, s (default 60; 0: none)"
    )
    add_execution_options(ap, EXECUTORS)
    ap.add_argument(
        "--opt",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help=f"planner option ({'/'.join(dict.fromkeys(registry.get_planner(p).options for p in planners))} "
        "field; listed below), e.g. dt=0.02, reactive.margin=0.03, ompl-bitstar.improve_time_s=10",
    )
    ap.add_argument(
        "--preset",
        default=None,
        help=f"planner preset: {DEFAULT_PRESET} (reactive, the default: the field alone as the only collision "
        "constraint, with the connect first, escapes, a 0.08 s step, joins and shortcuts, every segment certified "
        "by the field's Lipschitz bound; planners without it run their paper preset), paper (the paper's planner: "
        "one drive), field (the field alone, escapes, the connect, lookahead rows, margin 0.05 rad, 1 rad/s) or "
        "robust (reactive: Drake safety filter, escapes, connect; trajopt: knots seeded by the robust reactive "
        "planner, exact rows where the dense check collides); --opt overrides single options",
    )
    add_output_options(ap, "results/mbm", "results.jsonl")
    ap.add_argument(
        "--retry-failed",
        nargs="?",
        const="",
        default=None,
        metavar="REASON",
        help="with --resume: rerun the selected lines that failed (moved to results.retried-TIME.jsonl first), "
        f"e.g. after raising a budget (--opt {raisable_text()}, --limit-time); other "
        "settings must be the run's own. REASON: only the failures whose failure_reason contains it (e.g. "
        "'timeout', to re-measure runs stopped by the time limit on a busy machine)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(make_parser(), argv, _main, errors=(mbm.DataNotFoundError,))


def _main(args, argv) -> int:
    t_run = time.perf_counter()
    use_weights(args.weights)
    solvers = choose_solvers(args.solver)
    fields = choose_names(args.field, field_names(), "field", DEFAULT_FIELDS)
    planners = choose_names(args.planner, registry.planner_names(), "planner", ("reactive",))
    fieldless = registry.fieldless_columns()
    check_executor(args.executor)
    sets = resolve_sets(args.sets, mbm.list_sets())
    problems: list[tuple[str, int]] = []
    for s in sets:
        try:
            problems.extend((s, i) for i in parse_indices(args.problems, mbm.list_indices(s)))
        except ValueError as exc:
            raise UsageError(f"{s}: {exc}") from None
    if args.density <= 0 or not np.isfinite(args.density):
        raise UsageError(f"--density must be a positive number of points per m^2, got {args.density}")
    if args.workers is not None and args.workers < 0:
        raise UsageError("--workers must be >= 0")
    options = parse_options(args.opt, planners)
    with_presets = [registry.get_planner(p) for p in registry.preset_planners()]
    valid_presets = tuple(dict.fromkeys(n for spec in with_presets for n in spec.preset_names()))
    preset = DEFAULT_PRESET if args.preset is None else args.preset
    if preset not in valid_presets:
        raise UsageError(f"unknown preset {preset!r}; valid presets: {', '.join(valid_presets)}")
    for spec in with_presets:
        own = registry.preset_of(spec.name, args.preset)  # without --preset: DEFAULT_PRESET or the paper preset
        if spec.name in options and own not in spec.preset_names():
            raise UsageError(
                f"preset {own!r} is not one of {spec.name}'s; valid presets for {spec.name}: "
                f"{', '.join(spec.preset_names())}"
            )
        if spec.name in options:
            options[spec.name] = {**spec.preset(own), **options[spec.name]}
    limit_time = None if args.limit_time is None or args.limit_time <= 0 else float(args.limit_time)
    out: Path = args.out
    results = out / "results.jsonl"
    log = ResultLog(results, KEY_FIELDS, RESULT_KEYS)

    if args.report:
        if not results.exists():
            raise UsageError(f"no results at {results}")
        log.load()
        report(selected_rows(list(log.rows.values()), problems, planners, fields, solvers), out, args.quiet)
        return 0

    config = {
        "density": args.density,
        "seed": args.seed,
        "limit_time": limit_time,
        "options": {p: o for p, o in options.items() if o},
    }
    retry = args.retry_failed is not None
    if retry and not (args.resume and results.exists()):  # before --overwrite could delete anything
        raise UsageError(
            f"--retry-failed reruns the failed lines of an existing run: pass --resume and the --out of one (no {results})"
        )
    check_resume(results, args, config, () if retry else ("density", "seed", "options"), also=[out / EXTRAS_FILE])
    raised: list[str] = []
    if args.resume and results.exists():
        if retry:
            raised, diffs = retry_config_diffs(load_config(out), config)
            if diffs:
                raise UsageError(
                    f"--retry-failed with settings that differ from the run in {out} (beyond raising "
                    f"{raisable_text()} or --limit-time): " + "; ".join(diffs)
                )
        else:
            warn = check_config(out, config, ("limit_time",))
            if warn:
                print(f"warning: {warn[0]} (lines already written keep their limit)", file=sys.stderr)
    done = log.load()
    retried = None
    if retry:
        selected = selected_rows(list(done.values()), problems, planners, fields, solvers)
        reason = args.retry_failed
        failed = [log.key(r) for r in selected if not r["success"] and reason in (r.get("failure_reason") or "")]
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        backup = out / f"results.retried-{stamp}.jsonl"
        log.remove(failed, backup)
        done = log.rows
        retried = {"lines": len(failed), "moved_to": backup.name if failed else None, "raised": raised}
        if reason:
            retried["reason"] = reason
        print(
            f"--retry-failed: {len(failed)} failed line(s)"
            + (f" with {reason!r} in the failure reason" if reason else "")
            + (f" moved to {backup}" if failed else "")
            + (f"; raised {', '.join(raised)}" if raised else ""),
            file=sys.stderr,
        )
    if log.truncated_bytes or log.n_bad or log.n_duplicates:
        print(
            f"{results}: cut off a truncated last line ({log.truncated_bytes} bytes), skipped {log.n_bad} unreadable "
            f"and {log.n_duplicates} duplicate line(s)",
            file=sys.stderr,
        )
    units = build_units(problems, planners, fields, solvers, done, args.density, args.seed, limit_time, options)
    n_lines = sum(len(u["solvers"]) for u in units)
    if units:
        field_units = [u for u in units if u["planner"] not in fieldless]
        if field_units:
            first = field_units[0]
            scene = _scene(first["set"], first["index"], args.density, args.seed)
            preflight_fields(sorted({u["field"] for u in field_units}), scene)
        for name in dict.fromkeys(u["planner"] for u in units if u["planner"] in fieldless):
            try:
                registry.get_planner(name).check_available()
            except ImportError as exc:
                raise UsageError(str(exc)) from None
            except Exception as exc:
                raise UsageError(f"planner {name} is not available: {type(exc).__name__}: {exc}") from None

    out.mkdir(parents=True, exist_ok=True)
    meta = run_metadata(["benchmarks.mbm", *(sys.argv[1:] if argv is None else argv)])
    meta.update(
        {
            "benchmark": "mbm",
            "selection": {
                "sets": sets,
                "problems": args.problems,
                "planners": planners,
                "fields": fields,
                "solvers": solvers,
            },
            "executor": args.executor,
            "workers": args.workers,
            "lines_before": len(done),
            "lines_to_run": n_lines,
        }
    )
    if retried is not None:
        meta["retried_failed"] = retried
    update_run_json(out, meta, config)
    combos = [
        f"{p}/{'/'.join(fieldless[p])}" if p in fieldless else f"{p} x ({', '.join(fields)}) x ({', '.join(solvers)})"
        for p in planners
    ]
    print(
        f"{len(problems)} problems x {' + '.join(combos)}: "
        f"{len(done)} lines done, {n_lines} to run in {len(units)} units -> {results}",
        file=sys.stderr,
    )

    status = run_and_log(
        units, "benchmarks.mbm", log, n_lines, args, failure_rows, "mbm", "lines", extras=out / EXTRAS_FILE
    )
    rows = selected_rows(list(log.rows.values()), problems, planners, fields, solvers)
    finish_run_json(
        out, meta, config, t_run, status, {"lines": len(rows), "successes": sum(bool(r["success"]) for r in rows)}
    )
    report(rows, out, args.quiet)
    print(f"results: {out / 'results.jsonl'} (run.json, tables and plots beside it)\n"
          f"report:  python -m benchmarks.report {out} --out docs/results.md")
    return 0 if status == "complete" else 130


if __name__ == "__main__":
    raise SystemExit(main())
