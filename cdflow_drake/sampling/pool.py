"""A pool of per-link zero-set pairs on disk: ``python -m cdflow_drake.sampling.pool --out data/link``.

Layout of ``OUT``::

    manifest.json              config, seed, sizes, versions, geometry hash, statistics, wall times
    chunks/train_NNNN.npz      ``make_pairs`` arrays of one chunk (deterministic in (seed, split, chunk))
    chunks/test_NNNN.npz       held-out chunks: other seeds, so fresh configurations and continuous points

A rerun skips the chunks already written (resume); chunks are written atomically.

``--bank DIR`` draws the contacts' configurations from a bank of configurations where planners go (for example
``python -m cdflow_drake.visited --out DIR``'s visited configurations) instead of uniformly in the joint limits,
and makes near-contact pairs only (``zero_set.BANK_MIX``); the manifest records the bank's size and SHA-256.
Training reads such a pool beside a uniform one (``python -m cdflow_drake.train --data data/link2 data/bank``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .zero_set import KINDS, ZeroSetConfig, config_dict, make_pairs


@dataclass(frozen=True)
class PoolPreset:
    """Pool sizes (pairs)."""

    train: int
    test: int
    chunk: int = 50_000


POOL_PRESETS = {
    "default": PoolPreset(train=1_200_000, test=100_000),
    "tiny": PoolPreset(train=4_000, test=1_000, chunk=2_000),
}

def _robot():
    from ..torch_robot import default_panda

    return default_panda()


def _chunk_seed(seed: int, split: str, i: int) -> int:
    return int(np.random.SeedSequence([seed, 0 if split == "train" else 1, i]).generate_state(1)[0])


def _run_chunk(args) -> str:
    import torch

    torch.set_num_threads(1)
    out, split, i, n, seed, cfg = args
    d = make_pairs(_robot(), n, _chunk_seed(seed, split, i), cfg)
    path = Path(out) / "chunks" / f"{split}_{i:04d}.npz"
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **d)
    os.replace(tmp, path)
    return str(path)


def generate_pool(out: str | Path, preset: PoolPreset, seed: int = 0, workers: int = 2,
                  cfg: ZeroSetConfig | None = None, progress: bool = True, name: str = "custom") -> dict:
    """Write (or complete) the pool in ``out``; returns the manifest."""

    from tqdm import tqdm

    from .zero_set import group_lipschitz

    cfg = cfg or ZeroSetConfig()
    out = Path(out)
    if (out / "manifest.json").is_file():
        old = json.loads((out / "manifest.json").read_text())
        # a manifest without link_uniform: drawn by area; without bank: uniform configurations
        have = {"link_uniform": 0.0, "bank": "", "bank_sigma": ZeroSetConfig.bank_sigma,
                "bank_closest": ZeroSetConfig.bank_closest, **old.get("config", {})}
        want = config_dict(cfg)
        differ = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
        if differ or old.get("seed") != seed:
            what = ", ".join(f"{k}: {have.get(k)!r} on disk, {want.get(k)!r} asked" for k in differ)
            raise ValueError(f"{out} holds a pool made with another config or seed ({what or 'seed'}); "
                             "resume with the same settings, or write the new pool to another --out")
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    group_lipschitz(_robot())  # computed once, inherited by the forked workers
    jobs = []
    for split, total in (("train", preset.train), ("test", preset.test)):
        n_chunks = int(np.ceil(total / preset.chunk))
        for i in range(n_chunks):
            if not (out / "chunks" / f"{split}_{i:04d}.npz").is_file():
                jobs.append((str(out), split, i, min(preset.chunk, total - i * preset.chunk), seed, cfg))
    n_all = int(np.ceil(preset.train / preset.chunk) + np.ceil(preset.test / preset.chunk))
    bar = tqdm(total=n_all, initial=n_all - len(jobs), desc="pool chunks", unit="chunk", disable=not progress)
    from .dataset import package_versions, run_jobs

    run_jobs(_run_chunk, jobs, workers, bar)
    bar.close()
    prev = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").is_file() else {}
    stats = {split: pool_statistics(load_pool(out, split)) for split in ("train", "test")}

    manifest = {
        "format": "cdflow_drake.sampling.pool/1",
        "preset": name,
        "sizes": {"train": preset.train, "test": preset.test, "chunk": preset.chunk},
        "seed": seed,
        "config": config_dict(cfg),
        **({"bank": bank_summary(cfg.bank)} if cfg.bank else {}),
        "geometry_hash": _robot().geometry_hash(),
        "versions": package_versions(),
        "statistics": stats,
        "wall_seconds_runs": [*prev.get("wall_seconds_runs", []), time.time() - t0],
        "workers": workers,
    }
    tmp = out / "manifest.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, out / "manifest.json")
    return manifest


def bank_summary(path: str | Path) -> dict:
    """What a pool's configuration bank was: its path, size and the SHA-256 of its files (sorted by name)."""
    import hashlib

    from .zero_set import load_bank

    q, g = load_bank(path)
    p = Path(path)
    files = (sorted(p.glob("*.npz")) or sorted(p.glob("configurations/*.npz"))) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in files:
        h.update(f.read_bytes())
    return {"path": str(path), "configurations": len(q), "files": len(files), "sha256": h.hexdigest(),
            "groups": [int((g == k).sum()) for k in range(8)]}


def load_pool(out: str | Path, split: str = "train") -> dict[str, np.ndarray]:
    """All chunks of a split concatenated; a clear error when there are none."""
    files = sorted((Path(out) / "chunks").glob(f"{split}_*.npz"))
    files = [f for f in files if ".tmp" not in f.name]
    if not files:
        raise FileNotFoundError(f"{out} has no {split!r} chunks; make them with `python -m cdflow_drake.sampling.pool --out {out}`")
    parts = [dict(np.load(f)) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def pool_statistics(d: dict[str, np.ndarray]) -> dict:
    """Counts per kind and group, the exact fraction and the inside fraction."""
    return {
        "pairs": len(d["q"]),
        "exact": float(d["exact"].mean()),
        "inside": float((d["s"] < 0).mean()),
        "kinds": {KINDS[k]: int((d["kind"] == k).sum()) for k in range(len(KINDS))},
        "exact_by_group": [float(d["exact"][d["group"] == g].mean()) for g in range(1, 8)],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdflow_drake.sampling.pool", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("data/link"))
    ap.add_argument("--preset", default="default", choices=sorted(POOL_PRESETS))
    ap.add_argument("--train", type=int, default=None, help="override the preset's training pairs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--link-uniform", type=float, default=ZeroSetConfig.link_uniform,
                    help="share of contacts whose link is drawn uniformly within its group, the rest by surface "
                         f"area (default {ZeroSetConfig.link_uniform}; 0: by area only)")
    ap.add_argument("--bank", default="",
                    help="draw the contacts' configurations from this bank (an .npz of q (N, 7), or a folder of "
                         "them such as `python -m cdflow_drake.visited --out DIR`'s), near-contact pairs only")
    ap.add_argument("--test", type=int, default=None, help="override the preset's held-out pairs")
    a = ap.parse_args(argv)
    if not 0.0 <= a.link_uniform <= 1.0:
        ap.error(f"--link-uniform must be in [0, 1], got {a.link_uniform}")
    preset = POOL_PRESETS[a.preset]
    if a.train:
        preset = replace(preset, train=a.train)
    if a.test:
        preset = replace(preset, test=a.test)
    cfg = ZeroSetConfig(link_uniform=a.link_uniform)
    try:
        if a.bank:
            from .zero_set import BANK_MIX, load_bank

            load_bank(a.bank)
            cfg = replace(cfg, bank=str(a.bank), mix=BANK_MIX)
        m = generate_pool(a.out, preset, seed=a.seed, workers=a.workers, cfg=cfg, name=a.preset)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"statistics": m["statistics"], "wall_seconds": m["wall_seconds_runs"]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
