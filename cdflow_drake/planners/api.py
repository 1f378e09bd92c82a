"""``plan(...)``: one planning run by name (any registered planner), never raising for a failure inside the run."""

from __future__ import annotations

import time

import numpy as np

from ..fields.base import Scene, SceneField
from ..fields.registry import check_field_name, make_field
from ..limits import MBM
from .registry import PlannerSpec, check_solver_name, get_planner
from .result import PlanResult
from .solvers import SOLVER_ERRORS
from .status import PlanStatus

FIELD_BUILD_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, ValueError, OSError)
"""What building a field by name may raise for a field that cannot be had (missing or damaged weights, a scene
it cannot use): the run fails with ``PlanStatus.FIELD_ERROR``."""


def start_goal(problem_or_start_goal) -> tuple[object | None, np.ndarray, np.ndarray]:
    """(problem or None, start (7,), goal (7,)) from an MBM ``Problem`` or a ``(start, goal)`` pair (rad)."""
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


def _check_solver(spec: PlannerSpec, solver: str) -> str:
    """The solver a run of ``spec`` uses: a field planner's must be one of its solvers; a field-less planner
    has its own (its ``solver`` column), and any solver name given is accepted and not used."""
    if spec.takes_field:
        check_solver_name(solver)
        if solver not in spec.solvers:
            raise ValueError(f"{spec.name} runs with {', '.join(spec.solvers)}, not {solver!r}")
        return solver
    if solver not in spec.solvers:
        check_solver_name(solver)
    return spec.solvers[0]


def _fieldless_oracle(spec: PlannerSpec, problem, field, oracle):
    """The oracle a field-less planner checks collisions with (built from ``problem`` when not given)."""
    if field is not None:
        raise ValueError(f"{spec.name} checks collisions with Drake's exact geometry and takes no field: pass field=None")
    if oracle is None and problem is not None:
        from ..oracle import DrakeOracle

        return DrakeOracle.for_problem(problem, limits=MBM)
    if oracle is None or oracle is False:
        raise ValueError(
            f"{spec.name} needs a DrakeOracle (the collision checker) when given a (start, goal) pair: "
            "pass oracle=DrakeOracle.for_problem(problem)"
        )
    return oracle


def plan(
    problem_or_start_goal,
    field: SceneField | str | None,
    solver: str = "osqp",
    planner: str = "reactive",
    oracle=None,
    **options,
) -> PlanResult:
    """Plan from start to goal with ``field`` as the collision constraint (or, for the field-less planners,
    Drake's exact geometry).

    Args:
        problem_or_start_goal: an MBM ``Problem`` or a ``(start, goal)`` pair of (7,) configurations (rad).
        field: a ``SceneField`` (or torch callable), or a field name (``FIELD_NAMES``; needs a Problem, the
            field is bound to ``Scene.from_problem(problem)``). None for the field-less planners.
        solver: ``ipopt``, ``qrqp``, ``osqp`` or ``qpoases``; a field-less planner uses its own (drake-kto:
            ``ipopt``, the OMPL planners: ``ompl``), whatever is given.
        planner: a registered planner (``planners.registry``): ``reactive`` (step planner), ``trajopt`` (knot
            trajectory optimisation), or the field-less ``drake-kto`` and ``ompl-rrtconnect`` /
            ``ompl-bitstar`` / ``ompl-aorrtc`` (need ompl, ``pip install -e '.[peers]'``); these need a
            Problem or a ``DrakeOracle``.
        oracle: what verifies the executed path: a ``DrakeOracle`` (or anything with its ``check_path``);
            None: ``DrakeOracle.for_problem(problem, limits=MBM)`` when a Problem is given, else no check;
            False: no check (``success`` is then False: nothing is collision-free without a check).
        **options: fields of the planner's options dataclass (``ReactiveOptions``, ``TrajoptOptions``,
            ``KtoOptions``, ``OmplOptions``; e.g. ``dt``, ``margin``, ``n_knots``, ``seed``).

    Returns:
        A ``PlanResult``. Unknown solver, planner, field or option names, and bad option values, raise
        ``ValueError`` (naming the valid ones); what goes wrong inside the run (a solver failure or a solver's
        exception, a field that cannot be built or evaluated, the time limit) gives a ``PlanResult`` with its
        ``status`` and ``failure_reason`` instead. Any other exception is a bug and is raised (the benchmark
        records it as ``PlanStatus.ERROR``).
    """
    spec = get_planner(planner)
    solver = _check_solver(spec, solver)
    opts = spec.make_options(options)
    problem, start, goal = start_goal(problem_or_start_goal)
    t0 = time.perf_counter()
    field_name = ""
    if not spec.takes_field:
        oracle = _fieldless_oracle(spec, problem, field, oracle)
    else:
        if isinstance(field, str):
            check_field_name(field)
            if problem is None:
                raise ValueError(f"field {field!r} by name needs an MBM Problem (its scene); pass a SceneField instead")
        field_name = field if isinstance(field, str) else getattr(field, "name", type(field).__name__)
        if isinstance(field, str):
            try:
                field = make_field(field, Scene.from_problem(problem))
            except FIELD_BUILD_ERRORS as exc:
                reason = f"{type(exc).__name__}: {exc}"
                return _failed(planner, solver, start, goal, reason, t0, PlanStatus.FIELD_ERROR, field_name)
        if oracle is None and problem is not None:
            from ..oracle import DrakeOracle

            oracle = DrakeOracle.for_problem(problem, limits=MBM)
        oracle = oracle or None
    t_build = time.perf_counter()
    try:
        runner = spec.load().create(planner, field, solver, oracle, opts)
    except SOLVER_ERRORS as exc:  # CasADi could not build the solver
        reason = f"{type(exc).__name__}: {exc}"
        return _failed(planner, solver, start, goal, reason, t0, PlanStatus.SOLVER_FAILED, field_name)
    build = time.perf_counter() - t_build
    result = runner.plan(start, goal, oracle=oracle)
    result.extra["build_time_s"] = build  # solver construction, not in plan_time_s (reuse a planner to skip it)
    return result
