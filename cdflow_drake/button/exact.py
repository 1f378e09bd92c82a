"""Where the exact CDF's projection lands: Algorithm 1 from the start, over the button's surface points.

An exact CDF has a unit gradient pointing from the nearest contact configuration ``q*``, so the Newton projection
(``projection.run_trial``) goes straight to ``q*``: in one step, or in ``ceil(d* / max_step)`` steps under a step
cap (every point of the segment to ``q*`` has ``q*`` as a nearest contact).
"""

from __future__ import annotations

import math

import numpy as np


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
