"""Planners that use a scene field as the collision constraint: reactive step planner and trajectory optimisation.

``plan(problem_or_start_goal, field, solver=..., planner=...) -> PlanResult``; solvers: ``SOLVERS``
(ipopt, qrqp, osqp, qpoases); planners: ``PLANNERS`` (reactive, trajopt), and the field-less peers
``PEER_PLANNERS`` (ompl-rrtconnect, ompl-bitstar, ompl-aorrtc: OMPL on Drake's exact geometry, ``field=None``);
``ALL_PLANNERS`` is both.
"""

from .api import plan
from .ompl import OMPL_PLANNERS, OmplOptions, OmplPlanner, plan_ompl
from .reactive import CDF_Q, DEFAULT_MARGIN, REACTIVE_PRESETS, ReactiveOptions, ReactivePlanner
from .result import DENSE_STEP_RAD, GUARD_STEP_RAD, FieldOracle, PlanResult, verify
from .solvers import ALL_PLANNERS, PEER_PLANNERS, PLANNERS, QP_SOLVERS, SOLVERS, check_planner_name, check_solver_name
from .trajopt import TRAJOPT_PRESETS, TrajoptOptions, TrajoptPlanner

__all__ = [
    "ALL_PLANNERS",
    "CDF_Q",
    "DEFAULT_MARGIN",
    "DENSE_STEP_RAD",
    "GUARD_STEP_RAD",
    "OMPL_PLANNERS",
    "PEER_PLANNERS",
    "PLANNERS",
    "QP_SOLVERS",
    "REACTIVE_PRESETS",
    "SOLVERS",
    "TRAJOPT_PRESETS",
    "FieldOracle",
    "OmplOptions",
    "OmplPlanner",
    "PlanResult",
    "ReactiveOptions",
    "ReactivePlanner",
    "TrajoptOptions",
    "TrajoptPlanner",
    "check_planner_name",
    "check_solver_name",
    "plan",
    "plan_ompl",
    "verify",
]
