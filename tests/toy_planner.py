"""A planner of one's own, outside the package: the straight line from start to goal, judged by the oracle.

It follows ``cdflow_drake.planners.registry.Planner`` (``create``, ``plan``) with its options dataclass; one
``register(PlannerSpec("toy", "toy_planner", "ToyPlanner", "ToyOptions", ...))`` makes it a planner of
``plan()``, ``benchmarks.mbm``, ``benchmarks.peers`` and ``benchmarks.report`` (``tests/test_registry_toy.py``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cdflow_drake.limits import MBM
from cdflow_drake.planners.result import PlanResult, verify


@dataclass
class ToyOptions:
    """Options of the toy planner.

    Attributes:
        waypoints: configurations on the line, start and goal included.
        goal_tol: goal tolerance, rad.
        time_limit_s: accepted (``benchmarks.mbm`` passes its ``--limit-time``), not needed: the line takes no time.
    """

    waypoints: int = 16
    goal_tol: float = 0.01
    time_limit_s: float | None = None


class ToyPlanner:
    """The straight line in joint space; ``field`` is evaluated once at each waypoint (its time is the field time)."""

    planner_name = "toy"

    def __init__(self, name: str, field, solver: str, oracle, options: ToyOptions) -> None:
        self.name, self.field, self.solver, self.oracle, self.opt = name, field, solver, oracle, options

    @classmethod
    def create(cls, name: str, field, solver: str, oracle, options: ToyOptions) -> ToyPlanner:
        return cls(name, field, solver, oracle, options)

    def plan(self, start, goal, oracle=None) -> PlanResult:
        t0 = time.perf_counter()
        path = np.linspace(np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64), self.opt.waypoints)
        t_field = time.perf_counter()
        if self.field is not None:
            self.field.evaluate(path)
        field_time = time.perf_counter() - t_field
        result = PlanResult.unverified(
            path,
            goal,
            self.opt.goal_tol,
            plan_time_s=time.perf_counter() - t0,
            field_time_s=field_time,
            steps=len(path) - 1,
            planner=self.name,
            solver=self.solver,
            field_name=getattr(self.field, "name", ""),
            n_field_calls=int(self.field is not None),
            n_field_configs=len(path) if self.field is not None else 0,
        )
        return verify(result, oracle if oracle is not None else self.oracle, MBM)
