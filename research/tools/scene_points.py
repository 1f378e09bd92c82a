"""How well a scene's surface points cover its obstacles: point count and the largest hole, per sampler.

    python -m research.tools.scene_points [--sets ...] [--index 1] [--densities 300 1500] [--probes 300000]

For problem ``--index`` of every set, and each sampler (``lattice``, ``random``) at each density: the number of
points, and the distance from ``--probes`` random surface points to the nearest scene point (max and 99.9 %
quantile, cm): the hole a link can sink into unseen. The lattice's bound (``scene.covering_radius``) is printed
beside it. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import motionbenchmaker_data as mbm
from cdflow_drake.fields.base import DEFAULT_DENSITY
from cdflow_drake.scene import (
    SAMPLING_METHODS,
    covering_radius,
    lattice_spacing,
    obstacle_trimesh,
    sample_surface_points,
)


def surface_probes(problem, probes: int = 300_000, seed: int = 1) -> tuple[np.ndarray, float]:
    """(probes, 3) random points on ``problem``'s obstacle surfaces and their total area (m^2)."""
    import trimesh

    surface = trimesh.util.concatenate([obstacle_trimesh(o) for o in problem.obstacles])
    test, _ = trimesh.sample.sample_surface(surface, probes, seed=seed)
    return np.asarray(test), float(surface.area)


def measure_holes(
    problem,
    density: float,
    method: str,
    probes: int = 300_000,
    seed: int = 1,
    surface: tuple[np.ndarray, float] | None = None,
) -> dict:
    """Point count, sampling time (s) and hole sizes (m) of one problem's scene points (``surface``: the probes
    of ``surface_probes``, reused across samplers and densities)."""
    from scipy.spatial import cKDTree

    test, area = surface if surface is not None else surface_probes(problem, probes, seed)
    t0 = time.perf_counter()
    points = sample_surface_points(problem, density=density, method=method, seed=0)
    elapsed = time.perf_counter() - t0
    d = cKDTree(points).query(test)[0]
    return {
        "points": len(points),
        "area_m2": area,
        "time_s": elapsed,
        "max_m": float(d.max()),
        "q999_m": float(np.quantile(d, 0.999)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="+", default=None, help="MBM sets (default: all installed)")
    ap.add_argument("--index", type=int, default=1, help="problem index in each set (default 1)")
    ap.add_argument("--densities", nargs="+", type=float, default=[DEFAULT_DENSITY], help="points per m^2")
    ap.add_argument("--methods", nargs="+", choices=SAMPLING_METHODS, default=list(SAMPLING_METHODS))
    ap.add_argument("--probes", type=int, default=300_000, help="random surface points per scene")
    args = ap.parse_args(argv)
    sets = args.sets or mbm.list_sets()
    cols = [(m, d) for d in args.densities for m in args.methods]
    head = " | ".join(f"{m} @ {d:g}: points, max / 99.9 % hole (cm)" for m, d in cols)
    print(f"| set (problem {args.index}) | area (m^2) | {head} |")
    print("| --- | --- |" + " --- |" * len(cols))
    for s in sets:
        problem = mbm.load_problem(s, args.index)
        cells, surface = [], surface_probes(problem, args.probes)
        area = surface[1]
        for m, d in cols:
            r = measure_holes(problem, d, m, surface=surface)
            cells.append(f"{r['points']:,}, {100 * r['max_m']:.2f} / {100 * r['q999_m']:.2f}")
        print(f"| {s} | {area:.2f} | " + " | ".join(cells) + " |", flush=True)
    bounds = ", ".join(f"{100 * covering_radius(lattice_spacing(d)):.2f} cm at {d:g}" for d in args.densities)
    print(f"\nThe lattice's bound (scene.covering_radius): {bounds}.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
