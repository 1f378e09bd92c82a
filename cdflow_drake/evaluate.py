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
import datetime
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .fields.base import DEFAULT_DENSITY
from .scene import SAMPLING_METHODS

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
    from .torch_robot import default_panda

    robot = robot or default_panda(torch.float64)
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


BANDS = (-1.0, -0.1, -0.02, 0.0, 0.02, 0.1, 0.3, 1.0)
"""Edges of the distance bands (rad) of the held-out per-link metrics."""
MARGIN = 0.02  # rad: the planners' constraint margin for configuration-space fields


def evaluate_pool(net, held: dict, n: int = 20000, seed: int = 0) -> dict:
    """Per-band metrics of a per-link network on held-out zero-set pairs (``sampling.pool`` test chunks).

    Held-out pairs come from other seeds than the training chunks: fresh configurations and continuous
    points. On the exact rows (label c_k known), per band of the label: count, MAE, bias (mean d - c_k) and
    sign accuracy; the share of colliding rows (c_k < 0) the head calls free at the planners' margin; over all
    rows, the share outside the label interval by more than 0.01 rad, each way. Plus ``robot_check``.
    """
    gen = torch.Generator().manual_seed(seed)
    m = len(held["q"])
    idx = torch.randperm(m, generator=gen)[: min(n, m)]
    b = {k: v[idx] for k, v in held.items()}
    dtype = next(net.parameters()).dtype
    q, p, grp = b["q"].to(dtype), b["p"].to(dtype), b["group"].long() - 1
    with torch.no_grad():
        d = net.group_distance(q, p, grp).double()
    lo, hi, ex = b["lo"].double(), b["hi"].double(), b["exact"].bool()
    out = {"pairs": len(d), "exact_pairs": int(ex.sum()),
           "over_interval": float((d > hi + 0.01).double().mean()),
           "under_interval": float((d < lo - 0.01).double().mean())}
    y = lo[ex]
    de = d[ex]
    out["inside_free_at_margin"] = float((de[y < 0] >= MARGIN).double().mean())
    out["sign_accuracy"] = float(((de > 0) == (y > 0)).double().mean())
    out["mae_band_0.3"] = float((de - y).abs()[y.abs() <= 0.3].mean())
    out["zero_level"] = zero_level_of(de, y)
    for a, c in itertools.pairwise(BANDS):
        sel = (y > a) & (y <= c)
        key = f"band[{a:+.2f},{c:+.2f}]"
        if sel.any():
            out[key] = {"n": int(sel.sum()), "mae": float((de - y)[sel].abs().mean()),
                        "bias": float((de - y)[sel].mean()), "sign": float(((de > 0) == (y > 0))[sel].double().mean())}
    with torch.no_grad():
        qq = b["q"][ex].to(dtype).requires_grad_(True)
        with torch.enable_grad():
            dd = net.group_distance(qq, b["p"][ex].to(dtype), grp[ex])
            (g,) = torch.autograd.grad(dd.sum(), qq)
    out["grad_cosine"] = float(torch.nn.functional.cosine_similarity(g.double(), b["y_g"][ex].double(), dim=1).mean())
    out.update(robot_check(net, b))
    return out


ZERO_BAND = 0.02
"""rad: the exact held-out labels |c_k| <= this define the zero set for ``zero_level_of``."""

ZERO_QUANTILE = 0.25
"""``zero_level_of``'s quantile of the head's error on the zero set: a projection onto this level reaches the true
zero set (or beyond) for about 1 - ZERO_QUANTILE of the pairs."""


def zero_level_of(d: torch.Tensor, y: torch.Tensor, quantile: float = ZERO_QUANTILE) -> float:
    """The ``quantile`` of the head's error d - c_k (rad) on held-out exact pairs within ``ZERO_BAND`` of the zero
    set: a level the head reaches only on or past the true zero set, for about 1 - quantile of the pairs
    (``SceneField.zero_level``; negative for a head that under-estimates)."""
    sel = y.abs() <= ZERO_BAND
    return float((d[sel] - y[sel]).quantile(quantile)) if sel.any() else 0.0


OFFSET_BAND = 0.05
"""rad: the exact held-out labels |c_k| <= this are the near-contact rows ``group_offsets_of`` calibrates on."""

OFFSET_QUANTILE = 0.9
"""``--offsets``' default quantile of a group's over-estimate near contact."""


def group_offsets_of(net, held: dict, quantile: float = OFFSET_QUANTILE) -> list[float]:
    """(7,) rad: per link group, the ``quantile`` of the raw head's error ``d - c_k`` on the held-out exact pairs
    within ``OFFSET_BAND`` of contact, floored at 0. Subtracted from ``c_k`` (the weights' ``group_offsets``), a
    group then over-estimates near contact on only about ``1 - quantile`` of its pairs.

    ``net`` may carry offsets already (``net.group_offsets``): they are added back, so recalibrating gives the
    same offsets (idempotent)."""
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"offset quantile must be in (0, 1), got {quantile}")
    dtype = next(net.parameters()).dtype
    grp = held["group"].long() - 1
    with torch.no_grad():
        d = net.group_distance(held["q"].to(dtype), held["p"].to(dtype), grp).double()
    old = torch.as_tensor(getattr(net, "group_offsets", np.zeros(0)), dtype=torch.float64)
    if len(old):
        d = d + old[grp]
    y, ex = held["lo"].double(), held["exact"].bool()
    out = []
    for g in range(7):
        sel = ex & (grp == g) & (y.abs() <= OFFSET_BAND)
        if int(sel.sum()) < 50:
            raise ValueError(f"group {g + 1} has {int(sel.sum())} held-out exact pairs within {OFFSET_BAND} rad of "
                             "contact; calibrating needs >= 50 (a larger pool: python -m cdflow_drake.sampling.pool)")
        out.append(max(0.0, float((d[sel] - y[sel]).quantile(quantile))))
    return out


def robot_check(net, pairs: dict, n: int = 20000) -> dict:
    """Whole-robot check of any network on pairs (q, p): the true signed distance of ``p`` to the whole robot
    at ``q`` (torch mirror of Drake's hull geometry) against the network's ``distance`` (min over links).

    Returns the share of colliding pairs (s < 0) the network calls free at the margin, and sign agreement.
    """
    from .torch_robot import default_panda

    robot = default_panda(torch.float64)
    q, p = pairs["q"][:n].double(), pairs["p"][:n].double()
    with torch.no_grad():
        s = _robot_sd(robot, q, p)
        dtype = next(net.parameters()).dtype
        d = net.distance(q.to(dtype), p.to(dtype)).double()
    col = s < 0
    return {"robot_pairs": len(q), "robot_colliding": int(col.sum()),
            "robot_free_at_margin": float((d[col] >= MARGIN).double().mean()),
            "robot_sign_agreement": float(((d > 0) == (s > 0)).double().mean())}


def _robot_sd(robot, q, p):
    """Whole-robot (moving links) signed distance of one point per configuration, hull geometry, (N,)."""
    from .sampling.core import link_groups

    return robot.distance_and_grad(q, p, link_groups(robot)[0], geometry="hull")[0]


def mbm_configurations(problem, n_perturb: int = 4, sigma: float = 0.15, seed: int = 0, step: float = 0.1):
    """An MBM problem's reference path, interpolated at ``step`` rad (largest joint change), and ``n_perturb``
    Gaussian perturbations (``sigma`` rad) of each of its configurations, clipped to the MBM limits:
    ((N, 7), (N,) bool, True for the perturbed ones). Deterministic in (seed, set, index)."""
    from .limits import MBM
    from .oracle import densify

    path = problem.path if problem.path is not None else np.stack([problem.start, problem.goal])
    path = densify(np.asarray(path, dtype=np.float64), step)[0]
    rng = np.random.default_rng([seed, problem.index, sum(map(ord, problem.set_name))])
    pert = np.repeat(path, n_perturb, 0) + sigma * rng.normal(size=(len(path) * n_perturb, 7))
    Q = np.concatenate([path, MBM.clip(pert)])
    return Q, np.r_[np.zeros(len(path), bool), np.ones(len(pert), bool)]


def mbm_check(fields: dict, sets: list[str], problems: list[int], n_perturb: int = 4, sigma: float = 0.15,
              seed: int = 0, density: float = DEFAULT_DENSITY, margin: float = MARGIN, progress: bool = True,
              log: Path | None = None, sampling: str = "lattice") -> dict:
    """Fields judged by Drake on MBM configurations (``mbm_configurations``), every listed set and problem.

    Args:
        fields: label -> ``make(scene) -> SceneField``.
        log: a JSON-lines file of per-(problem, field) counts (a ``ResultLog``), appended (and fsync'ed) as each
            field of a problem finishes; the problems it already holds for every label are not run again (resume).

    Returns per label: ``colliding`` (robot vs scene, Drake), ``free_at_margin`` (share of the colliding
    configurations with C >= ``margin``: the planner would accept them), ``sign_agreement`` ((C > 0) equals
    Drake's free), ``false_alarm_1cm`` (share of the configurations with >= 1 cm clearance the field calls
    closer than the margin), and the same per set under ``by_set``.
    """
    from tqdm import tqdm

    import motionbenchmaker_data as mbm

    from .fields import Scene
    from .oracle import DrakeOracle
    from .result_log import ResultLog

    keys = ("n", "col", "miss", "agree", "clear", "alarm")
    # a damaged line or one cut off by a killed run is left out: that problem runs again
    rlog = None if log is None else ResultLog(log, ("set", "index", "field"), ("set", "index", "field", *keys))
    counts: dict[tuple[str, int, str], dict] = {} if rlog is None else dict(rlog.load())
    units = [(s, i) for s in sets for i in problems if any((s, i, f) not in counts for f in fields)]
    try:
        for set_name, index in tqdm(units, desc="mbm check", unit="problem", disable=not progress):
            problem = mbm.load_problem(set_name, index)
            Q, _ = mbm_configurations(problem, n_perturb, sigma, seed)
            dist = DrakeOracle.for_problem(problem).min_distance(Q, max_distance=0.05).distance
            scene = Scene.from_problem(problem, density=density, method=sampling)
            col, clear = dist <= 0, dist >= 0.01
            for label, make in fields.items():
                if (set_name, index, label) in counts:
                    continue
                C = make(scene).evaluate(Q).value
                r = {"set": set_name, "index": index, "field": label, "n": len(Q), "col": int(col.sum()),
                     "miss": int((C[col] >= margin).sum()), "agree": int(((C > 0) == ~col).sum()),
                     "clear": int(clear.sum()), "alarm": int((C[clear] < margin).sum())}
                counts[(set_name, index, label)] = r
                if rlog is not None:
                    rlog.write(r)
    finally:
        if rlog is not None:
            rlog.close()

    def summary(rows):
        a = {k: sum(r[k] for r in rows) for k in keys}
        return {"configurations": a["n"], "colliding": a["col"],
                "free_at_margin": a["miss"] / max(a["col"], 1), "sign_agreement": a["agree"] / max(a["n"], 1),
                "false_alarm_1cm": a["alarm"] / max(a["clear"], 1)}

    out = {}
    for label in fields:
        rows = [counts[(s, i, label)] for s in sets for i in problems]
        out[label] = summary(rows)
        out[label]["by_set"] = {s: summary([counts[(s, i, label)] for i in problems]) for s in sets}
    return out


def _field_makers(names: list[str], weights: dict[str, str]) -> dict:
    """label -> make(scene): shipped fields by name; ``LABEL=PATH`` weights files as extra labelled fields."""
    from .fields import LEARNED_WEIGHTS, make_field, register_weights
    from .fields.learned import make_learned_field

    makers = {}
    for name in names:
        path = weights.get(LEARNED_WEIGHTS[name]) if name in LEARNED_WEIGHTS else None
        makers[name] = (lambda scene, n=name, w=path: make_learned_field(n, scene, weights=w)) if path else (
            lambda scene, n=name: make_field(n, scene))
    for label, path in weights.items():
        if label in LEARNED_WEIGHTS.values():
            continue
        register_weights(label, path)  # the network kind is read from the file
        makers[label] = lambda scene, n=label: make_field(n, scene)
    return makers


def _parse_weights(items: list[str]) -> dict[str, str]:
    weights = {}
    for item in items:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise ValueError(f"bad --weights {item!r}: use NET=PATH (NET: cdf or cdflow) or LABEL=PATH")
        if not Path(path).is_file():
            raise FileNotFoundError(f"--weights {item}: no such file")
        weights[label] = path
    return weights


def mbm_markdown(res: dict, margin: float = MARGIN) -> str:
    """The MBM check as Markdown tables: all sets, then free@margin per set."""
    lines = ["| field | configurations | colliding | free at margin | sign agreement | false alarms (>= 1 cm) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for label, r in res.items():
        lines.append(f"| {label} | {r['configurations']} | {r['colliding']} | {100 * r['free_at_margin']:.1f} % | "
                     f"{100 * r['sign_agreement']:.1f} % | {100 * r['false_alarm_1cm']:.1f} % |")
    sets = list(next(iter(res.values()))["by_set"])
    lines += ["", f"Free at the {margin} rad margin, per set (share of the Drake-colliding configurations):", "",
              "| set | " + " | ".join(res) + " |", "| --- |" + " --- |" * len(res)]
    for s in sets:
        lines.append(f"| {s} | " + " | ".join(f"{100 * r['by_set'][s]['free_at_margin']:.1f} %" for r in res.values())
                     + " |")
    return "\n".join(lines) + "\n"


def _print_mbm(res: dict, margin: float) -> None:
    print(f"{'field':14s} {'configs':>8s} {'colliding':>9s} {'free@margin':>11s} {'sign agr.':>9s} {'alarm>=1cm':>10s}")
    for label, r in res.items():
        print(f"{label:14s} {r['configurations']:8d} {r['colliding']:9d} {100 * r['free_at_margin']:10.1f}% "
              f"{100 * r['sign_agreement']:8.1f}% {100 * r['false_alarm_1cm']:9.1f}%")
    print(f"(free@margin: share of Drake-colliding configurations (robot vs scene) with C >= {margin} rad, which a "
          "planner accepts; alarm: share of configurations with >= 1 cm clearance the field calls below the margin)")


def write_zero_level(path: Path, level: float, command: str, group_offsets: list[float] | None = None) -> None:
    """Store ``level`` (rad) as ``zero_level`` in the weights file at ``path`` (same network, new metadata) and in
    its model card (``.json``/``.md`` beside it, where they exist); with ``group_offsets`` ((7,) rad), those too
    (the loaded network subtracts them from its groups' values)."""
    from .models import link_net

    blob = torch.load(path, map_location="cpu", weights_only=True)
    cls = getattr(link_net, blob.get("class", ""), None)
    if cls is None:
        raise ValueError(f"{path} holds a {blob.get('class')!r} network; only per-link networks have a zero level")
    net, extra = cls.load_with_extra(path)
    meta = {"zero_level": float(level), "zero_level_command": command}
    if group_offsets is not None:
        if len(group_offsets) != 7 or not np.all(np.isfinite(group_offsets)):
            raise ValueError(f"group_offsets must be 7 finite values (rad), got {group_offsets}")
        meta.update(group_offsets=[float(v) for v in group_offsets], group_offsets_command=command)
    extra.update(meta)
    net.save(path, extra=extra)
    from .fields.learned import forget_loaded_networks

    forget_loaded_networks()  # loaded networks carry the old level
    card = path.with_suffix(".json")
    if card.is_file():
        from .train_io import model_card_markdown

        data = json.loads(card.read_text())
        data.update(meta)
        card.write_text(json.dumps(data, indent=2, default=str))
        path.with_suffix(".md").write_text(model_card_markdown(data))


def main(argv: list[str] | None = None) -> int:
    from .fields.learned import load_network, weights_kind
    from .train_io import load_batch, load_pool_tensors

    ap = argparse.ArgumentParser(prog="python -m cdflow_drake.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("data/default"), help="Algorithm 1 shards (the grid data)")
    ap.add_argument("--pool", type=Path, nargs="+", default=None,
                    help="zero-set pools (sampling.pool): held-out per-band metrics of per-link networks and the "
                         "whole-robot check of every network, on their test chunks joined")
    ap.add_argument("--mbm", action="store_true", help="judge the fields by Drake on MBM configurations")
    ap.add_argument("--sets", nargs="+", default=None, help="MBM sets (--mbm; default all)")
    ap.add_argument("--problems", default="1-80", help="MBM problem indices, e.g. 1-80 or 1,5,9 (--mbm)")
    ap.add_argument("--perturb", type=int, default=4, help="Gaussian perturbations per waypoint (--mbm)")
    ap.add_argument("--sigma", type=float, default=0.15, help="perturbation std, rad (--mbm)")
    ap.add_argument("--density", type=float, default=DEFAULT_DENSITY, help="scene points per m^2 (--mbm)")
    ap.add_argument("--sampling", choices=SAMPLING_METHODS, default="lattice",
                    help="scene points on the lattice (default) or random, the paper's sampler (--mbm)")
    ap.add_argument("--out", type=Path, default=None,
                    help="write the results as JSON here (--mbm: and per-problem counts, as they finish, beside it "
                         "as .jsonl)")
    ap.add_argument("--resume", action="store_true", help="--mbm: continue the check in --out's .jsonl")
    ap.add_argument("--calibrate", action="store_true",
                    help="with --pool: write each per-link network's held-out zero level (SceneField.zero_level, "
                         "on 20,000 or --n test pairs) into its weights file and model card")
    ap.add_argument("--offsets", type=float, default=None, metavar="QUANTILE",
                    help=f"with --calibrate: also write per-group offsets, each group's QUANTILE (e.g. "
                         f"{OFFSET_QUANTILE}) of its over-estimate within {OFFSET_BAND} rad of contact on all held-out "
                         "pairs, subtracted from its values when loaded (default: keep the weights' offsets)")
    ap.add_argument("--fields", nargs="+", default=None)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--weights", nargs="+", default=[], metavar="NET=PATH",
                    help="other weights than the shipped ones, e.g. cdflow=runs/cdflow/cdflow.pt (NET: cdf or "
                         "cdflow); any other LABEL=PATH adds that weights file as a field named LABEL")
    args = ap.parse_args(argv)
    t_run = time.perf_counter()
    torch.set_num_threads(args.threads)
    try:
        weights = _parse_weights(args.weights)
        if args.mbm:
            import motionbenchmaker_data as mbm
            from motionbenchmaker_data import parse_indices

            from .fields import FIELD_NAMES

            names = args.fields or ["none", "cdf", "cdflow"]
            bad = [f for f in names if f not in FIELD_NAMES]
            if bad:
                raise ValueError(f"unknown field(s) {bad}; valid: {', '.join(FIELD_NAMES)}")
            sets = args.sets or mbm.list_sets()
            unknown = [s for s in sets if s not in mbm.list_sets()]
            if unknown:
                raise ValueError(f"unknown set(s) {unknown}; installed: {', '.join(mbm.list_sets())}")
            available = sorted(set.intersection(*(set(mbm.list_indices(s)) for s in sets)))
            log = args.out.with_suffix(".jsonl") if args.out else None
            if log is not None and log.is_file() and not args.resume:
                raise ValueError(f"{log} exists: pass --resume to continue that check, or remove it to start over")
            res = mbm_check(_field_makers(names, weights), sets, parse_indices(args.problems, available), args.perturb,
                            args.sigma, density=args.density, progress=not args.no_progress, log=log,
                            sampling=args.sampling)
            _print_mbm(res, MARGIN)
            if args.out:
                from .provenance import run_metadata

                meta = run_metadata(["cdflow_drake.evaluate", *(sys.argv[1:] if argv is None else argv)])
                meta.update(end_time=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                            wall_s=time.perf_counter() - t_run)
                args.out.write_text(json.dumps({"args": vars(args) | {"out": str(args.out), "data": str(args.data),
                                                                    "pool": str(args.pool) if args.pool is None else " ".join(map(str, args.pool))}, "meta": meta,
                                                "results": res}, indent=1, default=str))
                args.out.with_suffix(".md").write_text(mbm_markdown(res))
                print(f"wrote {args.out} and {args.out.with_suffix('.md')}")
            return 0
        if args.pool:
            parts = [load_pool_tensors(d, "test") for d in args.pool]
            held = {k: torch.cat([h[k] for h in parts]) for k in parts[0] if all(k in h for h in parts)}
            rows = {}
            for label, path in {**{f: None for f in (args.fields or ["cdf", "cdflow"])}, **weights}.items():
                base = label if label in ("cdf", "cdflow") else weights_kind(path)
                net = load_network(base, path or weights.get(base))
                offsets = None
                if args.calibrate and args.offsets is not None and getattr(net, "per_link", False):
                    from .fields.learned import forget_loaded_networks, weights_path

                    offsets = group_offsets_of(net, held, args.offsets)
                    target = Path(path or weights.get(base) or weights_path(base))
                    cmd = " ".join(["python -m cdflow_drake.evaluate", *(argv or sys.argv[1:])])
                    write_zero_level(target, net.zero_level, cmd, offsets)  # the zero level is recomputed below
                    forget_loaded_networks()
                    net = load_network(base, path or weights.get(base))
                    print(f"{label}: group offsets {', '.join(f'{v:.4f}' for v in offsets)} rad written to {target}")
                n = max(args.n, 20000) if args.calibrate else args.n
                rows[label] = evaluate_pool(net, held, n=n) if getattr(net, "per_link", False) else \
                    robot_check(net, held, n=n)
                if args.calibrate and "zero_level" in rows[label]:
                    from .fields.learned import weights_path

                    target = Path(path or weights.get(base) or weights_path(base))
                    write_zero_level(target, rows[label]["zero_level"], " ".join(["python -m cdflow_drake.evaluate",
                                                                                  *(argv or sys.argv[1:])]), offsets)
                    print(f"{label}: zero level {rows[label]['zero_level']:+.4f} rad written to {target}")
            print(json.dumps(rows, indent=1))
            if args.out:
                args.out.write_text(json.dumps(rows, indent=1))
            return 0
        from .fields import LEARNED_WEIGHTS

        valid = ("sdf", *LEARNED_WEIGHTS)
        fields = args.fields or list(valid)
        bad = [f for f in fields if f not in valid]
        if bad:
            raise ValueError(f"unknown field(s) {bad}; valid: {', '.join(valid)}")
        held = load_batch(args.data, "test")
        rows = {}
        for f in fields:
            base = LEARNED_WEIGHTS.get(f)
            net = None if base is None else load_network(base, weights.get(base))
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
