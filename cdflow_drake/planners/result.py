"""What a planner returns, and how its path is verified (Drake dense check, docs/design.md, "Success and the dense check")."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..fields.base import SceneField
from ..limits import JointLimits
from ..oracle import DENSE_STEP_RAD, PathCheck, densify
from .status import PlanStatus

__all__ = ["DENSE_STEP_RAD", "GUARD_STEP_RAD", "FieldOracle", "PlanResult", "PlanStatus", "check_own_oracle", "verify"]

GUARD_STEP_RAD = 0.01
"""Joint step (rad) of trajopt's own Drake checks (its seed's check and the colliding-sample search of its exact
rows, ``planners.refine.colliding_samples``) and the default of ``planners.refine``'s segment checks. Twice the
judge's step, so that these checks do not pass the dense check by construction."""


@dataclass
class PlanResult:
    """One planning run.

    Attributes:
        success: ``reached_goal`` and ``collision_free`` (the definition in docs/design.md, "Success and the dense check": final configuration within
            the goal tolerance and the whole executed path collision-free under the dense check).
        reached_goal: ``track_error_rad <= goal_tol``.
        collision_free: the dense check of ``path`` found no collision; None if no check was run.
        path: (K, 7) the executed path (reactive: every step's configuration; trajopt: the knots), rad.
        steps: the paper's "Opt Steps": control steps (reactive) or solver iterations (trajopt).
        track_error_rad: ``||path[-1] - goal||`` (the paper's "Track."), rad.
        iterations: solver iterations, summed over all steps (QP solvers without a count, e.g. OSQP in
            CasADi, contribute one per solve; qpOASES counts working-set changes, 0 when its hot start is
            already optimal).
        field_time_s / solver_time_s / other_time_s: planning wall time split into field evaluations,
            solver calls (less the field time inside them) and the rest (Python, bookkeeping);
            they add up to ``plan_time_s``.
        plan_time_s: planning wall time (the verification is not included).
        check_time_s: wall time of the dense check.
        min_clearance_m: minimum robot-vs-scene distance along the checked path (m, capped at 5 cm by
            ``DrakeOracle.check_path``); for a ``FieldOracle`` the minimum field value (field units).
        failure_reason: why it is not a success (None on success): the detail beside ``status``.
        planner, solver, field_name: what ran.
        goal_tol: the tolerance used.
        n_field_calls / n_field_configs: field calls made and configurations evaluated.
        solver_status: the last solver return status.
        within_limits: every waypoint lies inside the planner's joint limits.
        first_collision: index of the first colliding path segment (None if free or unchecked).
        verified_by: ``"drake"``, ``"field"`` (``FieldOracle``, analytic test fields) or None.
        n_relaxed: reactive steps whose constraint was relaxed because one step could not reach the margin.
        status: how the run ended (``PlanStatus``), set where that is decided (the planner, or ``verify``).
        duration_s, peak_velocity, peak_acceleration, within_dynamic_limits: the path time-parameterised within
            the Panda's datasheet joint velocity and acceleration limits (``trajectory``): its duration (s), the
            largest ``|qdot_j| / vel_j`` and ``|qddot_j| / acc_j`` on its samples, and whether both are <= 1 (the
            check's verdict); None until ``trajectory`` runs (``verify(..., timing=True)`` runs it on a success).
    """

    success: bool
    reached_goal: bool
    collision_free: bool | None
    path: np.ndarray
    steps: int
    track_error_rad: float
    iterations: int = 0
    field_time_s: float = 0.0
    solver_time_s: float = 0.0
    other_time_s: float = 0.0
    plan_time_s: float = 0.0
    check_time_s: float = 0.0
    min_clearance_m: float | None = None
    failure_reason: str | None = None
    planner: str = ""
    solver: str = ""
    field_name: str = ""
    goal_tol: float = 0.0
    n_field_calls: int = 0
    n_field_configs: int = 0
    solver_status: str = ""
    within_limits: bool | None = None
    first_collision: int | None = None
    verified_by: str | None = None
    n_relaxed: int = 0
    extra: dict = field(default_factory=dict)
    status: PlanStatus | None = None
    duration_s: float | None = None
    peak_velocity: float | None = None
    peak_acceleration: float | None = None
    within_dynamic_limits: bool | None = None

    @classmethod
    def unverified(
        cls,
        path: np.ndarray,
        goal: np.ndarray,
        goal_tol: float,
        *,
        plan_time_s: float,
        field_time_s: float = 0.0,
        solver_time_s: float = 0.0,
        **attrs,
    ) -> PlanResult:
        """A run before its dense check (see :func:`verify`): ``track_error_rad`` and ``reached_goal`` from
        ``path[-1]`` and ``goal`` ((7,) rad), ``other_time_s`` as the rest of ``plan_time_s``.

        ``solver_time_s`` excludes the field time inside the solver. ``attrs``: the other attributes.
        """
        path = np.asarray(path)
        track = float(np.linalg.norm(path[-1] - np.asarray(goal)))
        return cls(
            success=False,
            reached_goal=track <= goal_tol,
            collision_free=None,
            path=path,
            track_error_rad=track,
            goal_tol=goal_tol,
            plan_time_s=plan_time_s,
            field_time_s=field_time_s,
            solver_time_s=solver_time_s,
            other_time_s=plan_time_s - field_time_s - solver_time_s,
            **attrs,
        )

    def trajectory(self, oracle=None, vel_limits=None, acc_limits=None, **kwargs):
        """The path as an executable trajectory: ``cdflow_drake.timing.time_parameterize`` of ``path`` within
        ``vel_limits`` (rad/s) and ``acc_limits`` (rad/s^2) (None: the Panda datasheet's), corner blends checked
        by ``oracle`` (a ``DrakeOracle`` of the problem; without one, or with a ``FieldOracle``, every corner is a
        stop and the trajectory runs the path exactly). The straight parts are taken as judged when the dense
        check with Drake passed. Sets ``duration_s``, ``peak_velocity``, ``peak_acceleration``,
        ``within_dynamic_limits`` and ``extra["timing"]`` (the other numbers of ``TimedPath.summary``); returns
        the ``TimedPath`` (``.trajectory`` is the Drake ``Trajectory``). ``kwargs``: ``time_parameterize``'s."""
        from ..limits import ACCELERATION_LIMITS, VELOCITY_LIMITS
        from ..timing import time_parameterize

        drake = oracle if hasattr(oracle, "in_collision") else None
        judged = self.collision_free if self.verified_by == "drake" else None
        tp = time_parameterize(
            self.path,
            VELOCITY_LIMITS if vel_limits is None else vel_limits,
            ACCELERATION_LIMITS if acc_limits is None else acc_limits,
            drake,
            polyline_free=judged,
            **kwargs,
        )
        self.duration_s, self.peak_velocity = tp.duration_s, tp.peak_velocity
        self.peak_acceleration, self.within_dynamic_limits = tp.peak_acceleration, tp.within_dynamic_limits
        main = ("duration_s", "peak_velocity", "peak_acceleration", "within_dynamic_limits")
        self.extra["timing"] = {k: v for k, v in tp.summary().items() if k not in main}
        return tp

    def to_dict(self, with_path: bool = False) -> dict:
        """A JSON-friendly dict (the path as nested lists only when ``with_path``)."""
        d = asdict(self)
        d["path"] = self.path.tolist() if with_path else None
        return d

    def __repr__(self) -> str:
        why = "" if self.success else f", status={self.status}, failure_reason={self.failure_reason!r}"
        return (
            f"PlanResult({self.planner}/{self.solver}/{self.field_name}: success={self.success}, "
            f"steps={self.steps}, track={self.track_error_rad:.4g} rad, plan={self.plan_time_s * 1e3:.1f} ms{why})"
        )


CHECK_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, ValueError, FloatingPointError)
"""What a dense check may raise for a path it cannot judge (Drake's C++ errors reach Python as RuntimeError or
ValueError; a field oracle's evaluation as ValueError or FloatingPointError). Anything else is a bug and raises."""


class FieldOracle:
    """A stand-in for ``DrakeOracle`` for analytic test fields: "collision" means ``C(q) <= threshold``.

    Only for fields with no Drake scene (e.g. ``JointSpaceBallField``); a real scene's paths are verified by
    ``DrakeOracle``, nothing else (docs/design.md, "Ground truth").
    """

    verified_by = "field"

    def __init__(self, field: SceneField, threshold: float = 0.0) -> None:
        self.field = field
        self.threshold = float(threshold)

    def check_path(self, path: np.ndarray, max_step: float = DENSE_STEP_RAD) -> PathCheck:
        dense, owner = densify(path, max_step)
        vals = self.field.evaluate(dense).value
        bad = np.flatnonzero(vals <= self.threshold)
        if len(bad):
            k = int(bad[0])
            return PathCheck(False, int(owner[k]), dense[k].copy(), float(vals.min()), k + 1, True)
        return PathCheck(True, None, None, float(vals.min()), len(dense), True)


def check_own_oracle(own, given) -> None:
    """A planner built on an oracle (its collision checker) is judged by that one: ``given`` must be it or None."""
    if given is not None and given is not own:
        raise ValueError("this planner checks with the oracle it was built with; pass that one (or None)")


TIMING_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, ValueError)
"""What time parameterisation may raise for a path it cannot time (Drake's C++ errors reach Python as these)."""


def verify(
    result: PlanResult, oracle, limits: JointLimits, max_step: float = DENSE_STEP_RAD, timing: bool = False
) -> PlanResult:
    """Fill in the dense check of ``result.path`` with ``oracle`` (None: unchecked), the success flag and the
    status (a failure the planner decided keeps its own status). With ``timing``, a success is then
    time-parameterised (``PlanResult.trajectory`` with ``oracle``; its wall time in ``extra["timing"]``, not in
    ``check_time_s``); an error there is ``extra["timing_error"]``, never the end of a benchmark."""
    t0 = time.perf_counter()
    result.within_limits = bool(np.all(limits.contains(result.path, tol=1e-6)))
    if oracle is not None:
        try:
            chk = oracle.check_path(result.path, max_step=max_step)
            result.collision_free = bool(chk.free)
            result.min_clearance_m = float(chk.min_clearance)
            result.first_collision = chk.first_collision
            result.verified_by = getattr(oracle, "verified_by", "drake")
        except CHECK_ERRORS as exc:  # a broken check is an unverified path, not the end of a benchmark run
            result.collision_free = None
            if result.failure_reason is None:
                result.failure_reason = f"path check failed: {type(exc).__name__}: {exc}"
                result.status = PlanStatus.UNVERIFIED
    result.check_time_s = time.perf_counter() - t0
    result.success = bool(result.reached_goal and result.collision_free is True and result.failure_reason is None)
    if result.success:
        result.status = PlanStatus.SUCCEEDED
    elif result.failure_reason is None:
        if not result.reached_goal:
            result.failure_reason = (
                f"goal not reached: track error {result.track_error_rad:.4g} rad > {result.goal_tol:g}"
            )
            result.status = PlanStatus.GOAL_NOT_REACHED
        elif result.collision_free is None:
            result.failure_reason = "path not verified (no oracle)"
            result.status = PlanStatus.UNVERIFIED
        else:
            result.failure_reason = f"path collides (segment {result.first_collision}, dense check)"
            result.status = PlanStatus.COLLIDES
        if result.solver_status and result.extra.get("solver_ok") is False:
            result.failure_reason += f" [solver: {result.solver_status}]"
    if timing and result.success:
        try:
            result.trajectory(oracle)
        except TIMING_ERRORS as exc:
            result.extra["timing_error"] = f"{type(exc).__name__}: {exc}"
    return result
