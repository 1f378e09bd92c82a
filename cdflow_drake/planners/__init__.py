"""Planners that use a scene field as the collision constraint: reactive step planner and trajectory optimisation.

``plan(problem_or_start_goal, field, solver=..., planner=...) -> PlanResult``; solvers: ``SOLVERS``
(ipopt, qrqp, osqp, qpoases); planners: ``PLANNERS`` (reactive, trajopt).
"""

from .api import plan
from .reactive import CDF_Q, DEFAULT_MARGIN, REACTIVE_PRESETS, ReactiveOptions, ReactivePlanner
from .result import DENSE_STEP_RAD, FieldOracle, PlanResult, verify
from .solvers import PLANNERS, QP_SOLVERS, SOLVERS, check_planner_name, check_solver_name
from .trajopt import TRAJOPT_PRESETS, TrajoptOptions, TrajoptPlanner

__all__ = [
    "CDF_Q",
    "DEFAULT_MARGIN",
    "DENSE_STEP_RAD",
    "PLANNERS",
    "QP_SOLVERS",
    "REACTIVE_PRESETS",
    "SOLVERS",
    "TRAJOPT_PRESETS",
    "FieldOracle",
    "PlanResult",
    "ReactiveOptions",
    "ReactivePlanner",
    "TrajoptOptions",
    "TrajoptPlanner",
    "check_planner_name",
    "check_solver_name",
    "plan",
    "verify",
]
