"""Fields judged by Drake where a planner goes: the configurations that field-only plans visit.

    python -m cdflow_drake.visited --plan-field cdflow --fields cdflow cdf sdf-points cdf-first-order \\
        --problems 1-2 --out results/visited-p2

A check of fixed configurations (``evaluate --mbm``: reference paths and perturbations of them) does not see the
errors a planner finds: a field-only planner drives to where the field reads free, so its paths gather where
the field reads free and Drake says contact. Here, for each MBM problem, the field-only reactive planner
(``--preset``, default ``field-robust``: no Drake query while planning) plans with ``--plan-field``; its
executed path, densified at ``--step`` rad, is judged by Drake (signed distance to the scene and the closest
robot body) and every field of ``--fields`` is evaluated on the same configurations.

Reported per field: the share of Drake-colliding visited configurations that the field reads free
(``C > 0``) and free at the margin (``C >= margin``: a step the planner accepts), per link group of the body
that Drake finds closest (link1..link6, then link7 + hand + fingers), and per band of Drake's distance; and
the field's value on those configurations (median, 95th percentile, and the 95th percentile per group: the
margin that a planner would need to keep 95 % of them out).

Written to ``--out``: ``visited.jsonl`` (one line per problem and field: the counts; a ``result_log.ResultLog``,
each line fsync'ed as it is written, so a rerun into the same ``--out`` runs only the missing lines),
``configurations/SET-INDEX.npz``
(the visited configurations ``q`` (N, 7) rad, Drake's ``distance`` (N,) m capped at 5 cm, the closest link
``group`` (N,), the plan's ``success``: data where planners go), ``visited.json`` (the summary) and
``visited.md`` (its tables).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

GROUP_NAMES = ("link1", "link2", "link3", "link4", "link5", "link6", "link7+hand")
"""The per-link groups of the link fields (``FieldResult.links`` columns) and of this report."""
BANDS_M = (-np.inf, -0.01, -0.002, 0.0, 0.005, 0.02, np.inf)
"""Edges of Drake's signed distance bands (m)."""
MARGINS = {"rad": 0.02, "m": 0.01}
"""The margin a planner keeps, per field unit (the reactive planner's default margin)."""
CAP_M = 0.05
"""Drake distances are queried up to this (m); farther ones read as this."""
LOG_KEY = ("set", "index", "field")
"""What identifies a line of ``visited.jsonl`` (a ``cdflow_drake.result_log.ResultLog``)."""
COUNT_KEYS = ("n", "col", "free", "free_margin", "agree", "groups", "bands", "col_values", "col_groups")
"""The keys of ``counts``: with the plan's ``success`` and the field's ``margin``, the rest of a line."""


def body_group(body: str) -> int:
    """The link group (index into ``GROUP_NAMES``) of a Panda body name; -1 for none."""
    for k in range(1, 7):
        if body == f"panda_link{k}":
            return k - 1
    return 6 if body in ("panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger") else -1


def visited_configurations(result, step: float = 0.01) -> np.ndarray:
    """(N, 7) the executed path of a ``PlanResult``, densified at ``step`` rad (largest joint change)."""
    from .oracle import densify

    path = np.asarray(result.path, dtype=np.float64).reshape(-1, 7)
    return densify(path, step)[0] if len(path) > 1 else path


def judge(oracle, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drake's signed distance (N,) m (capped at ``CAP_M``) robot vs scene and the closest body's group (N,)."""
    res = oracle.min_distance(q, max_distance=CAP_M)
    return res.distance, np.array([body_group(b) for b in res.robot_body], dtype=np.int64)


def counts(value: np.ndarray, distance: np.ndarray, group: np.ndarray, margin: float) -> dict:
    """Counts of one field's values (N,) on configurations with Drake ``distance`` (N,) and closest ``group``."""
    col = distance <= 0.0
    free, free_m = value > 0.0, value >= margin
    out = {
        "n": len(value),
        "col": int(col.sum()),
        "free": int((free & col).sum()),
        "free_margin": int((free_m & col).sum()),
        "agree": int((free == ~col).sum()),
        "groups": [
            [int((col & (group == g)).sum()), int((free_m & col & (group == g)).sum())] for g in range(len(GROUP_NAMES))
        ],
        "bands": [],
        "col_values": [round(float(v), 6) for v in value[col]],
        "col_groups": [int(g) for g in group[col]],
    }
    for lo, hi in itertools.pairwise(BANDS_M):
        m = (distance > lo) & (distance <= hi)
        out["bands"].append([int(m.sum()), int((free & m).sum()), int((free_m & m).sum())])
    return out


def summarise(rows: list[dict]) -> dict:
    """Per-field totals of ``counts`` rows: rates and the per-group and per-band tables."""
    a = {k: sum(r[k] for r in rows) for k in ("n", "col", "free", "free_margin", "agree")}
    col = max(a["col"], 1)
    groups = np.sum([r["groups"] for r in rows], axis=0) if rows else np.zeros((len(GROUP_NAMES), 2), int)
    bands = np.sum([r["bands"] for r in rows], axis=0) if rows else np.zeros((len(BANDS_M) - 1, 3), int)
    values = np.array([v for r in rows for v in r["col_values"]], dtype=np.float64)
    vgroups = np.array([g for r in rows for g in r["col_groups"]], dtype=np.int64)

    def q(x: np.ndarray, p: float) -> float | None:
        return float(np.quantile(x, p)) if len(x) else None

    return {
        "configurations": a["n"],
        "colliding_value_median": q(values, 0.5),
        "colliding_value_q95": q(values, 0.95),
        "colliding_value_q95_by_group": {n: q(values[vgroups == g], 0.95) for g, n in enumerate(GROUP_NAMES)},
        "colliding": a["col"],
        "false_free": a["free"] / col,
        "false_free_at_margin": a["free_margin"] / col,
        "sign_agreement": a["agree"] / max(a["n"], 1),
        "by_group": {
            name: {"colliding": int(c), "free_at_margin": int(f)} for name, (c, f) in zip(GROUP_NAMES, groups)
        },
        "by_band": [
            {"band_m": [float(lo), float(hi)], "n": int(n), "free": int(f), "free_at_margin": int(fm)}
            for (lo, hi), (n, f, fm) in zip(itertools.pairwise(BANDS_M), bands)
        ],
    }


def _band_label(lo: float, hi: float) -> str:
    def mm(x):
        return "-inf" if x == -np.inf else ("inf" if x == np.inf else f"{1000 * x:+g}")

    return f"({mm(lo)}, {mm(hi)}] mm"


def _table(title: str, header: list[str], rows: list[list[str]]) -> list[str]:
    """Markdown lines: a blank line, ``title``, and the table."""
    return ["", title, "", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)] + [
        "| " + " | ".join(r) + " |" for r in rows
    ]


def markdown(summary: dict, plan_field: str, preset: str) -> str:
    """The summary as markdown tables."""
    fields = summary["fields"]

    def num(x) -> str:
        return "-" if x is None else f"{x:+.4f}"

    bands = next(iter(fields.values()))["by_band"] if fields else []
    lines = [
        f"Visited configurations of the `{preset}` planner with `{plan_field}`: "
        f"{summary['problems']} problems, {summary['successes']} successes."
    ]
    lines += _table(
        "Drake-colliding visited configurations the field reads free:",
        ["field", "configurations", "Drake-colliding", "read free (C > 0)", "free at margin", "sign agreement"],
        [
            [
                f,
                str(s["configurations"]),
                str(s["colliding"]),
                f"{100 * s['false_free']:.1f} %",
                f"{100 * s['false_free_at_margin']:.1f} % (margin {s['margin']:g})",
                f"{100 * s['sign_agreement']:.1f} %",
            ]
            for f, s in fields.items()
        ],
    )
    lines += _table(
        "The field's value on Drake-colliding configurations (median / 95th percentile, field units):",
        ["field", "median", "95th percentile", *GROUP_NAMES],
        [
            [
                f,
                num(s["colliding_value_median"]),
                num(s["colliding_value_q95"]),
                *(num(s["colliding_value_q95_by_group"][n]) for n in GROUP_NAMES),
            ]
            for f, s in fields.items()
        ],
    )
    lines += _table(
        "Free at the margin among Drake-colliding configurations, by the closest link group:",
        ["field", *GROUP_NAMES],
        [
            [f, *(f"{s['by_group'][n]['free_at_margin']}/{s['by_group'][n]['colliding']}" for n in GROUP_NAMES)]
            for f, s in fields.items()
        ],
    )
    lines += _table(
        "Read free (C > 0) per band of Drake's signed distance (count free / configurations):",
        ["field", *(_band_label(*b["band_m"]) for b in bands)],
        [[f, *(f"{b['free']}/{b['n']}" for b in s["by_band"])] for f, s in fields.items()],
    )
    return "\n".join(lines) + "\n"


def run(
    sets: list[str],
    problems: list[int],
    fields: list[str],
    out: Path,
    plan_field: str = "cdflow",
    preset: str = "field-robust",
    solver: str = "osqp",
    step: float = 0.01,
    time_limit: float = 60.0,
    progress: bool = True,
) -> dict:
    """Plan each problem with ``plan_field``, judge the visited configurations by Drake and every field.

    Returns ``{"problems", "successes", "fields": {field: summarise(...)}}`` and writes ``out`` (module doc).
    """
    from tqdm import tqdm

    import motionbenchmaker_data as mbm

    from .fields import Scene
    from .fields.registry import make_field
    from .limits import MBM
    from .oracle import DrakeOracle
    from .planners import plan
    from .planners.reactive import REACTIVE_PRESETS
    from .result_log import ResultLog

    if preset not in REACTIVE_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(REACTIVE_PRESETS)}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "configurations").mkdir(exist_ok=True)
    log = ResultLog(out / "visited.jsonl", LOG_KEY, (*LOG_KEY, "success", "margin", *COUNT_KEYS))
    done = log.load()  # a last line cut short by a killed run is dropped: that problem runs again
    units = [(s, i) for s in sets for i in problems if any((s, i, f) not in done for f in fields)]
    with log:
        for set_name, index in tqdm(units, desc="visited", unit="problem", disable=not progress):
            problem = mbm.load_problem(set_name, index)
            scene = Scene.from_problem(problem)
            oracle = DrakeOracle.for_problem(problem, limits=MBM)
            npz = out / "configurations" / f"{set_name}-{index}.npz"
            if npz.is_file():
                saved = np.load(npz)
                q, dist, group, success = saved["q"], saved["distance"], saved["group"], bool(saved["success"])
            else:
                t0 = time.perf_counter()
                res = plan(
                    problem,
                    make_field(plan_field, scene),
                    solver=solver,
                    planner="reactive",
                    oracle=oracle,
                    time_limit_s=time_limit,
                    **REACTIVE_PRESETS[preset],
                )
                q = visited_configurations(res, step)
                dist, group = judge(oracle, q)
                success = bool(res.success)
                np.savez_compressed(
                    npz, q=q, distance=dist, group=group, success=success, plan_time_s=time.perf_counter() - t0
                )
            for name in fields:
                if (set_name, index, name) in done:
                    continue
                field = make_field(name, scene)
                margin = MARGINS[field.units]
                row = {
                    "set": set_name,
                    "index": index,
                    "field": name,
                    "success": success,
                    "margin": margin,
                    **counts(field.evaluate(q).value, dist, group, margin),
                }
                log.write(row)
    rows = [log.rows[(s, i, f)] for s in sets for i in problems for f in fields]
    return {
        "problems": len(sets) * len(problems),
        "successes": sum(r["success"] for r in rows if r["field"] == fields[0]),
        "fields": {
            f: {
                **summarise([r for r in rows if r["field"] == f]),
                "margin": next(r["margin"] for r in rows if r["field"] == f),
            }
            for f in fields
        },
    }


def make_parser() -> argparse.ArgumentParser:
    from .fields.registry import FIELD_NAMES

    ap = argparse.ArgumentParser(
        prog="python -m cdflow_drake.visited", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--plan-field", default="cdflow", help="the field the planner plans with (default cdflow)")
    ap.add_argument(
        "--fields",
        nargs="+",
        default=["cdflow", "cdf", "sdf-points", "cdf-first-order"],
        help=f"fields judged on the visited configurations ({', '.join(FIELD_NAMES)})",
    )
    ap.add_argument("--preset", default="field-robust", help="reactive preset (default field-robust)")
    ap.add_argument("--solver", default="osqp", help="step solver (default osqp)")
    ap.add_argument("--sets", nargs="+", default=None, help="MBM sets (default: all 10)")
    ap.add_argument("--problems", default="1-2", help="problem indices per set, e.g. 1-2 or 1,5 (default 1-2)")
    ap.add_argument("--step", type=float, default=0.01, help="densification of the executed path, rad")
    ap.add_argument("--limit-time", type=float, default=60.0, help="wall-time limit per plan, s (default 60)")
    ap.add_argument("--out", type=Path, default=Path("results/visited"), help="output folder")
    ap.add_argument("--weights", nargs="+", default=[], metavar="NET=PATH",
                    help="other weights than the shipped ones (cdflow=PATH), or LABEL=PATH: a field named LABEL with "
                         "those weights beside the shipped ones, to plan with or judge (e.g. cdflow-new=RUN/cdflow.pt)")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    import motionbenchmaker_data as mbm

    from .fields.registry import check_field_name, use_weights

    args = make_parser().parse_args(argv)
    try:
        use_weights(args.weights)
        for name in [args.plan_field, *args.fields]:
            check_field_name(name)
        sets = (
            mbm.list_sets() if args.sets is None else [s if s in mbm.list_sets() else f"{s}_panda" for s in args.sets]
        )
        unknown = sorted(set(sets) - set(mbm.list_sets()))
        if unknown:
            raise ValueError(f"unknown MBM sets {unknown}; choose from {mbm.list_sets()}")
        problems = mbm.parse_indices(args.problems, mbm.list_indices(sets[0]))
        summary = run(
            sets,
            problems,
            args.fields,
            args.out,
            args.plan_field,
            args.preset,
            args.solver,
            args.step,
            args.limit_time,
            progress=not args.no_progress,
        )
    except (ValueError, mbm.MBMDataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    (args.out / "visited.json").write_text(json.dumps(summary, indent=1) + "\n")
    md = markdown(summary, args.plan_field, args.preset)
    (args.out / "visited.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
