"""Train the CDF baseline or CDFlow on a sampled dataset.

    python -m cdflow_drake.train --field cdflow --preset default [--data data/default] [--out runs/cdflow]
                                 [--resume] [--seed 0] [--install]

Presets: ``tiny`` (tests, seconds), ``default`` (2 CPU cores, well under 45 minutes), ``fast`` (the default
recipe on a 64-wide network, for sub-millisecond scene queries), ``paper`` (the paper's
sizes and 50k steps, for a GPU). Checkpoints every ``checkpoint_every`` steps to ``OUT/checkpoint.pt``
(``--resume`` continues from it, bit-identically for the same seed), a progress bar, ``OUT/losses.csv``
and ``OUT/losses.png``; at the end ``OUT/<field>.pt`` and its model card. ``--install`` copies the weights
and card into the package (``cdflow_drake/weights``), as shipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .models import CDFConfig, CDFlowBatch, CDFlowConfig, CDFlowNet, CDFNet, LossWeights, cdf_loss
from .train_io import load_batch, load_pool_tensors, model_card_markdown
from .weights import WEIGHTS_FORMAT, robot_geometry_hash

TRAINABLE = ("cdf", "cdflow")


@dataclass(frozen=True)
class TrainPreset:
    """Training hyper-parameters (Adam, learning rate halved at each milestone)."""

    steps: int
    batch_size: int
    lr: float = 1e-3
    milestones: tuple[float, ...] = (0.5, 0.75, 0.9)  # fractions of ``steps``
    checkpoint_every: int = 500
    flow_objective: str = "nll"
    max_samples: int = 4
    sample_noise: float = 0.01
    trace: str = "hutchinson"  # trace estimator of the NLL's change of variables
    threads: int = 1
    model: str = "fast"  # architecture preset of the model config: fast | default | paper
    n_freqs: int | None = None  # positional-encoding bands (None: the architecture preset's)
    target_range: tuple[float, float] | None = None  # clamp y_d into [lo, hi] rad (a truncated field)
    drop_below: float | None = None  # drop training queries with y_d < this, rad (base/unreachable points)
    dist_over: float = 1.0  # expectile weight of distance over-estimates (LossWeights.dist_over)
    data: str = "grid"  # grid: Algorithm 1 shards (cdflow_drake.sampling); link: zero-set pool (sampling.pool)
    hidden: tuple[int, ...] | None = None  # per-group head widths of the link model (None: LinkFieldConfig's)
    frames: bool = False  # link model: heads read the point in their link's frame (LinkFieldConfig.frames)


def prepare_targets(batch: CDFlowBatch, preset: TrainPreset) -> CDFlowBatch:
    """Training queries after ``drop_below`` and ``target_range`` (the held-out split is never changed).

    Truncation (as for truncated SDFs) spends the network on the band a planner's constraint sees: values above
    ``hi`` only need to stay large, and ``y_d`` far below zero comes from points the arm cannot leave
    (near the base), whose target is not a distance to a reachable boundary.
    """
    if preset.drop_below is not None:
        batch = batch[batch.y_d >= preset.drop_below]
    if preset.target_range is not None:
        batch = replace(batch, y_d=batch.y_d.clamp(*preset.target_range))
    return batch


PRESETS: dict[str, TrainPreset] = {
    # tests: seconds; the paper's NLL objective (change of variables, Hutchinson trace) end to end
    "tiny": TrainPreset(steps=20, batch_size=32, checkpoint_every=10, model="fast", flow_objective="nll", max_samples=2),
    # 2 CPU cores: the fast architecture (sub-millisecond queries), flow trained by flow matching (the NLL costs
    # ~15x more per step on a CPU); the NLL is still computed for the model card on held-out data
    # 4 encoding bands, the field truncated to [-0.3, 1] rad and over-estimates weighted 5x (a conservative
    # field: over-estimating the distance is what lets a planner into collision)
    "default": TrainPreset(steps=12000, batch_size=256, checkpoint_every=500, model="default", flow_objective="fm",
                           n_freqs=4, target_range=(-0.3, 1.0), drop_below=-1.0, dist_over=5.0),
    # the default recipe on the 64-wide architecture: ~10x cheaper distance path, for sub-millisecond queries
    "fast": TrainPreset(steps=12000, batch_size=256, checkpoint_every=500, model="fast", flow_objective="fm",
                        n_freqs=4, target_range=(-0.3, 1.0), drop_below=-1.0, dist_over=5.0),
    # per-link heads (models.link_net) on the zero-set pool (sampling.pool): fresh random batches from >= 1M
    # pairs, interval labels, over-estimates 4x dearer; CDFlow's flow by flow matching on detached features
    "link": TrainPreset(steps=20000, batch_size=1024, checkpoint_every=500, model="link", flow_objective="fm",
                        milestones=(0.5, 0.75, 0.9), data="link", sample_noise=0.01, dist_over=4.0, frames=True),
    # the CDF baseline on the same pool with Li et al.'s symmetric squared error (no over-estimate weighting)
    "link-cdf": TrainPreset(steps=20000, batch_size=1024, checkpoint_every=500, model="link", data="link",
                            dist_over=1.0, frames=True),
    # GPU: the paper's sizes and objective
    "paper": TrainPreset(steps=50000, batch_size=4000, checkpoint_every=1000, model="paper", threads=8),
}


def get_preset(name: str) -> TrainPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}") from None


def _concat(parts: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Pools' tensors joined row-wise (one pool: itself)."""
    if len(parts) == 1:
        return parts[0]
    keys = set(parts[0]).intersection(*parts[1:])
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0] if k in keys}


def _take(data, idx):
    return {k: v[idx] for k, v in data.items()} if isinstance(data, dict) else data[idx]


def build_model(field: str, preset: TrainPreset, dtype: torch.dtype = torch.float32):
    """A fresh network for ``field`` with the preset's architecture."""
    if field not in TRAINABLE:
        raise ValueError(f"field {field!r} is not trained; trainable fields: {', '.join(TRAINABLE)}")
    if preset.model == "link":
        from .models.link_net import LinkCDFlowNet, LinkCDFNet, LinkFieldConfig

        cfg = LinkFieldConfig(frames=preset.frames)
        if preset.n_freqs is not None:
            cfg = replace(cfg, n_freqs=preset.n_freqs)
        if preset.hidden is not None:
            cfg = replace(cfg, hidden=tuple(preset.hidden))
        return (LinkCDFNet if field == "cdf" else LinkCDFlowNet)(cfg).to(dtype)
    cfg_cls = CDFConfig if field == "cdf" else CDFlowConfig
    cfg = {"fast": cfg_cls.fast, "paper": cfg_cls.paper, "default": cfg_cls}[preset.model]()
    if preset.n_freqs is not None:
        cfg = replace(cfg, n_freqs=preset.n_freqs)
    net = (CDFNet if field == "cdf" else CDFlowNet)(cfg)
    return net.to(dtype)


def _loss(field: str, net, batch: CDFlowBatch, preset: TrainPreset, gen: torch.Generator) -> dict:
    if preset.data == "link":
        from .models.link_net import LinkLossWeights

        w = LinkLossWeights(over=preset.dist_over)
        terms = net.field_losses(batch, w)
        if field == "cdflow" and batch["exact"].any():
            terms["fm"] = net.flow_loss(batch, noise=preset.sample_noise, generator=gen)
            terms["total"] = terms["total"] + w.flow * terms["fm"]
        return terms
    if field == "cdf":
        return cdf_loss(net, batch, LossWeights.li2024(dist_over=preset.dist_over), generator=gen)
    return net.losses(
        batch, LossWeights(dist_over=preset.dist_over), flow_objective=preset.flow_objective, max_samples=preset.max_samples,
        sample_noise=preset.sample_noise, trace=preset.trace, generator=gen,
    )


def _lr_at(step: int, preset: TrainPreset) -> float:
    return preset.lr * 0.5 ** sum(step >= m * preset.steps for m in preset.milestones)


def _plot(rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # matplotlib is an optional extra
        return
    keys = [k for k in rows[0] if k not in ("step", "lr", "time_s")]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3))
    steps = [r["step"] for r in rows]
    for ax, k in zip(np.atleast_1d(axes), keys, strict=True):
        ax.plot(steps, [r.get(k, float("nan")) for r in rows])
        ax.set_title(k)
        ax.set_xlabel("step")
        if k != "nll" and min(r.get(k, 1.0) for r in rows) > 0:
            ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(
    field: str,
    data_dir: Path | list[Path],
    out: Path,
    preset: TrainPreset,
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path | None:
    """Train ``field`` on the dataset in ``data_dir``; returns the path of the final weights.

    Link presets take a list of pools too: their train (and test) splits are concatenated and batches drawn
    uniformly from all of them, so each pool's share of a batch is its share of the pairs.

    ``stop_after``: stop (checkpointed, returning None) once this step is reached, as an interruption would.
    """
    torch.set_num_threads(preset.threads)
    out.mkdir(parents=True, exist_ok=True)
    dirs = [Path(d) for d in data_dir] if isinstance(data_dir, (list, tuple)) else [Path(data_dir)]
    if len(dirs) > 1 and preset.data != "link":
        raise ValueError(f"preset data {preset.data!r} reads one dataset; several (--data A B) need a link preset")
    data_dir = dirs[0]
    if preset.data == "link":
        data, held = (_concat([load_pool_tensors(d, split) for d in dirs]) for split in ("train", "test"))
    else:
        data = prepare_targets(load_batch(data_dir, "train"), preset)
        held = load_batch(data_dir, "test")
    n = len(data["q"]) if isinstance(data, dict) else len(data)
    torch.manual_seed(seed)
    net = build_model(field, preset)
    opt = torch.optim.Adam(net.parameters(), lr=preset.lr)
    gen = torch.Generator().manual_seed(seed + 1)
    step, rows, elapsed = 0, [], 0.0
    ckpt = out / "checkpoint.pt"
    if resume and ckpt.is_file():
        state = torch.load(ckpt, weights_only=False)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        step, rows, elapsed = state["step"], state["rows"], state["elapsed_s"]
    elif ckpt.is_file():
        raise FileExistsError(f"{ckpt} exists: pass --resume to continue it, or choose another --out")
    t_start = time.perf_counter() - elapsed
    bar = tqdm(total=preset.steps, initial=step, desc=f"train {field}", unit="step", disable=not progress)
    net.train()
    while step < preset.steps:
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, preset)
        idx = torch.randint(n, (preset.batch_size,), generator=gen)
        terms = _loss(field, net, _take(data, idx), preset, gen)
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        step += 1
        if step % 25 == 0 or step == preset.steps:
            row = {"step": step, "lr": _lr_at(step - 1, preset), "time_s": time.perf_counter() - t_start}
            row.update({k: float(v.detach()) for k, v in terms.items()})
            rows.append(row)
            bar.set_postfix(loss=f"{row['total']:.4f}")
        bar.update(1)
        if step % preset.checkpoint_every == 0 or step == preset.steps or step == stop_after:
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(),
                        "step": step, "rows": rows, "elapsed_s": time.perf_counter() - t_start}, tmp)
            tmp.replace(ckpt)
        if step == stop_after:
            bar.close()
            return None
    bar.close()
    wall = time.perf_counter() - t_start
    if rows:
        with open(out / "losses.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=sorted({k for r in rows for k in r}, key=lambda k: (k != "step", k)))
            w.writeheader()
            w.writerows(rows)
        _plot(rows, out / "losses.png")
    net.eval()
    from .evaluate import evaluate_network, evaluate_pool

    metrics = evaluate_pool(net, held) if preset.data == "link" else evaluate_network(net, held, field)
    manifests = [json.loads((d / "manifest.json").read_text()) for d in dirs]
    keep = ("preset", "seed", "config", "sizes", "statistics", "versions", "wall_seconds_runs", "bank")
    card = {
        "field": field,
        "weights_format": WEIGHTS_FORMAT,
        "geometry_hash": robot_geometry_hash(),
        "command": " ".join(["python -m cdflow_drake.train", *sys.argv[1:]]) if sys.argv[0].endswith("train.py") else None,
        "seed": seed,
        "preset": asdict(preset),
        "model_config": asdict(net.config),
        "n_parameters": net.n_parameters(),
        "train_wall_s": wall,
        "train_threads": preset.threads,
        "data_dir": " ".join(str(d) for d in dirs),
        "data_manifest": {k: manifests[0].get(k) for k in keep if k in manifests[0]},
        **({"extra_data_manifests": {str(d): {k: m.get(k) for k in keep if k in m}
                                     for d, m in zip(dirs[1:], manifests[1:])}} if len(dirs) > 1 else {}),
        "torch": torch.__version__,
        "final_losses": rows[-1] if rows else None,
        "heldout_metrics": metrics,
        "zero_level": metrics.get("zero_level", 0.0),
    }
    card = json.loads(json.dumps(card, default=str))  # plain JSON types: weights load with weights_only=True
    weights = out / f"{field}.pt"
    net.save(weights, extra=card)
    (out / f"{field}.json").write_text(json.dumps(card, indent=2, default=str))
    (out / f"{field}.md").write_text(model_card_markdown(card))
    return weights


def install_weights(out: Path, field: str) -> None:
    """Copy ``OUT/<field>.{pt,json,md}`` into the package's weights folder."""
    from .fields.learned import WEIGHTS_DIR

    for ext in ("pt", "json", "md"):
        shutil.copy(out / f"{field}.{ext}", WEIGHTS_DIR / f"{field}.{ext}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdflow_drake.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--field", required=True, help=f"one of {', '.join(TRAINABLE)}")
    ap.add_argument("--preset", default="default", help=f"one of {', '.join(PRESETS)}")
    ap.add_argument("--data", type=Path, nargs="+", default=[Path("data/default")],
                    help="dataset folder; link presets take several pools, drawn from in proportion to their pairs")
    ap.add_argument("--out", type=Path, default=None, help="default runs/<field>-<preset>")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--steps", type=int, default=None, help="override the preset's step count")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--hidden", type=int, nargs="+", default=None, help="override the link heads' widths")
    ap.add_argument("--install", action="store_true", help="copy the result into cdflow_drake/weights")
    args = ap.parse_args(argv)
    try:
        if args.field not in TRAINABLE:
            raise ValueError(f"field {args.field!r} is not trained; trainable fields: {', '.join(TRAINABLE)}")
        preset = get_preset(args.preset)
        if args.steps:
            preset = replace(preset, steps=args.steps)
        if args.threads:
            preset = replace(preset, threads=args.threads)
        if args.hidden:
            preset = replace(preset, hidden=tuple(args.hidden))
        for d in args.data:
            if not (d / "manifest.json").is_file():
                make = ("python -m cdflow_drake.sampling.pool" if preset.data == "link"
                        else "python -m cdflow_drake.sampling --preset default")
                raise FileNotFoundError(f"no dataset at {d}; make one with `{make} --out {d}`")
        out = args.out or Path("runs") / f"{args.field}-{args.preset}"
        weights = train(args.field, args.data if len(args.data) > 1 else args.data[0], out, preset, seed=args.seed, resume=args.resume)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {weights}")
    if args.install:
        install_weights(weights.parent, args.field)
        print(f"installed into {weights.parent}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
