"""Dataset verification against Drake: boundary, joint limits, brute-force d_min gap, multi-modality.

``python -m cdflow_drake.sampling.verify DIR [--n-boundary N] [--n-bruteforce N]`` writes ``DIR/verify.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..limits import DATASHEET
from .dataset import load_split


def boundary_check(qp: np.ndarray, p: np.ndarray, oracle=None) -> np.ndarray:
    """Drake signed distance (m) of each configuration ``qp`` (K, 7) to its point ``p`` (K, 3)."""
    from ..oracle import DrakeOracle

    oracle = oracle or DrakeOracle(())
    return np.array([oracle.point_distances(qp[i], p[i : i + 1])[0, 0] for i in range(len(qp))])


def limits_check(q: np.ndarray, qp: np.ndarray, mask: np.ndarray, tol: float = 1e-6) -> dict:
    """Joints 2..7 of every stored q' inside the datasheet limits; joint 1 within pi of the query's (periodic)."""
    sel = qp[mask]
    q_rep = np.repeat(q[:, None], qp.shape[1], 1)[mask]
    lo, hi = DATASHEET.lower, DATASHEET.upper
    inside = (sel[:, 1:] >= lo[1:] - tol) & (sel[:, 1:] <= hi[1:] + tol)
    d1 = np.abs(sel[:, 0] - q_rep[:, 0])
    return {"n": len(sel), "joints2to7_inside": bool(inside.all()), "n_outside": int((~inside.all(1)).sum()),
            "max_violation": float(np.max(np.maximum(lo[1:] - sel[:, 1:], sel[:, 1:] - hi[1:]).clip(0))),
            "q1_within_pi_of_query": bool((d1 <= np.pi + 1e-5).all()),
            "q1_outside_datasheet_frac": float(((sel[:, 0] < lo[0]) | (sel[:, 0] > hi[0])).mean())}


def bruteforce_gap(q: np.ndarray, p: np.ndarray, d_min: np.ndarray, n_global: int = 32, seed: int = 123) -> dict:
    """Re-solve queries with many more global seeds (``n_global`` per link group, no local refinement)."""
    from ..torch_robot import TorchPanda
    from .core import adaptive_refinement_sampling

    robot = TorchPanda()
    res = adaptive_refinement_sampling(robot, q, p, n_global=n_global, n_local=0, seed=seed)
    bf = res.d_min
    gap = d_min - bf  # > 0: the dense search found a closer boundary configuration
    ok = np.isfinite(bf) & np.isfinite(d_min)
    g = gap[ok]
    return {"n": len(q), "n_compared": int(ok.sum()), "seeds_per_group": n_global,
            "gap_max": float(g.max()) if len(g) else None, "gap_mean": float(g.mean()) if len(g) else None,
            "gap_median": float(np.median(g)) if len(g) else None,
            "frac_gap_gt_0.01": float((g > 0.01).mean()) if len(g) else None,
            "frac_gap_gt_0.1": float((g > 0.1).mean()) if len(g) else None,
            "bruteforce_found_none": int((~np.isfinite(bf)).sum())}


def verify_dataset(out: str | Path, n_boundary: int = 2000, n_bruteforce: int = 40, seed: int = 0) -> dict:
    """All checks on a dataset directory; writes ``verify.json`` there and returns it."""
    out = Path(out)
    rng = np.random.default_rng(seed)
    report = {}
    for split in ("train", "test"):
        d = load_split(out, split)
        if not d:
            continue
        mask = d["mask"]
        rows, cols = np.nonzero(mask)
        pick = rng.choice(len(rows), min(n_boundary, len(rows)), replace=False)
        qp = d["qp"][rows[pick], cols[pick]].astype(np.float64)
        pp = d["p"][rows[pick]].astype(np.float64)
        s = boundary_check(qp, pp)
        n_modes = d["n_modes"]
        report[split] = {
            "queries": len(d["q"]),
            "stored_qp": int(mask.sum()),
            "boundary": {"n_checked": len(s), "max_abs_s_m": float(np.abs(s).max()),
                         "p99_abs_s_m": float(np.percentile(np.abs(s), 99)), "all_within_1mm": bool(np.abs(s).max() <= 1e-3)},
            "limits": limits_check(d["q"].astype(np.float64), d["qp"].astype(np.float64), mask),
            "S_size_mean": float(mask.sum(1).mean()),
            "modes": {"mean": float(n_modes.mean()), "frac_multimodal": float((n_modes > 1).mean()),
                      "hist": np.bincount(n_modes).tolist(), "threshold_rad": 0.1},
            "y_g_norm_mean": float(np.linalg.norm(d["y_g"], axis=1).mean()),
            "inside_frac": float((d["sign"] < 0).mean()),
        }
        if split == "test" and n_bruteforce:
            sel = rng.choice(len(d["q"]), min(n_bruteforce, len(d["q"])), replace=False)
            report["bruteforce"] = bruteforce_gap(d["q"][sel].astype(np.float64), d["p"][sel].astype(np.float64),
                                                  d["d_min"][sel].astype(np.float64))
    (out / "verify.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out")
    ap.add_argument("--n-boundary", type=int, default=2000)
    ap.add_argument("--n-bruteforce", type=int, default=40)
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    print(json.dumps(verify_dataset(a.out, a.n_boundary, a.n_bruteforce), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
