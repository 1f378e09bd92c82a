"""``python -m cdflow_drake.sampling --preset default --out DIR [--seed S] [--workers W] [--verify]``."""

from __future__ import annotations

import argparse
import json

from .dataset import PRESETS, config_with, generate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="CDFlow adaptive refinement sampling dataset (sharded, resumable)")
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid-step", type=float, default=None, help="override the preset's (r, z) grid step (m)")
    ap.add_argument("--n-uniform", type=int, default=None, help="override uniform queries per point")
    ap.add_argument("--n-near", type=int, default=None, help="override near-boundary queries per point")
    ap.add_argument("--verify", action="store_true", help="run cdflow_drake.sampling.verify afterwards")
    a = ap.parse_args(argv)
    cfg = config_with(a.preset, grid_step=a.grid_step, n_uniform=a.n_uniform, n_near=a.n_near)
    m = generate(cfg, a.out, seed=a.seed, workers=a.workers, preset=a.preset)
    print(json.dumps({"statistics": m["statistics"], "points": m["points"], "size_bytes": m["size_bytes"],
                      "wall_seconds_this_run": round(m["wall_seconds_this_run"], 1)}, indent=1))
    if a.verify:
        from .verify import verify_dataset

        print(json.dumps(verify_dataset(a.out), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
