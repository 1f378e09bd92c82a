"""Random escapes from local minima: a drive strategy that wraps a step planner's legs (``planners.leg``).

As Barraquand and Latombe's randomized path planner: drive to the aim watching for stuck; when stuck and escapes
are left, head for a random waypoint (the best by field value of ``candidates`` random directions), follow it
for a bounded number of steps without the stuck test, then the aim again with a fresh stuck window. With
``n = 0`` it is the paper's single drive. ``ReactivePlanner.plan`` builds it from ``ReactiveOptions`` (``escapes``,
``escape_radius``, ``escape_steps``, ``escape_growth``); on its own::

    planner = ReactivePlanner(field, "osqp")
    state = RunState(path=[start], rng=np.random.default_rng(0), goal=goal)
    failure = Escapes(n=5, radius=0.5, steps=25, growth=1.0).drive(planner, state, goal)   # None: reached
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constraints.evaluator import FieldEvaluator
from ..limits import JointLimits
from .leg import LegEnd, RunState, StepPlanner
from .status import Failure

ESCAPE_CANDIDATES = 8
"""Random directions an escape compares by field value (one batched call)."""


@dataclass(frozen=True)
class Escapes:
    """At most ``n`` random escapes per drive, wrapping a ``StepPlanner``'s legs.

    Attributes:
        n: escapes per drive (0: the single drive, stuck ends it).
        radius: the first escape's waypoint distance, rad.
        steps: the first escape's step budget.
        growth: g: the i-th escape of a drive (i = 0, 1, ...) goes ``(1 + g i) radius`` far with
            ``(1 + g i) steps`` steps at most.
        candidates: random directions compared by field value (one batched call).
    """

    n: int
    radius: float = 0.5
    steps: int = 25
    growth: float = 0.0
    candidates: int = ESCAPE_CANDIDATES

    def __post_init__(self) -> None:
        if self.n < 0 or self.radius <= 0 or self.steps < 1 or self.candidates < 1:
            raise ValueError(
                "Escapes: need n >= 0, radius > 0, steps >= 1 and candidates >= 1; got "
                f"n={self.n}, radius={self.radius}, steps={self.steps}, candidates={self.candidates}"
            )

    def drive(self, planner: StepPlanner, state: RunState, aim: np.ndarray) -> Failure | None:
        """One drive from ``state.path[-1]`` to ``aim`` (7,) rad: legs of ``planner`` to the aim (watching for stuck)
        and to escape waypoints (drawn from ``state.rng``; ``state.n_escapes`` counts them). None when within
        ``goal_tol`` of the aim, else the failure (stuck after the last escape, the step cap, the deadline, ...)."""
        planner.begin_drive(state)
        leg = planner.drive_leg(state, aim, aim, watch_stuck=True)
        n_esc = 0
        while leg.end is LegEnd.STUCK and n_esc < self.n:
            scale = 1.0 + self.growth * n_esc
            waypoint = self.waypoint(planner.evaluator, planner.limits, state.path[-1], state.rng, scale)
            state.n_escapes += 1
            n_esc += 1
            leg = planner.drive_leg(state, waypoint, aim, budget=self.steps * scale)
            if leg.end in (LegEnd.TARGET, LegEnd.BUDGET):
                leg = planner.drive_leg(state, aim, aim, watch_stuck=True)
        if leg.end is LegEnd.STUCK and n_esc:
            return Failure(leg.failure.status, f"{leg.failure.reason}, after {n_esc} escapes")
        return leg.failure

    def waypoint(
        self, evaluator: FieldEvaluator, limits: JointLimits, q: np.ndarray, rng: np.random.Generator,
        scale: float = 1.0,
    ) -> np.ndarray:
        """A random waypoint (7,) ``scale * radius`` rad from ``q`` (within ``limits``): of ``candidates`` uniform
        directions, the one where the field is largest (one batched call; the first after a field error)."""
        dirs = rng.standard_normal((self.candidates, 7))
        cand = limits.clip(q + scale * self.radius * dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
        v, _ = evaluator(cand)
        if evaluator.error is not None or not np.any(np.isfinite(v)):
            return cand[0]
        return cand[int(np.nanargmax(v))]
