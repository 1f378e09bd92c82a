"""Held-out evaluation of the fields on single (q, p) queries.

    python -m cdflow_drake.evaluate [--data data/default] [--fields cdf cdflow cdflow-mc sdf] [--n 2000]

Metrics per field: distance MAE (rad) against y_d, overall and in the planning band |y_d| <= 0.3 rad (a
truncated field is not meant to match far values), gradient cosine to y_g, eikonal residual | ||grad|| - 1 |,
sign accuracy (overall and in the band), the fraction of inside queries (y_d < 0) the field reports as inside
or touching (d <= 0: the rest are penetrations a planner would not see), one-step and three-step projection success (Newton steps q <- q - d g / ||g||^2 onto the zero
level set; success when the torch mirror of the Drake geometry says |s(q, p)| <= 5 mm), and the query
time per (q, p) pair. ``sdf`` is the task-space distance of the point to the robot with its Jacobian
gradient (metres, so its MAE and eikonal columns do not apply).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

PROJECTION_TOL = 0.005  # m
NEAR_BAND = 0.3  # rad


def _value_and_grad(field: str, net, robot, q: torch.Tensor, p: torch.Tensor):
    if field == "sdf":
        d, g, _, _ = robot.distance_and_grad(q.double(), p.double())
        return d, g
    if field == "cdflow-mc":
        d, g = net.mc_distance_and_grad(q, p, n_samples=32, generator=torch.Generator().manual_seed(0))
        return d, g
    return net.distance_and_grad(q, p)


def evaluate_network(net, data, field: str, n: int = 2000, robot=None) -> dict:
    """Metrics of ``net`` (None for ``sdf``) on up to ``n`` held-out queries of ``data`` (a CDFlowBatch)."""
    from .fields.learned import _torch_panda

    robot = robot or _torch_panda(torch.float64)
    b = data[: min(n, len(data))]
    dtype = torch.float64 if net is None else next(net.parameters()).dtype
    q, p = b.q.to(dtype), b.p.to(dtype)
    t0 = time.perf_counter()
    d, g = _value_and_grad(field, net, robot, q, p)
    t_query = (time.perf_counter() - t0) / len(q)
    d, g = d.detach().double(), g.detach().double()
    cos = torch.nn.functional.cosine_similarity(g, b.y_g.double(), dim=1)
    out = {
        "queries": len(q),
        "grad_cosine": float(cos.mean()),
        "sign_accuracy": float(((d > 0) == (b.y_d > 0)).double().mean()),
        "query_us_per_pair": 1e6 * t_query,
    }
    near = b.y_d.abs() <= NEAR_BAND
    inside = b.y_d < 0
    out["sign_accuracy_near"] = float(((d > 0) == (b.y_d > 0))[near].double().mean())
    out["inside_detected"] = float((d[inside] <= 0).double().mean())
    if field != "sdf":
        out["distance_mae_rad"] = float((d - b.y_d.double()).abs().mean())
        out["distance_mae_near_rad"] = float((d - b.y_d.double()).abs()[near].mean())
        out["eikonal_residual"] = float((g.norm(dim=1) - 1).abs().mean())
    qk = q.detach().double()
    for k in (1, 2, 3):
        dk, gk = _value_and_grad(field, net, robot, qk.to(dtype), p)
        dk, gk = dk.detach().double(), gk.detach().double()
        qk = qk - (dk / gk.pow(2).sum(1).clamp_min(1e-9))[:, None] * gk
        if k in (1, 3):
            with torch.no_grad():
                s = robot.distance_and_grad(qk, p.double())[0]
            out[f"projection_{k}step_success"] = float((s.abs() <= PROJECTION_TOL).double().mean())
    return out


def main(argv: list[str] | None = None) -> int:
    from .fields.learned import load_network
    from .train import load_batch

    ap = argparse.ArgumentParser(prog="python -m cdflow_drake.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("data/default"))
    ap.add_argument("--fields", nargs="+", default=["sdf", "cdf", "cdflow", "cdflow-mc"])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--weights", nargs="+", default=[], metavar="NET=PATH",
                    help="other weights than the shipped ones, e.g. cdflow=runs/cdflow/cdflow.pt (NET: cdf or cdflow)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    valid = ("sdf", "cdf", "cdflow", "cdflow-mc")
    try:
        bad = [f for f in args.fields if f not in valid]
        if bad:
            raise ValueError(f"unknown field(s) {bad}; valid: {', '.join(valid)}")
        weights = {}
        for item in args.weights:
            net_name, sep, path = item.partition("=")
            if not sep or net_name not in ("cdf", "cdflow") or not path:
                raise ValueError(f"bad --weights {item!r}: use cdf=PATH or cdflow=PATH")
            weights[net_name] = path
        held = load_batch(args.data, "test")
        rows = {}
        for f in args.fields:
            base = "cdf" if f == "cdf" else "cdflow"
            net = None if f == "sdf" else load_network(base, weights.get(base))
            rows[f] = evaluate_network(net, held, f, n=args.n)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cols = {"distance_mae_rad": "MAE", "distance_mae_near_rad": "MAE band", "grad_cosine": "cos",
            "eikonal_residual": "eik", "sign_accuracy": "sign", "sign_accuracy_near": "sign band",
            "inside_detected": "inside det.", "projection_1step_success": "proj 1", "projection_3step_success": "proj 3",
            "query_us_per_pair": "us/pair"}
    print(f"{'field':10s} " + " ".join(f"{h:>11s}" for h in cols.values()))
    for f, r in rows.items():
        print(f"{f:10s} " + " ".join(f"{r[c]:11.4f}" if c in r else f"{'n/a':>11s}" for c in cols))
    print(f"({rows[next(iter(rows))]['queries']} held-out queries from {args.data}; projection success: |s| <= "
          f"{1000 * PROJECTION_TOL:.0f} mm by the torch mirror of Drake's geometry; band: |y_d| <= {NEAR_BAND} rad; "
          "inside det.: fraction of the inside queries with d <= 0)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
