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
the step cap, the exact CDF's success and steps, and the learned fields' one-step successes. A line is
``cdflow_drake.button.exact_trial``'s row, the table ``cdflow_drake.metrics.exact_reference_stats``'s.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from benchmarks import tables
from benchmarks.button import write_placements
from benchmarks.common import UsageError, add_output_options, add_weights_option, run_cli, use_weights
from benchmarks.runner import check_resume, update_run_json
from cdflow_drake import source_hashes
from cdflow_drake.button import BUTTON_RADIUS, EXACT_KEYS, exact_trial, generate_placements
from cdflow_drake.metrics import exact_reference_stats
from cdflow_drake.provenance import run_metadata
from cdflow_drake.result_log import ResultLog, write_json_atomic

KEYS = EXACT_KEYS
"""The keys every line of ``exact.jsonl`` has (``cdflow_drake.button.exact_trial``'s rows)."""


def format_cell(x) -> str:
    """A summary value as text: floats to 2 decimals, None as a dash."""
    if x is None:
        return "–"
    return f"{x:.2f}" if isinstance(x, float) else str(x)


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
    config = {
        k: getattr(args, k)
        for k in ("seed", "trials", "fields", "button_points", "n_global", "contact_tol", "max_step")
    }
    check_resume(path, args, config, tuple(config))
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
                row = exact_trial(
                    robot, p, args.fields, args.button_points, args.n_global, args.seed, args.contact_tol, args.max_step
                )
                log.write(row)
        done = log.load()
        doc = json.loads((out / "run.json").read_text())
        doc["wall_s"] = round(time.perf_counter() - t_run, 3)
        doc["modules"] = {**source_hashes.loaded_hashes(), **(doc.get("modules") or {})}  # those the work loaded too
        write_json_atomic(out / "run.json", doc)
    rows = sorted((r for r in done.values() if r["trial"] < args.trials), key=lambda r: r["trial"])
    if not rows:
        raise UsageError(f"no results in {path}")
    summary = exact_reference_stats(
        rows, [f for f in args.fields if f"{f}_start" in rows[0]], args.contact_tol, args.max_step
    )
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
