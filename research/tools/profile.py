"""Where a plan's time goes: one cProfile'd plan per (planner, preset), its wall time split into categories.

    python -m research.tools.profile [--planner reactive trajopt drake-kto ompl-rrtconnect] [--preset paper robust]
                                 [--field cdflow] [--solver osqp] [--set box_panda] [--index 1]
                                 [--time-limit S] [--no-unprofiled] [--top 15] [--cuts] [--out results/profile]

Presets apply where the planner has them (``REACTIVE_PRESETS``, ``TRAJOPT_PRESETS``); drake-kto and the OMPL
planners have none and no field (one run each, preset ``-``). The field and the Drake oracle are built and
warmed up before the plan; each case first runs once without the profiler (its wall time, and a warm start),
then once under cProfile.

Categories (``CATEGORIES``): every function's self time goes to the category of the innermost categorised
frame above it (itself included), except that a higher-ranked category is never overridden by a lower one
below it (``RULES``: the dense check outranks everything, trajopt's exact Drake rows outrank the field, the
field outranks solve/build/Drake). The stack is recovered from cProfile's caller graph: a function's callers
share its context in proportion to the cumulative time of each call edge (exact for tree-shaped call graphs).

- ``field``: ``cdflow_drake.fields.*``, ``models.*``, the ``FieldEvaluator`` and ``FieldCallback`` calls (and
  torch/numba beneath them);
- ``build``: QP/NLP data and solver objects: the planners' row/bound assembly (``_solve``, ``_context``,
  ``_bounds``, the row providers' ``rows``/``rows_at``, the backends' ``solve``/``solve_rows`` self time, trajopt's
  ``_build``/``margins``), ``make_conic``/``make_nlpsol`` and CasADi's symbolic and solver constructors,
  ``KinematicTrajectoryOptimization``'s methods (drake-kto's program);
- ``solve``: CasADi function calls (``Function_call``: OSQP/QRQP/qpOASES/IPOPT/sqpmethod), osqp/qpsolvers,
  ``pydrake.solvers`` (drake-kto's IPOPT, with its collision constraint inside), OMPL's planner (the self time
  of ``OmplPlanner.plan``: OMPL's C++ runs inside it, calling back into Python for validity checks);
- ``drake``: ``cdflow_drake.oracle``, the safety filter and refine helpers (exact rows, backtracking, shortcut
  checks, OMPL's validity callbacks), any other ``pydrake`` call;
- ``check``: ``planners.result.verify`` (the judge's dense check) and everything beneath it;
- ``python``: the rest (the planners' loops, numpy bookkeeping).

Output (``--out``): ``profile.csv`` (one line per plan: milliseconds and shares per category, the plan's own
``field_time_s``/``solver_time_s``/``check_time_s``), ``top_functions.csv`` (the ``--top`` functions by self time
per plan), ``profile.md`` (both tables) and ``profile.json``. The machine's load average is printed and saved.
``--cuts`` (with reactive/robust among the cases) also measures what the cuts the profile points to would save
(``research.tools.profile_cuts``: a rerun of that plan with recording QP and oracle), in ``profile.md`` and
``cuts.json``.
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import json
import os
import platform
import pstats
import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.common import UsageError, choose_names, run_cli

CATEGORIES: tuple[str, ...] = ("field", "build", "solve", "drake", "check", "python")
CATEGORY_TITLES = {
    "field": "field evaluation",
    "build": "QP/NLP build",
    "solve": "solve",
    "drake": "Drake rows/checks",
    "check": "dense check (verify)",
    "python": "Python overhead",
}
PROFILE_PLANNERS: tuple[str, ...] = (
    "reactive",
    "trajopt",
    "drake-kto",
    "ompl-rrtconnect",
    "ompl-bitstar",
    "ompl-aorrtc",
)
FIELD_PLANNERS: tuple[str, ...] = ("reactive", "trajopt")
NO_PRESET = "-"

_PKG = "cdflow_drake/"
_BUILD_FUNCS = {
    "__init__",
    "_make",
    "_build",
    "_solve",
    "_bounds",
    "_context",
    "within_reach",
    "value",
    "rows",
    "rows_at",
    "linear_rows",
    "solve_rows",
    "hints",
    "margins",
    "make_conic",
    "make_nlpsol",
    "qp_options",
    "ipopt_options",
    "sqp_options",
    "_constraint",
    "bounds",
}
_FIELD_FUNCS = {"evaluate", "_evaluate", "_evaluate_links", "value_and_grad", "value_and_grad_fast"}
_CASADI_BUILD = re.compile(r"\b(conic|qpsol|nlpsol|Function_new|Callback|sym|Sparsity)\b|casadi\._casadi\.new_")


@dataclass(frozen=True)
class Rule:
    """A function's own category: ``category`` at ``rank`` (a frame below a higher-ranked one keeps that one)."""

    category: str
    rank: float


FIELD, BUILD, SOLVE, DRAKE = Rule("field", 2), Rule("build", 1), Rule("solve", 1), Rule("drake", 1)
EXACT_ROWS = Rule("drake", 2.5)  # trajopt's exact rows are a SceneField over Drake: Drake, not the field
CHECK = Rule("check", 3)
PYTHON = Rule("python", 0)


def own_rule(func: tuple[str, int, str]) -> Rule | None:
    """The category a function claims for itself and its callees (None: it inherits its caller's)."""
    filename, _, name = func
    path = filename.replace("\\", "/")
    if filename == "~":  # a C function: name is e.g. "<built-in method casadi._casadi.Function_call>"
        if "casadi" in name:
            return BUILD if _CASADI_BUILD.search(name) else SOLVE
        if "pydrake" in name:
            if "pydrake.solvers" in name or "Solve" in name:
                return SOLVE
            return BUILD if "KinematicTrajectoryOptimization" in name else DRAKE
        if "osqp" in name or "qpoases" in name.lower():
            return SOLVE
        return None
    if _PKG in path:
        sub = path.rsplit(_PKG, 1)[1]
        if sub.startswith("planners/") and name in ("verify", "check_path"):
            return CHECK
        if sub == "oracle.py":
            return CHECK if name == "check_path" else DRAKE
        if sub.startswith("planners/refine") and name in ("_evaluate", "evaluate"):
            return EXACT_ROWS
        if sub.startswith(("planners/safety", "planners/refine")):
            return DRAKE
        if sub.startswith("planners/ompl"):
            return SOLVE if name == "plan" else (DRAKE if name in ("__call__", "checkMotion", "valid") else None)
        if sub.startswith("planners/kto") and name == "_solve":
            return SOLVE
        if sub.startswith("planners/"):
            if sub.startswith(("planners/step", "planners/backends")) and name in ("solve", "solve_rows"):
                return BUILD  # its self time: the per-step QP data (the solver call itself is CasADi's)
            return BUILD if name in _BUILD_FUNCS else None
        if sub.startswith("constraints/"):
            if sub.startswith("constraints/evaluator"):
                return FIELD if name in ("__call__", "links") or name in _FIELD_FUNCS else None
            if sub.startswith("constraints/casadi"):
                return FIELD if name in ("eval", "values") else None
            return None
        if sub.startswith("models/"):
            return FIELD
        if sub.startswith("fields/"):
            if sub == "fields/base.py":
                return FIELD if name in _FIELD_FUNCS or name == "__call__" else None
            return FIELD
        return None
    if "/casadi/" in path:
        return BUILD if name in ("sym", "conic", "nlpsol", "qpsol") or name.startswith("__init__") else None
    if "/osqp/" in path or "/qpsolvers/" in path:
        return SOLVE
    if "/pydrake/" in path:
        if "/solvers/" in path:
            return SOLVE
        return DRAKE
    return None


def _combine(ctx: dict[Rule, float], rule: Rule | None) -> dict[Rule, float]:
    """The context below a frame with ``rule`` when the frame's own context is ``ctx``."""
    if rule is None:
        return ctx
    out: dict[Rule, float] = {}
    for r, w in ctx.items():
        k = r if r.rank > rule.rank else rule
        out[k] = out.get(k, 0.0) + w
    return out


def attribute(stats: pstats.Stats, rule_of: Callable = own_rule, iterations: int = 60) -> tuple[dict, dict]:
    """Seconds per category, and each function's category shares of its self time.

    Returns ``({category: s}, {func: {category: share}})``. The context of a function (the rule in effect in
    its callers) is the cumulative-time-weighted mix of its callers' contexts, iterated to a fixed point.
    """
    raw = stats.stats  # func -> (cc, nc, tt, ct, callers{caller: (cc, nc, tt, ct)})
    rules = {f: rule_of(f) for f in raw}
    ctx: dict = {f: {PYTHON: 1.0} for f in raw}
    for _ in range(iterations):
        change = 0.0
        for f, (*_, callers) in raw.items():
            edges = [(c, e[3]) for c, e in callers.items() if c in raw]
            tot = sum(w for _, w in edges)
            if tot <= 0:
                new = {PYTHON: 1.0}
            else:
                new = {}
                for c, w in edges:
                    for r, x in _combine(ctx[c], rules[c]).items():
                        new[r] = new.get(r, 0.0) + x * w / tot
            change = max(change, max(abs(new.get(r, 0.0) - ctx[f].get(r, 0.0)) for r in set(new) | set(ctx[f])))
            ctx[f] = new
        if change < 1e-9:
            break
    per_cat = dict.fromkeys(CATEGORIES, 0.0)
    shares = {}
    for f, (_, _, tt, _, _) in raw.items():
        mine = _combine(ctx[f], rules[f])
        s = {}
        for r, x in mine.items():
            per_cat[r.category] += tt * x
            s[r.category] = s.get(r.category, 0.0) + x
        shares[f] = s
    return per_cat, shares


def func_label(func: tuple[str, int, str]) -> str:
    """``path.py:line(name)`` from the package or site-packages folder on; C functions by their name."""
    filename, line, name = func
    if filename == "~":
        return name
    p = filename.replace("\\", "/")
    if _PKG in p:
        p = _PKG + p.rsplit(_PKG, 1)[1]
    elif "site-packages/" in p:
        p = p.rsplit("site-packages/", 1)[1]
    return f"{p}:{line}({name})"


@dataclass
class PlanProfile:
    """One profiled plan: wall times (s), seconds per category, the plan's own timers and the top functions."""

    planner: str
    preset: str
    field: str
    solver: str
    problem: str
    success: bool
    failure_reason: str | None
    profiled_wall_s: float
    profile_total_s: float
    unprofiled_wall_s: float | None
    unprofiled_timers: dict | None
    categories_s: dict
    plan_time_s: float
    field_time_s: float
    solver_time_s: float
    check_time_s: float
    steps: int
    n_field_calls: int
    top: list = field(default_factory=list)
    calls: dict = field(default_factory=dict)

    def share(self, cat: str) -> float:
        return self.categories_s[cat] / self.profile_total_s if self.profile_total_s > 0 else float("nan")


def profile_call(run: Callable[[], object], top: int = 15) -> tuple[object, float, pstats.Stats, dict, list]:
    """Run ``run()`` under cProfile: (its result, wall s, stats, seconds per category, top functions by self time)."""
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    try:
        res = run()
    finally:
        prof.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(prof)
    per_cat, shares = attribute(stats)
    total = sum(per_cat.values())
    rows = []
    for f, (_, nc, tt, ct, _) in sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]:
        cat = max(shares[f].items(), key=lambda kv: kv[1])[0]
        rows.append(
            {
                "function": func_label(f),
                "category": cat,
                "calls": nc,
                "self_ms": 1e3 * tt,
                "self_pct": 100 * tt / total if total else 0.0,
                "cum_ms": 1e3 * ct,
            }
        )
    return res, wall, stats, per_cat, rows


def call_summary(stats: pstats.Stats) -> dict:
    """Calls and cumulative seconds of the functions the cuts in research/notes/performance.md are measured on."""
    want = {
        "Function_call": lambda f: f[0] == "~" and "Function_call" in f[2],
        "FieldEvaluator.__call__": lambda f: f[0].endswith("constraints/evaluator.py") and f[2] == "__call__",
        "FieldEvaluator.links": lambda f: f[0].endswith("constraints/evaluator.py") and f[2] == "links",
        "pair_distances": lambda f: f[0].endswith("oracle.py") and f[2] == "pair_distances",
        "in_collision": lambda f: f[0].endswith("oracle.py") and f[2] == "in_collision",
        "backtrack": lambda f: "planners/safety" in f[0] and f[2] == "backtrack",
        "verify": lambda f: "planners/" in f[0] and f[2] == "verify",
    }
    out = {}
    for key, match in want.items():
        hits = [v for f, v in stats.stats.items() if match(f)]
        out[key] = {"calls": int(sum(v[1] for v in hits)), "cum_s": float(max((v[3] for v in hits), default=0.0))}
    return out


# ------------------------------------------------------------------------------------------------ running
def presets_of(planner: str) -> dict[str, dict] | None:
    """The planner's named presets (None: it has none)."""
    from cdflow_drake.planners import REACTIVE_PRESETS, TRAJOPT_PRESETS

    return {"reactive": REACTIVE_PRESETS, "trajopt": TRAJOPT_PRESETS}.get(planner)


def plan_runner(planner: str, problem, field_obj, oracle, solver: str, options: dict) -> Callable[[], object]:
    """A zero-argument function that makes one plan (the public ``plan``; drake-kto through ``plan_kto`` if
    ``plan`` does not take it)."""
    from cdflow_drake import planners as pl

    if planner in FIELD_PLANNERS:
        return lambda: pl.plan(problem, field_obj, solver=solver, planner=planner, oracle=oracle, **options)
    if planner == "drake-kto" and planner not in getattr(pl, "ALL_PLANNERS", ()):
        from cdflow_drake.planners.kto import plan_kto

        return lambda: plan_kto(problem, oracle=oracle, **options)
    solver_name = "ompl" if planner.startswith("ompl") else solver
    return lambda: pl.plan(problem, None, solver=solver_name, planner=planner, oracle=oracle, **options)


def profile_case(
    planner: str,
    preset: str,
    problem,
    field_obj,
    field_name: str,
    oracle,
    solver: str,
    time_limit: float | None = None,
    unprofiled: bool = True,
    top: int = 15,
) -> PlanProfile:
    """Profile one plan of ``planner`` with ``preset`` (``NO_PRESET`` for the planners without presets)."""
    presets = presets_of(planner)
    options = dict(presets[preset]) if presets is not None else {}
    if time_limit is not None:
        options["time_limit_s"] = float(time_limit)
    run = plan_runner(planner, problem, field_obj, oracle, solver, options)
    t_free = timers = None
    if unprofiled:
        t0 = time.perf_counter()
        r0 = run()
        t_free = time.perf_counter() - t0
        timers = {k: float(getattr(r0, k)) for k in ("plan_time_s", "field_time_s", "solver_time_s", "check_time_s")}
        timers["success"] = bool(r0.success)
    res, wall, stats, per_cat, rows = profile_call(run, top)
    fieldless = planner not in FIELD_PLANNERS
    return PlanProfile(
        planner=planner,
        preset=preset,
        field="exact" if fieldless else field_name,
        solver=res.solver,
        problem=problem.name if hasattr(problem, "name") else "",
        success=bool(res.success),
        failure_reason=res.failure_reason,
        profiled_wall_s=wall,
        profile_total_s=float(sum(per_cat.values())),
        unprofiled_wall_s=t_free,
        unprofiled_timers=timers,
        categories_s=per_cat,
        plan_time_s=float(res.plan_time_s),
        field_time_s=float(res.field_time_s),
        solver_time_s=float(res.solver_time_s),
        check_time_s=float(res.check_time_s),
        steps=int(res.steps),
        n_field_calls=int(res.n_field_calls),
        top=rows,
        calls=call_summary(stats),
    )


# ------------------------------------------------------------------------------------------------ tables
def category_table(profiles: list[PlanProfile]) -> list[dict]:
    """One row per plan: wall times and each category in ms and % of the profiled total."""
    out = []
    for p in profiles:
        row = {
            "planner": p.planner,
            "preset": p.preset,
            "field": p.field,
            "solver": p.solver,
            "success": p.success,
            "wall_ms": 1e3 * p.profiled_wall_s,
            "unprofiled_ms": None if p.unprofiled_wall_s is None else 1e3 * p.unprofiled_wall_s,
        }
        for c in CATEGORIES:
            row[f"{c}_ms"] = 1e3 * p.categories_s[c]
            row[f"{c}_pct"] = 100 * p.share(c)
        row.update(
            sum_ms=1e3 * p.profile_total_s,
            plan_field_ms=1e3 * p.field_time_s,
            plan_solver_ms=1e3 * p.solver_time_s,
            plan_check_ms=1e3 * p.check_time_s,
            steps=p.steps,
        )
        out.append(row)
    return out


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.0f}" if abs(v) >= 10 else f"{v:.1f}"
    return str(v)


def markdown_tables(profiles: list[PlanProfile], header: str) -> str:
    """The category table, the cross-check against the plans' own timers, and the top functions per plan."""
    lines = [
        header,
        "",
        "| planner | preset | ok | wall ms (unprofiled) | " + " | ".join(CATEGORY_TITLES[c] for c in CATEGORIES) + " |",
        "|---|---|---|---:|" + "---:|" * len(CATEGORIES),
    ]
    for p in profiles:
        cells = [f"{1e3 * p.categories_s[c]:.0f} ({100 * p.share(c):.0f} %)" for c in CATEGORIES]
        un = "-" if p.unprofiled_wall_s is None else f"{1e3 * p.unprofiled_wall_s:.0f}"
        lines.append(
            f"| {p.planner} | {p.preset} | {'yes' if p.success else 'no'} | "
            f"{1e3 * p.profiled_wall_s:.0f} ({un}) | " + " | ".join(cells) + " |"
        )
    lines += [
        "",
        "Cross-check against the plan's own timers, ms: the profiled run's categories against its "
        "`field_time_s`, `solver_time_s` (reactive: build + solve and the Drake rows at the tentative step; "
        "OMPL: the whole search, its Drake checks included) and `check_time_s`; then the same timers of the "
        "unprofiled run, as shares of its wall time.",
        "",
        "| planner | preset | field / field_time_s | build+solve / solver_time_s | check / check_time_s "
        "| unprofiled: field, solver, check |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for p in profiles:
        c = p.categories_s
        t = p.unprofiled_timers
        un = "-"
        if t is not None and p.unprofiled_wall_s:
            w = p.unprofiled_wall_s
            un = (
                f"{1e3 * t['field_time_s']:.0f} ({100 * t['field_time_s'] / w:.0f} %), "
                f"{1e3 * t['solver_time_s']:.0f} ({100 * t['solver_time_s'] / w:.0f} %), "
                f"{1e3 * t['check_time_s']:.0f} ({100 * t['check_time_s'] / w:.0f} %)"
            )
        lines.append(
            f"| {p.planner} | {p.preset} | {1e3 * c['field']:.0f} / {1e3 * p.field_time_s:.0f} | "
            f"{1e3 * (c['build'] + c['solve']):.0f} / {1e3 * p.solver_time_s:.0f} | "
            f"{1e3 * c['check']:.0f} / {1e3 * p.check_time_s:.0f} | {un} |"
        )
    for p in profiles:
        lines += [
            "",
            f"Top {len(p.top)} functions by self time: {p.planner} / {p.preset} "
            f"({1e3 * p.profile_total_s:.0f} ms profiled)",
            "",
            "| function | category | calls | self ms | self % | cum ms |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for r in p.top:
            lines.append(
                f"| `{r['function']}` | {r['category']} | {r['calls']} | {r['self_ms']:.0f} | "
                f"{r['self_pct']:.1f} | {r['cum_ms']:.0f} |"
            )
    return "\n".join(lines) + "\n"


def print_table(profiles: list[PlanProfile]) -> None:
    head = f"{'planner':16s} {'preset':7s} {'ok':3s} {'wall ms':>8s} " + " ".join(f"{c:>13s}" for c in CATEGORIES)
    print(head)
    for p in profiles:
        cells = " ".join(f"{1e3 * p.categories_s[c]:7.0f} {100 * p.share(c):3.0f}% " for c in CATEGORIES)
        print(f"{p.planner:16s} {p.preset:7s} {'yes' if p.success else 'no':3s} {1e3 * p.profiled_wall_s:8.0f} {cells}")


def write_outputs(out: Path, profiles: list[PlanProfile], meta: dict, cuts: dict | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = category_table(profiles)
    with open(out / "profile.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(out / "top_functions.csv", "w", newline="") as fh:
        w = csv.DictWriter(
            fh, fieldnames=["planner", "preset", "function", "category", "calls", "self_ms", "self_pct", "cum_ms"]
        )
        w.writeheader()
        for p in profiles:
            for r in p.top:
                w.writerow({"planner": p.planner, "preset": p.preset, **r})
    header = (
        f"Profile of one plan per planner and preset: {meta['problem']}, field {meta['field']}, solver "
        f"{meta['solver']}; {meta['machine']}; load average {meta['load_before']} before, "
        f"{meta['load_after']} after; commit {meta['commit']}."
    )
    text = markdown_tables(profiles, header)
    if cuts is not None:
        from research.tools.profile_cuts import cuts_markdown

        text += "\n" + cuts_markdown(cuts)
        (out / "cuts.json").write_text(json.dumps(cuts, indent=1, default=str))
    (out / "profile.md").write_text(text)
    (out / "profile.json").write_text(
        json.dumps({"meta": meta, "plans": [asdict(p) for p in profiles]}, indent=1, default=str)
    )


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"


def commit() -> str:
    import subprocess

    try:
        return (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).parent,
                timeout=10,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def cases(planners: list[str], presets: list[str]) -> list[tuple[str, str]]:
    """(planner, preset) pairs: every preset for the planners that have them, ``NO_PRESET`` once for the others."""
    out = []
    for pl in planners:
        have = presets_of(pl)
        if have is None:
            out.append((pl, NO_PRESET))
            continue
        for pr in presets:
            if pr not in have:
                raise UsageError(f"unknown preset {pr!r} for {pl}; valid presets: {', '.join(have)}")
            out.append((pl, pr))
    return out


def _body(args, argv) -> int:
    import torch

    import motionbenchmaker_data as mbm
    from cdflow_drake.fields import FIELD_NAMES, Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from cdflow_drake.planners import SOLVERS

    planners = choose_names(args.planner, PROFILE_PLANNERS, "planner", ("reactive",))
    presets = choose_names(args.preset, ("paper", "robust"), "preset", ("paper",))
    fld = choose_names([args.field], FIELD_NAMES, "field", ("cdflow",))[0]
    solver = choose_names([args.solver], SOLVERS, "solver", ("osqp",))[0]
    sets = mbm.list_sets()
    set_name = choose_names([args.set], sets, "set", sets, alias=lambda s: f"{s}_panda")[0]
    todo = cases(planners, presets)
    try:
        problem = mbm.load_problem(set_name, args.index)
    except mbm.MBMDataError as exc:
        raise UsageError(f"{exc} (valid indices of {set_name}: see motionbenchmaker_data.list_indices)") from None
    torch.set_num_threads(1)
    meta = {
        "problem": f"{set_name} #{args.index}",
        "field": fld,
        "solver": solver,
        "machine": machine(),
        "load_before": load(),
        "commit": commit(),
        "argv": argv or sys.argv[1:],
        "torch_threads": 1,
    }
    print(
        f"{set_name} #{args.index}, field {fld}, solver {solver}; {meta['machine']}; load average {meta['load_before']}"
    )
    field_obj = None
    if any(pl in FIELD_PLANNERS for pl, _ in todo):
        field_obj = make_field(fld, Scene.from_problem(problem))
        field_obj.evaluate(problem.start)
        if getattr(field_obj, "has_per_link", False):
            field_obj.evaluate(problem.start, per_link=True)
    oracle = DrakeOracle.for_problem(problem, limits=MBM)
    oracle.check_path(np.stack([problem.start, problem.start]))
    profiles = []
    t0 = time.perf_counter()
    for pl, pr in todo:
        p = profile_case(
            pl, pr, problem, field_obj, fld, oracle, solver, args.time_limit, not args.no_unprofiled, args.top
        )
        profiles.append(p)
        un = "" if p.unprofiled_wall_s is None else f", {p.unprofiled_wall_s:.2f} s unprofiled"
        print(
            f"  {pl}/{pr}: {'success' if p.success else 'failed'}, {p.profiled_wall_s:.2f} s profiled{un}, "
            f"categories sum to {p.profile_total_s:.2f} s; load {load()}",
            flush=True,
        )
    cuts = None
    robust = next((p for p in profiles if p.planner == "reactive" and p.preset == "robust"), None)
    if args.cuts and robust is not None:
        from research.tools.profile_cuts import cuts_markdown, measure_cuts

        cuts = measure_cuts(problem, field_obj, oracle, robust, solver)
    elif args.cuts:
        print("(--cuts: no reactive/robust case to measure them on)")
    meta.update(load_after=load(), wall_s=time.perf_counter() - t0)
    print_table(profiles)
    for p in profiles:
        print(f"top {len(p.top)} by self time, {p.planner}/{p.preset}:")
        for r in p.top:
            print(
                f"  {r['self_ms']:8.1f} ms {r['self_pct']:5.1f} % {r['category']:6s} {r['calls']:7d}  {r['function']}"
            )
    if cuts is not None:
        print(cuts_markdown(cuts))
    write_outputs(args.out, profiles, meta, cuts)
    print(
        f"wrote {args.out}/profile.csv, top_functions.csv, profile.md, profile.json "
        f"({meta['wall_s']:.0f} s; load average {meta['load_after']})"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m research.tools.profile",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--planner", nargs="+", default=None, help=f"{', '.join(PROFILE_PLANNERS)} (default reactive)")
    ap.add_argument(
        "--preset", nargs="+", default=None, help="paper, robust (where the planner has them; default paper)"
    )
    ap.add_argument("--field", default="cdflow", help="the field of reactive/trajopt (default cdflow)")
    ap.add_argument("--solver", default="osqp", help="the solver of reactive/trajopt (default osqp)")
    ap.add_argument("--set", default="box_panda", help="MBM set (default box_panda)")
    ap.add_argument("--index", type=int, default=1, help="problem index in the set (default 1)")
    ap.add_argument(
        "--time-limit", type=float, default=None, help="time_limit_s of every plan (default: the planners')"
    )
    ap.add_argument("--no-unprofiled", action="store_true", help="skip the unprofiled run before each profiled one")
    ap.add_argument("--top", type=int, default=15, help="functions by self time listed per plan (default 15)")
    ap.add_argument("--cuts", action="store_true", help="also measure the cuts on the reactive/robust plan")
    ap.add_argument("--out", type=Path, default=Path("results/profile"), help="output folder (default results/profile)")
    return run_cli(ap, argv, _body, errors=(LookupError, OSError))


if __name__ == "__main__":
    raise SystemExit(main())
