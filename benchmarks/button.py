"""The paper's Table I: whole-body button pressing by kinematic projection, in Drake.

    python -m benchmarks.button                       # 1000 placements, fields sdf-ee cdf cdflow cdflow-mc
    python -m benchmarks.button --fields sdf-ee --trials 50 --out results/button_small

The task is ``cdflow_drake.button`` (the placements, the projection, Drake's contact check: its module docs give
the setup in full); this command runs it for every field and placement and writes Table I.

- **Placements**: ``--trials`` buttons (a sphere of radius 0.01 m; default 1000) from ``--seed``
  (``generate_placements``: 60 % regular, 20 % close to the base, 20 % near-singular; every one touchable by
  construction, more than 2 cm from the start), saved to ``placements.csv``.
- **Trial**: independent, from the Panda's ready pose ``HOME_Q`` (the paper moves the sphere "to the next
  location"; independent trials from one pose are reproducible, order-free and parallel). The field ``C`` is
  ``make_field(name, button_scene(centre, --button-points))`` (default 32 surface points, a Fibonacci lattice);
  ``run_trial`` projects with ``--step`` (newton, default: onto the zero level set of the linearised field;
  gradient; search: the multiple of the Newton step, 0.25 to 2, whose field value is nearest the zero level),
  aimed at ``--zero-level`` (field, default: the field's calibrated ``SceneField.zero_level``; 0: C = 0), each step
  capped at ``--max-step`` rad (default 1.5) and clipped into the datasheet joint limits.
- **Contact** (Drake, the button as the only obstacle): robot-button distance <= ``--contact-tol`` (default
  5 mm), free of self-collision (a contact in self-collision is a failure). Off by default (the paper's
  projection): ``--creep`` (a guarded approach), ``--self-margin`` (a self-distance correction of every step),
  ``--verify-samples`` (Drake checks ``cdflow-mc``'s flow samples, ``--mc-samples``, and the step goes to the
  nearest one touching the button).
- **Failure**: no contact within ``--time-limit`` s of wall time (default 3 s, the paper's; the time counts the
  field evaluations, the steps and the Drake checks, not the per-trial set-up) or ``--max-steps`` steps
  (default 100), or a field error.
- **Metrics** (Table I): success rate; average steps over the successful trials; query time = mean wall time of
  one step's field evaluations (ms; two calls with ``--step search``). ``trials.jsonl`` has one line per (field,
  trial), resumable like the MBM benchmark.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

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
    check_executor,
    check_resume,
    finish_run_json,
    import_ray,
    load_config,
    run_and_log,
    update_run_json,
)
from cdflow_drake.button import (
    HOME_Q,
    PROPORTIONS,
    SELF_ACTIVATION,
    STEP_RULES,
    button_scene,
    generate_placements,
    robot_alone,
    run_trial,
)
from cdflow_drake.fields import field_names
from cdflow_drake.provenance import run_metadata
from cdflow_drake.result_log import ResultLog

DEFAULT_FIELDS = ("sdf-ee", "cdf", "cdflow", "cdflow-mc")
ZERO_LEVELS = ("field", "0")
"""``--zero-level``: the field's calibrated zero level, or 0."""
KEY_FIELDS = ("field", "trial")
"""What identifies a line of ``trials.jsonl``."""
TRIAL_KEYS = (
    "field",
    "trial",
    "category",
    "success",
    "steps",
    "contact_distance_m",
    "contact_body",
    "self_collision",
    "query_time_ms",
    "time_s",
    "final_field_value",
    "failure_reason",
)


# ----------------------------------------------------------------------------------------------- work units
def _trial_row(unit: dict, placement: dict, **values) -> dict:
    row = {k: None for k in TRIAL_KEYS}
    row.update({"field": unit["field"], "trial": int(placement["trial"]), "category": placement["category"]})
    row.update({"success": False, "steps": 0})
    row.update({k: v for k, v in values.items() if k in TRIAL_KEYS})
    return row


def failure_rows(unit: dict, reason: str) -> list[dict]:
    return [_trial_row(unit, p, failure_reason=reason) for p in unit["placements"]]


def run_unit(unit: dict) -> list[dict]:
    """Trials of one field on a chunk of placements; never raises."""
    from cdflow_drake.fields import make_field
    from cdflow_drake.oracle import DrakeOracle

    o = unit["options"]
    rows = []
    try:
        alone = robot_alone()
    except Exception as exc:
        return failure_rows(unit, f"error: building the robot: {type(exc).__name__}: {exc}")
    for p in unit["placements"]:
        try:
            scene = button_scene(np.asarray(p["center"]), o["button_points"])
            oracle = DrakeOracle(scene.obstacles)
            extra = {"mc_samples": o["mc_samples"]} if o.get("mc_samples") and unit["field"] == "cdflow-mc" else {}
            field = make_field(unit["field"], scene, **extra)
            warm_up(unit["field"], field, HOME_Q)
        except Exception as exc:
            rows.append(_trial_row(unit, p, failure_reason=f"error: set-up: {type(exc).__name__}: {exc}"))
            continue
        try:
            res = run_trial(
                field,
                oracle,
                alone,
                contact_tol=o["contact_tol"],
                time_limit=o["time_limit"],
                max_steps=o["max_steps"],
                step_rule=o["step"],
                max_step=o["max_step"],
                creep=o.get("creep", 0.0),
                self_margin=o.get("self_margin", 0.0),
                verify_samples=o.get("verify_samples", False),
                zero_level=field.zero_level if o.get("zero_level", "0") == "field" else 0.0,
            )
            rows.append(_trial_row(unit, p, **res))
        except Exception as exc:
            rows.append(_trial_row(unit, p, failure_reason=f"error: {type(exc).__name__}: {exc}"))
    return rows


# ----------------------------------------------------------------------------------------------- main
def write_placements(path: Path, placements: list[dict]) -> None:
    rows = []
    for p in placements:
        c, q = p["center"], p["target_q"]
        rows.append(
            {
                "trial": p["trial"],
                "category": p["category"],
                "x": c[0],
                "y": c[1],
                "z": c[2],
                "target_body": p["target_body"],
                **{f"target_q{j + 1}": q[j] for j in range(7)},
            }
        )
    tables.write_csv(path, rows)


def describe_options(config: dict) -> str:
    """The options of a run that differ from the paper's projection, as command-line flags ('' for none)."""
    flags = []
    for key, flag in (("self_margin", "--self-margin"), ("creep", "--creep"), ("mc_samples", "--mc-samples")):
        if config.get(key):
            flags.append(f"{flag} {config[key]:g}")
    if config.get("verify_samples"):
        flags.append("--verify-samples")
    if config.get("step", "newton") != "newton":
        flags.append(f"--step {config['step']}")
    if config.get("zero_level", "0") != "0":
        flags.append(f"--zero-level {config['zero_level']}")
    return " ".join(flags)


def report(rows: list[dict], out: Path, quiet: bool = False, config: dict | None = None) -> None:
    text, t1, ctext, cat = tables.table1(rows, describe_options(config or {}))
    tables.write_csv(out / "table1.csv", t1)
    tables.write_csv(out / "table1_by_category.csv", cat)
    if not quiet:
        print(text)
        print()
        print(ctext)
        print(f"\nCSV: {out / 'table1.csv'}, {out / 'table1_by_category.csv'}")
    png = plots.save_table1_plot(t1, cat, rows, out / "table1.png")
    if not quiet:
        print(plot_message(png, len(rows)))


def make_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.button", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--fields", "--field", nargs="+", default=None, help=f"default: {' '.join(DEFAULT_FIELDS)}")
    ap.add_argument("--trials", type=int, default=1000, help="button placements (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the placements (default 0)")
    ap.add_argument("--time-limit", type=float, default=3.0, help="per trial, s (default 3, the paper's)")
    ap.add_argument("--max-steps", type=int, default=100, help="per trial (default 100)")
    ap.add_argument(
        "--contact-tol", type=float, default=0.005, help="contact: Drake distance <= this, m (default 0.005)"
    )
    ap.add_argument(
        "--step",
        default="newton",
        help=f"{' | '.join(STEP_RULES)} (default newton; search: the "
        "multiple of the Newton step whose field value is nearest the zero level)",
    )
    ap.add_argument("--max-step", type=float, default=1.5, help="cap on ||dq|| per step, rad (default 1.5)")
    ap.add_argument(
        "--creep",
        type=float,
        default=0.0,
        help="guarded approach: once the projection step is shorter than this (rad), step this far along -grad "
        "until Drake reports contact (default 0: off, the paper's projection)",
    )
    ap.add_argument(
        "--self-margin",
        type=float,
        default=0.0,
        help="keep the robot this far (m) from itself at every step, by a Drake-linearised correction of the step "
        "(default 0: off, the paper's projection)",
    )
    ap.add_argument(
        "--verify-samples",
        action="store_true",
        help="sample-and-verify: Drake checks the flow samples of a Monte-Carlo field (cdflow-mc) at every step and "
        "goes to the nearest one touching the button (default off: the paper's projection)",
    )
    ap.add_argument(
        "--mc-samples",
        type=int,
        default=None,
        help="flow samples per query of cdflow-mc (default: the field's, 32); more samples, fewer steps with "
        "--verify-samples",
    )
    ap.add_argument(
        "--zero-level",
        default="field",
        choices=ZERO_LEVELS,
        help="field: project onto the field's calibrated zero level (SceneField.zero_level, from its model card); "
        "0: onto C = 0 (default field)",
    )
    ap.add_argument("--button-points", type=int, default=32, help="surface points of the button (0: the centre)")
    ap.add_argument("--chunk", type=int, default=10, help="trials per work unit (default 10)")
    add_execution_options(ap, EXECUTORS)
    add_output_options(ap, "results/button", "trials.jsonl")
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(make_parser(), argv, _main)


def _main(args, argv) -> int:
    t_run = time.perf_counter()
    use_weights(args.weights)
    fields = choose_names(args.fields, field_names(), "field", DEFAULT_FIELDS)  # --weights labels too
    if args.step not in STEP_RULES:
        raise UsageError(f"unknown step rule {args.step!r}; valid: {', '.join(STEP_RULES)}")
    check_executor(args.executor)
    if args.executor == "ray":
        import_ray()  # a missing ray is a usage error before anything is written
    for name, v in (("--trials", args.trials), ("--max-steps", args.max_steps), ("--chunk", args.chunk - 1)):
        if v < 0:
            raise UsageError(f"{name} must be >= {1 if name == '--chunk' else 0}")
    if args.mc_samples is not None and args.mc_samples < 1:
        raise UsageError("--mc-samples must be >= 1")
    if args.time_limit <= 0 or args.contact_tol < 0 or args.max_step <= 0 or args.creep < 0 or args.self_margin < 0:
        raise UsageError("--time-limit and --max-step must be > 0, --contact-tol, --creep and --self-margin >= 0")
    if args.self_margin >= SELF_ACTIVATION:
        raise UsageError(
            f"--self-margin must be below {SELF_ACTIVATION:g} m (the pairs the correction sees); got {args.self_margin:g}"
        )
    out: Path = args.out
    results = out / "trials.jsonl"
    log = ResultLog(results, KEY_FIELDS, TRIAL_KEYS)
    if args.report:
        if not results.exists():
            raise UsageError(f"no results at {results}")
        log.load()
        rows = [r for r in log.rows.values() if r["field"] in fields and r["trial"] < args.trials]
        report(rows, out, args.quiet, load_config(out))
        return 0
    options = {
        "contact_tol": args.contact_tol,
        "time_limit": args.time_limit,
        "max_steps": args.max_steps,
        "step": args.step,
        "max_step": args.max_step,
        "creep": args.creep,
        "self_margin": args.self_margin,
        "button_points": args.button_points,
        "verify_samples": args.verify_samples,
        "mc_samples": args.mc_samples,
        "zero_level": args.zero_level,
    }
    config = {"seed": args.seed, "proportions": list(PROPORTIONS), "trials": args.trials, **options}
    defaults = {"verify_samples": False, "mc_samples": None, "zero_level": "0"}  # options added after the first runs
    check_resume(results, args, config, ("seed", "trials", "proportions", *options), defaults)
    done = log.load()
    if any((f, t) not in done for f in fields for t in range(args.trials)):
        preflight_fields(fields, button_scene(np.array([0.5, 0.0, 0.4]), args.button_points))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    placements = generate_placements(args.trials, args.seed)
    t_place = time.perf_counter() - t0
    write_placements(out / "placements.csv", placements)
    chunk = max(1, args.chunk)
    units = []
    for f in fields:
        todo = [p for p in placements if (f, p["trial"]) not in done]
        for k in range(0, len(todo), chunk):
            units.append(
                {
                    "field": f,
                    "placements": [
                        {"trial": p["trial"], "category": p["category"], "center": [float(x) for x in p["center"]]}
                        for p in todo[k : k + chunk]
                    ],
                    "options": options,
                }
            )
    n_lines = sum(len(u["placements"]) for u in units)
    meta = run_metadata(["benchmarks.button", *(sys.argv[1:] if argv is None else argv)])
    meta.update(
        {
            "benchmark": "button",
            "fields": fields,
            "executor": args.executor,
            "workers": args.workers,
            "placement_time_s": round(t_place, 3),
            "lines_before": len(done),
            "lines_to_run": n_lines,
        }
    )
    update_run_json(out, meta, config)
    print(
        f"{args.trials} placements ({t_place:.1f} s) x ({', '.join(fields)}): {len(done)} trials done, "
        f"{n_lines} to run -> {results}",
        file=sys.stderr,
    )
    status = run_and_log(units, "benchmarks.button", log, n_lines, args, failure_rows, "button", "trials")
    rows = [r for r in log.rows.values() if r["field"] in fields and r["trial"] < args.trials]
    finish_run_json(
        out, meta, config, t_run, status, {"trials": len(rows), "successes": sum(bool(r["success"]) for r in rows)}
    )
    report(rows, out, args.quiet, config)
    return 0 if status == "complete" else 130


if __name__ == "__main__":
    raise SystemExit(main())
