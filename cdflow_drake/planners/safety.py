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
2. **Backtracking**: the segment ``q -> q + u dt`` is checked densely at the judge's own samples (``DENSE_STEP_RAD``;
   docs/design.md, "Success and the dense check", says why not coarser); while it collides, the step is halved (at most ``max_halvings`` times, then the robot stays where it is).
   With ``check_every`` = k > 1 only every k-th of those samples (and the step's end) is checked while driving;
   the steps that stay in the final path are checked at every sample afterwards (``path_free``; the planner
   plans again with ``check_every`` = 1 if one fails), so the steps of the drives that are thrown away cost a
   k-th of their checks.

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
        check_every: the backtracking checks every this-many-th of the judge's samples of a step, and its end
            (1: all of them; ``path_free`` checks a path at all of them).
    """

    oracle: object
    margin: float = 0.005
    activation: float = 0.05
    max_rows: int | None = 8
    max_halvings: int = 6
    check_every: int = 1

    def __post_init__(self) -> None:
        if not (hasattr(self.oracle, "min_distance") and hasattr(self.oracle, "in_collision")):
            raise ValueError(
                "the safety filter needs a DrakeOracle (min_distance, in_collision); "
                f"got {type(self.oracle).__name__}: pass oracle=DrakeOracle.for_problem(problem)"
            )
        bad_rows = self.max_rows is not None and self.max_rows < 1
        if self.margin < 0 or self.activation <= self.margin or bad_rows or self.max_halvings < 0:
            raise ValueError("safety: need 0 <= margin < activation, max_rows >= 1 (or None), max_halvings >= 0")
        if int(self.check_every) != self.check_every or self.check_every < 1:
            raise ValueError(f"safety: check_every must be an integer >= 1 (1: every sample), got {self.check_every}")
        self.reset()

    def reset(self) -> None:
        self.n_rows_added = 0
        self.n_halvings = 0
        self.n_reused = 0
        self._last: tuple[bytes, tuple[np.ndarray, np.ndarray]] | None = None

    def distances(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``max_rows`` closest pairs within ``activation`` at (7,) ``q``: distances (K,) m, gradients (K, 7) m/rad.

        The last answer is kept: a step that the re-solve and the backtracking leave as it was ends where the
        rows at the tentative next configuration were computed, and the next step's rows start there
        (``n_reused`` counts the answers given again; only for a bit-identical ``q``)."""
        key = np.asarray(q, dtype=np.float64).tobytes()
        if self._last is not None and self._last[0] == key:
            self.n_reused += 1
            return self._last[1]
        out = self.oracle.pair_distances(q, self.activation, include_self=True, keep=self.max_rows)
        self._last = (key, out)
        return out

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
        """The segment ``q0 -> q1`` (rad) is collision-free at the judge's samples (``q0`` assumed free; with
        ``check_every`` > 1, at every ``check_every``-th of them and the end)."""
        return segment_free(self.oracle, q0, q1, DENSE_STEP_RAD, every=self.check_every)

    def path_free(self, path: np.ndarray, which: np.ndarray | None = None) -> bool:
        """The segments ``path[i] -> path[i + 1]`` of the (K, 7) ``path`` (those where the (K - 1,) mask ``which`` is
        True; None: all) are collision-free at every one of the judge's samples, whatever ``check_every``."""
        idx = range(len(path) - 1) if which is None else np.flatnonzero(which)
        return all(segment_free(self.oracle, path[i], path[i + 1], DENSE_STEP_RAD) for i in idx)

    def free_prefix(self, path: np.ndarray) -> np.ndarray:
        """The (K, 7) ``path`` up to the start of its first segment that collides at one of the judge's samples
        (the whole path if none does)."""
        for i in range(len(path) - 1):
            if not segment_free(self.oracle, path[i], path[i + 1], DENSE_STEP_RAD):
                return path[: i + 1]
        return path

    def backtrack(self, q: np.ndarray, u: np.ndarray, dt: float, clip) -> np.ndarray:
        """The longest of ``u, u/2, u/4, ...`` whose segment from ``q`` is free (0 if none), rad/s."""
        for _ in range(self.max_halvings + 1):
            if self.segment_free(q, clip(q + dt * u)):
                return u
            u = 0.5 * u
            self.n_halvings += 1
        return np.zeros_like(u)
