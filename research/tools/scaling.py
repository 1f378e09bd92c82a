"""How the field scales: query time against scene points and batch size, and plan time against the scene.

    python -m research.tools.scaling [--fields cdflow cdf sdf] [--points 1000 3000 10000 30000 100000]
                                 [--batch 1 8 64 512] [--sets all] [--problems 1-2] [--repeats 7]
                                 [--scene bookshelf_tall_panda] [--index 1] [--time-limit 30]
                                 [--no-plans] [--out results/scaling]

1. **Query time** (one torch thread, value + gradient, ``SceneField.evaluate``): the surface of one real MBM
   scene (``--scene``/``--index``) is sampled at the density that gives each ``--points`` count (``density =
   points / surface area``; ``Scene.from_problem(problem, density, method="random")``: area-proportional
   random points, so the counts land within a few points of the target; the default lattice overshoots small
   counts), then each batch size B of ``--batch`` is timed: warm-up
   calls first, then the median over ``--repeats`` calls, each at B new random configurations (``MBM``
   limits, seeded), with ``time.perf_counter``. ``sdf`` is Drake's exact distance to the obstacles: it has
   no points, so it is timed once per batch size (its rows say ``exact``).
2. **Plan time per set**: the reactive planner, ``robust`` preset, field ``--plan-field`` (cdflow), solver
   ``--plan-solver`` (osqp), problems ``--problems`` (1-2) of each set of ``--sets``: the median plan time, the
   successes, the scene's point count (``DEFAULT_DENSITY``) and obstacles.

Output (``--out``): ``query.csv``, ``plans.csv``, ``scaling.md`` (both tables), ``query_vs_points.png``
(log-log, one panel per field, one line per batch size) and ``scaling.json``. The load average is printed.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from benchmarks.common import UsageError, choose_names, run_cli
from motionbenchmaker_data import parse_indices

DEFAULT_POINTS: tuple[int, ...] = (1000, 3000, 10000, 30000, 100000)
DEFAULT_BATCHES: tuple[int, ...] = (1, 8, 64, 512)
POINT_FREE_FIELDS: tuple[str, ...] = ("sdf", "sdf-ee", "none")
"""Fields that do not use the scene's points (Drake's exact geometry, or nothing)."""


@dataclass
class QueryRow:
    """Median time of one field call (value + gradient) of ``batch`` configurations against ``points`` points."""

    field: str
    points: int | None  # None: the field has no points (exact geometry)
    target_points: int | None
    density: float | None
    batch: int
    median_ms: float
    per_config_us: float
    repeats: int
    build_ms: float


@dataclass
class PlanRow:
    """Plans of one set: median plan time (s) over its problems."""

    set: str
    problems: str
    points: int
    obstacles: int
    n: int
    successes: int
    median_plan_s: float
    max_plan_s: float
    median_field_s: float


def surface_area(problem) -> float:
    """Total obstacle surface area of ``problem``, m^2 (what ``sample_surface_points`` samples by)."""
    from cdflow_drake.scene import obstacle_trimesh

    return float(sum(obstacle_trimesh(o).area for o in problem.obstacles))


def density_for(problem, n_points: int) -> float:
    """The sampling density (points/m^2) that gives about ``n_points`` surface points on ``problem``'s scene."""
    if n_points < 1:
        raise ValueError(f"a point count must be >= 1, got {n_points}")
    return n_points / surface_area(problem)


def time_calls(fn, inputs: list, repeats: int, warmup: int = 2) -> float:
    """Median seconds of ``fn(x)`` over ``repeats`` calls on ``inputs`` (cycled), after ``warmup`` calls."""
    for x in inputs[:warmup]:
        fn(x)
    times = []
    for r in range(repeats):
        x = inputs[r % len(inputs)]
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def query_rows(
    field_name: str, problem, points: list[int], batches: list[int], repeats: int, seed: int = 0, log=print
) -> list[QueryRow]:
    """Query times of ``field_name`` on ``problem``'s scene at each point count and batch size."""
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM

    rng = np.random.default_rng(seed)
    qs = {b: [MBM.sample(b, rng) for _ in range(min(repeats, 5))] for b in batches}
    targets: list[int | None] = [None] if field_name in POINT_FREE_FIELDS else list(points)
    make_field(field_name, Scene.from_problem(problem)).evaluate(qs[batches[0]][0])  # cold: weights, numba
    rows = []
    for target in targets:
        if target is None:
            density, scene = None, Scene(tuple(problem.obstacles))
        else:
            density = density_for(problem, target)
            scene = Scene.from_problem(problem, density=density, seed=seed, method="random")
        t0 = time.perf_counter()
        fld = make_field(field_name, scene)
        build = time.perf_counter() - t0
        n = None if target is None else len(scene.points)
        for b in batches:
            reps = max(3, min(repeats, int(repeats * 8 / b) if b > 8 else repeats))
            med = time_calls(fld.evaluate, qs[b], reps)
            rows.append(QueryRow(field_name, n, target, density, b, 1e3 * med, 1e6 * med / b, reps, 1e3 * build))
            log(
                f"  {field_name:7s} {'exact' if n is None else n:>7} points  batch {b:4d}: {1e3 * med:9.3f} ms "
                f"({1e6 * med / b:8.1f} us/config, {reps} calls)"
            )
    return rows


def plan_rows(
    sets: list[str], indices_spec: str, field_name: str, solver: str, time_limit: float | None, log=print
) -> list[PlanRow]:
    """The robust reactive planner on problems ``indices_spec`` of each set: median plan time per set."""
    import motionbenchmaker_data as mbm
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM
    from cdflow_drake.oracle import DrakeOracle
    from cdflow_drake.planners import REACTIVE_PRESETS, plan

    opts = dict(REACTIVE_PRESETS["robust"])
    if time_limit is not None:
        opts["time_limit_s"] = float(time_limit)
    rows = []
    for s in sets:
        idx = parse_indices(indices_spec, mbm.list_indices(s))
        times, field_times, ok, pts, n_obs = [], [], 0, [], 0
        for i in idx:
            problem = mbm.load_problem(s, i)
            scene = Scene.from_problem(problem)
            fld = make_field(field_name, scene)
            fld.evaluate(problem.start)  # warm-up (numba kernels, caches)
            oracle = DrakeOracle.for_problem(problem, limits=MBM)
            res = plan(problem, fld, solver=solver, planner="reactive", oracle=oracle, **opts)
            times.append(res.plan_time_s)
            field_times.append(res.field_time_s)
            ok += bool(res.success)
            pts.append(len(scene.points))
            n_obs = len(problem.obstacles)
            log(
                f"  {s} #{i}: {'success' if res.success else 'failed'}, {res.plan_time_s:.2f} s "
                f"(field {res.field_time_s:.2f} s), {len(scene.points)} points; load {load()}"
            )
        rows.append(
            PlanRow(
                s,
                indices_spec,
                int(np.median(pts)),
                n_obs,
                len(idx),
                ok,
                float(np.median(times)),
                float(np.max(times)),
                float(np.median(field_times)),
            )
        )
    return rows


def plot_queries(rows: list[QueryRow], png: Path) -> Path | None:
    """Log-log query time against points, one panel per field, one line per batch size (None: no matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fields = list(dict.fromkeys(r.field for r in rows))
    fig, axes = plt.subplots(1, len(fields), figsize=(4.2 * len(fields), 3.6), squeeze=False, sharey=True)
    xs_all = [r.points for r in rows if r.points is not None]
    for ax, f in zip(axes[0], fields, strict=True):
        mine = [r for r in rows if r.field == f]
        for b in sorted({r.batch for r in mine}):
            line = sorted((r for r in mine if r.batch == b), key=lambda r: r.points or 0)
            if line[0].points is None:  # exact geometry: a flat line across the point range
                x = [min(xs_all), max(xs_all)] if xs_all else [1, 2]
                ax.plot(x, [line[0].median_ms] * 2, "--", label=f"B={b}")
            else:
                ax.plot([r.points for r in line], [r.median_ms for r in line], "o-", label=f"B={b}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f + (" (exact geometry: no points)" if mine[0].points is None else ""), fontsize=9)
        ax.set_xlabel("scene points")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("time per call (value + gradient), ms")
    axes[0][-1].legend(title="batch", fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def _num(x: float) -> str:
    return f"{x:.0f}" if x >= 100 else (f"{x:.1f}" if x >= 10 else f"{x:.3g}")


def markdown(query: list[QueryRow], plans: list[PlanRow], meta: dict) -> str:
    batches = sorted({r.batch for r in query})
    lines = [
        f"Field query time (value + gradient, 1 torch thread, median ms per call; us per configuration in "
        f"brackets): scene {meta['scene']} sampled at the density that gives each point count; "
        f"{meta['machine']}; load average {meta['load_before']} before, {meta['load_after']} after.",
        "",
        "| field | points | " + " | ".join(f"B={b}" for b in batches) + " | build ms |",
        "|---|---:|" + "---:|" * len(batches) + "---:|",
    ]
    keys = list(dict.fromkeys((r.field, r.points) for r in query))
    for f, n in keys:
        cells = []
        for b in batches:
            r = next((x for x in query if x.field == f and x.points == n and x.batch == b), None)
            cells.append("-" if r is None else f"{_num(r.median_ms)} ({_num(r.per_config_us)})")
        build = next(x.build_ms for x in query if x.field == f and x.points == n)
        lines.append(f"| {f} | {'exact' if n is None else n} | " + " | ".join(cells) + f" | {build:.0f} |")
    if plans:
        lines += [
            "",
            f"Plan time per set: reactive, robust preset, {meta['plan_field']}, {meta['plan_solver']}, "
            f"problems {plans[0].problems}; median over the problems.",
            "",
            "| set | points | obstacles | problems | successes | median plan s | max plan s | median field s |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for p in plans:
            lines.append(
                f"| {p.set} | {p.points} | {p.obstacles} | {p.n} | {p.successes} | {p.median_plan_s:.2f} | "
                f"{p.max_plan_s:.2f} | {p.median_field_s:.2f} |"
            )
    return "\n".join(lines) + "\n"


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _write_csv(path: Path, rows: list) -> None:
    if not rows:
        return
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(asdict(rows[0])))
        w.writeheader()
        w.writerows(asdict(r) for r in rows)


def _body(args, argv) -> int:
    import torch

    import motionbenchmaker_data as mbm
    from cdflow_drake.fields import FIELD_NAMES
    from cdflow_drake.planners import SOLVERS
    from research.tools.profile import commit, machine

    fields = choose_names(args.fields, FIELD_NAMES, "field", ("cdflow", "cdf", "sdf"))
    all_sets = mbm.list_sets()
    sets = choose_names(args.sets, all_sets, "set", all_sets, alias=lambda s: f"{s}_panda")
    scene_set = choose_names([args.scene], all_sets, "set", all_sets, alias=lambda s: f"{s}_panda")[0]
    plan_field = choose_names([args.plan_field], FIELD_NAMES, "field", ("cdflow",))[0]
    plan_solver = choose_names([args.plan_solver], SOLVERS, "solver", ("osqp",))[0]
    if any(n < 1 for n in args.points) or any(b < 1 for b in args.batch) or args.repeats < 1:
        raise UsageError("--points, --batch and --repeats must be >= 1")
    try:
        problem = mbm.load_problem(scene_set, args.index)
        for s in sets:
            parse_indices(args.problems, mbm.list_indices(s))
    except (ValueError, mbm.MBMDataError) as exc:
        raise UsageError(str(exc)) from None
    torch.set_num_threads(1)
    meta = {
        "scene": f"{scene_set} #{args.index} ({surface_area(problem):.2f} m^2)",
        "machine": machine(),
        "load_before": load(),
        "commit": commit(),
        "argv": argv or sys.argv[1:],
        "plan_field": plan_field,
        "plan_solver": plan_solver,
        "torch_threads": 1,
    }
    print(f"query times on {meta['scene']}; {meta['machine']}; load average {meta['load_before']}", flush=True)
    t0 = time.perf_counter()
    query = []
    for f in fields:
        query += query_rows(f, problem, list(args.points), list(args.batch), args.repeats, args.seed)
    t_query = time.perf_counter() - t0
    plans = []
    if not args.no_plans:
        print(f"plan time per set: reactive robust {plan_field} {plan_solver}, problems {args.problems}", flush=True)
        plans = plan_rows(sets, args.problems, plan_field, plan_solver, args.time_limit)
    meta.update(load_after=load(), query_wall_s=t_query, wall_s=time.perf_counter() - t0)
    text = markdown(query, plans, meta)
    print(text)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / "query.csv", query)
    _write_csv(out / "plans.csv", plans)
    (out / "scaling.md").write_text(text)
    (out / "scaling.json").write_text(
        json.dumps({"meta": meta, "query": [asdict(r) for r in query], "plans": [asdict(r) for r in plans]}, indent=1)
    )
    png = plot_queries(query, out / "query_vs_points.png")
    print(
        f"wrote {out}/query.csv, plans.csv, scaling.md, scaling.json"
        + (f", {png}" if png else " (no plot: pip install matplotlib)")
        + f" ({meta['wall_s']:.0f} s; load average {meta['load_after']})"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m research.tools.scaling",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--fields", nargs="+", default=None, help="fields to time (default cdflow cdf sdf)")
    ap.add_argument("--points", nargs="+", type=int, default=list(DEFAULT_POINTS), help="scene point counts")
    ap.add_argument("--batch", nargs="+", type=int, default=list(DEFAULT_BATCHES), help="configurations per call")
    ap.add_argument("--repeats", type=int, default=7, help="timed calls per cell (fewer for B > 8; default 7)")
    ap.add_argument("--scene", default="bookshelf_tall_panda", help="the set whose scene is sampled")
    ap.add_argument("--index", type=int, default=1, help="the problem of --scene (default 1)")
    ap.add_argument("--sets", nargs="+", default=None, help="sets for the plan times (default all)")
    ap.add_argument("--problems", default="1-2", help="problems of each set for the plan times (default 1-2)")
    ap.add_argument("--plan-field", default="cdflow")
    ap.add_argument("--plan-solver", default="osqp")
    ap.add_argument("--time-limit", type=float, default=None, help="time_limit_s of each plan (default: the planner's)")
    ap.add_argument("--no-plans", action="store_true", help="only the query times")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/scaling"), help="output folder (default results/scaling)")
    return run_cli(ap, argv, _body)


if __name__ == "__main__":
    raise SystemExit(main())
