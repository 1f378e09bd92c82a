"""Planners that use a scene field as the collision constraint (reactive step planner, trajectory optimisation)
and their exact-geometry peers.

``plan(problem_or_start_goal, field, solver=..., planner=...) -> PlanResult``; solvers: ``SOLVERS``
(CasADi's ``CASADI_SOLVERS``: ipopt, qrqp, osqp, qpoases; the qpsolvers step backends ``QPSOLVERS_SOLVERS``:
qp-daqp, qp-proxqp, ...); planners (``planners.registry``, the one list): ``PLANNERS`` (reactive,
trajopt, field-kto: Drake's KinematicTrajectoryOptimization with the field as its constraint), and the field-less peers ``PEER_PLANNERS`` (drake-kto, ompl-rrtconnect, ompl-bitstar, ompl-aorrtc:
Drake's exact geometry, ``field=None``); ``ALL_PLANNERS`` is both. ``PlanResult.status`` is a ``PlanStatus``. The reactive planner's drive strategies,
``Escapes`` and ``Connect``, wrap its legs (``ReactivePlanner.drive_leg``, ``planners.leg``).

The names are imported on first use (PEP 562), so ``import cdflow_drake.planners.status`` (or ``.registry``)
stays light: no CasADi, Drake or torch until a planner is used.
"""

from __future__ import annotations

from ..lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "plan": "api",
    "OMPL_PLANNERS": "ompl",
    "OmplOptions": "ompl",
    "OmplPlanner": "ompl",
    "plan_ompl": "ompl",
    "Connect": "connect",
    "ESCAPE_CANDIDATES": "escapes",
    "Escapes": "escapes",
    "Leg": "leg",
    "LegEnd": "leg",
    "RunState": "leg",
    "StepPlanner": "leg",
    "CDF_Q": "reactive",
    "DEFAULT_MARGIN": "reactive",
    "REACTIVE_PRESETS": "reactive",
    "ReactiveOptions": "reactive",
    "ReactivePlanner": "reactive",
    "DENSE_STEP_RAD": "result",
    "GUARD_STEP_RAD": "result",
    "FieldOracle": "result",
    "PlanResult": "result",
    "verify": "result",
    "PlanStatus": "status",
    "FieldKtoOptions": "field_kto",
    "FieldKtoPlanner": "field_kto",
    "KtoOptions": "kto",
    "KtoPlanner": "kto",
    "plan_kto": "kto",
    "Planner": "registry",
    "PlannerSpec": "registry",
    "get_planner": "registry",
    "planner_names": "registry",
    "register": "registry",
    "ALL_PLANNERS": "solvers",
    "PEER_PLANNERS": "solvers",
    "PLANNERS": "solvers",
    "CASADI_SOLVERS": "solvers",
    "QP_SOLVERS": "solvers",
    "QPSOLVERS_SOLVERS": "solvers",
    "SOLVERS": "solvers",
    "check_planner_name": "solvers",
    "check_solver_name": "solvers",
    "TRAJOPT_PRESETS": "trajopt",
    "TrajoptOptions": "trajopt",
    "TrajoptPlanner": "trajopt",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, __name__)
