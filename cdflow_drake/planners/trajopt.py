"""Trajectory optimisation over N knots (docs/design.md, "Trajectory optimisation").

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

Robust mode (``TRAJOPT_PRESETS["robust"]``, off by default; every piece is also an option of its own):

- ``init_path="reactive"``: the knots start on the path of the robust reactive planner (the same field, the
  Drake safety filter, escapes and connect; ``seed_solver`` takes its steps), instead of the straight line,
  which runs through the shelves and boxes of most MBM scenes. A verified seed is shortcut greedily (every new
  segment dense-checked by Drake) and its vertices become knots, so the initial knot path passes the dense
  check. The seed's time counts in ``plan_time_s``. The seed comes from a planner passed in (``seed_planner``;
  default ``default_seed_planner``, the robust reactive one). Runs given the same ``seed_cache`` dict (the
  benchmark gives one to the four solvers of one problem) share one seed run: each result reports its time,
  ``extra["seed_reused"]`` says which.
- ``exact_rounds=R``: after each solve the knot path is checked densely with the oracle (Drake), and each
  colliding stretch gets exact rows ``d(q) >= exact_margin`` (Drake's minimum distance, robot vs scene and
  robot vs itself, at that interpolation weight of its segment's knots); then the problem is solved again, at
  most R more times (lazy constraint generation, as TrajOpt adds contacts where they occur).
- ``trust_radius``: a trust region around the last knots that passed the check (TrajOpt's accept/shrink
  loop); with a verified seed the returned path always passes the dense check, which still judges it.

Field-alone mode (``TRAJOPT_PRESETS["field-robust"]``, the default preset of ``benchmarks.mbm``):
``init_path="field-reactive"`` seeds the knots with the path of the field-alone reactive planner
(``REACTIVE_PRESETS["field-robust"]``: its steps, joins and shortcuts certified by the field's ``FieldGuard``; no
Drake query), its corners on knots where they fit (``knots_on_polyline``), else the path resampled by arc length.
The knots are then optimised with the field as the only collision constraint, the margins following the seed's
own (``_seed_margins``: relaxed near start and goal by the knots' distance to them, down to the field's value
there where that is below 0). The optimised knot path is kept only if it is shorter than the seed's path, its
sharpest corner is no sharper (``sharpest_turn_rad``) and the seed planner's ``FieldGuard`` certifies every
segment of it; where it is refused, its blends with the initial knots (halfway, a quarter, ...: shorter than the
seed, the length being convex) are tried in turn (``extra["blend"]``); otherwise the plan is the seed's path
itself (``extra["kept_seed"]`` and ``extra["seed_kept_because"]``). So the result is never longer or rougher than
its seed, and Drake's first word on it is the judge's. Knots held on the seed's path (near start and goal) are
parameters of the NLP, not bounds with lb = ub.

The loop is a small state machine (``_Phase``: SOLVE -> CHECK -> SOLVE ... -> DONE) over its state (``_Loop``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field, fields
from enum import Enum

import casadi as ca
import numpy as np

from ..constraints.casadi import FieldCallback
from ..constraints.evaluator import FieldDeadlineError, FieldEvaluator, as_evaluator
from ..limits import MBM, JointLimits, get_limits
from .field_guard import DIP_FRACTION, FieldGuard
from .reactive import FIELD_MARGIN, REACTIVE_PRESETS, ReactiveOptions, ReactivePlanner, resolve_margin
from .refine import ExactClearance, colliding_samples, knots_on_polyline, resample_path, shortcut_path
from .registry import resolve_options
from .result import PlanResult, verify
from .solvers import (
    CASADI_SOLVERS,
    SOLVER_ERRORS,
    AbortCallback,
    check_solver_name,
    iteration_count,
    make_nlpsol,
    solve_ok,
)
from .status import Failure, PlanStatus

INIT_PATHS: tuple[str, ...] = ("line", "reactive", "field-reactive")

TRAJOPT_PRESETS: dict[str, dict] = {
    "paper": {},
    "field-robust": {
        "init_path": "field-reactive",
        "margin": FIELD_MARGIN,
        "between": 3,
        "link_rows": False,
        "w_acc": 1.0,
        "tol_du": 1e-2,
        "max_iter": 10,
        "n_knots": 16,
    },
    "robust": {"init_path": "reactive", "exact_rounds": 4, "tol_du": 1e-2, "max_iter": 20, "trust_radius": 0.1},
}
"""Named option sets, the same names as ``REACTIVE_PRESETS``: ``paper`` = the defaults (straight-line start,
the field alone); ``field-robust`` = knots from the field-alone reactive planner's path (``REACTIVE_PRESETS
["field-robust"]``), the field as the only collision constraint at that planner's margin (``FIELD_MARGIN``) at
the knots and 3 points inside each segment, the scene minimum's row only (no per-link rows: the guard certifies
the minimum), 16 knots, a smoothness weight of 1, a stationarity tolerance of 1e-2 and 10 iterations, the optimised
path (or a blend of it with the seed's knots) kept only where it beats the seed (module docstring, "Field-alone
mode"); ``robust`` = knots from the shortcut robust reactive path, up to 4 more solves
with exact rows where the dense check collides, a 0.1 rad trust region, a stationarity tolerance of 1e-2 and 20
iterations per solve."""

ANYTIME_FRACTION = 0.9
"""With a trust region (accepted knots always pass the dense check) the solves stop at this fraction of
``time_limit_s`` and the last accepted knots are returned."""

EXACT_SLOT_CHUNK = 8
"""Exact rows are added in solver objects built for multiples of this many rows (unused rows are inactive)."""

EXACT_SLOTS = 64
"""Exact rows at most, over all rounds (4 rounds of the robust preset add a few dozen at most)."""


@dataclass
class TrajoptOptions:
    """Options of the trajectory-optimisation planner.

    Attributes:
        n_knots: knots including start and goal.
        between: constraint samples inside each segment (1: midpoints).
        margin: constraint margin in field units (None: 0.01 m for ``sdf``, 0.02 rad otherwise; a mapping {units:
            value} picks by the field's units, as ``FIELD_MARGIN``).
        goal_relax_radius: the margin shrinks linearly to 0 within this distance of start and goal, rad.
        w_len, w_acc: weights of the squared-length and squared-second-difference costs.
        goal_tol: goal tolerance, rad (the path ends at the goal clipped into the limits).
        max_iter: solver iteration cap (IPOPT iterations or SQP iterations).
        limits: joint limits (default ``MBM``).
        time_limit_s: wall-time limit (None: none).
        ipopt_hessian: IPOPT's Hessian: ``exact`` (default; the cost's exact Hessian, the field's curvature
            dropped: Gauss-Newton-like, 4x fewer iterations than L-BFGS here) or ``limited-memory``.
        sqp_hessian: ``exact`` (cost curvature only; convex QPs) or ``limited-memory`` (BFGS).
        init: (N, 7) initial knots (None: ``init_path``).
        init_path: the initial knots when ``init`` is None: ``line`` (the straight line), ``reactive`` (the
            robust reactive planner's path with the same field; a verified one shortcut by Drake with its
            vertices as knots, else resampled by arc length; needs a ``DrakeOracle``) or ``field-reactive`` (the
            field-alone reactive planner's path, no Drake query; the result is the optimised path only where it
            beats that seed, else the seed's path: module docstring, "Field-alone mode").
        seed_solver: the reactive seed's solver (the default seed planner's; a ``seed_planner`` passed to the
            constructor has its own).
        seed_cache: a dict the caller keeps for the plans of one problem (the benchmark keeps one per problem and
            field, shared by its solvers): the seed run is made once and reused (``extra["seed_reused"]``, its
            time counted in every plan); None: every plan makes its own seed run.
        exact_rounds: re-solves after the first, each after a dense check (exact rows at its collisions;
            with ``trust_radius`` also after a passing check, to go on from there). 0: one solve, no check.
            Needs a ``DrakeOracle``. ``extra["rounds"]``: (iterations, colliding samples, stretches) per check.
        exact_margin: clearance the exact rows ask for, m (shrinks near start and goal like ``margin``).
        trust_radius: a trust region, rad per joint (None: none). Each solve keeps the knots within this of
            the last accepted knots; a result that passes the dense check and does not raise the cost is
            accepted (the region doubles); one that collides gets exact rows, and the region halves. Only when the initial knots pass the
            check (a shortcut reactive seed): the returned knots are then the last accepted ones, which pass.
            The field rows then ask for ``min(margin, C(accepted knots' samples))``: the field may call a
            verified path too close, and the accepted knots stay feasible. The optimiser is then anytime: at
            ``ANYTIME_FRACTION`` of ``time_limit_s`` it stops and returns the accepted knots
            (``extra["stopped_by_time"]``).
        tol_du: stationarity tolerance (None: the solvers' defaults, 1e-6 for SQP, 1e-7 for IPOPT). With a
            learned field the cost settles within ~10 iterations and then creeps along the constraint surface
            for hundreds; 1e-2 stops there. Feasibility keeps its tolerance (1e-6). IPOPT also stops after 3
            iterations in a row below 10 ``tol_du`` (its "acceptable" level).
        link_rows: one field row per link group at every sample (``c_k(q) >= margin`` for each group k), so
            that the rows stay smooth where the scene minimum switches from one link to another. None
            (default): on for fields with per-link values (``SceneField.has_per_link``), off otherwise.
        timing: time-parameterise a successful path after the judge's check (``PlanResult.trajectory``: the
            Panda's datasheet velocity and acceleration limits, corner blends checked by Drake), filling
            ``duration_s``, ``peak_velocity``, ``peak_acceleration`` and ``within_dynamic_limits``; not counted in
            the plan time. Off by default (about 0.1-0.5 s per plan).
        blend_halvings: field-alone mode: where the optimised knots do not beat the seed, the blends of the
            initial and optimised knots at 1/2, 1/4, ... (this many) are tried in turn (``extra["blend"]``: the
            weight of the optimised knots in the plan, 1 for the optimum itself, 0 for the seed's path); 0: none.
        solver_options: extra CasADi ``nlpsol`` options.
    """

    n_knots: int = 24
    between: int = 1
    margin: float | dict | None = None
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
    init_path: str = "line"
    seed_solver: str = "osqp"
    seed_cache: dict | None = None
    exact_rounds: int = 0
    exact_margin: float = 0.005
    tol_du: float | None = None
    trust_radius: float | None = None
    link_rows: bool | None = None
    timing: bool = False
    blend_halvings: int = 4
    solver_options: dict = field(default_factory=dict)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def _length(path: np.ndarray) -> float:
    """Joint-space arc length of a (K, 7) path, rad."""
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def corner_angles(path: np.ndarray) -> np.ndarray:
    """(C,) the turning angle at each corner of the (K, 7) polyline ``path``, rad: the angle between the incoming
    and outgoing directions (repeated and collinear points are no corners, so it does not depend on how a segment
    is cut into steps)."""
    from ..timing import corners

    V = corners(path)
    if len(V) < 3:
        return np.zeros(0)
    d = np.diff(V, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.arccos(np.clip(np.einsum("ij,ij->i", u[1:], u[:-1]), -1.0, 1.0))


def turning_rad(path: np.ndarray) -> float:
    """Total turning angle of the (K, 7) polyline ``path``, rad (``corner_angles`` summed; a straight line has 0)."""
    return float(corner_angles(path).sum())


def sharpest_turn_rad(path: np.ndarray) -> float:
    """The largest turning angle at a corner of the (K, 7) polyline ``path``, rad: the roughness the field-alone
    mode compares (a sharp corner is where an executed trajectory must slow down most; 0 for a straight line)."""
    a = corner_angles(path)
    return float(a.max()) if len(a) else 0.0


@dataclass
class _Seed:
    result: PlanResult  # the reactive run
    knots: np.ndarray  # (N, 7) initial knots
    knots_free: bool  # the knot path passes the dense check
    time_s: float  # the reactive run, the shortcut and the knots' check
    n_vertices: int  # vertices of the shortcut path (0: not shortcut)
    reused: bool = False
    path: np.ndarray | None = None  # field-reactive: the seed's path, the plan when the optimised one is not better
    guard: FieldGuard | None = None  # field-reactive: the certificate the optimised path must pass
    on_path: bool = False  # field-reactive: the knots lie on the seed's path with every corner a knot


class _Phase(Enum):
    """The robust loop's states: solve the knots, check the result densely, or stop."""

    SOLVE = "solve"
    CHECK = "check"
    DONE = "done"


@dataclass
class _Loop:
    """The robust loop's state (``TrajoptPlanner._run``): the accepted knots, the exact rows and the trust region."""

    X: np.ndarray  # (N-2, 7) knots: the last accepted ones with a trust region, else the last solved
    W_exact: np.ndarray  # (k, N) exact rows' knot weights
    m_exact: np.ndarray  # (k,) their margins
    radius: float | None  # the trust region, rad per joint (None: none)
    trust: bool
    m_field: np.ndarray | None = None  # (M,) the field rows' margins (None: ``TrajoptPlanner.margins``)
    fixed: np.ndarray | None = None  # (N-2,) bool: interior knots held where they start (None: none)
    rnd: int = 0
    accepted: int = 0
    status: str = ""
    iterations: int = 0
    solver_ok: bool = False
    failure: Failure | None = None
    solver_time: float = 0.0
    stopped_by_time: bool = False
    rounds: int = 0  # the round of the last solve
    history: list = field(default_factory=list)  # per checked round: iterations, colliding samples, stretches


@dataclass
class _Solve:
    X: np.ndarray
    status: str = ""
    iterations: int = 0
    ok: bool = False
    failure: Failure | None = None
    time_s: float = 0.0


def default_seed_planner(field, o: TrajoptOptions) -> ReactivePlanner:
    """The reactive planner that seeds ``o.init_path`` with ``field`` (its own evaluator), ``o.seed_solver``,
    ``o.limits`` and ``o.time_limit_s``: ``REACTIVE_PRESETS["robust"]`` (the Drake safety filter) for ``reactive``,
    ``REACTIVE_PRESETS["field-robust"]`` (the field alone) for ``field-reactive``."""
    preset = REACTIVE_PRESETS["field-robust" if o.init_path == "field-reactive" else "robust"]
    opts = ReactiveOptions(**{**preset, "limits": o.limits, "time_limit_s": o.time_limit_s})
    return ReactivePlanner(FieldEvaluator(field), o.seed_solver, opts)


class TrajoptPlanner:
    """Knot trajectory optimisation with one solver; the CasADi solver is built once (for ``n_knots``).

    Args:
        field: a ``SceneField`` (or torch callable, or ``FieldEvaluator``).
        solver: ``ipopt``, or ``qrqp``/``osqp``/``qpoases`` (``sqpmethod`` with that QP solver); the qpsolvers
            step backends are refused (``seed_solver`` may be one).
        options: ``TrajoptOptions`` (or keyword arguments with the same names).
        seed_planner: the planner whose path seeds the knots with ``init_path="reactive"`` (a ``Planner``:
            ``plan(start, goal, oracle) -> PlanResult``, its own time limit); None: ``default_seed_planner``.
    """

    planner_name = "trajopt"

    def __init__(
        self, field, solver: str = "ipopt", options: TrajoptOptions | None = None, seed_planner=None, **kwargs
    ) -> None:
        self.solver = check_solver_name(solver)
        if solver not in CASADI_SOLVERS:
            raise ValueError(
                f"trajopt runs with {', '.join(CASADI_SOLVERS)} (CasADi's nlpsol), not {solver!r}, a step backend "
                "(it may be the reactive seed's: seed_solver)"
            )
        o = self.opt = resolve_options(self.planner_name, options, kwargs)
        if o.n_knots < 3 or o.between < 0 or o.blend_halvings < 0:
            raise ValueError("n_knots must be >= 3, between >= 0 and blend_halvings >= 0")
        if o.init_path not in INIT_PATHS:
            raise ValueError(f"unknown init_path {o.init_path!r}; valid: {', '.join(INIT_PATHS)}")
        check_solver_name(o.seed_solver)
        if o.exact_rounds < 0 or o.exact_margin < 0:
            raise ValueError("exact_rounds must be >= 0 and exact_margin >= 0")
        self.evaluator: FieldEvaluator = as_evaluator(field)
        self.limits = get_limits(o.limits)
        self.margin = resolve_margin(o.margin, self.evaluator.units)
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
        hess = "none"
        if (self.solver == "ipopt" and o.ipopt_hessian == "exact") or (
            self.solver != "ipopt" and o.sqp_hessian == "exact"
        ):
            hess = "gauss-newton"
        self._hessian_mode = hess
        per_link = self.evaluator.has_per_link if o.link_rows is None else bool(o.link_rows)
        if per_link and not self.evaluator.has_per_link:
            raise ValueError(
                f"link_rows=True needs a field with per-link values; {self.evaluator.name!r} has none "
                "(use link_rows=None or False)"
            )
        self._callback = FieldCallback(
            self.evaluator, self.n_samples, hessian=hess, name="field_knots", per_link=per_link
        )
        self.n_link_rows = self._callback.n_rows  # field rows per sample: 1, or the link groups (link_rows)
        self.exact_evaluator: FieldEvaluator | None = None
        self._exact_callbacks: dict[int, FieldCallback] = {}
        self._nlps: dict[int, tuple] = {}
        self._seed_planner = seed_planner
        self._build(0)
        self._nlp = self._nlps[0][0]

    @classmethod
    def create(cls, name: str, field, solver: str, oracle, options: TrajoptOptions) -> TrajoptPlanner:
        """The ``Planner`` protocol's constructor (the oracle is passed to ``plan``)."""
        return cls(field, solver, options)

    def _build(self, k: int) -> None:
        """The solver with ``k`` exact rows (their knot weights are parameters)."""
        o = self.opt
        N = o.n_knots
        X = ca.MX.sym("X", 7, self.n_int)
        p = ca.MX.sym("p", 7, 2)  # start, goal
        # Held knots are parameters, not bounds lb = ub (an active-set QP such as QRQP cycles between the two
        # sides of such a bound): where the mask F is 1 the knot is X0, and its variable only meets a decoupled
        # pull to X0.
        F = ca.MX.sym("F", 7, self.n_int)
        X0 = ca.MX.sym("X0", 7, self.n_int)
        Xe = F * X0 + (1 - F) * X
        Qall = ca.horzcat(p[:, 0], Xe, p[:, 1])  # (7, N)
        samples = ca.mtimes(Qall, ca.DM(self.sample_weights.T))  # (7, M)
        d1 = Qall[:, 1:] - Qall[:, :-1]
        f = o.w_len * ca.sumsqr(d1) + ca.sumsqr(F * (X - X0))
        if o.w_acc > 0 and N >= 3:
            f += o.w_acc * ca.sumsqr(d1[:, 1:] - d1[:, :-1])
        g = [self._callback(samples)]
        params = [ca.vec(p), ca.vec(F), ca.vec(X0)]
        if k:
            Wx = ca.MX.sym("W", N, k)
            cb = FieldCallback(self.exact_evaluator, k, hessian=self._hessian_mode, name=f"exact_{k}")
            self._exact_callbacks[k] = cb
            g.append(cb(ca.mtimes(Qall, Wx)))
            params.append(ca.vec(Wx))
        nlp = {"x": ca.vec(X), "p": ca.vertcat(*params), "f": f, "g": ca.vertcat(*g)}
        extra = dict(o.solver_options)
        if self.solver == "ipopt":
            if o.tol_du is not None:
                extra.setdefault("ipopt.tol", float(o.tol_du))
                extra.setdefault("ipopt.acceptable_tol", 10 * float(o.tol_du))
                extra.setdefault("ipopt.acceptable_iter", 3)  # a nonsmooth field's error hovers, never settles
                extra.setdefault("ipopt.constr_viol_tol", 1e-6)
            extra.setdefault("ipopt.max_iter", o.max_iter)
            if o.init_path == "field-reactive":  # start at the seed and stay near it: a small barrier, no push
                extra.setdefault("ipopt.mu_init", 1e-4)
                extra.setdefault("ipopt.bound_push", 1e-6)
                extra.setdefault("ipopt.bound_frac", 1e-6)
            if o.time_limit_s is not None:
                extra.setdefault("ipopt.max_wall_time", float(o.time_limit_s))
            h = o.ipopt_hessian
        else:
            if o.tol_du is not None:
                extra.setdefault("tol_du", float(o.tol_du))
            extra.setdefault("max_iter", o.max_iter)
            h = o.sqp_hessian
        n_p = 14 + 14 * self.n_int + N * k
        abort = AbortCallback(7 * self.n_int, self.n_samples * self.n_link_rows + k, n_p, self._should_stop)
        self._nlps[k] = (make_nlpsol(self.solver, nlp, h, extra, abort=abort), abort)

    def _evaluators(self) -> list[FieldEvaluator]:
        return [self.evaluator] + ([self.exact_evaluator] if self.exact_evaluator is not None else [])

    def _should_stop(self) -> bool:
        now = time.perf_counter()
        return any(ev.error is not None or (ev.deadline is not None and now > ev.deadline) for ev in self._evaluators())

    def set_field(self, field) -> None:
        """Use another field with the same solver object (with ``link_rows``: another per-link field)."""
        if self._callback.per_link and not bool(getattr(as_evaluator(field).field, "has_per_link", False)):
            raise ValueError("this planner was built with per-link rows; the new field has no per-link values")
        self.evaluator.rebind(field)
        if self.opt.margin is None or isinstance(self.opt.margin, dict):
            self.margin = resolve_margin(self.opt.margin, self.evaluator.units)

    def margins(self, start: np.ndarray, goal: np.ndarray, tau: np.ndarray | None = None, margin=None) -> np.ndarray:
        """(M,) per-sample margins, relaxed near the fixed start and goal (``tau``: positions in [0, 1] of
        other samples; ``margin``: another full margin)."""
        L = float(np.linalg.norm(goal - start))
        r = self.opt.goal_relax_radius
        tau = self.sample_tau if tau is None else np.asarray(tau)
        d = np.minimum(tau, 1 - tau) * L
        return (self.margin if margin is None else margin) * np.minimum(1.0, d / r)

    # ------------------------------------------------------------------------------------------ pieces
    def _seed(self, start: np.ndarray, goal: np.ndarray, oracle) -> _Seed:
        """The seed planner's run from ``start`` to ``goal``, shortcut and turned into knots (made once per
        ``seed_cache`` for the same field object, start, goal, oracle and options)."""
        o = self.opt
        key = (
            id(self.evaluator.field),
            start.tobytes(),
            goal.tobytes(),
            o.seed_solver,
            o.time_limit_s,
            o.n_knots,
            id(oracle),
            id(self._seed_planner),
        )
        cache = o.seed_cache
        if cache is not None and key in cache:
            return dataclasses.replace(cache[key], reused=True)
        if self._seed_planner is None:
            self._seed_planner = default_seed_planner(self.evaluator.field, o)
        if o.init_path == "field-reactive":
            seed = self._field_seed(start, goal)
            if cache is not None:
                cache[key] = seed
            return seed
        t0 = time.perf_counter()
        res = self._seed_planner.plan(start, goal, oracle=oracle)
        goal_c = self.limits.clip(goal)
        n_vertices = 0
        if res.collision_free and res.reached_goal:
            # Shortcut the verified path, then put every vertex on a knot: the knot path is the shortcut one.
            poly = shortcut_path(np.vstack([res.path[:-1], goal_c]), oracle)
            n_vertices = len(poly)
            if n_vertices <= o.n_knots:
                knots = knots_on_polyline(poly, o.n_knots)
            else:
                knots = resample_path(poly, o.n_knots)
        else:  # no verified path: its end, then straight to the goal
            pts = res.path if res.reached_goal else np.vstack([res.path, goal_c])
            knots = resample_path(np.vstack([start, pts[1:-1], goal_c]), o.n_knots)
        free = colliding_samples(knots, oracle).n_colliding == 0
        seed = _Seed(res, knots, free, time.perf_counter() - t0, n_vertices)
        if cache is not None:
            cache[key] = seed
        return seed

    def _field_seed(self, start: np.ndarray, goal: np.ndarray) -> _Seed:
        """The field-alone seed (``init_path="field-reactive"``): the seed planner's run without an oracle (no Drake
        query), its corners as knots (``knots_on_polyline``; resampled by arc length when there are more than
        ``n_knots``), and the ``FieldGuard`` the optimised path must pass (the seed planner's margin, fraction,
        Lipschitz bound and goal relaxation)."""
        from ..timing import corners

        o = self.opt
        t0 = time.perf_counter()
        sp = self._seed_planner
        res = sp.plan(start, goal, oracle=None)
        goal_c = self.limits.clip(goal)
        path, on_path = None, False
        if res.reached_goal:  # the knots end where the seed ends (within goal_tol of the goal)
            path = res.path
            poly = corners(res.path)
            n_vertices = len(poly)
            on_path = n_vertices <= o.n_knots
            knots = knots_on_polyline(poly, o.n_knots) if on_path else resample_path(poly, o.n_knots)
        else:  # no path to the goal: its end, then straight to the goal
            n_vertices = 0
            knots = resample_path(np.vstack([start, res.path[1:], goal_c]), o.n_knots)
        guard = None
        if path is not None:
            so = getattr(sp, "opt", None)
            ev = self.evaluator
            vg, _ = ev(goal_c[None])
            floor = min(0.0, float(vg[0])) if ev.error is None and np.isfinite(vg[0]) else 0.0
            guard = FieldGuard(
                ev,
                float(getattr(sp, "margin", self.margin)),
                float(getattr(so, "guard_fraction", 0.5)),
                float(getattr(sp, "lipschitz", 1.0)),
                float(getattr(so, "goal_relax_radius", o.goal_relax_radius)),
                goal_c,
                floor,
            )
        return _Seed(res, knots, False, time.perf_counter() - t0, n_vertices, path=path, guard=guard, on_path=on_path)

    def _end_required(self, q: np.ndarray, end: np.ndarray, c_end: float, full: float) -> np.ndarray:
        """(B,) ``s full + (1 - s) min(0, c_end)``, ``s = min(1, ||q - end|| / goal_relax_radius)``: a requirement
        relaxed near ``end`` (field value ``c_end`` there) as the reactive rows relax theirs near the goal."""
        s = np.minimum(1.0, np.linalg.norm(np.atleast_2d(q) - end, axis=1) / self.opt.goal_relax_radius)
        return s * full + (1.0 - s) * min(0.0, c_end)

    def _seed_margins(self, knots: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(M,) field-row margins at the samples of the (N, 7) initial ``knots`` of a field-alone seed: the full
        margin relaxed near both ends (``_end_required``, by each sample's distance to start and goal), capped at
        what the knots have (``min(m, C(sample))``): knots on the seed's path are feasible, and the optimiser never
        asks the field for more than the seed has, nor lets it fall below that."""
        X = self.sample_weights @ knots
        vals, _ = self.evaluator(np.vstack([start[None], goal[None], X]))
        vals = np.where(np.isfinite(vals), vals, -np.inf)
        m = np.minimum(
            self._end_required(X, start, float(vals[0]), self.margin),
            self._end_required(X, goal, float(vals[1]), self.margin),
        )
        return np.minimum(m, vals[2:])

    def _fixed_ends(self, knots: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(N-2,) bool: the interior ``knots`` (N, 7) within ``goal_relax_radius`` of start or goal, which a field-alone
        seed's optimisation holds on the seed's path: there the margins relax and a learned field is least sure (a
        goal it puts inside), and consecutive knots on the seed's path (every corner a knot) span pieces of its
        certified segments."""
        X = knots[1:-1]
        r = self.opt.goal_relax_radius
        return (np.linalg.norm(X - start, axis=1) < r) | (np.linalg.norm(X - goal, axis=1) < r)

    def _start_required(self, q: np.ndarray, start: np.ndarray, guard: FieldGuard) -> np.ndarray:
        """The guard's requirement relaxed near ``start`` as it is near the goal (the guard itself relaxes near the
        goal only): (B,)."""
        v, _ = guard.evaluator(start[None])
        c = float(v[0]) if np.isfinite(v[0]) else 0.0
        return self._end_required(q, start, c, guard.fraction * guard.margin)

    def _segment_floor(self, knots: np.ndarray, guard: FieldGuard) -> np.ndarray:
        """(N-1,) for each segment of the (N, 7) initial ``knots``: the least field value at its samples (its ends
        and the ``between`` points) less the guard's dip allowance (``DIP_FRACTION`` of its margin), the
        requirement above which the optimised segment is certified at least as well as the seed's stretch it
        starts from (the seed's own steps may dip by that much below the guard's requirement)."""
        N, b = len(knots), self.opt.between
        v, _ = self.evaluator(np.vstack([knots, self.sample_weights[N - 2 :] @ knots]))
        v = np.where(np.isfinite(v), v, -np.inf)
        ends = np.minimum(v[: N - 1], v[1:N])
        inner = v[N:].reshape(N - 1, b).min(axis=1) if b else np.full(N - 1, np.inf)
        return np.minimum(ends, inner) - DIP_FRACTION * guard.margin

    def _better_than_seed(
        self, path: np.ndarray, seed: _Seed, start: np.ndarray, fixed: np.ndarray, floor: np.ndarray
    ) -> str | None:
        """Why the optimised knot ``path`` (N, 7) does not beat the field-alone ``seed``'s path (None: it does):
        not shorter, a sharper corner (``sharpest_turn_rad``), or a segment that the seed's ``FieldGuard`` does not certify
        (its requirement also relaxed near the start, ``_start_required``: as a cap per segment, the larger of its
        ends' values, which bounds it along the segment, and at most the segment's ``floor``, ``_segment_floor``).
        A segment between two held knots (``fixed``, (N-2,); the ends count as held) of knots on the seed's path
        is a piece of one of the seed's segments and needs no certificate of its own."""
        L, L0 = _length(path), _length(seed.path)
        if not L < L0 - 1e-9:
            return f"not shorter ({L:.4g} rad vs the seed's {L0:.4g})"
        T, T0 = sharpest_turn_rad(path), sharpest_turn_rad(seed.path)
        if T > T0 + 1e-9:
            return f"a sharper corner ({T:.4g} rad vs the seed's {T0:.4g})"
        g = seed.guard
        held = np.concatenate([[True], fixed, [True]])
        todo = ~(held[:-1] & held[1:]) if seed.on_path else np.ones(len(path) - 1, dtype=bool)
        a, b = path[:-1][todo], path[1:][todo]
        cap = np.maximum(self._start_required(a, start, g), self._start_required(b, start, g))
        g.n_checks += 1
        cap = np.minimum(cap, floor[todo])
        if len(a) and not np.all(g.certified(a, b, cap=cap) >= 1.0):
            g.n_refused += 1
            return "not certified by the field guard"
        return None

    def _best_blend(
        self, path: np.ndarray, init: np.ndarray, seed: _Seed, start: np.ndarray, fixed: np.ndarray
    ) -> tuple[np.ndarray, float, str | None]:
        """The optimised knots ``path`` (N, 7), or where they do not beat the ``seed`` (``_better_than_seed``) the
        first of the blends ``(1 - a) init + a path`` for a = 1/2, 1/4, ... (``blend_halvings`` of them) that does:
        the initial knots ``init`` (N, 7) lie on the seed's path and the length is convex, so every blend of a
        shorter optimum is shorter than the seed; the guard then certifies a path nearer the seed's. Returns
        the path, its ``a`` and, where no blend beats the seed, the optimised knots' reason (else None)."""
        floor = self._segment_floor(init, seed.guard)
        why = self._better_than_seed(path, seed, start, fixed, floor)
        if why is None or why.startswith("not shorter"):
            return path, 1.0, why
        a = 1.0
        for _ in range(self.opt.blend_halvings):
            a *= 0.5
            blended = (1.0 - a) * init + a * path
            if self._better_than_seed(blended, seed, start, fixed, floor) is None:
                return blended, a, None
        return path, 1.0, why

    def cost(self, X: np.ndarray, start: np.ndarray, goal: np.ndarray) -> float:
        """The objective at the (N-2, 7) interior knots ``X`` (rad^2)."""
        d1 = np.diff(np.vstack([start, X, goal]), axis=0)
        f = self.opt.w_len * float(np.sum(d1**2))
        if self.opt.w_acc > 0:
            f += self.opt.w_acc * float(np.sum(np.diff(d1, axis=0) ** 2))
        return f

    def _solve(
        self,
        X0: np.ndarray,
        start,
        goal,
        W_exact: np.ndarray,
        m_exact: np.ndarray,
        radius: float | None = None,
        m_field: np.ndarray | None = None,
        fixed: np.ndarray | None = None,
    ) -> _Solve:
        """One solver run from the (N-2, 7) knots ``X0`` with the exact rows ``W_exact`` (k, N), margins (k,),
        the knots within ``radius`` (rad per joint) of ``X0`` (None: the joint limits only), and the field rows'
        bounds ``m_field`` (M,) or, with per-link rows, (M, G) (None: ``margins``)."""
        k = len(W_exact)
        K = 0 if k == 0 else EXACT_SLOT_CHUNK * int(np.ceil(k / EXACT_SLOT_CHUNK))
        if K not in self._nlps:
            self._build(K)
        nlp = self._nlps[K][0]
        N = self.opt.n_knots
        W = np.zeros((N, K))
        W[0, :] = 1.0  # inactive rows sit at the start (their bound is -inf)
        W[:, :k] = W_exact.T
        m_field = self.margins(start, goal) if m_field is None else np.asarray(m_field)
        if m_field.ndim == 1:
            m_field = np.repeat(m_field, self.n_link_rows)  # row jG + g: group g of sample j
        lbg = np.concatenate([m_field.reshape(-1), m_exact, np.full(K - k, -np.inf)])
        lbx = np.tile(self.limits.lower, (self.n_int, 1))
        ubx = np.tile(self.limits.upper, (self.n_int, 1))
        if radius is not None:
            lbx, ubx = np.maximum(lbx, X0 - radius), np.minimum(ubx, X0 + radius)
        held = np.zeros((self.n_int, 7))
        if fixed is not None and fixed.any():  # these knots stay where they are (parameters of the NLP)
            held[fixed] = 1.0
        X0c = self.limits.clip(X0)
        out = _Solve(X=X0.copy())
        t0 = time.perf_counter()
        try:
            sol = nlp(
                x0=X0c.reshape(-1),  # column j of X = knot j: vec() is column-major
                p=np.concatenate([start, goal, held.reshape(-1), X0c.reshape(-1), W.reshape(-1, order="F")]),
                lbx=lbx.reshape(-1),
                ubx=ubx.reshape(-1),
                lbg=lbg,
                ubg=np.inf,
            )
            stats = nlp.stats()
            out.status = str(stats.get("return_status", ""))
            out.iterations = iteration_count(stats)
            out.ok = solve_ok(stats)
            Xs = np.asarray(sol["x"], dtype=np.float64).reshape(self.n_int, 7)
            Xs = np.where(held > 0, X0c, Xs)
            if np.all(np.isfinite(Xs)):
                out.X = Xs
            else:
                out.failure = Failure(
                    PlanStatus.SOLVER_FAILED, f"{self.solver} returned non-finite knots ({out.status})"
                )
            ev = self.evaluator
            past = ev.deadline is not None and time.perf_counter() > ev.deadline
            timed_out = any(e.timed_out for e in self._evaluators())
            if timed_out or "Maximum_WallTime_Exceeded" in out.status or (past and "User_Requested_Stop" in out.status):
                out.failure = Failure(PlanStatus.TIMEOUT, f"timeout after {self.opt.time_limit_s:g} s ({out.status})")
            else:
                err = next((e.error for e in self._evaluators() if e.error is not None), None)
                if err is not None:
                    out.failure = Failure(
                        PlanStatus.FIELD_ERROR, f"field evaluation failed: {type(err).__name__}: {err}"
                    )
        except FieldDeadlineError:
            out.failure = Failure(PlanStatus.TIMEOUT, f"timeout after {self.opt.time_limit_s:g} s")
        except SOLVER_ERRORS as exc:  # a solver exception ends this run, never the benchmark
            out.failure = Failure(PlanStatus.SOLVER_FAILED, f"{self.solver} raised {type(exc).__name__}: {exc}")
        out.time_s = time.perf_counter() - t0
        return out

    # ------------------------------------------------------------------------------------------ the robust loop
    # States (``_Phase``): SOLVE the knots (with a trust region, the field rows first capped at what the accepted
    # knots have) -> CHECK the result densely -> accept it (free and no dearer: the region doubles), refuse it
    # (free but dearer: the region halves) or add exact rows where it collides (the region halves) -> the next
    # round's SOLVE, until converged, out of rounds, out of time or failed (DONE).
    def _solve_phase(self, loop: _Loop, start, goal) -> tuple[_Phase, _Solve | None]:
        """One solve from the loop's knots; the next phase and the solve."""
        o = self.opt
        m_field = loop.m_field
        if loop.trust:  # never ask the field for more than the verified knots have: they are feasible
            v, _ = self._callback.values(self.sample_weights @ np.vstack([start, loop.X, goal]))
            if self.evaluator.timed_out:  # the deadline passed before this round: the accepted knots stand
                loop.stopped_by_time = True
                return _Phase.DONE, None
            if not np.all(np.isfinite(v)):
                loop.failure = Failure(
                    PlanStatus.FIELD_ERROR, f"field {self.evaluator.name!r} failed: {self.evaluator.error}"
                )
                return _Phase.DONE, None
            m = self.margins(start, goal) if loop.m_field is None else loop.m_field
            m_field = np.minimum(m if v.ndim == 1 else m[:, None], v)
        s = self._solve(loop.X, start, goal, loop.W_exact, loop.m_exact, loop.radius, m_field, loop.fixed)
        loop.iterations += s.iterations
        loop.solver_time += s.time_s
        loop.status, loop.failure, loop.solver_ok, loop.rounds = s.status, s.failure, s.ok, loop.rnd
        if loop.trust and s.failure is not None and s.failure.status is PlanStatus.TIMEOUT:
            loop.stopped_by_time = True  # the last accepted knots stand
            loop.failure = None
            return _Phase.DONE, s
        if s.failure is not None:
            return _Phase.DONE, s
        if loop.rnd == o.exact_rounds and not loop.trust:
            loop.X = s.X
            return _Phase.DONE, s
        return _Phase.CHECK, s

    def _check_phase(self, loop: _Loop, s: _Solve, start, goal, oracle) -> _Phase:
        """The dense check of the solve ``s``: accept, refuse or add exact rows; the next phase."""
        col = colliding_samples(np.vstack([start, self.limits.clip(s.X), goal]), oracle)
        loop.history.append((s.iterations, col.n_colliding, len(col.weights)))
        if col.n_colliding == 0 and loop.trust and self.cost(s.X, start, goal) > self.cost(loop.X, start, goal) + 1e-12:
            loop.radius *= 0.5  # free but no better (an interior-point step cut short): not accepted
            return self._next_round(loop)
        if col.n_colliding == 0:
            moved = float(np.abs(s.X - loop.X).max())
            loop.X = s.X
            loop.accepted += 1
            if not loop.trust or (s.ok and moved < 1e-3):  # converged where it stands
                return _Phase.DONE
            loop.radius *= 2.0
            return self._next_round(loop)
        if not loop.trust:
            loop.X = s.X
        else:
            loop.radius *= 0.5
        room = EXACT_SLOTS - len(loop.W_exact)
        if room <= 0:  # no more rows; with a trust region the region still halves
            return self._next_round(loop) if loop.trust else _Phase.DONE
        loop.W_exact = np.vstack([loop.W_exact, col.weights[:room]])
        loop.m_exact = np.concatenate([loop.m_exact, self.margins(start, goal, col.tau[:room], self.opt.exact_margin)])
        return self._next_round(loop)

    def _next_round(self, loop: _Loop) -> _Phase:
        loop.rnd += 1
        return _Phase.SOLVE if loop.rnd <= self.opt.exact_rounds else _Phase.DONE

    # ------------------------------------------------------------------------------------------ plan
    def plan(self, start: np.ndarray, goal: np.ndarray, oracle=None) -> PlanResult:
        """Optimise knots from ``start`` to ``goal``; verify the knot path with ``oracle`` if given."""
        o = self.opt
        start = np.asarray(start, dtype=np.float64).reshape(7)
        goal_in = np.asarray(goal, dtype=np.float64).reshape(7)
        goal = self.limits.clip(goal_in)
        needs_oracle = (o.init is None and o.init_path == "reactive") or o.exact_rounds > 0
        if needs_oracle and not hasattr(oracle, "min_distance"):
            raise ValueError(
                "init_path='reactive' and exact_rounds > 0 need a DrakeOracle: "
                "pass oracle=DrakeOracle.for_problem(problem), or use init_path='line', exact_rounds=0"
            )
        if o.exact_rounds > 0:
            if self.exact_evaluator is None:
                self.exact_evaluator = FieldEvaluator(ExactClearance(oracle))
            elif self.exact_evaluator.field.oracle is not oracle:
                self.exact_evaluator.rebind(ExactClearance(oracle))
        evs = self._evaluators()
        for ev in evs:
            ev.reset_stats()
            ev.clear_cache()
        t_start = time.perf_counter()
        extra: dict = {"n_samples": self.n_samples, "n_link_rows": self.n_link_rows}
        seed_time = seed_field_time = 0.0
        init_free = False
        seed = None
        if o.init is not None:
            init = np.asarray(o.init, dtype=np.float64).reshape(o.n_knots, 7)
        elif o.init_path in ("reactive", "field-reactive"):
            seed = self._seed(start, goal_in, oracle)
            seed_time, seed_field_time, init = seed.time_s, seed.result.field_time_s, seed.knots
            init_free = seed.knots_free
            extra.update(
                seed_time_s=seed_time,
                seed_reused=seed.reused,
                seed_steps=seed.result.steps,
                seed_success=seed.result.success if seed.guard is None else None,  # a field-alone seed: not judged
                seed_failure=seed.result.failure_reason,
                seed_shortcut_vertices=seed.n_vertices,
                seed_knots_free=seed.knots_free,
            )
            if seed.path is not None:
                extra["seed_length_rad"] = _length(seed.path)
                seed = dataclasses.replace(seed, guard=dataclasses.replace(seed.guard, evaluator=self.evaluator))
                goal = seed.path[-1].copy()  # the knots end where the seed ends (within goal_tol of the goal)
        else:
            init = np.linspace(start, goal, o.n_knots)
        # A reused seed ran before this call: its time counts here as if it had run now.
        spent_before = seed_time if extra.get("seed_reused") else 0.0
        trust = o.trust_radius is not None and init_free
        # With a trust region the accepted knots always pass the check, so the optimiser is anytime: it stops
        # at ANYTIME_FRACTION of the limit and returns them (a solve then cut short is no failure).
        budget = None if o.time_limit_s is None else o.time_limit_s * (ANYTIME_FRACTION if trust else 1.0)
        deadline = None if budget is None else t_start + budget - spent_before
        for ev in evs:
            ev.deadline = deadline
            ev.soft_fail = True
        loop = _Loop(
            X=self.limits.clip(init[1:-1]),
            W_exact=np.zeros((0, o.n_knots)),
            m_exact=np.zeros(0),
            radius=o.trust_radius if trust else None,
            trust=trust,
            m_field=None if seed is None or seed.path is None else self._seed_margins(init, start, goal),
            fixed=None if seed is None or seed.path is None else self._fixed_ends(init, start, goal),
        )
        try:
            phase, s = _Phase.SOLVE, None
            while phase is not _Phase.DONE:
                if phase is _Phase.SOLVE:
                    phase, s = self._solve_phase(loop, start, goal)
                else:
                    phase = self._check_phase(loop, s, start, goal, oracle)
            if loop.stopped_by_time:
                extra["stopped_by_time"] = True
            if trust:
                extra.update(trust_accepted=loop.accepted, trust_radius_end=loop.radius)
        finally:
            for ev in evs:
                ev.deadline = None
                ev.soft_fail = False
        X, W_exact, status, failure, solver_time = loop.X, loop.W_exact, loop.status, loop.failure, loop.solver_time
        iterations, solver_ok, rounds, history = loop.iterations, loop.solver_ok, loop.rounds, loop.history
        path = np.vstack([start, self.limits.clip(X), goal])
        if seed is not None and seed.path is not None:  # a field-alone seed: the optimised path only if it beats it
            why = f"optimiser failed: {failure.reason}" if failure is not None else None
            extra.update(optimised_length_rad=_length(path), optimised_sharpest_turn_rad=sharpest_turn_rad(path))
            blend = 1.0
            if why is None:
                path, blend, why = self._best_blend(path, init, seed, start, loop.fixed)
            extra.update(kept_seed=why is not None, blend=blend if why is None else 0.0)
            if why is not None:
                extra["seed_kept_because"] = why
                path, failure = seed.path, None
        field_time = sum(ev.time_s for ev in evs)
        plan_time = spent_before + (time.perf_counter() - t_start)
        extra.update(solver_ok=solver_ok, exact_rounds_used=rounds, n_exact_rows=len(W_exact), rounds=history)
        extra.update(init_length_rad=_length(init), length_rad=_length(path))
        if self.exact_evaluator is not None:
            extra["exact_time_s"] = self.exact_evaluator.time_s
        res = PlanResult.unverified(
            path,
            goal_in,
            o.goal_tol,
            plan_time_s=plan_time,
            field_time_s=field_time + seed_field_time,
            solver_time_s=solver_time - field_time,
            steps=iterations,
            iterations=iterations,
            failure_reason=None if failure is None else failure.reason,
            status=None if failure is None else failure.status,
            planner=self.planner_name,
            solver=self.solver,
            field_name=self.evaluator.name,
            n_field_calls=self.evaluator.n_calls,
            n_field_configs=self.evaluator.n_configs,
            solver_status=status,
            extra=extra,
        )
        if failure is None and not res.reached_goal:
            res.failure_reason = f"goal outside the joint limits: {res.track_error_rad:.3g} rad from the clipped goal"
            res.status = PlanStatus.GOAL_NOT_REACHED
        return verify(res, oracle, self.limits, timing=o.timing)
