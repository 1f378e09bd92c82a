"""``plan(...)``: one planning run by name, never raising for a failure inside the run."""

from __future__ import annotations

import time

import numpy as np

from ..fields.base import Scene, SceneField
from ..fields.registry import check_field_name, make_field
from ..limits import MBM
from .ompl import OMPL_PLANNERS, OMPL_SOLVER, plan_ompl
from .reactive import ReactiveOptions, ReactivePlanner
from .result import PlanResult
from .solvers import SOLVER_ERRORS, check_planner_name, check_solver_name
from .status import PlanStatus
from .trajopt import TrajoptOptions, TrajoptPlanner

_OPTIONS = {"reactive": ReactiveOptions, "trajopt": TrajoptOptions}
_PLANNERS = {"reactive": ReactivePlanner, "trajopt": TrajoptPlanner}


def _start_goal(problem_or_start_goal):
    if hasattr(problem_or_start_goal, "start") and hasattr(problem_or_start_goal, "goal"):
        p = problem_or_start_goal
        return p, np.asarray(p.start, dtype=np.float64), np.asarray(p.goal, dtype=np.float64)
    try:
        start, goal = problem_or_start_goal
    except (TypeError, ValueError):
        raise ValueError("pass an MBM Problem or a (start, goal) pair of (7,) configurations") from None
    start = np.asarray(start, dtype=np.float64).reshape(-1)
    goal = np.asarray(goal, dtype=np.float64).reshape(-1)
    if start.shape != (7,) or goal.shape != (7,):
        raise ValueError(f"start and goal must be (7,), got {start.shape} and {goal.shape}")
    return None, start, goal


FIELD_BUILD_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, ValueError, OSError)
"""What building a field by name may raise for a field that cannot be had (missing or damaged weights, a scene
it cannot use): the run fails with ``PlanStatus.FIELD_ERROR``."""


def _failed(planner, solver, start, goal, reason, t0, status: PlanStatus, field_name="") -> PlanResult:
    path = np.asarray(start, dtype=np.float64).reshape(1, 7)
    return PlanResult(
        success=False,
        reached_goal=False,
        collision_free=None,
        path=path,
        steps=0,
        track_error_rad=float(np.linalg.norm(path[-1] - goal)),
        plan_time_s=time.perf_counter() - t0,
        other_time_s=time.perf_counter() - t0,
        failure_reason=reason,
        status=status,
        planner=planner,
        solver=solver,
        field_name=field_name,
    )


def plan(
    problem_or_start_goal,
    field: SceneField | str | None,
    solver: str = "osqp",
    planner: str = "reactive",
    oracle=None,
    **options,
) -> PlanResult:
    """Plan from start to goal with ``field`` as the collision constraint.

    Args:
        problem_or_start_goal: an MBM ``Problem`` or a ``(start, goal)`` pair of (7,) configurations (rad).
        field: a ``SceneField`` (or torch callable), or a field name (``FIELD_NAMES``; needs a Problem, the
            field is bound to ``Scene.from_problem(problem)``).
            None for the OMPL planners (they check collisions with Drake's exact geometry).
        solver: ``ipopt``, ``qrqp``, ``osqp`` or ``qpoases`` (not used by the OMPL planners, which also
            accept ``ompl``).
        planner: ``reactive`` (step planner), ``trajopt`` (knot trajectory optimisation), or the field-less
            peers ``ompl-rrtconnect`` / ``ompl-bitstar`` / ``ompl-aorrtc`` (``planners.ompl``: need ompl, ``pip install -e
            '.[peers]'``, and a Problem or a ``DrakeOracle``).
        oracle: what verifies the executed path: a ``DrakeOracle`` (or anything with its ``check_path``);
            None: ``DrakeOracle.for_problem(problem, limits=MBM)`` when a Problem is given, else no check;
            False: no check (``success`` is then False: nothing is collision-free without a check).
        **options: ``ReactiveOptions`` / ``TrajoptOptions`` / ``OmplOptions`` fields (e.g. ``dt``, ``margin``,
            ``n_knots``, ``seed``).

    Returns:
        A ``PlanResult``. Unknown solver, planner, field or option names, and bad option values, raise
        ``ValueError`` (naming the valid ones); what goes wrong inside the run (a solver failure or a solver's
        exception, a field that cannot be built or evaluated, the time limit) gives a ``PlanResult`` with its
        ``status`` and ``failure_reason`` instead. Any other exception is a bug and is raised (the benchmark
        records it as ``PlanStatus.ERROR``).
    """
    if not (planner in OMPL_PLANNERS and solver == OMPL_SOLVER):
        check_solver_name(solver)
    check_planner_name(planner)
    if planner in OMPL_PLANNERS:
        return plan_ompl(problem_or_start_goal, planner, field=field, oracle=oracle, **options)
    valid = _OPTIONS[planner].names()
    bad = sorted(set(options) - set(valid))
    if bad:
        raise ValueError(f"unknown {planner} option(s) {bad}; valid: {', '.join(valid)}")
    problem, start, goal = _start_goal(problem_or_start_goal)
    if isinstance(field, str):
        check_field_name(field)
        if problem is None:
            raise ValueError(f"field {field!r} by name needs an MBM Problem (its scene); pass a SceneField instead")
    t0 = time.perf_counter()
    field_name = field if isinstance(field, str) else getattr(field, "name", type(field).__name__)
    if isinstance(field, str):
        try:
            field = make_field(field, Scene.from_problem(problem))
        except FIELD_BUILD_ERRORS as exc:
            return _failed(planner, solver, start, goal, f"{type(exc).__name__}: {exc}", t0, PlanStatus.FIELD_ERROR,
                           field_name)
    if oracle is None and problem is not None:
        from ..oracle import DrakeOracle

        oracle = DrakeOracle.for_problem(problem, limits=MBM)
    t_build = time.perf_counter()
    try:
        runner = _PLANNERS[planner](field, solver, _OPTIONS[planner](**options))
    except SOLVER_ERRORS as exc:  # CasADi could not build the solver
        return _failed(planner, solver, start, goal, f"{type(exc).__name__}: {exc}", t0, PlanStatus.SOLVER_FAILED,
                       field_name)
    build = time.perf_counter() - t_build
    result = runner.plan(start, goal, oracle=oracle or None)
    result.extra["build_time_s"] = build  # solver construction, not in plan_time_s (reuse a planner to skip it)
    return result
