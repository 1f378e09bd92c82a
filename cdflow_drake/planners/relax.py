"""Conflicting field rows relaxed together, not dropped.

Near a narrow passage two link groups can both sit below the margin with gradients that point apart (the
hand against a shelf's floor, link 6 against its top): no velocity in the box meets every row, and the step is
infeasible. Dropping the other groups' rows then lets them sink while the minimising group is lifted; on MBM with
the ``field`` preset the scene minimum then alternates between two groups and walks into the obstacle within a
few dozen steps.

``joint_shortfall`` instead finds the least uniform shortfall ``delta >= 0`` (field units) such that
``A u >= b - delta`` has a solution in the box: one small LP (HiGHS, 8 variables). The step is then solved with
every row lowered by ``delta`` (plus ``SLACK``): it keeps the goal objective and loses the same amount on every
row, so that no group is pushed in to lift another where no direction lifts them all.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

SLACK = 1e-4
"""Extra lowering beyond the LP's shortfall (field units), so that the QP meets the rows strictly."""


def joint_shortfall(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float | None:
    """``min delta`` s.t. ``A u + delta >= b``, ``lb <= u <= ub``, ``delta >= 0``.

    Args:
        A: (k, n) rows on the velocity. b: (k,) their right-hand sides. lb, ub: (n,) the box.
    Returns:
        The shortfall (0 when the rows are feasible), or None if the LP failed (e.g. NaN rows).
    """
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if A.ndim != 2 or b.shape != (A.shape[0],) or not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        return None
    k, n = A.shape
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    # -(A u + delta) <= -b
    a_ub = -np.hstack([A, np.ones((k, 1))])
    bounds = [(float(lo), float(hi)) for lo, hi in zip(lb, ub, strict=True)] + [(0.0, None)]
    res = linprog(cost, A_ub=a_ub, b_ub=-b, bounds=bounds, method="highs")
    if res.status != 0:
        return None
    return max(0.0, float(res.x[-1]))
