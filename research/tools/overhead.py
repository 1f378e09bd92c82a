"""Overhead of the Drake and CasADi constraint wrappers against a raw field call, microseconds per evaluation.

    python -m research.tools.overhead [--repeats 2000] [--batches 1 32] [--no-sdf] [--learned] [--json out.json]

For each field and batch size B, the median time per evaluation of:

- ``raw``: the field itself. For the torch MLP stand-in (7-64-64-1, tanh, float32): value + autograd
  gradient of a (B, 7) tensor, with the numpy conversions (what any caller must do); for ``sdf``:
  ``SdfField.evaluate`` (Drake's distance query); for a learned field (``--learned``, if weights exist):
  ``evaluate``.
- ``evaluator``: ``FieldEvaluator`` (the shared entry point: timing, counters, one-entry cache).
- ``drake_float`` / ``drake_autodiff``: ``PyFunctionConstraint.Eval`` of the constraint from
  ``field_constraint`` with float and with ``AutoDiffXd`` input (7B derivatives, gradient chained).
- ``casadi_value`` / ``casadi_jac``: ``FieldCallback`` called numerically, and the CasADi function of its
  (block-diagonal, sparse) Jacobian.

Every call gets a configuration different from the previous one of its column (no cache hits: the raw
column and the wrappers see the same inputs but the wrappers' cache only remembers their own last call);
torch uses ``default_torch_threads(B)`` threads in every column; the columns are timed round-robin (one call
of each per round) so that a changing machine load affects them alike. ``overhead`` = column - raw.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import casadi as ca
import numpy as np
import torch
from pydrake.autodiffutils import InitializeAutoDiff

from cdflow_drake.constraints import FieldEvaluator, TorchField, default_torch_threads
from cdflow_drake.constraints.casadi import FieldCallback
from cdflow_drake.constraints.drake import field_constraint

COLUMNS = ("raw", "evaluator", "drake_float", "drake_autodiff", "casadi_value", "casadi_jac")


def stand_in_mlp(seed: int = 0) -> torch.nn.Module:
    """A small torch MLP standing in for a learned field (same call pattern, known cost)."""
    torch.manual_seed(seed)
    return torch.nn.Sequential(
        torch.nn.Linear(7, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1)
    ).float()


def _interleaved_median_us(fns: dict, inputs: dict, repeats: int) -> dict:
    """Median microseconds per call of each function, timed round-robin (one call of each per round) so that
    a changing machine load affects every column alike."""
    names = list(fns)
    for name in names:  # warm-up
        for x in inputs[name][:3]:
            fns[name](x)
    times = {name: np.empty(repeats) for name in names}
    for r in range(repeats):
        for name in names:
            x = inputs[name][r % len(inputs[name])]
            t0 = time.perf_counter()
            fns[name](x)
            times[name][r] = time.perf_counter() - t0
    return {name: float(np.median(t) * 1e6) for name, t in times.items()}


def raw_torch(mlp: torch.nn.Module):
    def call(q: np.ndarray):
        with torch.enable_grad():
            qt = torch.as_tensor(q, dtype=torch.float32).requires_grad_(True)
            v = mlp(qt).reshape(-1)
            (g,) = torch.autograd.grad(v.sum(), qt)
        return v.detach().double().numpy(), g.double().numpy()

    return call


def measure(name: str, field, raw, batch: int, repeats: int, seed: int = 0) -> dict:
    """One row: microseconds per evaluation of each column for ``batch`` configurations."""
    rng = np.random.default_rng(seed)
    qs = [rng.uniform(-1.5, 1.5, size=(batch, 7)) for _ in range(16)]
    # One evaluator (one cache) per column: consecutive calls of a column never hit its cache, except the
    # Jacobian function's value-then-Jacobian pair, which shares one field call as in a solver.
    ev = FieldEvaluator(field)
    con = field_constraint(FieldEvaluator(field), batch)
    con_ad = field_constraint(FieldEvaluator(field), batch)
    xs = [q.reshape(-1) for q in qs]
    xads = [InitializeAutoDiff(x) for x in xs]
    cb = FieldCallback(FieldEvaluator(field), batch)
    cb_jac = FieldCallback(FieldEvaluator(field), batch)
    X = ca.MX.sym("X", 7, batch)
    jac = ca.Function("field_jacobian", [X], [ca.jacobian(cb_jac(X), X)])
    dms = [ca.DM(q.T) for q in qs]
    prev = torch.get_num_threads()
    torch.set_num_threads(default_torch_threads(batch))  # the raw column runs with the wrappers' thread count
    try:
        fns = {
            "raw": raw,
            "evaluator": ev,
            "drake_float": con.Eval,
            "drake_autodiff": con_ad.Eval,
            "casadi_value": cb,
            "casadi_jac": jac,
        }
        inputs = {
            "raw": qs,
            "evaluator": qs,
            "drake_float": xs,
            "drake_autodiff": xads,
            "casadi_value": dms,
            "casadi_jac": dms,
        }
        row = _interleaved_median_us(fns, inputs, repeats)
    finally:
        torch.set_num_threads(prev)
    return {"field": name, "batch": batch, "us": row, "overhead_us": {k: row[k] - row["raw"] for k in COLUMNS}}


def print_table(rows: list[dict], out=sys.stdout) -> None:
    head = f"{'field':<14}{'B':>4}  " + "".join(f"{c:>15}" for c in COLUMNS)
    print("microseconds per evaluation (median); in brackets: overhead over raw", file=out)
    print(head, file=out)
    for r in rows:
        cells = []
        for c in COLUMNS:
            v, o = r["us"][c], r["overhead_us"][c]
            cells.append(f"{v:>8.1f}" + ("       " if c == "raw" else f" ({o:+5.0f})"))
        print(f"{r['field']:<14}{r['batch']:>4}  " + "".join(f"{s:>15}" for s in cells), file=out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--no-sdf", action="store_true", help="skip the Drake sdf field")
    ap.add_argument("--learned", action="store_true", help="also time the learned cdf/cdflow fields if weights exist")
    ap.add_argument("--set", default="box_panda", help="MBM scene for sdf / learned fields")
    ap.add_argument("--index", type=int, default=1)
    ap.add_argument("--json", help="write the rows to this JSON file")
    args = ap.parse_args(argv)

    rows = []
    mlp = stand_in_mlp()
    for b in args.batches:
        rows.append(measure("torch-mlp", TorchField(mlp), raw_torch(mlp), b, args.repeats))
    if not args.no_sdf or args.learned:
        import motionbenchmaker_data as mbm
        from cdflow_drake.fields import Scene, make_field

        problem = mbm.load_problem(args.set, args.index)
        scene = Scene.from_problem(problem)
        names = ([] if args.no_sdf else ["sdf"]) + (["cdf", "cdflow"] if args.learned else [])
        for name in names:
            try:
                field = make_field(name, scene)
            except (FileNotFoundError, ImportError, ValueError) as exc:
                print(f"skipping {name}: {exc}", file=sys.stderr)
                continue
            for b in args.batches:
                reps = max(50, args.repeats // (10 * b))  # these fields cost ~1 ms per configuration
                rows.append(measure(name, field, lambda q, f=field: f.evaluate(q), b, reps))
    print_table(rows)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
