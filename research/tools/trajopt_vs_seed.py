"""Field-alone trajopt against its seed, from one or more ``benchmarks.mbm`` result folders:

    python -m research.tools.trajopt_vs_seed results/traj-p8 [results/old-traj-p8 ...]

Each folder needs ``trajopt`` rows and the ``reactive`` row with the seed's solver (OSQP, ``seed_solver``) of the
same problems (``--planner reactive trajopt``; or ``--seeds FOLDER`` with them). Prints per folder and trajopt solver: successes of the seed and of
trajopt, problems where trajopt fails and the seed succeeds, the median length over trajopt's successes as a
fraction of its seed's (``extras.jsonl``: ``length_rad`` / ``seed_length_rad``; 1 where the seed is kept), the
seed kept and blended counts, median plan time with and without the seed, median iterations, and the successes
within the datasheet's dynamic limits (``within_dynamic_limits``, with ``--opt timing=True``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

KEY = ("set", "index", "solver", "field", "planner")


def _rows(path: Path) -> dict[tuple, dict]:
    if not path.is_file():
        return {}
    rows = (json.loads(x) for x in path.read_text().splitlines() if x.strip())
    return {tuple(r[k] for k in KEY): r for r in rows}


def summarise(folder: Path, seed_solver: str = "osqp", seeds: Path | None = None) -> list[dict]:
    """One dict per (field, trajopt solver) of ``folder``; the seed's rows from ``seeds`` (another folder with
    the same preset's reactive rows) where given, else from ``folder``."""
    res, ext = _rows(folder / "results.jsonl"), _rows(folder / "extras.jsonl")
    seed_rows = res if seeds is None else _rows(seeds / "results.jsonl")
    out = []
    groups = sorted({(k[3], k[2]) for k in res if k[4] == "trajopt"})
    for field, solver in groups:
        keys = [k for k in res if k[4] == "trajopt" and k[2] == solver and k[3] == field]
        seed = {k: seed_rows.get((k[0], k[1], seed_solver, field, "reactive")) for k in keys}
        keys = [k for k in keys if seed[k] is not None]
        ok = [k for k in keys if res[k]["success"]]
        e = {k: ext.get(k, {}) for k in keys}
        ratio = [e[k]["length_rad"] / e[k]["seed_length_rad"] for k in ok if e[k].get("seed_length_rad")]
        t = [res[k]["plan_time_s"] for k in keys]
        t_opt = [res[k]["plan_time_s"] - e[k].get("seed_time_s", 0.0) for k in keys]
        out.append({
            "folder": str(folder), "field": field, "solver": solver, "problems": len(keys),
            "seed_success": sum(bool(seed[k]["success"]) for k in keys), "success": len(ok),
            "lost": sum(bool(seed[k]["success"]) and not res[k]["success"] for k in keys),
            "length_ratio": float(np.median(ratio)) if ratio else float("nan"),
            "kept_seed": sum(bool(e[k].get("kept_seed")) for k in keys),
            "blended": sum(0.0 < float(e[k].get("blend") or 0.0) < 1.0 for k in keys),
            "plan_s": float(np.median(t)) if t else float("nan"),
            "optimiser_s": float(np.median(t_opt)) if t_opt else float("nan"),
            "iterations": float(np.median([res[k]["opt_steps"] for k in keys])) if keys else float("nan"),
            "within_limits": sum(bool(e[k].get("within_dynamic_limits")) for k in ok),
        })
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--seed-solver", default="osqp")
    ap.add_argument("--seeds", type=Path, default=None, help="a folder with the seed's reactive rows")
    a = ap.parse_args(argv)
    cols = ("folder", "field", "solver", "problems", "seed_success", "success", "lost", "length_ratio", "kept_seed",
            "blended", "plan_s", "optimiser_s", "iterations", "within_limits")
    print("| " + " | ".join(cols) + " |")
    print("|" + " --- |" * len(cols))
    for f in a.folders:
        for r in summarise(f, a.seed_solver, a.seeds):
            print("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
