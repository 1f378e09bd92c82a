"""The exact-geometry peer: Drake's ``KinematicTrajectoryOptimization`` (the ``drake-kto`` benchmark row).

A B-spline path ``q(s)``, ``s`` in [0, 1], scaled to a duration ``T``:

    min   T + path length
    s.t.  q(0) = start, q(1) = goal, dq/ds(0) = dq/ds(1) = 0
          joint position bounds (``MBM``), joint velocity bounds, T in [t_min, t_max]
          MinimumDistanceLowerBoundConstraint(plant, b(s_i)) at ``n_collision_samples`` interior s_i

on the ``DrakeOracle``'s own plant and scene graph (the exact scene geometry, robot self pairs with the
SRDF filters included). Initial guess: the straight line from start to goal (control points evenly spaced on
it). Solver: IPOPT (Drake's ``IpoptSolver``). Refinement (``refine_rounds``, default 3): Drake's constraint only
sees its samples, and a spline that is free there often collides between them (docs/design.md, "Measured facts": ~40 % of
the solver's successes); so while time is left, the constraint is added where the sampled spline collides and
the problem re-solved from the last solution. The result is judged like every other planner: the spline is
sampled so that no joint moves more than ``DENSE_STEP_RAD`` between samples and that path goes through the
same dense Drake check (``DrakeOracle.check_path``); ``success`` = end within ``goal_tol`` of the goal and
that check free (the solver's own claim is not needed and not sufficient: it only sees its samples).

Bound near the ends: MBM goals can be 0.3 mm from an obstacle, so a fixed lower bound ``margin_m`` would make
the last samples infeasible. ``b(s) = e + (margin_m - e) * min(1, d_s / relax_s)``, where ``d_s`` is the
distance (in s) to the nearer end and ``e`` half that end's clearance (capped at ``margin_m``).

``planners.field_kto`` (``field-kto``) is this program with a scene field as its only collision constraint (the
methods of ``KtoPlanner`` that reach the constraint are its hooks).

Benchmark columns: ``field = "exact"`` (no learned or sampled field; Drake's geometry) and
``solver = "ipopt"``. ``steps`` are IPOPT iterations, summed over the solves (read from IPOPT's output file), ``field_time_s``
is 0 (the distance queries run inside the solver and are not separated), ``plan_time_s`` the solve.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import time
from dataclasses import dataclass, field, fields

import numpy as np

from ..limits import MBM, JointLimits, get_limits
from .registry import resolve_options
from .result import DENSE_STEP_RAD, PlanResult, check_own_oracle, verify
from .status import PlanStatus

DRAKE_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, ValueError)
"""What Drake raises for a failure inside its C++ code (pybind11: std::runtime_error / logic_error as
RuntimeError, std::invalid_argument as ValueError); the run then fails (``PlanStatus.SOLVER_FAILED``)."""

KTO_FIELD = "exact"
"""The ``field`` column of drake-kto rows: Drake's exact geometry, no field."""
KTO_SOLVER = "ipopt"
"""The ``solver`` column of drake-kto rows."""
KTO_PLANNER = "drake-kto"


@dataclass
class KtoSplineOptions:
    """The options drake-kto and field-kto share: the spline, its bounds, the solver and the refinement (units:
    rad, s). The collision bound is each planner's own (``KtoOptions.margin_m``, m; field-kto's ``margin``, field
    units).

    Attributes:
        num_control_points: B-spline control points (start and goal included).
        spline_order: B-spline order (4: cubic).
        n_collision_samples: interior values of s where the collision constraint is imposed (evenly spaced; the
            dense check afterwards looks between them too).
        relax_s: the bound ramps down towards its value at the end within this s of each end.
        max_velocity: joint velocity bound (rad/s; the path is scaled to its duration).
        min_duration, max_duration: duration bounds, s.
        goal_tol: goal tolerance on ``||q(1) - goal||``, rad.
        limits: joint limits (``JointLimits`` or a name; default ``MBM``). A goal outside them is clipped.
        time_limit_s: IPOPT's ``max_wall_time`` (None: none).
        max_iter: IPOPT's ``max_iter`` (per solve).
        refine_rounds: after a solve whose sampled spline (samples <= 0.01 rad apart) collides, add constraints
            where it does (``refine_samples`` at most: the ends and middle of each colliding run) and re-solve from
            that solution, up to this many times within the time limit (0: one solve, the plain straight-line-guess
            KTO).
        refine_samples: the most constraints one refinement round adds.
        timing: time-parameterise a successful path after the judge's check (``PlanResult.trajectory``: the
            Panda's datasheet velocity and acceleration limits, corner blends checked by Drake); not in the plan
            time. Off by default.
        solver_options: extra IPOPT options (name -> value).
    """

    num_control_points: int = 10
    spline_order: int = 4
    n_collision_samples: int = 25
    relax_s: float = 0.1
    max_velocity: float = 2.0
    min_duration: float = 0.1
    max_duration: float = 20.0
    goal_tol: float = 0.01
    limits: JointLimits | str = MBM
    time_limit_s: float | None = 60.0
    max_iter: int = 1000
    refine_rounds: int = 3
    refine_samples: int = 12
    timing: bool = False
    solver_options: dict = field(default_factory=dict)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass
class KtoOptions(KtoSplineOptions):
    """Options of the drake-kto planner (units: m, rad, s): ``KtoSplineOptions`` and Drake's distance bound.

    Attributes:
        margin_m: lower bound on the minimum signed distance (robot vs scene and robot vs itself), m; "collides"
            for the refinement is Drake's ``in_collision`` on the sampled spline.
        influence_distance_offset: Drake's influence distance above the bound, m.
    """

    margin_m: float = 0.002
    influence_distance_offset: float = 0.01


_ITER_RE = re.compile(r"Number of Iterations\.*:\s*(\d+)")


def _refine_points(bad: np.ndarray, n: int, limit: int) -> list[float]:
    """s values to constrain for colliding sample indices ``bad`` of ``n`` evenly spaced samples: the ends and
    the middle of each run of consecutive colliding samples, at most ``limit`` in all (runs spread evenly)."""
    runs = np.split(bad, np.flatnonzero(np.diff(bad) > 1) + 1)
    pts: list[float] = []
    for run in runs:
        idx = sorted({int(run[0]), int(run[len(run) // 2]), int(run[-1])})
        pts.extend(i / (n - 1) for i in idx)
    pts = [p for p in pts if 0.0 < p < 1.0]
    if len(pts) > limit:
        pts = [pts[i] for i in np.linspace(0, len(pts) - 1, limit).round().astype(int)]
    return sorted(set(pts))


def sample_spline(traj, max_step: float = DENSE_STEP_RAD, n0: int = 100) -> np.ndarray:
    """(K, 7) samples of a Drake trajectory, evenly spaced in time, no joint moving more than ``max_step``; (2, 7)
    NaN for a trajectory whose times are not finite (a KTO iterate with a NaN duration: evaluating it would abort
    the process in Drake's ``BsplineBasis``)."""
    t0, t1 = traj.start_time(), traj.end_time()
    if not (np.isfinite(t0) and np.isfinite(t1)):
        return np.full((2, traj.rows()), np.nan)
    pts = np.array([traj.value(t).ravel() for t in np.linspace(t0, t1, n0)])
    step = float(np.abs(np.diff(pts, axis=0)).max()) if len(pts) > 1 else 0.0
    if step > max_step:
        n = math.ceil((n0 - 1) * step / max_step * 1.2) + 1
        pts = np.array([traj.value(t).ravel() for t in np.linspace(t0, t1, n)])
    return pts


class KtoPlanner:
    """Drake ``KinematicTrajectoryOptimization`` on an oracle's exact geometry.

    The collision constraint is reached through a few methods that field-kto (``planners.field_kto``) replaces
    with the field's: ``_end_relief`` (the bound at the two ends), ``_add_collision`` (constraints at given s),
    ``_colliding`` (the dense samples a refinement round constrains), ``_judge`` (the oracle ``verify`` uses)
    and the run hooks ``_begin`` / ``_interrupted`` / ``_end`` / ``_columns``.

    Args:
        oracle: the problem's ``DrakeOracle`` (its plant and scene graph are used by the constraint, and its
            ``check_path`` judges the result).
        options: ``KtoOptions`` (or keyword arguments with the same names).
    """

    planner_name = KTO_PLANNER

    def __init__(self, oracle, options: KtoOptions | None = None, **kwargs) -> None:
        o = self.opt = resolve_options(KTO_PLANNER, options, kwargs)
        self._check_spline_options()
        if o.margin_m < 0:
            raise ValueError("margin_m must be >= 0")
        if o.influence_distance_offset <= 0:
            raise ValueError("influence_distance_offset must be > 0")
        self.oracle = oracle
        self.margin = float(o.margin_m)
        self.limits = get_limits(o.limits)
        self.system = oracle.system
        # The constraint evaluates on its own context (the oracle's is used by check_path).
        self._context = self.system.create_context()
        self._plant_context = self.system.plant.GetMyMutableContextFromRoot(self._context)
        self._constraints: dict[float, object] = {}

    def _check_spline_options(self) -> None:
        o = self.opt
        if o.num_control_points < o.spline_order or o.n_collision_samples < 0:
            raise ValueError("num_control_points must be >= spline_order and n_collision_samples >= 0")
        if o.relax_s <= 0:
            raise ValueError("relax_s must be > 0")

    @classmethod
    def create(cls, name: str, field, solver: str, oracle, options: KtoOptions) -> KtoPlanner:
        """The ``Planner`` protocol's constructor (no field; ``oracle``: the exact geometry and the judge)."""
        return cls(oracle, options)

    # ------------------------------------------------------------------ the collision constraint (drake-kto's)
    def _constraint(self, bound: float):
        from pydrake.multibody.inverse_kinematics import MinimumDistanceLowerBoundConstraint

        key = round(float(bound), 6)
        if key not in self._constraints:
            self._constraints[key] = MinimumDistanceLowerBoundConstraint(
                self.system.plant, key, self._plant_context, None, self.opt.influence_distance_offset
            )
        return self._constraints[key]

    def _end_relief(self, start: np.ndarray, goal: np.ndarray) -> tuple[float, float]:
        """Half the clearance (capped at the margin) of start and goal: the bound at the two ends."""
        o = self.opt
        cap = o.margin_m + o.influence_distance_offset
        d = self.oracle.min_distance(np.stack([start, goal]), max_distance=cap, include_self=True).distance
        e = 0.5 * np.clip(d, 0.0, o.margin_m)
        return float(e[0]), float(e[1])

    def _add_collision(self, kto, s: np.ndarray, b: np.ndarray) -> None:
        """Constrain the path at the values ``s`` with the lower bounds ``b``."""
        for si, bi in zip(s, b, strict=True):
            kto.AddPathPositionConstraint(self._constraint(bi), float(si))

    def _colliding(self, path: np.ndarray, e_ends: tuple[float, float]) -> np.ndarray:
        """Indices of the (K, 7) dense samples (evenly spaced in s) that a refinement round constrains."""
        return np.flatnonzero(self.oracle.in_collision(path))

    def _judge(self, oracle):
        """The oracle that judges the result (drake-kto: its own)."""
        check_own_oracle(self.oracle, oracle)
        return self.oracle

    # ------------------------------------------------------------------ run hooks (nothing to do for drake-kto)
    def _begin(self, t_start: float) -> None:
        """Before the run (``t_start``: its ``time.perf_counter()``)."""

    def _interrupted(self) -> tuple[PlanStatus, str] | None:
        """Before the first solve and after each: (status, reason) if the run must stop there, else None. After a
        solve, a ``TIMEOUT`` still judges that solve's iterate (as IPOPT's own wall-time stop does); any other
        status discards it (the previous solve's path, if any, is judged)."""
        return None

    def _end(self) -> None:
        """After the run (also after a failure)."""

    def _columns(self) -> dict:
        """``PlanResult`` attributes of the run beside the planner's: ``field_name`` and the field's statistics."""
        return {"field_name": KTO_FIELD}

    def _solver_time_less_field(self, solve_time: float) -> float:
        """The solve time less the field time inside the solves (drake-kto: no field)."""
        return solve_time

    def _ipopt_defaults(self) -> dict:
        """IPOPT options under ``solver_options`` (which override them; drake-kto: none, IPOPT's own defaults)."""
        return {}

    # ------------------------------------------------------------------ the bound and the solve
    def _bound_at(self, s: float, e0: float, e1: float) -> float:
        o = self.opt
        e = e0 if s <= 0.5 else e1
        return e + (self.margin - e) * min(1.0, min(s, 1.0 - s) / o.relax_s)

    def _samples(self, e_ends: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        s = np.linspace(0.0, 1.0, self.opt.n_collision_samples + 2)[1:-1]
        return s, np.array([self._bound_at(float(x), *e_ends) for x in s])

    def bounds(self, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s_i, b_i): the interior collision samples and their lower bounds (m; field-kto: field units)."""
        return self._samples(self._end_relief(start, goal))

    def _solve(self, prog, time_limit: float | None):
        """One IPOPT solve: (result, iterations, wall time)."""
        from pydrake.solvers import IpoptSolver, SolverOptions

        o = self.opt
        opts = SolverOptions()
        sid = IpoptSolver.id()
        opts.SetOption(sid, "print_level", 0)
        opts.SetOption(sid, "max_iter", int(o.max_iter))
        if time_limit is not None:
            opts.SetOption(sid, "max_wall_time", max(0.1, float(time_limit)))
        for k, v in {**self._ipopt_defaults(), **o.solver_options}.items():
            opts.SetOption(sid, str(k), v)
        fd, log = tempfile.mkstemp(prefix="kto_ipopt_", suffix=".txt")
        os.close(fd)
        try:
            opts.SetOption(sid, "output_file", log)
            opts.SetOption(sid, "file_print_level", 3)
            t0 = time.perf_counter()
            result = IpoptSolver().Solve(prog, None, opts)
            dt = time.perf_counter() - t0
            with open(log, errors="replace") as fh:
                m = _ITER_RE.search(fh.read())
        finally:
            os.unlink(log)
        return result, int(m.group(1)) if m else 0, dt

    def _program(self, start: np.ndarray, goal: np.ndarray):
        """The KTO without its collision constraint: costs, bounds, the ends, the straight-line guess."""
        from pydrake.planning import KinematicTrajectoryOptimization
        from pydrake.trajectories import BsplineTrajectory

        o = self.opt
        kto = KinematicTrajectoryOptimization(7, o.num_control_points, o.spline_order, 1.0)
        kto.AddDurationCost(1.0)
        kto.AddPathLengthCost(1.0)
        kto.AddPositionBounds(self.limits.lower, self.limits.upper)
        kto.AddVelocityBounds(-o.max_velocity * np.ones(7), o.max_velocity * np.ones(7))
        kto.AddDurationConstraint(o.min_duration, o.max_duration)
        kto.AddPathPositionConstraint(start, start, 0.0)
        kto.AddPathPositionConstraint(goal, goal, 1.0)
        kto.AddPathVelocityConstraint(np.zeros(7), np.zeros(7), 0.0)
        kto.AddPathVelocityConstraint(np.zeros(7), np.zeros(7), 1.0)
        cps = np.linspace(start, goal, kto.num_control_points()).T  # (7, N) straight line
        kto.SetInitialGuess(BsplineTrajectory(kto.basis(), cps))
        return kto

    def plan(self, start: np.ndarray, goal: np.ndarray, oracle=None) -> PlanResult:
        """Optimise a path from ``start`` to ``goal`` ((7,) rad) and judge it with the oracle's dense check
        (``oracle``: None or this planner's own)."""
        judge = self._judge(oracle)
        o = self.opt
        start = np.asarray(start, dtype=np.float64).reshape(7)
        goal_in = np.asarray(goal, dtype=np.float64).reshape(7)
        goal = self.limits.clip(goal_in)
        t_start = time.perf_counter()
        failure = None
        status = ""
        iterations = 0
        solver_ok = False
        path = np.stack([start, start])
        solve_time = 0.0
        n_refined = 0
        failed_as = None
        late_stop = None  # (status, reason) of a solve cut short whose run still judges a path
        self._begin(t_start)
        try:
            e_ends = self._end_relief(start, goal)
            stop = self._interrupted()
            if stop is not None:
                failed_as, failure = stop
                raise _Stop
            kto = self._program(start, goal)
            prog = kto.get_mutable_prog()
            if self.opt.n_collision_samples > 0:
                self._add_collision(kto, *self._samples(e_ends))
            rounds = 0
            while True:
                remaining = None if o.time_limit_s is None else o.time_limit_s - (time.perf_counter() - t_start)
                result, its, dt = self._solve(prog, remaining)
                iterations += its
                solve_time += dt
                status = result.get_solver_details().ConvertStatusToString()
                stop = self._interrupted()
                if stop is not None and stop[0] is not PlanStatus.TIMEOUT:
                    # A failure that makes this solve's iterate untrustworthy: the last solution (if any) stands.
                    if rounds == 0:
                        failed_as, failure = stop
                        path = np.stack([start, start])
                    else:
                        late_stop = stop
                    break
                solver_ok = bool(result.is_success())
                traj = kto.ReconstructTrajectory(result)
                path = sample_spline(traj)
                if not np.all(np.isfinite(path)):
                    failure = f"ipopt returned a non-finite trajectory ({status})" if stop is None else stop[1]
                    failed_as = PlanStatus.SOLVER_FAILED if stop is None else stop[0]
                    path = np.stack([start, start])
                    break
                if stop is not None:  # the time is up: this iterate is judged, as after IPOPT's own wall-time stop
                    late_stop = stop
                    break
                if rounds >= o.refine_rounds or "wall time" in status.lower():
                    break
                remaining = None if o.time_limit_s is None else o.time_limit_s - (time.perf_counter() - t_start)
                if remaining is not None and remaining < 0.5:
                    break
                bad = self._colliding(path, e_ends)
                if len(bad) == 0:
                    break
                # Refinement: constrain the spline where its samples collide, re-solve from the last solution.
                rounds += 1
                s_new = np.array(_refine_points(bad, len(path), o.refine_samples))
                if len(s_new):
                    self._add_collision(kto, s_new, np.array([self._bound_at(float(x), *e_ends) for x in s_new]))
                kto.SetInitialGuess(traj)
            n_refined = rounds
        except _Stop:
            pass
        except DRAKE_ERRORS as exc:  # Drake's failure ends this run, never the benchmark
            failure = f"{self.planner_name} raised {type(exc).__name__}: {exc}"
            failed_as = PlanStatus.SOLVER_FAILED
        finally:
            self._end()
        plan_time = time.perf_counter() - t_start
        cols = self._columns()
        res = PlanResult.unverified(
            path,
            goal_in,
            o.goal_tol,
            plan_time_s=plan_time,
            solver_time_s=self._solver_time_less_field(solve_time),
            steps=iterations,
            iterations=iterations,
            failure_reason=failure,
            status=failed_as,
            planner=self.planner_name,
            solver=KTO_SOLVER,
            solver_status=status,
            extra={"solver_ok": solver_ok, "refine_rounds": n_refined},
            **cols,
        )
        if failure is not None:
            return res
        res = verify(res, judge, self.limits, timing=o.timing)
        if res.success:
            return res
        if late_stop is not None:  # the solve (or refinement round) that might have mended it was cut short
            where = f" in refinement round {n_refined}" if n_refined else ""
            res.status = late_stop[0]
            res.failure_reason = f"{late_stop[1]}{where}; {res.failure_reason}"
        elif "wall time" in status.lower():
            res.failure_reason = f"timeout after {o.time_limit_s:g} s (ipopt: {status}); {res.failure_reason}"
            res.status = PlanStatus.TIMEOUT
        return res


class _Stop(Exception):
    """Ends a run before its first solve (``KtoPlanner._interrupted`` said so)."""


def plan_kto(problem_or_start_goal, oracle=None, **options) -> PlanResult:
    """One drake-kto run: ``plan(problem_or_start_goal, None, planner="drake-kto", oracle=oracle, **options)`` (an
    MBM ``Problem``: its oracle is built, ``limits=MBM``; ``(start, goal)``: with an ``oracle``). Unknown option
    names raise; failures inside the run give a ``PlanResult`` with its status and ``failure_reason``."""
    from .api import plan

    return plan(problem_or_start_goal, None, solver=KTO_SOLVER, planner=KTO_PLANNER, oracle=oracle, **options)
