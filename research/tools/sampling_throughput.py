"""Throughput of the batched torch sampler vs a straightforward per-sample Drake + SciPy SLSQP implementation.

Both solve the same queries (q, p) with the same seeding (Algorithm 1's global stage: ``n_global`` seeds per
link group + the query itself, no local refinement), one after the other in one process:

- ours: ``adaptive_refinement_sampling(..., n_local=0)`` on ``TorchPanda`` (batched, analytic gradients);
- baseline: for every seed, ``scipy.optimize.minimize(method="SLSQP")`` of ``||x - q||^2`` subject to
  ``s(x, p) = 0`` with ``s`` from Drake's ``ComputeSignedDistanceToPoint`` (``DrakeOracle.point_distances``),
  finite-difference constraint Jacobian, joint bounds; d_min = the best converged solution.

``python -m research.tools.sampling_throughput [--queries 200] [--baseline-queries 4]`` prints pairs/s of both and
the ratio, and how often the two agree on d_min (within 0.01 rad) on the baseline's queries.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _queries(n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    from cdflow_drake.limits import DATASHEET

    q = DATASHEET.sample(n, rng)
    q[:, 0] = rng.uniform(-np.pi, np.pi, n)
    r, z = rng.uniform(0.3, 0.7, n), rng.uniform(0.1, 0.8, n)
    return q, np.stack([r, np.zeros(n), z], 1)


def baseline_slsqp(q, p, n_global: int, seed: int = 0, maxiter: int = 100) -> np.ndarray:
    """d_min per query from per-seed SLSQP on Drake's point distance (NaN when nothing converged)."""
    from scipy.optimize import minimize

    from cdflow_drake.limits import DATASHEET
    from cdflow_drake.oracle import DrakeOracle

    oracle = DrakeOracle(())
    rng = np.random.default_rng(seed)
    bounds = list(zip(DATASHEET.lower, DATASHEET.upper))
    bounds[0] = (None, None)
    out = np.full(len(q), np.nan)
    for i in range(len(q)):
        seeds = DATASHEET.sample(7 * n_global + 1, rng)
        seeds[0] = q[i]
        best = np.inf
        for x0 in seeds:
            res = minimize(
                lambda x, qi=q[i]: float(np.sum((x - qi) ** 2)),
                x0,
                jac=lambda x, qi=q[i]: 2 * (x - qi),
                method="SLSQP",
                bounds=bounds,
                options={"maxiter": maxiter},
                constraints=[{"type": "eq", "fun": lambda x, pi=p[i]: oracle.point_distances(x, pi[None])[0]}],
            )
            s = oracle.point_distances(res.x, p[i][None])[0, 0]
            if abs(s) < 1e-5:
                best = min(best, float(np.linalg.norm(res.x - q[i])))
        out[i] = best if np.isfinite(best) else np.nan
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--baseline-queries", type=int, default=4)
    ap.add_argument("--n-global", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import torch

    from cdflow_drake.sampling import adaptive_refinement_sampling
    from cdflow_drake.torch_robot import TorchPanda

    torch.set_num_threads(1)
    rng = np.random.default_rng(a.seed)
    q, p = _queries(a.queries, rng)
    robot = TorchPanda()
    t = time.perf_counter()
    res = adaptive_refinement_sampling(robot, q, p, n_global=a.n_global, n_local=0, seed=a.seed)
    t_ours = time.perf_counter() - t
    nb = a.baseline_queries
    t = time.perf_counter()
    d_base = baseline_slsqp(q[:nb], p[:nb], a.n_global, a.seed)
    t_base = time.perf_counter() - t
    ours, base = a.queries / t_ours, nb / t_base
    d_ours = res.d_min[:nb]
    both = np.isfinite(d_ours) & np.isfinite(d_base)
    out = {
        "ours_pairs_per_s": ours,
        "baseline_pairs_per_s": base,
        "ratio": ours / base,
        "ours_queries": a.queries,
        "ours_seconds": t_ours,
        "baseline_queries": nb,
        "baseline_seconds": t_base,
        "seeds_per_query": 7 * a.n_global + 1,
        "threads": 1,
        "d_min_ours_minus_baseline": (d_ours - d_base).tolist(),
        "agree_within_0.01": int((np.abs(d_ours - d_base)[both] < 0.01).sum()),
        "found_ours": int(np.isfinite(d_ours).sum()),
        "found_baseline": int(np.isfinite(d_base).sum()),
    }
    print(json.dumps(out, indent=1))
    print(f"ours {ours:.2f} pairs/s, baseline {base:.3f} pairs/s, ratio {ours / base:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
