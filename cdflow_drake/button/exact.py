"""Where the exact CDF's projection lands: Algorithm 1 from the start, over the button's surface points.

An exact CDF has a unit gradient pointing from the nearest contact configuration ``q*``, so the Newton projection
(``projection.run_trial``) goes straight to ``q*``: in one step, or in ``ceil(d* / max_step)`` steps under a step
cap (every point of the segment to ``q*`` has ``q*`` as a nearest contact).

``exact_trial`` measures one placement (the exact CDF's ``q*`` judged by Drake, beside one Newton step of learned
fields); ``cdflow_drake.metrics.exact_reference_stats`` tabulates such rows per placement category
(``benchmarks.button_exact`` is the command).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from .placements import HOME_Q, button_scene

EXACT_KEYS = ("trial", "category", "d_exact", "contact_mm_exact", "self_collision_exact", "time_s")
"""The keys of every ``exact_trial`` row (the learned fields add theirs)."""


def exact_projection(robot, q0: np.ndarray, points: np.ndarray, n_global: int = 4, seed: int = 0):
    """The exact CDF at ``q0`` (7,) over the (M, 3) ``points``: ``(d*, q*)`` (rad, (7,)); (nan, None) if Algorithm 1
    finds no contact configuration (every link group out of reach).

    ``robot``: a ``TorchPanda`` (the torch mirror of the Drake geometry); the datasheet joint limits, joint 1 not
    periodic; ``n_global`` global seeds per link group, ``seed`` its random seed
    (``sampling.core.adaptive_refinement_sampling``).
    """
    from cdflow_drake.limits import DATASHEET
    from cdflow_drake.sampling.core import adaptive_refinement_sampling

    q = np.repeat(np.asarray(q0, dtype=np.float64).reshape(1, 7), len(points), axis=0)
    r = adaptive_refinement_sampling(
        robot, q, points, n_global=n_global, limits=DATASHEET, periodic_q1=False, seed=seed
    )
    if not np.isfinite(r.d_min).any():
        return math.nan, None
    i = int(np.nanargmin(r.d_min))
    d = np.where(r.mask[i], np.linalg.norm(r.qp[i] - q[i], axis=1), np.inf)
    return float(r.d_min[i]), r.qp[i][int(np.argmin(d))].copy()


def exact_trial(
    robot,
    placement: dict,
    fields: Sequence[str] = (),
    n_points: int = 32,
    n_global: int = 4,
    seed: int = 0,
    contact_tol: float = 0.005,
    max_step: float = 1.5,
) -> dict:
    """One placement from ``HOME_Q``: the exact CDF (``exact_projection`` over the button's ``n_points`` surface
    points) and, for each learned field of ``fields``, its first step.

    Drake judges ``q*`` as it judges a trial: its distance to the button (``contact_mm_exact``, mm; contact is
    <= ``contact_tol`` m) and self-collision. A learned field's step is ``projection.run_trial`` cut at one step
    (its Newton projection capped at ``max_step`` rad, aimed at the field's zero level, Drake's contact check):
    ``{name}_start`` (its value at the start, rad), ``{name}_step1_mm`` (Drake's distance to the button where the
    step lands) and ``{name}_step1_contact`` (a one-step success). The row has ``EXACT_KEYS`` and those.
    """
    from cdflow_drake.fields import make_field
    from cdflow_drake.oracle import DrakeOracle

    from .projection import robot_alone, run_trial

    t0 = time.perf_counter()
    scene = button_scene(np.asarray(placement["center"]), n_points)
    oracle = DrakeOracle(scene.obstacles)
    alone = robot_alone()
    d, qs = exact_projection(robot, HOME_Q, np.asarray(scene.points), n_global, seed)
    row = {"trial": int(placement["trial"]), "category": placement["category"], "d_exact": d}
    if qs is None:
        row.update(contact_mm_exact=None, self_collision_exact=None)
    else:
        row["contact_mm_exact"] = 1000.0 * float(oracle.min_distance(qs, max_distance=1.0).distance[0])
        row["self_collision_exact"] = bool(alone.in_collision(qs)[0])
    row["time_s"] = time.perf_counter() - t0
    for name in fields:
        field = make_field(name, scene)
        one = run_trial(
            field,
            oracle,
            alone,
            HOME_Q,
            contact_tol=contact_tol,
            time_limit=math.inf,
            max_steps=1,
            max_step=max_step,
            zero_level=field.zero_level,
        )
        row[f"{name}_start"] = one["final_field_value"]
        row[f"{name}_step1_mm"] = 1000.0 * one["contact_distance_m"]
        row[f"{name}_step1_contact"] = bool(one["success"])
    return row
