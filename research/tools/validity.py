"""Validity of the MBM problems under Drake: starts, goals and reference paths, plus query timings.

    python -m research.tools.validity [--sets ...] [--problems 1-80] [--workers 2] [--out results/validity]

Per set: starts and goals collision-free against the scene and against the robot itself (SRDF filters),
inside the datasheet and MBM joint limits; the reference paths dense-checked (0.01 rad); the median time
per configuration of a collision check and of a minimum-distance query. Writes ``validity.jsonl`` (one
line per problem, resumable) and ``validity.csv`` (the per-set table).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

import motionbenchmaker_data as mbm
from motionbenchmaker_data import parse_indices


def check_problem(set_name: str, index: int) -> dict:
    from cdflow_drake.limits import DATASHEET, MBM
    from cdflow_drake.oracle import DrakeOracle

    p = mbm.load_problem(set_name, index)
    scene = DrakeOracle.for_problem(p)
    alone = DrakeOracle((), finger_opening=float(p.start_fingers[0]))
    qs = np.stack([p.start, p.goal])
    any_coll = scene.in_collision(qs)
    self_coll = alone.in_collision(qs)
    dist = scene.min_distance(qs, max_distance=1.0)
    path = scene.check_path(p.path)
    # timings on the start configuration's neighbourhood
    rng = np.random.default_rng(index)
    probe = np.clip(p.start + 0.3 * rng.standard_normal((20, 7)), MBM.lower, MBM.upper)
    t0 = time.perf_counter()
    scene.in_collision(probe)
    t1 = time.perf_counter()
    scene.min_distance(probe, max_distance=np.inf)
    t2 = time.perf_counter()
    return {
        "set": set_name,
        "index": index,
        "start_free": bool(not any_coll[0]),
        "goal_free": bool(not any_coll[1]),
        "start_self_free": bool(not self_coll[0]),
        "goal_self_free": bool(not self_coll[1]),
        "start_clearance_m": float(dist.distance[0]),
        "goal_clearance_m": float(dist.distance[1]),
        "start_in_datasheet": bool(DATASHEET.contains(p.start)[0]),
        "goal_in_datasheet": bool(DATASHEET.contains(p.goal)[0]),
        "goal_in_mbm": bool(MBM.contains(p.goal)[0]),
        "path_free": path.free,
        "path_first_collision": path.first_collision,
        "path_segments": len(p.path) - 1,
        "path_min_clearance_m": path.min_clearance,
        "collision_check_s": (t1 - t0) / len(probe),
        "min_distance_s": (t2 - t1) / len(probe),
        "n_geometries": len(scene.system.obstacle_geometries),
    }


def summarise(rows: list[dict]) -> list[dict]:
    table = []
    for s in sorted({r["set"] for r in rows}):
        rs = [r for r in rows if r["set"] == s]
        table.append(
            {
                "set": s,
                "problems": len(rs),
                "starts_free": sum(r["start_free"] for r in rs),
                "goals_free": sum(r["goal_free"] for r in rs),
                "self_free": sum(r["start_self_free"] and r["goal_self_free"] for r in rs),
                "goals_outside_datasheet": sum(not r["goal_in_datasheet"] for r in rs),
                "min_goal_clearance_mm": 1000 * min(r["goal_clearance_m"] for r in rs),
                "paths_free_pct": 100.0 * sum(r["path_free"] for r in rs) / len(rs),
                "collision_check_us": 1e6 * float(np.median([r["collision_check_s"] for r in rs])),
                "min_distance_us": 1e6 * float(np.median([r["min_distance_s"] for r in rs])),
                "geometries": rs[0]["n_geometries"],
            }
        )
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="*", default=None)
    ap.add_argument("--problems", default=None, help="e.g. 1-20 or 1,5,7 (default: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("results/validity"))
    args = ap.parse_args(argv)
    sets = args.sets or mbm.list_sets()
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "validity.jsonl"
    done = {}
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            done[(r["set"], r["index"])] = r
    todo = [(s, i) for s in sets for i in parse_indices(args.problems, mbm.list_indices(s)) if (s, i) not in done]
    with open(log, "a") as f, ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(check_problem, s, i) for s, i in todo]
        for fut in tqdm(futures, desc="validity", unit="problem"):
            r = fut.result()
            done[(r["set"], r["index"])] = r
            f.write(json.dumps(r) + "\n")
            f.flush()
    rows = [done[k] for k in sorted(done) if k[0] in sets]
    table = summarise(rows)
    with open(args.out / "validity.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    hdr = f"{'set':24s} {'n':>4s} {'start ok':>8s} {'goal ok':>8s} {'self ok':>8s} {'goal>ds':>7s} {'min goal mm':>11s} {'paths ok %':>10s} {'coll us':>8s} {'dist us':>8s} {'geoms':>5s}"
    print(hdr)
    for t in table:
        print(
            f"{t['set']:24s} {t['problems']:4d} {t['starts_free']:8d} {t['goals_free']:8d} {t['self_free']:8d} "
            f"{t['goals_outside_datasheet']:7d} {t['min_goal_clearance_mm']:11.2f} {t['paths_free_pct']:10.1f} "
            f"{t['collision_check_us']:8.1f} {t['min_distance_us']:8.1f} {t['geometries']:5d}"
        )
    tot = {
        k: sum(t[k] for t in table)
        for k in ("problems", "starts_free", "goals_free", "self_free", "goals_outside_datasheet")
    }
    paths = sum(r["path_free"] for r in rows)
    print(
        f"{'all':24s} {tot['problems']:4d} {tot['starts_free']:8d} {tot['goals_free']:8d} {tot['self_free']:8d} "
        f"{tot['goals_outside_datasheet']:7d} {'':11s} {100.0 * paths / len(rows):10.1f}  ({paths}/{len(rows)} paths free)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
