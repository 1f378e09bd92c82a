"""Query time of each field: value + gradient of one configuration against a full MBM scene point cloud.

    python -m benchmarks.query [--fields sdf cdf cdflow cdflow-mc] [--set bookshelf_tall_panda] [--index 1]
                               [--density 1500] [--sampling lattice random] [--repeats 200] [--batch 64]
                               [--per-link]

One torch thread, median over ``--repeats`` queries at random configurations, for a single configuration
and for a batch of ``--batch`` configurations, and the time to build the field for the scene (a second
``make_field``, once weights and robot tables are cached: the per-problem cost in a benchmark). Prints one
line per field and, last, the cdflow single-query median in ms. ``--per-link`` times what a planner step
calls instead, ``evaluate(q[None], per_link=True)`` (the per-link-group values and gradients), for the fields
that have them.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

import motionbenchmaker_data as mbm
from benchmarks.common import UsageError, add_weights_option, use_weights
from cdflow_drake.fields import FIELD_NAMES, Scene, check_field_name, make_field
from cdflow_drake.fields.base import DEFAULT_DENSITY
from cdflow_drake.limits import MBM
from cdflow_drake.scene import SAMPLING_METHODS


def time_field(field, qs: np.ndarray, batch: int, repeats: int, per_link: bool = False) -> tuple[float, float]:
    """(single-query median s, batch-query median s) over ``repeats`` evaluations (``per_link``: the per-link
    call ``evaluate(q[None], per_link=True)``)."""
    field.evaluate(qs[:batch], per_link=per_link)  # warm-up
    single, batched = [], []
    for r in range(repeats):
        q = qs[r % len(qs)][None]
        t0 = time.perf_counter()
        field.evaluate(q, per_link=per_link)
        single.append(time.perf_counter() - t0)
    for r in range(max(1, repeats // 10)):
        qb = np.roll(qs, r, axis=0)[:batch]
        t0 = time.perf_counter()
        field.evaluate(qb, per_link=per_link)
        batched.append(time.perf_counter() - t0)
    return float(np.median(single)), float(np.median(batched))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.query", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--fields", nargs="+", default=list(FIELD_NAMES))
    ap.add_argument("--set", default="bookshelf_tall_panda")
    ap.add_argument("--index", type=int, default=1)
    ap.add_argument("--density", type=float, default=DEFAULT_DENSITY)
    ap.add_argument("--sampling", nargs="+", choices=SAMPLING_METHODS, default=["lattice"],
                    help="scene point samplers, timed back to back (default: lattice)")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-link", action="store_true",
                    help="time evaluate(q, per_link=True), a planner step's call (fields with per-link values)")
    add_weights_option(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        use_weights(args.weights)
        for f in args.fields:
            check_field_name(f)
        problem = mbm.load_problem(args.set, args.index)
    except (ValueError, UsageError, mbm.MBMDataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    qs = MBM.sample(max(args.repeats, args.batch), rng)
    medians = {}
    for method in args.sampling:
        scene = Scene.from_problem(problem, density=args.density, seed=args.seed, method=method)
        print(
            f"scene {problem.name}: {len(scene.points)} points ({args.density:g}/m^2, {method}), 1 thread, "
            f"median of {args.repeats} single queries and {max(1, args.repeats // 10)} batches of {args.batch}"
        )
        print(f"{'field':10s} {'single ms':>10s} {f'batch{args.batch} ms':>12s} {'per-config us':>14s} {'build ms':>9s}")
        for f in args.fields:
            try:
                make_field(f, scene)  # cold: loads weights, builds robot tables
                t0 = time.perf_counter()
                field = make_field(f, scene)
                build = time.perf_counter() - t0
            except (FileNotFoundError, RuntimeError, ValueError) as e:
                print(f"{f:10s} unavailable: {e}")
                continue
            if args.per_link and not field.has_per_link:
                print(f"{f:10s} has no per-link values (--per-link)")
                continue
            s, b = time_field(field, qs, args.batch, args.repeats, args.per_link)
            medians.setdefault(f, s)
            print(f"{f:10s} {1e3 * s:10.3f} {1e3 * b:12.3f} {1e6 * b / args.batch:14.1f} {1e3 * build:9.1f}")
    if "cdflow" in medians:
        kind = "per-link single-query" if args.per_link else "single-query"
        print(f"cdflow {kind} median: {1e3 * medians['cdflow']:.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
