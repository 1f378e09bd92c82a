"""What the cuts that the profile points to would save, measured on the same plan (``research.tools.profile --cuts``).

Each cut is measured, not assumed, and given as a share of the unprofiled plan's wall time:

1. ``qp_calls``: the plan's own QPs, recorded as the reactive planner passes them to CasADi's ``conic`` (with
   their CasADi times), replayed through OSQP's own Python object set up once and then updated
   (``update(q, l, u, Ax)`` and a warm start) with the same settings; saving = CasADi - OSQP, in total. The
   answers are compared.
2. ``assembly``: the per-step rebuild of the QP data (row lists, zero-padded matrices, bounds, argument dicts)
   that preallocated arrays updated in place would avoid: at most the profile's ``build`` share.
3. ``drake_gate``: the safety filter's exact rows (``pair_distances``) recorded during a rerun of the plan with
   the field value at each queried configuration; a gate "query Drake only where the field is below the largest
   value at which Drake found a pair within the activation distance" skips the calls above it; saving = their
   measured time. The threshold is fitted on this plan (optimistic), so the saving is also given with 0.1 rad
   of slack.
4. ``field_batching``: the value call ``ev(q)`` a per-link field repeats at every step next to ``ev.links(q)``
   (whose minimum is the value), and the per-configuration cost of batched calls (B = 1, 2, 4, 8): the points
   of a step's segment evaluated in one call instead of one call each.
"""

from __future__ import annotations

import time

import numpy as np

SLACK_RAD = 0.1


def _median_us(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(ts))


class RecordingQP:
    """Stands in for a planner's CasADi QP function: calls it, and records each call's arguments and seconds."""

    def __init__(self, qp) -> None:
        self.qp = qp
        self.calls: list[tuple[dict, float, np.ndarray]] = []  # (arguments, seconds, answer x)

    def __call__(self, **kw):
        t0 = time.perf_counter()
        out = self.qp(**kw)
        secs = time.perf_counter() - t0
        self.calls.append(
            (
                {k: np.array(v, dtype=np.float64) for k, v in kw.items()},
                secs,
                np.asarray(out["x"], dtype=np.float64).reshape(-1),
            )
        )
        return out

    def stats(self) -> dict:
        return self.qp.stats()


def replay_osqp(calls: list[tuple[dict, float, np.ndarray]]) -> dict:
    """The recorded QPs (``h, g, a, lba, uba, lbx, ubx, x0``) again, by OSQP's own object set up once and then
    updated (``update(q, l, u, Ax)``, warm-started at ``x0``), with the planner's settings; against the recorded
    CasADi times. Returns seconds in total, the median per solve (us) and the largest difference in ``u`` from
    CasADi's answers where both solved (rad/s)."""
    import osqp
    from scipy import sparse

    kw0 = calls[0][0]
    n = len(kw0["lba"])
    inf = 1e30
    indptr = np.arange(0, 7 * (n + 1) + 1, n + 1)  # CSC of [A; I], every entry of A stored
    indices = np.concatenate([np.r_[np.arange(n), n + j] for j in range(7)])

    def parts(kw):
        A = np.asarray(kw["a"]).reshape(n, 7)
        Ax = np.concatenate([np.r_[A[:, j], 1.0] for j in range(7)])
        lo = np.r_[np.maximum(np.asarray(kw["lba"]).reshape(n), -inf), np.asarray(kw["lbx"]).reshape(7)]
        hi = np.r_[np.minimum(np.broadcast_to(kw["uba"], n), inf), np.asarray(kw["ubx"]).reshape(7)]
        return Ax, lo, hi, np.asarray(kw["g"]).reshape(7)

    Ax, lo, hi, g = parts(kw0)
    P = sparse.triu(sparse.csc_matrix(np.asarray(kw0["h"]).reshape(7, 7)), format="csc")
    prob = osqp.OSQP()
    prob.setup(
        P,
        g,
        sparse.csc_matrix((Ax, indices, indptr), shape=(n + 7, 7)),
        lo,
        hi,
        verbose=False,
        eps_abs=1e-6,
        eps_rel=1e-6,
        max_iter=10000,
        polish=False,
        warm_starting=True,
    )
    ts, diffs = [], []
    for kw, _, x_casadi in calls:
        t0 = time.perf_counter()
        Ax, lo, hi, g = parts(kw)
        prob.update(q=g, l=lo, u=hi, Ax=Ax)
        prob.warm_start(x=np.asarray(kw["x0"]).reshape(7))
        res = prob.solve()
        ts.append(time.perf_counter() - t0)
        if res.info.status_val == 1 and np.all(np.isfinite(x_casadi)):  # OSQP_SOLVED
            diffs.append(float(np.max(np.abs(np.asarray(res.x) - x_casadi))))
    ts = np.asarray(ts)
    casadi = np.asarray([s for _, s, _ in calls])
    return {
        "n_solves": len(calls),
        "casadi_s": float(casadi.sum()),
        "osqp_s": float(ts.sum()),
        "casadi_median_us": 1e6 * float(np.median(casadi)),
        "osqp_median_us": 1e6 * float(np.median(ts)),
        "max_abs_diff_u": max(diffs, default=float("nan")),
        "n_compared": len(diffs),
    }


class RecordingOracle:
    """A ``DrakeOracle`` that records each ``pair_distances`` / ``in_collision`` call (configurations, pairs, s)."""

    def __init__(self, oracle) -> None:
        self._oracle = oracle
        self.pairs: list[tuple[np.ndarray, int, float]] = []
        self.collisions: list[tuple[np.ndarray, float]] = []

    def __getattr__(self, name):
        return getattr(self._oracle, name)

    def pair_distances(self, q, max_distance, include_self=True, keep=None):
        t0 = time.perf_counter()
        d, g = self._oracle.pair_distances(q, max_distance, include_self=include_self, keep=keep)
        self.pairs.append((np.asarray(q, dtype=np.float64).reshape(7), len(d), time.perf_counter() - t0))
        return d, g

    def in_collision(self, q):
        t0 = time.perf_counter()
        out = self._oracle.in_collision(q)
        self.collisions.append((np.asarray(q, dtype=np.float64).reshape(-1, 7), time.perf_counter() - t0))
        return out


def record_plan(problem, field, oracle, solver: str = "osqp") -> dict:
    """Rerun the robust reactive plan with a recording oracle and (where the planner exposes it) a recording QP."""
    from cdflow_drake.planners import REACTIVE_PRESETS, ReactivePlanner

    rec = RecordingOracle(oracle)
    planner = ReactivePlanner(field, solver, **REACTIVE_PRESETS["robust"])
    step = getattr(planner, "_step", None)
    qp = RecordingQP(step.qp) if step is not None and hasattr(step, "qp") else None
    if qp is not None:
        step.qp = qp
    t0 = time.perf_counter()
    res = planner.plan(
        np.asarray(problem.start, dtype=np.float64), np.asarray(problem.goal, dtype=np.float64), oracle=rec
    )
    return {"result": res, "wall_s": time.perf_counter() - t0, "oracle": rec, "qp": qp}


def drake_gate(rec: RecordingOracle, field, wall: float) -> dict:
    """What a field gate on the exact rows would have skipped in the recorded plan (seconds, shares of ``wall``)."""
    if not rec.pairs:
        return {"n_pair_calls": 0, "share": 0.0, "share_slack": 0.0}
    qs = np.stack([q for q, _, _ in rec.pairs])
    n = np.array([k for _, k, _ in rec.pairs])
    secs = np.array([s for _, _, s in rec.pairs])
    c = field.evaluate(qs).value
    gate = float(np.max(c[n > 0])) if np.any(n > 0) else float(np.min(c))
    seg_s = np.array([s for _, s in rec.collisions])
    seg_c = np.array([float(np.min(field.evaluate(q).value)) for q, _ in rec.collisions])
    out = {
        "n_pair_calls": len(n),
        "pair_calls_s": float(secs.sum()),
        "empty_fraction": float(np.mean(n == 0)),
        "gate_rad": gate,
        "in_collision_calls": len(seg_s),
        "in_collision_s": float(seg_s.sum()),
    }
    for tag, thr in (("", gate), ("_slack", gate + SLACK_RAD)):
        skip = c > thr
        out[f"skipped_calls{tag}"] = int(skip.sum())
        out[f"skipped_s{tag}"] = float(secs[skip].sum())
        out[f"share{tag}"] = float(secs[skip].sum() / wall)
        out[f"segment_skipped_s{tag}"] = float(seg_s[seg_c > thr].sum()) if len(seg_s) else 0.0
    return out


def field_batching(field, q0: np.ndarray, batches=(1, 2, 4, 8), repeats: int = 50, seed: int = 0) -> dict:
    """Median us per call of ``evaluate`` (and ``per_link``) at each batch size, configurations near ``q0``."""
    rng = np.random.default_rng(seed)
    out = {"value_us": {}, "links_us": {}}
    per_link = bool(getattr(field, "has_per_link", False))
    for b in batches:
        qs = [q0 + rng.normal(0.0, 0.05, (b, 7)) for _ in range(8)]
        i = iter(range(10**9))
        out["value_us"][b] = _median_us(lambda qs=qs, i=i: field.evaluate(qs[next(i) % 8]), repeats)
        if per_link:
            out["links_us"][b] = _median_us(lambda qs=qs, i=i: field.evaluate(qs[next(i) % 8], per_link=True), repeats)
    return out


def measure_cuts(problem, field, oracle, robust_profile, solver: str = "osqp") -> dict:
    """Every cut's measured saving, as a share of the recorded rerun's wall time (the unprofiled robust plan)."""
    run = record_plan(problem, field, oracle, solver)
    wall = run["wall_s"]
    cuts: dict = {"wall_s": wall, "success": bool(run["result"].success)}
    if run["qp"] is not None and run["qp"].calls and solver == "osqp":
        qp = replay_osqp(run["qp"].calls)
        cuts["qp_calls"] = {**qp, "share": max(0.0, qp["casadi_s"] - qp["osqp_s"]) / wall}
    total = robust_profile.profile_total_s
    cuts["assembly"] = {"share": robust_profile.categories_s["build"] / total if total else 0.0}
    cuts["drake_gate"] = drake_gate(run["oracle"], field, wall)
    batch = field_batching(field, np.asarray(problem.start, dtype=np.float64))
    calls = robust_profile.calls
    n_value = calls["FieldEvaluator.__call__"]["calls"] if getattr(field, "has_per_link", False) else 0
    v1 = batch["value_us"][1]
    cuts["merge_value_call"] = {"share": n_value * v1 * 1e-6 / wall, "n_value_calls": n_value, "value_us": v1}
    cuts["field_batching"] = batch
    return cuts


def cuts_markdown(cuts: dict) -> str:
    """The cuts as a table: what is cut, what was measured, the share of the plan's wall time it saves."""
    g, m, b = cuts["drake_gate"], cuts["merge_value_call"], cuts["field_batching"]
    links = b["links_us"] or b["value_us"]
    per = {k: v / k for k, v in links.items()}
    lines = [
        f"Cuts measured on a rerun of the robust reactive plan ({cuts['wall_s']:.2f} s, "
        f"{'success' if cuts['success'] else 'failed'}): the share of its wall time each would save.",
        "",
        "| cut | measured | saves |",
        "|---|---|---:|",
    ]
    q = cuts.get("qp_calls")
    if q:
        lines.append(
            f"| solver object built once and updated (OSQP's own object: `update` + warm start, not CasADi's "
            f"`conic` call) | the plan's {q['n_solves']} QPs replayed: {1e3 * q['casadi_s']:.0f} ms by CasADi, "
            f"{1e3 * q['osqp_s']:.0f} ms by OSQP (median {q['casadi_median_us']:.0f} vs {q['osqp_median_us']:.0f} us); "
            f"answers agree to {q['max_abs_diff_u']:.1e} rad/s | {100 * q['share']:.1f} % |"
        )
    else:
        lines.append("| solver object built once and updated | not measured (no recorded OSQP step QP) | - |")
    lines += [
        f"| no per-step reallocations (QP data preallocated, updated in place) | the profile's QP/NLP build "
        f"category (row lists, zero-padded matrices, bound vectors, argument dicts per step) | at most "
        f"{100 * cuts['assembly']['share']:.1f} % |",
        f"| Drake rows only where the field says contact is near (c <= {g.get('gate_rad', float('nan')):.3f} rad) | "
        f"{g.get('skipped_calls', 0)} of {g.get('n_pair_calls', 0)} exact-row queries skipped "
        f"({1e3 * g.get('skipped_s', 0.0):.0f} of {1e3 * g.get('pair_calls_s', 0.0):.0f} ms; "
        f"{100 * g.get('empty_fraction', 0.0):.0f} % found no pair); {SLACK_RAD} rad safer gate: "
        f"{g.get('skipped_calls_slack', 0)} calls, {100 * g.get('share_slack', 0.0):.1f} % | {100 * g['share']:.1f} % |",
        f"| one field call per step (the per-link call's minimum is the value) | {m['n_value_calls']} value calls x "
        f"{m['value_us']:.0f} us | {100 * m['share']:.1f} % |",
        "| batched field calls along a step's segment | us per configuration at batch size "
        + ", ".join(f"{k}: {v:.0f}" for k, v in per.items())
        + f" | {100 * (1 - per[max(per)] / per[1]):.0f} % of each extra point's cost |",
    ]
    return "\n".join(lines) + "\n"
