"""Table I's reference: where the exact CDF's projection lands, beside one step of the learned fields.

    python -m benchmarks.button_exact --trials 100 --out results/button-exact        # the placements of seed 0

For each button placement of ``benchmarks.button`` (same ``--seed``, same placements) and the start ``HOME_Q``:

- **The exact CDF** (``cdflow_drake.button.exact_projection``): the paper's Algorithm 1
  (``sampling.core.adaptive_refinement_sampling``, the torch mirror of the Drake geometry, the datasheet joint
  limits, joint 1 not periodic) over the button's surface points gives ``d* = min_p c(HOME_Q, p)`` and the nearest
  contact configuration ``q*``. An exact CDF has a unit gradient
  pointing from ``q*``, so ``benchmarks.button``'s Newton projection goes straight to ``q*``: in one step, or in
  ``ceil(d* / max_step)`` steps under the ``--max-step`` cap (every point of the segment to ``q*`` has ``q*`` as
  a nearest contact). Drake judges ``q*`` as it judges a trial: contact (robot-button distance <= ``--contact-tol``)
  and no self-collision.
- **The learned fields** (``--fields``, default cdf cdflow): their value at the start (against ``d*``: how far the
  head reads where the start is far from contact) and where their first Newton step lands (Drake's distance to the
  button there, and whether it is a contact: a one-step success).

``exact.jsonl`` (one line per trial, resumable), ``table.csv`` and the printed table: per category, the share of
placements with ``d*`` beyond 1 rad (the learned fields' label truncation, ``ZeroSetConfig.truncate``) and beyond
the step cap, the exact CDF's success and steps, and the learned fields' one-step successes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import tables
from benchmarks.button import write_placements
from benchmarks.common import UsageError, add_output_options, add_weights_option, run_cli, use_weights
from benchmarks.runner import check_config, update_run_json
from cdflow_drake import source_hashes
from cdflow_drake.button import (
    BUTTON_RADIUS,
    CATEGORIES,
    HOME_Q,
    button_scene,
    exact_projection,
    generate_placements,
    robot_alone,
    run_trial,
)
from cdflow_drake.provenance import run_metadata
from cdflow_drake.result_log import ResultLog, write_json_atomic

TRUNCATION = 1.0
"""rad: the learned fields' labels are clipped here (``sampling.zero_set.ZeroSetConfig.truncate``)."""
KEYS = ("trial", "category", "d_exact", "contact_mm_exact", "self_collision_exact", "time_s")


def run_placement(robot, placement: dict, fields: list[str], args) -> dict:
    from cdflow_drake.fields import make_field
    from cdflow_drake.oracle import DrakeOracle

    t0 = time.perf_counter()
    scene = button_scene(np.asarray(placement["center"]), args.button_points)
    oracle = DrakeOracle(scene.obstacles)
    alone = robot_alone()
    d, qs = exact_projection(robot, HOME_Q, np.asarray(scene.points), args.n_global, args.seed)
    row = {"trial": int(placement["trial"]), "category": placement["category"], "d_exact": d}
    if qs is None:
        row.update(contact_mm_exact=None, self_collision_exact=None)
    else:
        row["contact_mm_exact"] = 1000.0 * float(oracle.min_distance(qs, max_distance=1.0).distance[0])
        row["self_collision_exact"] = bool(alone.in_collision(qs)[0])
    row["time_s"] = time.perf_counter() - t0
    for name in fields:  # benchmarks.button's trial cut at one step: its projection, its Drake contact check
        field = make_field(name, scene)
        one = run_trial(
            field,
            oracle,
            alone,
            HOME_Q,
            contact_tol=args.contact_tol,
            time_limit=math.inf,
            max_steps=1,
            max_step=args.max_step,
            zero_level=field.zero_level,
        )
        row[f"{name}_start"] = one["final_field_value"]
        row[f"{name}_step1_mm"] = 1000.0 * one["contact_distance_m"]
        row[f"{name}_step1_contact"] = bool(one["success"])
    return row


def format_cell(x) -> str:
    """A summary value as text: floats to 2 decimals, None as a dash."""
    if x is None:
        return "–"
    return f"{x:.2f}" if isinstance(x, float) else str(x)


def exact_success(row: dict, contact_tol: float) -> bool:
    return bool(
        row["contact_mm_exact"] is not None
        and row["contact_mm_exact"] <= 1000.0 * contact_tol
        and not row["self_collision_exact"]
    )


def summarise(rows: list[dict], fields: list[str], contact_tol: float, max_step: float) -> list[dict]:
    """One row per category and one for all: the shares and means of the module doc."""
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


def make_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.button_exact", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--trials",
        type=int,
        default=100,
        help="placements: those of benchmarks.button --trials N --seed S (default 100)",
    )
    ap.add_argument("--seed", type=int, default=0, help="placement seed (benchmarks.button's; default 0)")
    ap.add_argument(
        "--fields", nargs="*", default=["cdf", "cdflow"], help="learned fields beside it (default cdf cdflow)"
    )
    ap.add_argument("--button-points", type=int, default=32, help="points on the button's surface (default 32)")
    ap.add_argument("--n-global", type=int, default=4, help="Algorithm 1's global seeds per link group (default 4)")
    ap.add_argument("--contact-tol", type=float, default=0.005, help="contact: distance <= this, m (default 0.005)")
    ap.add_argument("--max-step", type=float, default=1.5, help="benchmarks.button's step cap, rad (default 1.5)")
    add_weights_option(ap)
    add_output_options(ap, "results/button-exact", "exact.jsonl")
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(make_parser(), argv, _main)


def _main(args, argv) -> int:
    import torch
    from tqdm import tqdm

    from cdflow_drake.fields import check_field_name
    from cdflow_drake.torch_robot import default_panda

    use_weights(args.weights)
    if args.trials < 1 or args.n_global < 1 or args.button_points < 1:
        raise UsageError("--trials, --n-global and --button-points must be >= 1")
    if args.contact_tol < 0 or args.max_step <= 0:
        raise UsageError("--contact-tol must be >= 0 and --max-step > 0")
    for name in args.fields:
        try:
            check_field_name(name)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    torch.set_num_threads(1)
    out: Path = args.out
    path = out / "exact.jsonl"
    if path.exists() and not (args.resume or args.report):
        if not args.overwrite:
            raise UsageError(f"{path} exists: pass --resume to continue that run or --overwrite to start over")
        path.unlink()
    config = {
        k: getattr(args, k)
        for k in ("seed", "trials", "fields", "button_points", "n_global", "contact_tol", "max_step")
    }
    if args.resume and path.exists():
        diffs = check_config(out, config, tuple(config))
        if diffs:
            raise UsageError(f"--resume with settings that differ from the run in {out}: " + "; ".join(diffs))
    log = ResultLog(path, ("trial",), KEYS)
    done = log.load()
    if not args.report:
        out.mkdir(parents=True, exist_ok=True)
        t_run = time.perf_counter()
        meta = run_metadata(["benchmarks.button_exact", *(sys.argv[1:] if argv is None else argv)])
        update_run_json(out, {**meta, "benchmark": "button_exact"}, config)
        placements = generate_placements(args.trials, args.seed)
        write_placements(out / "placements.csv", placements)
        robot = default_panda()
        todo = [p for p in placements if (int(p["trial"]),) not in done]
        with log.open():
            for p in tqdm(todo, desc="exact CDF", disable=args.no_progress):
                log.write(run_placement(robot, p, args.fields, args))
        done = log.load()
        doc = json.loads((out / "run.json").read_text())
        doc["wall_s"] = round(time.perf_counter() - t_run, 3)
        doc["modules"] = {**source_hashes.loaded_hashes(), **(doc.get("modules") or {})}  # those the work loaded too
        write_json_atomic(out / "run.json", doc)
    rows = sorted((r for r in done.values() if r["trial"] < args.trials), key=lambda r: r["trial"])
    if not rows:
        raise UsageError(f"no results in {path}")
    summary = summarise(rows, [f for f in args.fields if f"{f}_start" in rows[0]], args.contact_tol, args.max_step)
    tables.write_csv(out / "table.csv", summary)
    if not args.quiet:
        keys = list(summary[0])
        print(f"{len(rows)} placements (seed {args.seed}), button radius {BUTTON_RADIUS:g} m, from HOME_Q")
        for line in summary:
            print("  " + "; ".join(f"{k}: {format_cell(line[k])}" for k in keys))
        print(f"CSV: {out / 'table.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
