"""Drake's ``KinematicTrajectoryOptimization`` with a scene field as its only collision constraint (``field-kto``).

The same B-spline program as drake-kto (``planners.kto``: ``min T + path length``, joint position and velocity
bounds, start and goal fixed with zero velocity, the straight-line initial guess, IPOPT through Drake, the
refinement rounds), with Drake's ``MinimumDistanceLowerBoundConstraint`` replaced by the field:

    C(q(s_i)) >= b(s_i)   at ``n_collision_samples`` interior s_i

(``constraints.drake.add_path_field_constraint``: one batched field call for all samples per evaluation, the
field's gradient chained into IPOPT's Jacobian). ``C`` is any ``SceneField``: a learned field (rad), ``sdf`` /
``sdf-points`` (m), or ``none`` (C = 1 rad everywhere: the KTO without a collision constraint, the null row).

Bound near the ends: a learned field can read an MBM goal (0.3 mm from an obstacle) as slightly inside, so a
fixed bound would make the last samples infeasible. ``b(s) = e + (margin - e) * min(1, d_s / relax_s)``, with
``d_s`` the distance (in s) to the nearer end and ``e = min(C_end, 0.5 min(C_end, margin))``: half the field's
value at that end (capped at the margin) where it is positive, the value itself where the field reads the end
as inside.

Refinement, driven by the field: after a solve, the spline is sampled so that no joint moves more than 0.01 rad
between samples, the field is evaluated there in one call, and where it reads below ``b(s) - refine_below *
margin`` (the bound, less a fraction of the margin, so that the dips of an active constraint between its samples
do not count), the constraint is added at the ends and middle of each such run and the problem re-solved from the
last solution (``refine_rounds``, ``refine_samples``).

No Drake distance query runs while planning: Drake only judges the result afterwards (``verify``: the oracle's
dense check, as for every planner; ``success`` = end within ``goal_tol`` of the goal and that check free).

Benchmark columns: ``field`` = the field's name, ``solver = "ipopt"``; ``steps`` are IPOPT iterations summed over
the solves, ``field_time_s`` the time inside the field (the constraint's callbacks, the end values and the
refinement checks), ``solver_time_s`` the solves less the field time inside them, ``plan_time_s`` the whole run.

Run it beside drake-kto::

    python -m benchmarks.mbm --planner drake-kto field-kto --field cdflow --solver ipopt --problems 1
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constraints.drake import add_path_field_constraint
from ..constraints.evaluator import FieldDeadlineError, FieldEvaluator, as_evaluator
from ..limits import get_limits
from .kto import KTO_SOLVER, KtoPlanner, KtoSplineOptions
from .reactive import DEFAULT_MARGIN, resolve_margin
from .registry import resolve_options
from .status import PlanStatus

FIELD_KTO_PLANNER = "field-kto"

ACCEPTABLE_ITER = 3
"""IPOPT's ``acceptable_iter`` with ``FieldKtoOptions.tol``: consecutive iterations at the acceptable level that end a solve."""
ACCEPTABLE_VIOLATION = 1e-4
"""IPOPT's ``acceptable_constr_viol_tol`` with ``FieldKtoOptions.tol`` (field units; IPOPT's default, 1e-2, is half the
learned fields' margin)."""


@dataclass
class FieldKtoOptions(KtoSplineOptions):
    """Options of the field-kto planner: ``KtoSplineOptions`` (units: rad, s) and the field's bound.

    Attributes:
        margin: lower bound on the field away from the ends, in the field's units (m for ``sdf``, rad for the
            learned fields); None: the reactive planner's default by the field's units (``reactive.DEFAULT_MARGIN``:
            0.01 m, 0.02 rad); a mapping {units: value} its entry (e.g. ``{"rad": 0.05, "m": 0.02}``).
        refine_below: a dense sample of a solved spline is refined when the field there reads below its bound
            less this fraction of the margin (0: below the bound; 1: below the bound less the margin, i.e. the
            field's zero level away from the ends). In [0, 1].
        tol: IPOPT's ``tol`` (the scaled optimality error a solve stops at), with ``acceptable_tol`` = 10 ``tol``
            reached ``ACCEPTABLE_ITER`` iterations in a row and ``acceptable_constr_viol_tol`` =
            ``ACCEPTABLE_VIOLATION`` (field units): a learned field's minimum over its candidates is not smooth, so
            the error hovers around 1e-2 and IPOPT's own ``tol`` (1e-8) is never met (every solve runs to
            ``max_iter``). None: IPOPT's defaults. ``solver_options`` override these.
    """

    margin: float | dict | None = None
    refine_below: float = 0.5
    tol: float | None = 1e-2


class FieldKtoPlanner(KtoPlanner):
    """``KinematicTrajectoryOptimization`` with ``field`` as its collision constraint (no Drake query while planning).

    Args:
        field: a ``SceneField`` (or torch callable, or a ``FieldEvaluator`` to share its statistics).
        options: ``FieldKtoOptions`` (or keyword arguments with the same names).
    """

    planner_name = FIELD_KTO_PLANNER

    def __init__(self, field, options: FieldKtoOptions | None = None, **kwargs) -> None:
        if field is None:
            raise ValueError("field-kto takes a field as its collision constraint (field='none' for none)")
        o = self.opt = resolve_options(FIELD_KTO_PLANNER, options, kwargs)
        self._check_spline_options()
        if not 0.0 <= o.refine_below <= 1.0:
            raise ValueError("refine_below must lie in [0, 1]")
        if o.tol is not None and not o.tol > 0:
            raise ValueError("tol must be > 0 (or None: IPOPT's defaults)")
        self.evaluator: FieldEvaluator = as_evaluator(field)
        self.margin = resolve_margin(o.margin, self.evaluator.units)
        if not np.isfinite(self.margin):
            raise ValueError("margin must be finite")
        self.limits = get_limits(o.limits)
        self.oracle = None
        self._field_in_solves = 0.0
        self._binding = None  # (kto, binding, s, b): the field constraint of the run in progress

    @classmethod
    def create(cls, name: str, field, solver: str, oracle, options: FieldKtoOptions) -> FieldKtoPlanner:
        """The ``Planner`` protocol's constructor (the oracle is passed to ``plan``: the judge only)."""
        return cls(field, options)

    # ------------------------------------------------------------------ the collision constraint: the field
    def _end_relief(self, start: np.ndarray, goal: np.ndarray) -> tuple[float, float]:
        """The bound at the two ends: half the field's value there (capped at the margin), or the value itself
        where it is negative (the field reads that end as inside)."""
        v, _ = self.evaluator(np.stack([start, goal]))
        if not np.all(np.isfinite(v)):
            return 0.0, 0.0  # the field failed (``_interrupted`` says how); the run ends before using these
        e = np.minimum(v, 0.5 * np.minimum(v, self.margin))
        return float(e[0]), float(e[1])

    def _add_collision(self, kto, s: np.ndarray, b: np.ndarray) -> None:
        """One batched field constraint on all the samples so far: a refinement round's samples replace the
        constraint with one on the old and new samples together (one field call per evaluation, which the
        evaluator's one-entry cache serves to IPOPT's value and Jacobian requests alike)."""
        if self._binding is not None and self._binding[0] is kto:
            kto.get_mutable_prog().RemoveConstraint(self._binding[1])
            s = np.concatenate([self._binding[2], s])
            b = np.concatenate([self._binding[3], b])
        order = np.argsort(s, kind="stable")
        s, b = np.asarray(s, dtype=np.float64)[order], np.asarray(b, dtype=np.float64)[order]
        self._binding = (kto, add_path_field_constraint(kto, self.evaluator, margin=b, s=s), s, b)

    def _colliding(self, path: np.ndarray, e_ends: tuple[float, float]) -> np.ndarray:
        """The dense samples where the field reads below the bound less ``refine_below`` of the margin."""
        v, _ = self.evaluator(np.ascontiguousarray(path, dtype=np.float64))
        s = np.linspace(0.0, 1.0, len(path))
        b = np.array([self._bound_at(float(x), *e_ends) for x in s])
        return np.flatnonzero(~(v >= b - self.opt.refine_below * self.margin))  # NaN (a failed field) counts too

    def _judge(self, oracle):
        """The oracle passed to ``plan`` judges the result (None: unchecked); the planner never queries it."""
        return oracle

    # ------------------------------------------------------------------ run hooks: the field's deadline and errors
    def _begin(self, t_start: float) -> None:
        ev = self.evaluator
        ev.reset_stats()
        ev.clear_cache()
        ev.deadline = None if self.opt.time_limit_s is None else t_start + float(self.opt.time_limit_s)
        ev.soft_fail = True  # a failing field returns NaN: IPOPT stops, ``_interrupted`` reports it
        self._field_in_solves = 0.0
        self._binding = None

    def _ipopt_defaults(self) -> dict:
        tol = self.opt.tol
        if tol is None:
            return {}
        return {
            "tol": float(tol),
            "acceptable_tol": 10.0 * float(tol),
            "acceptable_iter": ACCEPTABLE_ITER,
            "acceptable_constr_viol_tol": ACCEPTABLE_VIOLATION,
        }

    def _solve(self, prog, time_limit: float | None):
        t_field = self.evaluator.time_s
        out = super()._solve(prog, time_limit)
        self._field_in_solves += self.evaluator.time_s - t_field
        return out

    def _interrupted(self) -> tuple[PlanStatus, str] | None:
        ev = self.evaluator
        if ev.timed_out or isinstance(ev.error, FieldDeadlineError):
            return PlanStatus.TIMEOUT, f"timeout after {self.opt.time_limit_s:g} s (the field's deadline)"
        if ev.error is not None:
            return PlanStatus.FIELD_ERROR, f"field {ev.name!r} failed: {type(ev.error).__name__}: {ev.error}"
        return None

    def _end(self) -> None:
        self._binding = None
        self.evaluator.deadline = None
        self.evaluator.soft_fail = False

    def _columns(self) -> dict:
        ev = self.evaluator
        return {
            "field_name": ev.name,
            "field_time_s": ev.time_s,
            "n_field_calls": ev.n_calls,
            "n_field_configs": ev.n_configs,
        }

    def _solver_time_less_field(self, solve_time: float) -> float:
        return max(0.0, solve_time - self._field_in_solves)


__all__ = ["DEFAULT_MARGIN", "FIELD_KTO_PLANNER", "KTO_SOLVER", "FieldKtoOptions", "FieldKtoPlanner"]
