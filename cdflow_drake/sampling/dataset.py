"""Sharded CDF / CDFlow training data: ``python -m cdflow_drake.sampling --preset default --out DIR``.

Layout of ``DIR``::

    manifest.json            config, seed, versions, geometry hash, statistics, wall time
    shards/lib_NNNN.npz      CDF library of the shard's grid points
    shards/train_NNNN.npz    training queries with Algorithm 1 targets
    shards/test_NNNN.npz     held-out queries (same points, independent queries)
    shards/done_NNNN.json    written last: the shard is complete (a rerun skips it)

Query files (B queries, S = ``s_max``): ``q`` (B, 7) float32 (joint 1 relative to the point's azimuth, in
[-pi, pi)), ``p`` (B, 3) float32 (``(r, 0, z)``), ``y_d`` (B,) float32 signed distance target
``sign(s) mean ||q - q'||`` (rad), ``y_g`` (B, 7) float32 ``sign(s) mean (q - q')/||q - q'||`` (the
gradient of c± w.r.t. q, i.e. its ascent direction: outside it points away from S, inside it points from q
toward S, the way out; its norm is < 1 where S has several modes), ``qp``
(B, S, 7) float32 the set S(q, p) (zero padded), ``mask`` (B, S) bool, ``link`` (B, S) int8 contact link
(``TorchPanda.link_names``), ``s`` (B,) float32 s(q, p) in m, ``sign`` (B,) int8, ``d_min`` (B,) float32,
``n_modes`` (B,) int8, ``kind`` (B,) int8 (0 uniform, 1 near the boundary), ``point`` (B,) int32 grid index.
Library files (G points, n entries): ``points`` (G, 3) float32, ``point`` (G,) int32, ``lib_q`` (G, n, 7)
float32, ``lib_k`` (G, n) int8 joint prefix of each entry, ``lib_mask`` (G, n) bool.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

SHOULDER = np.array([0.0, 0.0, 0.333])


@dataclass(frozen=True)
class Config:
    """Dataset configuration (all lengths in m, angles in rad)."""

    r_min: float = 0.05
    r_max: float = 1.0
    z_min: float = -0.4
    z_max: float = 1.2
    grid_step: float = 0.05
    base_margin: float = 0.01
    max_reach: float = 1.2
    points_per_shard: int = 16
    n_uniform: int = 40
    n_near: int = 40
    n_test: int = 10
    near_radius: float = 0.3
    n_library: int = 96
    n_global: int = 2
    n_local: int = 4
    eps: float = 0.1
    tol_abs: float = 0.01
    tol_rel: float = 0.01
    n_keep: int = 4
    s_max: int = 16
    iters: int = 60
    mode_thr: float = 0.1
    library_iters: int = 25
    reachable_groups: bool = False
    extra: dict = field(default_factory=dict)


PRESETS = {
    "default": Config(),
    "tiny": Config(r_min=0.4, r_max=0.6, z_min=0.3, z_max=0.3, grid_step=0.2, points_per_shard=1, n_uniform=3,
                   n_near=3, n_test=2, n_library=24, n_global=1, n_local=2, iters=40),
}


def grid_points(cfg: Config, robot) -> tuple[np.ndarray, dict]:
    """Grid points ``(r, 0, z)`` kept for the dataset, and counts of the excluded ones."""
    import torch

    r = np.arange(cfg.r_min, cfg.r_max + 1e-9, cfg.grid_step)
    z = np.arange(cfg.z_min, cfg.z_max + 1e-9, cfg.grid_step)
    R, Z = np.meshgrid(r, z, indexing="ij")
    pts = np.stack([R.ravel(), np.zeros(R.size), Z.ravel()], 1)
    base = [i for i in range(robot.n_links) if robot.prefix[i] == 0]
    with torch.no_grad():
        s0 = robot.signed_distance(np.zeros(7), pts, links=base).numpy()[0]
    far = np.linalg.norm(pts - SHOULDER, axis=1) > cfg.max_reach
    on_base = s0 < cfg.base_margin
    keep = ~far & ~on_base
    return pts[keep], {"grid": len(pts), "excluded_base": int(on_base.sum()), "excluded_reach": int(far.sum())}


def package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    import scipy
    import torch

    try:
        drake = version("drake")
    except PackageNotFoundError:  # pragma: no cover
        drake = "unknown"

    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__, "drake": drake, "cdflow_drake": version("cdflow-drake")}


def _queries(cfg: Config, robot, pts: np.ndarray, lib_q, lib_mask, n_u: int, n_n: int, rng) -> tuple:
    """Query configurations for each point: uniform (joint 1 relative, in [-pi, pi)) and near the boundary."""
    from ..limits import DATASHEET

    lo, hi = DATASHEET.lower, DATASHEET.upper
    Q, P, K, idx = [], [], [], []
    for g in range(len(pts)):
        qu = rng.uniform(lo, hi, size=(n_u, 7))
        qu[:, 0] = rng.uniform(-np.pi, np.pi, n_u)
        valid = np.nonzero(lib_mask[g])[0]
        if len(valid) and n_n:
            base = lib_q[g, rng.choice(valid, n_n)]
            u = rng.normal(size=(n_n, 7))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            qn = base + u * rng.uniform(-cfg.near_radius, cfg.near_radius, (n_n, 1))
            qn[:, 1:] = np.clip(qn[:, 1:], lo[1:], hi[1:])
            qn[:, 0] = np.remainder(qn[:, 0] + np.pi, 2 * np.pi) - np.pi
        else:
            qn = np.zeros((0, 7))
        Q += [qu, qn]
        K += [np.zeros(n_u, np.int8), np.ones(len(qn), np.int8)]
        P.append(np.repeat(pts[g : g + 1], n_u + len(qn), 0))
        idx.append(np.full(n_u + len(qn), g))
    return np.concatenate(Q), np.concatenate(P), np.concatenate(K), np.concatenate(idx)


def _label(cfg: Config, robot, q, p, seed: int) -> dict:
    from .core import adaptive_refinement_sampling, count_modes

    res = adaptive_refinement_sampling(
        robot, q, p, n_global=cfg.n_global, n_local=cfg.n_local, eps=cfg.eps, tol_abs=cfg.tol_abs,
        tol_rel=cfg.tol_rel, n_keep=cfg.n_keep, s_max=cfg.s_max, periodic_q1=True, seed=seed, iters=cfg.iters)
    return {
        "y_d": res.y_d, "y_g": res.y_g, "qp": res.qp, "mask": res.mask, "link": res.link, "s": res.s,
        "sign": np.where(res.s < 0, -1, 1).astype(np.int8), "d_min": res.d_min,
        "n_modes": count_modes(res.qp, res.mask, cfg.mode_thr).astype(np.int8),
    }


def _save_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def run_shard(cfg: Config, seed: int, shard: int, pts: np.ndarray, point_ids: np.ndarray, out: Path) -> dict:
    """Library, training and held-out queries for one shard of grid points (deterministic in (seed, shard))."""
    import torch

    from .core import build_library

    torch.set_num_threads(1)
    t0 = time.time()
    robot = _robot()
    ss = np.random.SeedSequence([seed, shard])
    s_lib, s_tr, s_te, s_q1, s_q2 = (int(x) for x in ss.generate_state(5))
    lib_q, lib_k, lib_mask = build_library(robot, pts, cfg.n_library, seed=s_lib, iters=cfg.library_iters,
                                           reachable_groups=cfg.reachable_groups)
    shards = out / "shards"
    _save_npz(shards / f"lib_{shard:04d}.npz", points=pts.astype(np.float32), point=point_ids.astype(np.int32),
              lib_q=lib_q.astype(np.float32), lib_k=lib_k, lib_mask=lib_mask)
    stats = {"shard": shard, "points": len(pts), "library_ok": float(lib_mask.mean())}
    for split, n_u, n_n, s_lab, s_q in (("train", cfg.n_uniform, cfg.n_near, s_tr, s_q1),
                                         ("test", cfg.n_test // 2, cfg.n_test - cfg.n_test // 2, s_te, s_q2)):
        rng = np.random.default_rng(s_q)
        q, p, kind, gi = _queries(cfg, robot, pts, lib_q, lib_mask, n_u, n_n, rng)
        lab = _label(cfg, robot, q, p, s_lab)
        found = np.isfinite(lab["d_min"])
        arrays = {"q": q, "p": p, "kind": kind, "point": point_ids[gi], **lab}
        arrays = {k: v[found] for k, v in arrays.items()}
        for k in ("q", "p", "y_d", "y_g", "qp", "s", "d_min"):
            arrays[k] = arrays[k].astype(np.float32)
        arrays["point"] = arrays["point"].astype(np.int32)
        _save_npz(shards / f"{split}_{shard:04d}.npz", **arrays)
        stats[split] = {"queries": len(q), "kept": int(found.sum()), "inside": int((arrays["sign"] < 0).sum()),
                        "S_hist": np.bincount(arrays["mask"].sum(1), minlength=cfg.s_max + 1).tolist(),
                        "modes_hist": np.bincount(arrays["n_modes"], minlength=cfg.s_max + 1).tolist()}
    stats["seconds"] = time.time() - t0
    tmp = shards / f"done_{shard:04d}.tmp"
    tmp.write_text(json.dumps(stats))
    os.replace(tmp, shards / f"done_{shard:04d}.json")
    return stats


_ROBOT = None


def _robot():
    global _ROBOT
    if _ROBOT is None:
        from ..torch_robot import TorchPanda

        _ROBOT = TorchPanda()
    return _ROBOT


def _worker(args):
    return run_shard(*args)


def run_jobs(fn, jobs: list, workers: int, bar) -> None:
    """``fn(job)`` for every job, in a fork pool of ``workers`` processes when there are several of both (else in
    this process), ticking the progress ``bar`` once per finished job."""
    import multiprocessing as mp

    if workers > 1 and len(jobs) > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            for _ in pool.imap_unordered(fn, jobs):
                bar.update(1)
    else:
        for j in jobs:
            fn(j)
            bar.update(1)


def generate(cfg: Config, out: str | Path, seed: int = 0, workers: int = 1, preset: str = "custom") -> dict:
    """Build (or resume) the dataset in ``out``; returns the manifest."""

    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    out = Path(out)
    (out / "shards").mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    robot = _robot()
    from .core import group_reach

    group_reach(robot)  # computed once, inherited by the forked workers
    pts, excl = grid_points(cfg, robot)
    ids = np.arange(len(pts))
    n_shards = int(np.ceil(len(pts) / cfg.points_per_shard))
    jobs = []
    for k in range(n_shards):
        if (out / "shards" / f"done_{k:04d}.json").is_file():
            continue
        sl = slice(k * cfg.points_per_shard, (k + 1) * cfg.points_per_shard)
        jobs.append((cfg, seed, k, pts[sl], ids[sl], out))
    bar = tqdm(total=n_shards, initial=n_shards - len(jobs), desc="shards", unit="shard")
    run_jobs(_worker, jobs, workers, bar)
    bar.close()
    shard_stats = [json.loads((out / "shards" / f"done_{k:04d}.json").read_text()) for k in range(n_shards)]
    agg = {}
    for split in ("train", "test"):
        agg[split] = {
            "queries": int(sum(s[split]["queries"] for s in shard_stats)),
            "kept": int(sum(s[split]["kept"] for s in shard_stats)),
            "inside": int(sum(s[split]["inside"] for s in shard_stats)),
            "S_hist": np.sum([s[split]["S_hist"] for s in shard_stats], 0).tolist(),
            "modes_hist": np.sum([s[split]["modes_hist"] for s in shard_stats], 0).tolist(),
        }
    prev = {}
    if (out / "manifest.json").is_file():
        prev = json.loads((out / "manifest.json").read_text())
    manifest = {
        "format": "cdflow_drake.sampling/1",
        "preset": preset,
        "config": asdict(cfg),
        "seed": seed,
        "workers": workers,
        "versions": package_versions(),
        "geometry_hash": robot.geometry_hash(),
        "link_names": robot.link_names,
        "points": {"kept": len(pts), **excl},
        "n_shards": n_shards,
        "statistics": agg,
        "shard_seconds_total": float(sum(s["seconds"] for s in shard_stats)),
        "wall_seconds_this_run": time.time() - t0,
        "wall_seconds_runs": [*prev.get("wall_seconds_runs", []), time.time() - t0],
        "size_bytes": int(sum(f.stat().st_size for f in (out / "shards").glob("*.npz"))),
        "conventions": {
            "q1": "relative to the point's azimuth (points at azimuth 0); joint 1 treated as periodic (unlimited)",
            "y_d": "sign(s(q,p)) * mean ||q - q'|| over S (rad)",
            "y_g": "sign(s(q,p)) * mean (q - q')/||q - q'|| over S: the gradient of c± w.r.t. q",
        },
    }
    tmp = out / "manifest.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, out / "manifest.json")
    return manifest


def load_split(out: str | Path, split: str = "train") -> dict:
    """All shards of a split concatenated (numpy arrays keyed as in the module doc)."""
    files = sorted((Path(out) / "shards").glob(f"{split}_*.npz"))
    parts = [dict(np.load(f)) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}


def load_library(out: str | Path) -> dict:
    """All library shards concatenated (``points``, ``point``, ``lib_q``, ``lib_k``, ``lib_mask``)."""
    files = sorted((Path(out) / "shards").glob("lib_*.npz"))
    parts = [dict(np.load(f)) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}


def config_with(preset: str, **overrides) -> Config:
    """A preset with some fields replaced."""
    return replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
