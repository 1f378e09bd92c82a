"""A Drake safety filter for the reactive planner: exact geometry as a last line of defence.

A learned field is a few millimetres to centimetres wrong near contact (the held-out band MAE is ~0.05 rad),
so a step that the field calls safe can enter an obstacle. The filter keeps the executed path collision-free
under Drake's exact geometry, the same geometry the dense check judges by:

1. **Rows** (a row provider, ``planners.rows``): every geometry pair (robot vs scene, robot vs itself) closer
   than ``activation`` (m) gives the step a linearised row ``d_i(q) + grad d_i(q) . u dt >= m_s`` (``grad d_i`` from the witness points'
   Jacobians, as the ``sdf`` field), the ``max_rows`` closest pairs at most: one row per pair, not only the
   closest, because in tight spots (a hand between two cage bars) a single row sends the robot from one
   obstacle into the next. After solving, the tentative next configuration is checked the same way and the
   pairs there that fall short are added (linearised about the tentative step) before one re-solve.
2. **Backtracking**: the segment ``q -> q + u dt`` is checked densely at the judge's own samples (``DENSE_STEP_RAD``,
   since 2026-12-18: at twice the judge's step, ``GUARD_STEP_RAD``, a 0.16 rad step of the robust preset's 0.08 s
   period passed the filter and collided under the judge on 1 of 800 MBM problems); while it
   collides, the step is halved (at most ``max_halvings`` times, then the robot stays where it is).

Since every accepted segment is checked, a path made with the filter is collision-free by construction
(the benchmark's dense check still runs and still judges). The field keeps guiding the robot; the filter only
acts near contact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .refine import segment_free
from .result import DENSE_STEP_RAD
from .rows import Rows, StepContext, rows_from


@dataclass
class SafetyFilter:
    """Exact-geometry rows and segment checks from a ``DrakeOracle``.

    Attributes:
        oracle: the scene's ``DrakeOracle`` (``min_distance`` and ``in_collision``).
        margin: required exact clearance away from the goal, m (shrinks to 0 near the goal like the field margin).
        activation: rows are added only when the exact distance is below this, m.
        max_rows: at most this many exact rows (closest pairs) at ``q``, and as many again at the tentative next
            configuration (None: every pair within ``activation``).
        max_halvings: step halvings while the segment collides.
    """

    oracle: object
    margin: float = 0.005
    activation: float = 0.05
    max_rows: int | None = 8
    max_halvings: int = 6

    def __post_init__(self) -> None:
        if not (hasattr(self.oracle, "min_distance") and hasattr(self.oracle, "in_collision")):
            raise ValueError(
                "the safety filter needs a DrakeOracle (min_distance, in_collision); "
                f"got {type(self.oracle).__name__}: pass oracle=DrakeOracle.for_problem(problem)"
            )
        bad_rows = self.max_rows is not None and self.max_rows < 1
        if self.margin < 0 or self.activation <= self.margin or bad_rows or self.max_halvings < 0:
            raise ValueError("safety: need 0 <= margin < activation, max_rows >= 1 (or None), max_halvings >= 0")
        self.n_rows_added = 0
        self.n_halvings = 0

    def reset(self) -> None:
        self.n_rows_added = 0
        self.n_halvings = 0

    def distances(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``max_rows`` closest pairs within ``activation`` at (7,) ``q``: distances (K,) m, gradients (K, 7) m/rad."""
        d, g = self.oracle.pair_distances(q, self.activation, include_self=True)
        return (d, g) if self.max_rows is None else (d[: self.max_rows], g[: self.max_rows])

    def rows(self, q: np.ndarray, ctx: StepContext) -> Rows:
        """Rows ``d_i(q) + dt grad d_i(q) . u >= s margin`` of the closest pairs at (7,) ``q`` (``s = ctx.scale(q)``:
        the margin shrinks near the goal; each ``b`` lowered to what one step can reach, ``ctx.within_reach``)."""
        return self._rows(q, None, ctx)

    def rows_at(self, qn: np.ndarray, u: np.ndarray, ctx: StepContext) -> Rows:
        """The same rows at the tentative ``qn`` (reached by the velocity ``u``), linearised about ``u``:
        ``d_i(qn) + dt grad d_i(qn) . (u' - u) >= s margin``."""
        return self._rows(qn, u, ctx)

    def _rows(self, q: np.ndarray, u_at: np.ndarray | None, ctx: StepContext) -> Rows:
        s = ctx.scale(q)
        pairs = []
        for d, grad in zip(*self.distances(q)):
            need, _ = ctx.within_reach(s * self.margin - d, grad)
            a = ctx.dt * np.asarray(grad, dtype=np.float64)
            pairs.append((a, need + (0.0 if u_at is None else float(a @ u_at))))
        return rows_from(pairs)

    def segment_free(self, q0: np.ndarray, q1: np.ndarray) -> bool:
        """The segment ``q0 -> q1`` (rad) is collision-free at the judge's samples (``q0`` assumed free)."""
        return segment_free(self.oracle, q0, q1, DENSE_STEP_RAD)

    def backtrack(self, q: np.ndarray, u: np.ndarray, dt: float, clip) -> np.ndarray:
        """The longest of ``u, u/2, u/4, ...`` whose segment from ``q`` is free (0 if none), rad/s."""
        for _ in range(self.max_halvings + 1):
            if self.segment_free(q, clip(q + dt * u)):
                return u
            u = 0.5 * u
            self.n_halvings += 1
        return np.zeros_like(u)
