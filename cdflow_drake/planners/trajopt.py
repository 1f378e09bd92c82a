"""Trajectory optimisation over N knots (DESIGN.md section 4).

Decision variables: the N-2 interior knots (start and goal are fixed). Cost:
``w_len * sum_i ||q_{i+1} - q_i||^2 + w_acc * sum_i ||q_{i+1} - 2 q_i + q_{i-1}||^2`` (squared length, which
also spaces the knots evenly, plus optional smoothness). Constraint: ``C >= m`` at the interior knots and at
``between`` evenly spaced points inside each segment (midpoints by default), all in one batched
``FieldCallback`` call; joint limits as bounds. Solved by IPOPT (``nlpsol``, limited-memory Hessian) or by
``sqpmethod`` with qrqp/osqp/qpoases; by default both use the exact Hessian of the cost with the field's
curvature dropped (``FieldCallback(hessian="gauss-newton")``), so each SQP subproblem is a convex QP;
``limited-memory`` (L-BFGS) is an option.

Margins: ``m * min(1, d_start / r, d_goal / r)``, with d the joint distance of the sample's position on the
initial straight line to the start/goal and ``r = goal_relax_radius``: the full margin along the path,
shrinking to 0 at the fixed endpoints (MBM goals may be 0.3 mm from an obstacle).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import casadi as ca
import numpy as np

from ..constraints.casadi import FieldCallback
from ..constraints.evaluator import FieldDeadlineError, FieldEvaluator, as_evaluator
from ..limits import MBM, JointLimits, get_limits
from .reactive import default_margin
from .result import PlanResult, verify
from .solvers import AbortCallback, check_solver_name, iteration_count, make_nlpsol, solve_ok


@dataclass
class TrajoptOptions:
    """Options of the trajectory-optimisation planner.

    Attributes:
        n_knots: knots including start and goal.
        between: constraint samples inside each segment (1: midpoints).
        margin: constraint margin in field units (None: 0.01 m for ``sdf``, 0.02 rad otherwise).
        goal_relax_radius: the margin shrinks linearly to 0 within this distance of start and goal, rad.
        w_len, w_acc: weights of the squared-length and squared-second-difference costs.
        goal_tol: goal tolerance, rad (the path ends at the goal clipped into the limits).
        max_iter: solver iteration cap (IPOPT iterations or SQP iterations).
        limits: joint limits (default ``MBM``).
        time_limit_s: wall-time limit (None: none).
        ipopt_hessian: IPOPT's Hessian: ``exact`` (default; the cost's exact Hessian, the field's curvature
            dropped: Gauss-Newton-like, 4x fewer iterations than L-BFGS here) or ``limited-memory``.
        sqp_hessian: ``exact`` (cost curvature only; convex QPs) or ``limited-memory`` (BFGS).
        init: (N, 7) initial knots (None: the straight line).
        solver_options: extra CasADi ``nlpsol`` options.
    """

    n_knots: int = 24
    between: int = 1
    margin: float | None = None
    goal_relax_radius: float = 0.2
    w_len: float = 1.0
    w_acc: float = 0.0
    goal_tol: float = 0.01
    max_iter: int = 200
    limits: JointLimits | str = MBM
    time_limit_s: float | None = 60.0
    ipopt_hessian: str = "exact"
    sqp_hessian: str = "exact"
    init: np.ndarray | None = None
    solver_options: dict = field(default_factory=dict)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


class TrajoptPlanner:
    """Knot trajectory optimisation with one solver; the CasADi solver is built once (for ``n_knots``).

    Args:
        field: a ``SceneField`` (or torch callable, or ``FieldEvaluator``).
        solver: ``ipopt``, or ``qrqp``/``osqp``/``qpoases`` (``sqpmethod`` with that QP solver).
        options: ``TrajoptOptions`` (or keyword arguments with the same names).
    """

    planner_name = "trajopt"

    def __init__(self, field, solver: str = "ipopt", options: TrajoptOptions | None = None, **kwargs) -> None:
        self.solver = check_solver_name(solver)
        if options is not None and kwargs:
            raise ValueError("pass either options or keyword options, not both")
        if options is None:
            bad = set(kwargs) - set(TrajoptOptions.names())
            if bad:
                raise ValueError(f"unknown trajopt option(s) {sorted(bad)}; valid: {', '.join(TrajoptOptions.names())}")
            options = TrajoptOptions(**kwargs)
        o = self.opt = options
        if o.n_knots < 3 or o.between < 0:
            raise ValueError("n_knots must be >= 3 and between >= 0")
        self.evaluator: FieldEvaluator = as_evaluator(field)
        self.limits = get_limits(o.limits)
        self.margin = default_margin(self.evaluator.units) if o.margin is None else float(o.margin)
        N, b = o.n_knots, o.between
        self.n_int = N - 2
        # Sample positions as weights on the full knot list (N knots): interior knots, then segment points.
        taus, W = [], []
        for i in range(1, N - 1):
            w = np.zeros(N)
            w[i] = 1.0
            W.append(w)
            taus.append(i / (N - 1))
        for i in range(N - 1):
            for j in range(1, b + 1):
                t = j / (b + 1)
                w = np.zeros(N)
                w[i], w[i + 1] = 1 - t, t
                W.append(w)
                taus.append((i + t) / (N - 1))
        self.sample_weights = np.asarray(W)  # (M, N)
        self.sample_tau = np.asarray(taus)
        self.n_samples = len(W)
        self._build()

    def _build(self) -> None:
        o = self.opt
        N = o.n_knots
        X = ca.MX.sym("X", 7, self.n_int)
        p = ca.MX.sym("p", 7, 2)  # start, goal
        Qall = ca.horzcat(p[:, 0], X, p[:, 1])  # (7, N)
        samples = ca.mtimes(Qall, ca.DM(self.sample_weights.T))  # (7, M)
        hess = "none"
        if (self.solver == "ipopt" and o.ipopt_hessian == "exact") or (
            self.solver != "ipopt" and o.sqp_hessian == "exact"
        ):
            hess = "gauss-newton"
        self._callback = FieldCallback(self.evaluator, self.n_samples, hessian=hess, name="field_knots")
        d1 = Qall[:, 1:] - Qall[:, :-1]
        f = o.w_len * ca.sumsqr(d1)
        if o.w_acc > 0 and N >= 3:
            f += o.w_acc * ca.sumsqr(d1[:, 1:] - d1[:, :-1])
        nlp = {"x": ca.vec(X), "p": ca.vec(p), "f": f, "g": self._callback(samples)}
        extra = dict(o.solver_options)
        if self.solver == "ipopt":
            extra.setdefault("ipopt.max_iter", o.max_iter)
            if o.time_limit_s is not None:
                extra.setdefault("ipopt.max_wall_time", float(o.time_limit_s))
            h = o.ipopt_hessian
        else:
            extra.setdefault("max_iter", o.max_iter)
            h = o.sqp_hessian
        self._abort = AbortCallback(7 * self.n_int, self.n_samples, 14, self._should_stop)
        self._nlp = make_nlpsol(self.solver, nlp, h, extra, abort=self._abort)

    def _should_stop(self) -> bool:
        ev = self.evaluator
        return ev.error is not None or (ev.deadline is not None and time.perf_counter() > ev.deadline)

    def set_field(self, field) -> None:
        """Use another field with the same solver object."""
        self.evaluator.rebind(field)
        if self.opt.margin is None:
            self.margin = default_margin(self.evaluator.units)

    def margins(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(M,) per-sample margins, relaxed near the fixed start and goal."""
        L = float(np.linalg.norm(goal - start))
        r = self.opt.goal_relax_radius
        d = np.minimum(self.sample_tau, 1 - self.sample_tau) * L
        return self.margin * np.minimum(1.0, d / r)

    def plan(self, start: np.ndarray, goal: np.ndarray, oracle=None) -> PlanResult:
        """Optimise knots from ``start`` to ``goal``; verify the knot path with ``oracle`` if given."""
        o = self.opt
        start = np.asarray(start, dtype=np.float64).reshape(7)
        goal_in = np.asarray(goal, dtype=np.float64).reshape(7)
        goal = self.limits.clip(goal_in)
        ev = self.evaluator
        ev.reset_stats()
        ev.clear_cache()
        t_start = time.perf_counter()
        ev.deadline = None if o.time_limit_s is None else t_start + o.time_limit_s
        ev.soft_fail = True
        if o.init is None:
            init = np.linspace(start, goal, o.n_knots)
        else:
            init = np.asarray(o.init, dtype=np.float64).reshape(o.n_knots, 7)
        x0 = self.limits.clip(init[1:-1]).reshape(-1)  # column j of X = knot j: vec() is column-major
        lbx = np.tile(self.limits.lower, self.n_int)
        ubx = np.tile(self.limits.upper, self.n_int)
        failure = None
        status = ""
        iterations = 0
        solver_ok = False
        X = init[1:-1].copy()
        solver_time = 0.0
        field_in_solver = 0.0
        try:
            t0 = time.perf_counter()
            sol = self._nlp(
                x0=x0,
                p=np.concatenate([start, goal]),
                lbx=lbx,
                ubx=ubx,
                lbg=self.margins(start, goal),
                ubg=np.inf,
            )
            solver_time = time.perf_counter() - t0
            field_in_solver = ev.time_s
            stats = self._nlp.stats()
            status = str(stats.get("return_status", ""))
            iterations = iteration_count(stats)
            solver_ok = solve_ok(stats)
            Xs = np.asarray(sol["x"], dtype=np.float64).reshape(self.n_int, 7)
            if np.all(np.isfinite(Xs)):
                X = Xs
            else:
                failure = f"{self.solver} returned non-finite knots ({status})"
            past = ev.deadline is not None and time.perf_counter() > ev.deadline
            if ev.timed_out or "Maximum_WallTime_Exceeded" in status or (past and "User_Requested_Stop" in status):
                failure = f"timeout after {o.time_limit_s:g} s ({status})"
            elif ev.error is not None:
                failure = f"field evaluation failed: {type(ev.error).__name__}: {ev.error}"
        except FieldDeadlineError:
            failure = f"timeout after {o.time_limit_s:g} s"
        except Exception as exc:  # a solver exception ends this run, never the benchmark
            failure = f"{self.solver} raised {type(exc).__name__}: {exc}"
        finally:
            ev.deadline = None
            ev.soft_fail = False
            if solver_time == 0.0:
                solver_time = time.perf_counter() - t_start
                field_in_solver = ev.time_s
        plan_time = time.perf_counter() - t_start
        path = np.vstack([start, self.limits.clip(X), goal])
        res = PlanResult.unverified(
            path,
            goal_in,
            o.goal_tol,
            plan_time_s=plan_time,
            field_time_s=ev.time_s,
            solver_time_s=solver_time - field_in_solver,
            steps=iterations,
            iterations=iterations,
            failure_reason=failure,
            planner=self.planner_name,
            solver=self.solver,
            field_name=ev.name,
            n_field_calls=ev.n_calls,
            n_field_configs=ev.n_configs,
            solver_status=status,
            extra={"solver_ok": solver_ok, "n_samples": self.n_samples},
        )
        if failure is None and not res.reached_goal:
            res.failure_reason = f"goal outside the joint limits: {res.track_error_rad:.3g} rad from the clipped goal"
        return verify(res, oracle, self.limits)
