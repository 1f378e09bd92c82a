"""A step planner's leg: what the drive strategies (``planners.escapes``, ``planners.connect``) wrap.

A **leg** steps from a run's last configuration towards a ``target`` until it is within ``goal_tol`` of the
``stop`` configuration (the real aim), within ``goal_tol`` of the target, its step budget is used up, the run's
step cap or deadline is reached, the field or the solver fails, or (only when asked to watch for it) it is stuck.
A **drive** is one or more legs towards one aim from a fresh warm start (``StepPlanner.begin_drive``): the
``Escapes`` strategy makes a drive of legs, ``Connect`` alternates drives from both ends. ``RunState`` is one
direction's path and counters, shared by the legs and drives of that direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .status import Failure, PlanStatus

if TYPE_CHECKING:
    from ..constraints.evaluator import FieldEvaluator
    from ..limits import JointLimits
    from .field_guard import FieldGuard
    from .safety import SafetyFilter


STEP_CAP = Failure(PlanStatus.GOAL_NOT_REACHED, "step cap")
"""A leg (and so its drive) that used up ``max_steps`` (the planner writes the full reason)."""


class LegEnd(Enum):
    """How a leg ended."""

    STOP = "stop"
    """Within ``goal_tol`` of the ``stop`` configuration (the real aim)."""
    TARGET = "target"
    """Within ``goal_tol`` of the target (a waypoint other than the stop)."""
    BUDGET = "budget"
    """The leg's step budget is used up."""
    STUCK = "stuck"
    """No progress of ``stuck_tol`` towards the stop in ``stuck_window`` steps (only when watched for)."""
    MAX_STEPS = "max_steps"
    """The run's step cap (``max_steps``, shared by all drives) is reached away from the stop."""
    FAILED = "failed"
    """The deadline, a field error or a solver failure."""


@dataclass(frozen=True)
class Leg:
    """A leg's end and, where it is a failure of the drive, the ``Failure``.

    ``failure`` is None for ``STOP``, ``TARGET`` and ``BUDGET``; ``STEP_CAP`` for ``MAX_STEPS``; the stuck failure
    (its reason without any escape count) for ``STUCK``; the deadline's, field's or solver's for ``FAILED``.
    """

    end: LegEnd
    failure: Failure | None = None


@dataclass
class RunState:
    """One direction's path and counters (the run from the start, and with ``Connect`` the one from the goal).

    Attributes:
        path: the configurations so far, (7,) rad each; a leg starts at ``path[-1]`` and appends every step.
        rng: the direction's random stream (escape waypoints).
        goal: the problem's goal (7,), rad: margins relax near it whatever a leg's target (None: never).
        floor: the field's margin floor at the goal (field units).
        safety: the Drake safety filter (None: off): its rows join every step.
        guard: the segment checker of the steps, joins and connect (the safety filter, a ``FieldGuard``, or None).
        k: the step counter, shared by all drives of a run (``max_steps`` caps it).
        u_prev: the last step's velocity (7,), rad/s: the next step's warm start (reset by ``begin_drive``).
        n_connect_rounds: the ``Connect`` rounds started (on the start's state).
        solver_time, field_in_solver: s. The other counters: see ``ReactivePlanner``'s ``extra``.
    """

    path: list
    rng: np.random.Generator
    goal: np.ndarray | None = None
    floor: float = 0.0
    safety: SafetyFilter | None = None
    guard: SafetyFilter | FieldGuard | None = None
    k: int = 0
    u_prev: np.ndarray = field(default_factory=lambda: np.zeros(7))
    n_connect_rounds: int = 0
    solver_time: float = 0.0
    field_in_solver: float = 0.0
    iterations: int = 0
    n_relaxed: int = 0
    n_escapes: int = 0
    n_field_dropped: int = 0
    n_link_dropped: int = 0
    n_link_relaxed: int = 0
    n_failed_steps: int = 0
    n_joins: int = 0
    status: str = ""

    def __post_init__(self) -> None:
        if self.guard is None:  # the Drake safety filter checks the run's segments unless another guard is given
            self.guard = self.safety

    def merge_counts(self, other: RunState) -> None:
        """Add ``other``'s counters to this state's (the path, ``k`` and the warm start stay)."""
        for name in ("solver_time", "field_in_solver", "iterations", "n_relaxed", "n_escapes", "n_field_dropped",
                     "n_link_dropped", "n_link_relaxed", "n_failed_steps", "n_joins"):
            setattr(self, name, getattr(self, name) + getattr(other, name))


class StepPlanner(Protocol):
    """What the drive strategies wrap (``ReactivePlanner`` is one): legs, and the field and limits of its steps."""

    evaluator: FieldEvaluator
    limits: JointLimits

    def begin_drive(self, state: RunState) -> None:
        """A new drive: forget the warm start (``state.u_prev`` and the step solver's)."""

    def drive_leg(
        self, state: RunState, target: np.ndarray, stop: np.ndarray, *, budget: float | None = None,
        watch_stuck: bool = False,
    ) -> Leg:
        """Step from ``state.path[-1]`` towards ``target`` (7,) rad until a ``LegEnd``; ``stop`` is the real aim."""
