"""The reactive step planner (docs/design.md, "The reactive step (paper preset)"; the CDF authors' public QP planner).

Single integrator ``q_{k+1} = q_k + u dt``. Each step solves

    min_u  (q_{k+1} - q_goal)^T Q (q_{k+1} - q_goal) + u^T R u
    s.t.   C(q_k) + grad C(q_k) . u dt >= m_k          (QP solvers: CasADi ``conic`` qrqp/osqp/qpoases, qp-*: qpsolvers)
           C(q_k + u dt)             >= m_k          (IPOPT: the true nonlinear constraint, ``FieldCallback``)
           -u_max <= u <= u_max,  lower <= q_k + u dt <= upper   (velocity bounds and joint limits)

Choices (defaults in ``ReactiveOptions``):

- The constraint is the **hard linear** one above. Each step is the objective plus the union of its row
  providers' rows (``planners.rows``: the field row, the per-link rows, the lookahead rows, the Drake safety
  rows of ``planners.safety``) plus the velocity/joint-limit box, solved by the solver's backend
  (``planners.backends``).
- **Margin near the goal**: ``m_k = s margin + (1 - s) floor`` with ``s = min(1, ||q_k - q_goal|| /
  goal_relax_radius)`` and ``floor = min(0, C(q_goal))``: the full margin away from the goal, shrinking
  linearly to 0 at the goal (MBM goals may be 0.3 mm from an obstacle), or to the field's own value at the
  goal where a (conservative, learned) field puts the given collision-free goal slightly inside: the goal is
  then still admissible. Exact fields have ``C(q_goal) >= 0`` and so ``floor = 0``.
- **Feasibility**: when no admissible ``u`` can lift the linearised field to ``m_k`` in one step (deep
  inside the margin), the requirement is lowered to 90 % of what the velocity/limit box can reach
  (``n_relaxed`` counts such steps): the step then moves away as fast as possible instead of failing.
- ``lookahead = k > 0`` (QP solvers, off by default): re-linearise at the tentative next configuration and
  add that row when it falls short of the margin. The scene minimum switches between obstacles/links, and
  with one row the robot can enter another obstacle within one step (seen on MBM with ``sdf``).
- Stop: ``||q_k - q_goal|| <= goal_tol``, the step cap, no progress towards the goal in ``stuck_window``
  steps (a local minimum), a solver failure, or the time limit.
- Solver handling (``planners.backends``: ``QPStep`` and its QP backends, ``IpoptStep``): each QP answer is checked against its constraints (QRQP can report success at an
  infeasible point, CasADi issue #3141; it gets active-set warm starts and retries); qpOASES is rebuilt
  after a failed solve (its hot start needs a solved previous QP). IPOPT first solves the linearised step (a
  QP, by IPOPT, no field calls), then the true constraint warm-started from it (at most 10 iterations); an
  unconverged step is used if it is feasible to 1 % of the margin, else the linearised step is
  (``extra["n_ipopt_fallback"]``): where the closest point switches, the scene minimum is non-smooth and
  IPOPT can cycle at its iteration cap (docs/design.md, "Measured facts").
- Beyond the paper's planner (all off by default; ``REACTIVE_PRESETS["robust"]`` turns them on):
  ``safety`` (``planners.safety``: Drake's exact geometry adds rows near contact and backtracks colliding
  steps, so the executed path is collision-free by construction), ``escapes`` (random waypoints out of local
  minima, as Barraquand and Latombe's randomized path planner) and ``connect`` (drive from the goal towards
  the start and alternate, a greedy bidirectional connect). With them the planner is no longer purely
  reactive: ``connect`` plans offline and returns the joined path.
- **Legs and strategies** (``planners.leg``): ``ReactivePlanner.drive_leg`` is the step planner's leg (step
  towards a target until the real aim, the target, a step budget, the step cap, the deadline, a failure or,
  when watched for, stuck); the escapes and the connect are strategies that wrap it, each in its own module:
  ``planners.escapes.Escapes`` makes a drive of legs (to the aim, to escape waypoints; ``escapes=0``: the
  paper's single drive) and ``planners.connect.Connect`` wraps a drive. ``plan`` composes them from the
  options: ``Connect(connect, seed, plain_drives).drive(partial(Escapes(escapes, ...).drive, planner), state,
  goal, plain_drive=partial(Escapes(0, ...).drive, planner))``.
- Defaults: dt = 0.02 s, u_max = 2 rad/s per joint (0.04 rad per step), Q = the CDF authors' diagonal
  (150, 190, 80, 70, 70, 90, 100), R = 0.01 I, margin 0.01 m (``sdf``) / 0.02 rad (CDF fields),
  goal_relax_radius 0.2 rad, goal_tol 0.01 rad, 300 steps, stuck after 40 steps without 1 mrad of progress.
- Joint limits are ``MBM`` (the datasheet's, with joint 4's upper bound at +0.0175 rad, which holds every MBM
  goal); a goal outside the limits is clipped into them (the track error then shows the difference).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from functools import partial

import numpy as np

from ..constraints.evaluator import FieldDeadlineError, FieldEvaluator, as_evaluator
from ..limits import MBM, JointLimits, get_limits
from .approach import choose_approach
from .backends.base import FieldRowValue, StepAnswer, StepProblem
from .connect import Connect
from .escapes import ESCAPE_CANDIDATES as ESCAPE_CANDIDATES
from .escapes import Escapes
from .field_guard import LIPSCHITZ, FieldGuard
from .leg import STEP_CAP, Leg, LegEnd, RunState
from .refine import resample_steps, shortcut_steps
from .registry import resolve_options
from .relax import SLACK, joint_shortfall
from .result import DENSE_STEP_RAD, PlanResult, verify
from .rows import (
    N_LINK_ROWS,
    FieldRow,
    FieldSample,
    LinkRows,
    LookaheadRow,
    Rows,
    StepContext,
    no_rows,
    read_field,
    stack_rows,
)
from .safety import SafetyFilter
from .solvers import QP_SOLVERS, SOLVER_ERRORS, check_solver_name, make_step
from .status import Failure, PlanStatus

CDF_Q = (150.0, 190.0, 80.0, 70.0, 70.0, 90.0, 100.0)
"""Goal weights of the CDF authors' QP planner (frankaemika/qp_mp.py)."""

ROW_CONFLICTS = ("relax", "drop")
"""``ReactiveOptions.row_conflict``'s choices."""

DEFAULT_MARGIN = {"m": 0.01, "rad": 0.02}
"""Default constraint margin by field units: 1 cm for ``sdf``, 0.02 rad for configuration-space fields."""


FIELD_MARGIN = {"m": 0.02, "rad": 0.05}
"""The ``field`` preset's margins: 2.5 times the defaults, for a learned field whose error near contact is ~0.02 rad."""

ROBUST_DT = 0.08
"""The ``robust`` and ``field-robust`` presets' control period, s (four times the default ``dt``, same velocity
bound): with every step's segment checked a coarser step is safe, and a plan takes a quarter of the steps
(docs/design.md, "The robust preset")."""

STEPS: dict[str, dict] = {
    "paper": {},
    "slow": {"u_max": 1.0},
    "coarse": {"dt": ROBUST_DT},
}
"""The control step (``dt``, ``u_max``): ``paper`` 0.02 s at 2 rad/s per joint (0.04 rad per step); ``slow`` half
the velocity bound (0.02 rad per step); ``coarse`` a 0.08 s step (``ROBUST_DT``) at the same velocity bound, for
a planner whose steps are segment-checked."""

STRATEGIES: dict[str, dict] = {
    "paper": {},
    "escapes-connect": {"escapes": 5, "escape_growth": 1.0, "connect": 4, "max_steps": 4000},
    "connect-first": {"escapes": 5, "escape_growth": 1.0, "connect": 72, "plain_drives": 2, "max_steps": 24000},
}
"""The drives and their step budget: ``paper`` one drive of 300 steps; ``escapes-connect`` up to 5 random escapes
of growing length per drive and up to 4 connect rounds, 4000 steps for all drives together;
``connect-first`` the connect at the first stuck (the forward drive and the drive from the goal make no
escapes, ``plain_drives=2``), the later of its 72 rounds with their escapes, 24000 steps."""

GUARDS: dict[str, dict] = {
    "paper": {},
    "drake-filter": {"safety": True, "safety_check_every": 4},
    "field-guard": {"field_guard": True},
}
"""What checks a step while planning: ``paper`` nothing (the field rows alone); ``drake-filter`` Drake's safety
filter (``planners.safety``), every 4th of the judge's samples of a step while driving and all of them on the
final path; ``field-guard`` the field's own Lipschitz-certified segment check (``planners.field_guard``), no
Drake query until the judge's check."""

REFINES: dict[str, dict] = {
    "paper": {},
    "shortcut-join": {"shortcut": True, "join_radius": 0.2},
}
"""Refinements a segment check accepts (the field's guard under ``field_guard``, else Drake's dense check of the
oracle passed to ``plan``): ``paper`` none; ``shortcut-join`` greedy shortcuts of a path that reached the goal
and, for a leg stuck within 0.2 rad of its aim, the straight segment to the aim (a join needs the Drake filter
or the field's guard)."""

FIELD_ROWS: dict[str, dict] = {
    "paper": {},
    "learned-field": {"lookahead": 2, "margin": FIELD_MARGIN, "row_conflict": "relax"},
}
"""The field's rows in a step: ``paper`` one linearisation at ``q_k``, the ``DEFAULT_MARGIN`` and, on a conflict
with the link rows, the field row alone; ``learned-field`` up to two lookahead rows, the margins of
``FIELD_MARGIN`` and conflicting rows relaxed together (``planners.relax``)."""

APPROACHES: dict[str, dict] = {
    "paper": {},
    "hand-retreat": {"goal_approach": 0.05},
}
"""How the plan ends at its goal: ``paper`` straight at the goal; ``hand-retreat``, where the field reads the goal
below the margin (a grasp in a tight spot), at a pre-goal 5 cm back along a direction of the hand, then the
hand's straight motion into the goal (``planners.approach``)."""

OPTION_GROUPS: dict[str, dict[str, dict]] = {
    "guard": GUARDS,
    "strategy": STRATEGIES,
    "step": STEPS,
    "refine": REFINES,
    "rows": FIELD_ROWS,
    "approach": APPROACHES,
}
"""The option groups a preset chooses from, by ``compose``'s keyword."""


def compose(
    *,
    guard: str = "paper",
    strategy: str = "paper",
    step: str = "paper",
    refine: str = "paper",
    rows: str = "paper",
    approach: str = "paper",
) -> dict:
    """The options of one named choice per option group (``GUARDS``, ``STRATEGIES``, ``STEPS``, ``REFINES``,
    ``FIELD_ROWS``, ``APPROACHES``; ``paper``: the group's defaults, no options), merged into a new dict."""
    chosen = {"guard": guard, "strategy": strategy, "step": step, "refine": refine, "rows": rows, "approach": approach}
    out: dict = {}
    for group, name in chosen.items():
        options = OPTION_GROUPS[group]
        if name not in options:
            raise ValueError(f"unknown {group} {name!r}; valid: {', '.join(options)}")
        out.update(options[name])
    return out


REACTIVE_PRESETS: dict[str, dict] = {
    "paper": compose(),
    "field": compose(strategy="escapes-connect", step="slow", rows="learned-field"),
    "field-robust": compose(
        guard="field-guard",
        strategy="connect-first",
        step="coarse",
        refine="shortcut-join",
        rows="learned-field",
        approach="hand-retreat",
    ),
    "robust": compose(guard="drake-filter", strategy="connect-first", step="coarse", refine="shortcut-join"),
}
"""Named option sets, each a choice per option group (``compose``; why each is set so: docs/design.md, "The
robust preset" and "The field preset"):

- ``paper``: the defaults, the paper's planner: the field alone, one drive, 300 steps.
- ``field``: the field still the only collision constraint (no Drake geometry until the judge's check), with the
  random escapes and the connect, the ``slow`` step and the ``learned-field`` rows.
- ``robust``: the Drake safety filter, the connect first and then the escapes, the ``coarse`` step, and the
  Drake-checked shortcut of the path and joins of stuck legs (``shortcut-join``).
- ``field-robust``: the robust preset's drives, step, shortcut and joins with the field's own segment check
  (``field_guard``) in the Drake filter's place, the field preset's rows, and the hand's straight approach of a
  goal the field reads below the margin (``hand-retreat``): no Drake query until the judge's check."""


def _field_failure(ev: FieldEvaluator, step: int, limit: float | None) -> Failure:
    if ev.timed_out or isinstance(ev.error, FieldDeadlineError):
        return Failure(PlanStatus.TIMEOUT, f"timeout after {limit:g} s ({step} steps)")
    return Failure(
        PlanStatus.FIELD_ERROR, f"field evaluation failed in step {step}: {type(ev.error).__name__}: {ev.error}"
    )


SAFETY_ROWS = 8
"""The Drake safety filter's rows at most (closest pairs) at ``q_k``, and as many again at the tentative ``q_{k+1}``."""


def resolve_margin(margin: float | dict | None, units: str) -> float:
    """The margin in the field's ``units``: ``None`` gives ``default_margin``, a mapping {units: value} its entry."""
    if margin is None:
        return default_margin(units)
    if isinstance(margin, dict):
        if units not in margin:
            raise ValueError(
                f"margin {margin} has no entry for the field's units {units!r}; give one, e.g. {{{units!r}: 0.05}}"
            )
        margin = margin[units]
    return float(margin)


def default_margin(units: str) -> float:
    return DEFAULT_MARGIN.get(units, DEFAULT_MARGIN["rad"])


def _weight_matrix(w, name: str) -> np.ndarray:
    a = np.asarray(w, dtype=np.float64)
    if a.ndim == 0:
        return float(a) * np.eye(7)
    if a.shape == (7,):
        return np.diag(a)
    if a.shape == (7, 7):
        return 0.5 * (a + a.T)
    raise ValueError(f"{name} must be a scalar, (7,) diagonal or (7, 7), got shape {a.shape}")


@dataclass
class ReactiveOptions:
    """Options of the reactive planner (units: rad, s).

    The fields are flat (``plan(..., **options)``, ``benchmarks.mbm --opt KEY=VALUE``); they are documented in
    the option groups the presets choose from (``compose``), then the solver's and the run's.

    Step (``STEPS``):
        dt: integration step, s.
        u_max: joint velocity bound(s), rad/s (scalar or (7,)); Panda's datasheet allows 2.175-2.61 rad/s.
        Q: goal weight (scalar, (7,) diagonal or (7, 7)); default the CDF authors' diagonal.
        R: velocity weight (scalar, (7,) or (7, 7)).
        limits: joint limits (``JointLimits`` or a name, default ``MBM``).

    Field rows (``FIELD_ROWS``):
        margin: constraint margin in field units (None: 0.01 m for ``sdf``, 0.02 rad otherwise; a mapping
            {units: value} picks by the field's units, as the ``field`` preset's ``FIELD_MARGIN``).
        goal_relax_radius: the margin shrinks linearly to 0 within this joint distance of the goal, rad.
        lookahead: QP solvers only; 0 = the single linearisation of docs/design.md, "The reactive step (paper
            preset)". k > 0: after solving, evaluate the field at the tentative next configuration and, if it
            falls short of the margin (the minimum switched to another obstacle or link), add that
            linearisation as a second row and re-solve, up to k times (one extra field call per step, reused by
            the next step).
        link_rows: one linearised row per link group besides the scene minimum's (``c_j(q_k) + grad c_j .
            u dt >= m_k`` for each group j within ``link_activation`` of the margin), so that another link
            cannot enter an obstacle while the minimum switches. None: on when the field has per-link values
            (``SceneField.has_per_link``); True needs such a field. The step then reads the field once per
            step, per link (``FieldEvaluator.links``): the field row is the minimising group's.
        link_activation: groups whose value exceeds the margin by more than this (rad) get no row.
        row_conflict: what a step does when the field row and the link rows cannot all be met in the box:
            ``relax`` lowers them all by the least common shortfall (``planners.relax``, one LP) and re-solves;
            ``drop`` (the default: the paper and robust presets) solves with the field row alone; either way the
            link rows are dropped if the relaxed step still fails. ``extra["link_rows_relaxed"]`` and
            ``extra["link_rows_dropped"]`` count the steps. The ``field`` and ``field-robust`` presets relax
            (docs/planners.md, "Conflicting field rows").

    Strategy (``STRATEGIES``):
        max_steps: step cap, all drives together.
        stuck_window, stuck_tol: stop when the best distance to the goal has not improved by ``stuck_tol``
            in ``stuck_window`` steps.
        escapes: when stuck (a local minimum), head for a random waypoint instead of failing, at most this
            many times per drive (the run from the start, and each ``connect`` round) (Barraquand and Latombe's
            randomized path planner; 0 = off, the paper's planner). The waypoint is ``escape_radius`` rad away,
            the best by field value of ``ESCAPE_CANDIDATES`` (8) random directions; it is followed (same
            constraints) for at most ``escape_steps`` steps, then the goal again with a fresh stuck window.
            ``escape_growth`` g: the i-th escape of a drive (i = 0, 1, ...) goes ``(1 + g i)`` times as far and
            may take as many times the steps (random walks of growing length, as in the randomized path
            planner). ``seed`` seeds the directions.
        connect: when the run from the start is stuck (after its escapes), drive from the goal to the start
            (the reverse problem), then alternately from one path's end to the other path's nearest node, at
            most ``connect`` drives, until they meet (a greedy bidirectional connect, as RRT-Connect's, with two
            paths instead of trees); the path is then the start's run up to the meeting node followed by the
            goal's run reversed. 0 = off. All drives share ``max_steps``.
        plain_drives: with ``connect``, the first this many drives (the run from the start, then the connect's
            rounds in order) make no escapes, so that the connect starts at the first stuck and the escapes come
            in the later rounds (0: every drive has its escapes).

    Guard (``GUARDS``):
        safety: add the Drake safety filter (``planners.safety``): exact-geometry rows near contact and
            backtracking of colliding steps, so the executed path is collision-free by construction. Needs a
            ``DrakeOracle`` passed to ``plan``. Off by default (the paper's setting: the field alone).
        safety_margin, safety_activation: the filter's exact clearance margin and activation distance, m
            (``SAFETY_ROWS`` closest pairs at most, at ``q_k`` and again at the tentative ``q_{k+1}``).
        safety_check_every: while driving, the filter checks every this-many-th of the judge's samples of a step
            (and its end); the control steps left in the final path (after the shortcut) are then checked at every
            sample, and if one collides the whole plan is made again with every sample checked
            (``extra["safety_replanned"]``; its time counts). 1 = every sample while driving (the reference).
        field_guard: the field's own segment check (``planners.field_guard.FieldGuard``) in the Drake filter's
            place, the field still the only collision constraint: each step is halved until the field along
            it, certified by its Lipschitz bound, stays at the guard's requirement (``guard_fraction`` of the step
            margin; a step from below that may lower the field by a tenth of the margin), and the joins
            (``join_radius``), the connect's joining segment and the shortcuts (``shortcut``) are accepted when it
            does along all of them. No Drake query until the judge. Excludes ``safety``.
        guard_fraction: the guard's requirement as a fraction of the step margin (in (0, 1]).
        lipschitz: the field's Lipschitz bound for the guard's certificate, field units per rad (None:
            ``LIPSCHITZ`` by units; a mapping {units: value} picks by the field's units).

    Refine (``REFINES``):
        shortcut: after a drive that reached the goal, shorten the path by greedy shortcuts
            (``planners.refine.shortcut_steps``, as OMPL simplifies its paths), each cut into steps of at most the
            step bound (``u_max dt`` per joint), so that the result is still a sequence of admissible steps, and
            accepted only if those steps pass the segment check at the samples the judge takes of them: the
            field's guard under ``field_guard``, else Drake's dense check (needs the ``DrakeOracle`` passed to
            ``plan``). The time counts in the plan time (``extra["shortcut_time_s"]``,
            ``extra["length_before_shortcut_rad"]``).
        join_radius: with a segment check (the safety filter or ``field_guard``): a leg that is stuck within
            this distance of its aim (rad) ends with the straight segment to the aim, cut into steps of at most
            ``u_max dt`` per joint, when the check passes those steps at every one of the judge's samples
            (``extra["n_joins"]`` counts them). For a learned field that reads below its margin next to a goal
            in a tight spot, where the margin row holds the robot back. 0 = off (the paper and field presets).

    Approach (``APPROACHES``):
        goal_approach: m; where the field reads the goal below the margin, the plan aims at a pre-goal this far
            back along a direction of the hand and ends with the hand's straight motion from there into the goal
            (``planners.approach.choose_approach``: the first of ``HAND_DIRECTIONS`` whose retreat tracks its
            line and whose pre-goal the field reads within ``approach_tolerance`` of the best one's). The approach
            is not checked by the field (which does not resolve it; the judge does). ``extra["approach"]`` names
            the direction chosen. 0 = off (the paper, field and robust presets).
        approach_tolerance: field units; how much lower than the best pre-goal's the field may read a preferred
            direction's pre-goal.

    Solver:
        ipopt_hessian: IPOPT's Hessian, ``limited-memory`` or ``exact`` (field curvature dropped).
        ipopt_shortcut: skip IPOPT's nonlinear solve where it cannot change the answer: the field row is
            inactive at the linearised step and the true constraint holds there (one field call instead of
            IPOPT's ~9; ``extra["n_ipopt_shortcut"]`` counts them). False: always solve (the reference).
        solver_options: extra CasADi options for the QP (``conic``) or NLP (``nlpsol``) solver; for a qpsolvers
            backend, keyword options of its solver (e.g. ``{"eps_abs": 1e-8}`` for qp-proxqp).

    Run:
        goal_tol: goal tolerance on ``||q - q_goal||``, rad.
        time_limit_s: wall-time limit of one ``plan`` call (None: none).
        timing: time-parameterise a successful path after the judge's check (``PlanResult.trajectory``: the
            Panda's datasheet velocity and acceleration limits, corner blends checked by Drake), filling
            ``duration_s``, ``peak_velocity``, ``peak_acceleration`` and ``within_dynamic_limits``; not counted in
            the plan time. Off by default.
    """

    dt: float = 0.02
    u_max: float | tuple = 2.0
    Q: float | tuple = CDF_Q
    R: float | tuple = 0.01
    margin: float | dict | None = None
    goal_relax_radius: float = 0.2
    goal_tol: float = 0.01
    max_steps: int = 300
    stuck_window: int = 40
    stuck_tol: float = 1e-3
    limits: JointLimits | str = MBM
    time_limit_s: float | None = 60.0
    ipopt_hessian: str = "limited-memory"
    ipopt_shortcut: bool = True
    lookahead: int = 0
    escapes: int = 0
    escape_radius: float = 0.5
    escape_steps: int = 25
    escape_growth: float = 0.0
    seed: int = 0
    connect: int = 0
    plain_drives: int = 0
    safety: bool = False
    safety_margin: float = 0.005
    safety_activation: float = 0.05
    safety_check_every: int = 1
    join_radius: float = 0.0
    link_rows: bool | None = None
    link_activation: float = 0.3
    row_conflict: str = "drop"
    shortcut: bool = False
    field_guard: bool = False
    guard_fraction: float = 0.5
    lipschitz: float | dict | None = None
    timing: bool = False
    goal_approach: float = 0.0
    approach_tolerance: float = 0.01
    solver_options: dict = field(default_factory=dict)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def _solver_split(step) -> dict[str, float]:
    """A qpsolvers step's running totals (``QpsolversStep``: build and solve times, solves); {} for the others."""
    if not hasattr(step, "solve_time_s"):
        return {}
    return {"qp_build_time_s": step.build_time_s, "qp_solve_time_s": step.solve_time_s, "n_qp_solves": step.n_solves}


class ReactivePlanner:
    """The reactive step planner with one solver; the CasADi solver object is built once and reused.

    Args:
        field: a ``SceneField`` (or torch callable, or ``FieldEvaluator``).
        solver: ``ipopt`` (NLP, true constraint) or ``qrqp``/``osqp``/``qpoases`` (QP, linearised), or a
            qpsolvers step backend (``qp-daqp``, ``qp-proxqp``, ...: the same linearised QP; ``SOLVERS``).
        options: ``ReactiveOptions`` (or keyword arguments with the same names).
    """

    planner_name = "reactive"
    relax_fraction = 0.9
    """When the margin cannot be reached in one step, ask for this fraction of the reachable increase."""

    def __init__(self, field, solver: str = "osqp", options: ReactiveOptions | None = None, **kwargs) -> None:
        self.solver = check_solver_name(solver)
        options = resolve_options(self.planner_name, options, kwargs)
        self.opt = options
        self.evaluator: FieldEvaluator = as_evaluator(field)
        self.limits = get_limits(options.limits)
        o = options
        if o.dt <= 0 or o.goal_tol <= 0 or o.goal_relax_radius <= 0:
            raise ValueError("dt, goal_tol and goal_relax_radius must be > 0")
        self.u_max = np.broadcast_to(np.asarray(o.u_max, dtype=np.float64), (7,)).copy()
        if np.any(self.u_max <= 0):
            raise ValueError("u_max must be > 0")
        self.Q = _weight_matrix(o.Q, "Q")
        self.R = _weight_matrix(o.R, "R")
        self.margin = resolve_margin(o.margin, self.evaluator.units)
        if o.lookahead < 0:
            raise ValueError("lookahead must be >= 0")
        if o.escapes < 0 or o.escape_radius <= 0 or o.escape_steps < 1:
            raise ValueError("escapes must be >= 0, escape_radius > 0 and escape_steps >= 1")
        if o.connect < 0:
            raise ValueError(f"connect must be >= 0 (0: off), got {o.connect}")
        # The drive strategies (planners.escapes, planners.connect) around this planner's legs (drive_leg).
        self.escapes = Escapes(o.escapes, o.escape_radius, o.escape_steps, o.escape_growth)
        if o.plain_drives < 0:
            raise ValueError(f"plain_drives must be >= 0 (drives without escapes), got {o.plain_drives}")
        self.connect = Connect(o.connect, o.seed, o.plain_drives)
        self._plain = Escapes(0, o.escape_radius, o.escape_steps, o.escape_growth)
        if not o.join_radius >= 0:
            raise ValueError(f"join_radius must be >= 0 rad (0: off), got {o.join_radius}")
        if o.join_radius > 0 and not (o.safety or o.field_guard):
            raise ValueError(
                f"join_radius={o.join_radius} needs a segment check of the joining steps: the Drake safety filter "
                "(safety=True) or the field's guard (field_guard=True)"
            )
        if not (o.goal_approach >= 0 and o.approach_tolerance >= 0):
            raise ValueError(
                f"goal_approach (m, 0: off) and approach_tolerance must be >= 0, got {o.goal_approach} and "
                f"{o.approach_tolerance}"
            )
        if o.safety and o.field_guard:
            raise ValueError(
                "safety=True and field_guard=True exclude each other: the Drake filter checks segments with Drake's "
                "geometry, the guard with the field alone; choose one"
            )
        self.lipschitz = resolve_margin(o.lipschitz if o.lipschitz is not None else LIPSCHITZ, self.evaluator.units)
        if not self.lipschitz > 0:
            raise ValueError(f"lipschitz must be > 0 (field units per rad), got {self.lipschitz}")
        if o.safety and not 0 <= o.safety_margin < o.safety_activation:
            raise ValueError("safety: need 0 <= safety_margin < safety_activation")
        if int(o.safety_check_every) != o.safety_check_every or o.safety_check_every < 1:
            raise ValueError(
                f"safety_check_every must be an integer >= 1 (1: every sample), got {o.safety_check_every}"
            )
        self._n_safe = 2 * SAFETY_ROWS if o.safety else 0  # rows at q_k, rows at the tentative q_{k+1}
        if o.link_rows and not self.evaluator.has_per_link:
            raise ValueError(f"link_rows=True needs a field with per-link values; {self.evaluator.name!r} has none")
        self.link_rows = self.evaluator.has_per_link if o.link_rows is None else bool(o.link_rows)
        if o.row_conflict not in ROW_CONFLICTS:
            raise ValueError(f"unknown row_conflict {o.row_conflict!r}; choose one of {', '.join(ROW_CONFLICTS)}")
        self._n_safe += N_LINK_ROWS if self.link_rows else 0
        self._field_row = FieldRow()
        self._link_provider = LinkRows(o.link_activation)
        self._lookahead_row = LookaheadRow(self.evaluator)
        # The QP step also holds the lookahead rows; IPOPT's keeps the field row nonlinear and has no lookahead.
        n_rows = self._n_safe + (int(o.lookahead) if self.solver in QP_SOLVERS else 0)
        self._step = make_step(
            self.solver,
            Q=self.Q,
            R=self.R,
            dt=o.dt,
            n_rows=n_rows,
            options=o.solver_options,
            evaluator=self.evaluator,
            should_stop=self._should_stop,
            hessian=o.ipopt_hessian,
            shortcut=o.ipopt_shortcut,
        )

    @classmethod
    def create(cls, name: str, field, solver: str, oracle, options: ReactiveOptions) -> ReactivePlanner:
        """The ``Planner`` protocol's constructor (the oracle is passed to ``plan``)."""
        return cls(field, solver, options)

    def _should_stop(self) -> bool:
        ev = self.evaluator
        return ev.error is not None or (ev.deadline is not None and time.perf_counter() > ev.deadline)

    def set_field(self, field) -> None:
        """Use another field (same solver objects; e.g. the next problem's scene)."""
        self.evaluator.rebind(field)
        if self.opt.margin is None or isinstance(self.opt.margin, dict):
            self.margin = resolve_margin(self.opt.margin, self.evaluator.units)

    def _bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dt = self.opt.dt
        lb = np.minimum(np.maximum(-self.u_max, (self.limits.lower - q) / dt), self.u_max)
        ub = np.maximum(np.minimum(self.u_max, (self.limits.upper - q) / dt), -self.u_max)
        return lb, np.maximum(ub, lb)

    def _context(self, q: np.ndarray, goal: np.ndarray, floor: float, sample: FieldSample) -> StepContext:
        """The providers' context of the step from ``q`` (margins from the real ``goal``)."""
        lb, ub = self._bounds(q)
        o = self.opt
        return StepContext(
            dt=o.dt,
            lb=lb,
            ub=ub,
            goal=goal,
            relax_radius=o.goal_relax_radius,
            margin=self.margin,
            floor=floor,
            relax_fraction=self.relax_fraction,
            field=sample,
        )

    def _solve(self, q, target, ctx: StepContext, fr: FieldRowValue, blocks: list[Rows], u0) -> StepAnswer:
        """The step: the objective towards ``target``, the field row ``fr`` (``need = -inf``: without it), the union
        of the providers' ``blocks`` of rows and the box."""
        A, b = stack_rows(*blocks)
        return self._step.solve(StepProblem(q, target, ctx.lb, ctx.ub, u0, fr, A, b, self.margin))

    def _lookahead(
        self, q, target, ctx: StepContext, fr: FieldRowValue, blocks: list[Rows], u
    ) -> tuple[np.ndarray, int]:
        """QP solvers, ``lookahead > 0``: add the field row re-linearised at the tentative next configuration
        while it falls short (module docstring), at most ``lookahead`` times; the step and the extra iterations.
        These rows are not relaxed with the link rows (``row_conflict``): a contradicting one ends the loop."""
        rows, its = no_rows(), 0
        for _ in range(self.opt.lookahead):
            new = self._lookahead_row.rows_at(self.limits.clip(q + ctx.dt * u), u, ctx)
            if not len(new[1]):
                break
            rows = stack_rows(rows, new)
            u2, ok2, _, its2 = self._solve(q, target, ctx, fr, [rows, *blocks], u)
            its += its2
            if not ok2:  # the rows contradict each other: keep the last good step
                break
            u = u2
        return u, its

    def _solve_relaxed(self, q, target, ctx: StepContext, fr: FieldRowValue, rows: Rows, safe: Rows, u0):
        """The step with the field row and the field's other ``rows`` all lowered by their least common shortfall
        (``planners.relax``); the Drake ``safe`` rows stay. Returns ``_solve``'s (u, ok, status, iterations) and
        the (field row, rows) lowered."""
        if not np.isfinite(fr.need):
            return u0, False, "relaxation failed", 0, (fr, rows)
        delta = joint_shortfall(
            np.vstack([ctx.dt * fr.grad[None], rows[0]]), np.concatenate([[fr.need], rows[1]]), ctx.lb, ctx.ub
        )
        if delta is None:
            return u0, False, "relaxation failed", 0, (fr, rows)
        fr2 = FieldRowValue(fr.c, fr.need - delta - SLACK, fr.grad)
        rows2 = (rows[0], rows[1] - delta - SLACK)
        u, ok, status, its = self._solve(q, target, ctx, fr2, [rows2, safe], u0)
        return u, ok, status, its, (fr2, rows2)

    def _step_velocity(self, q, target, ctx: StepContext, st: RunState, u0) -> tuple[np.ndarray, bool, int, list[Rows]]:
        """One step's velocity from the field row and the providers' rows: the link rows dropped if they make the
        step infeasible, the lookahead rows (QP solvers) and the exact rows at the tentative next configuration
        added where they fall short (one re-solve). Returns (u, ok, iterations, the blocks of rows in force)."""
        safety = st.safety
        fr, relaxed = self._field_row.value(q, ctx)
        st.n_relaxed += relaxed
        link = self._link_provider.rows(q, ctx) if self.link_rows else no_rows()
        safe = safety.rows(q, ctx) if safety is not None else no_rows()
        t0 = time.perf_counter()
        f0 = self.evaluator.time_s
        u, ok, st.status, its = self._solve(q, target, ctx, fr, [link, safe], u0)
        if not ok and len(link[1]) and self.opt.row_conflict == "relax":
            # The rows contradict each other or the box: lower them all by their least common shortfall.
            u, ok, st.status, its2, (fr2, link2) = self._solve_relaxed(q, target, ctx, fr, link, safe, u0)
            its += its2
            if ok:
                fr, link = fr2, link2
                st.n_link_relaxed += 1
        if not ok and len(link[1]):  # still infeasible (or ``drop``): the field row alone
            link = no_rows()
            u, ok, st.status, its2 = self._solve(q, target, ctx, fr, [safe], u0)
            its += its2
            st.n_link_dropped += 1
        if ok and self.solver in QP_SOLVERS:
            u, its2 = self._lookahead(q, target, ctx, fr, [link, safe], u)
            its += its2
        if ok and safety is not None:
            # Re-linearise the exact distances at the tentative next configuration; re-solve once.
            A, b = safety.rows_at(self.limits.clip(q + ctx.dt * u), u, ctx)
            short = [i for i in range(len(b)) if float(A[i] @ u) < b[i] - 1e-9]
            if short:
                extra = (A[short], b[short])
                u2, ok2, _, its2 = self._solve(q, target, ctx, fr, [link, safe, extra], u)
                its += its2
                if ok2:
                    safe = stack_rows(safe, extra)
                    safety.n_rows_added += len(short)
                    u = u2
        st.solver_time += time.perf_counter() - t0
        st.field_in_solver += self.evaluator.time_s - f0
        return u, ok, its, [link, safe]

    def begin_drive(self, state: RunState) -> None:
        """A new drive: forget the warm start (``state.u_prev`` and the step solver's, ``StepSolver.reset``)."""
        state.u_prev = np.zeros(7)
        self._step.reset()

    def drive_leg(
        self,
        state: RunState,
        target: np.ndarray,
        stop: np.ndarray,
        *,
        budget: float | None = None,
        watch_stuck: bool = False,
    ) -> Leg:
        """One leg (``planners.leg``): step from ``state.path[-1]`` towards ``target`` (7,) rad, appending every
        configuration to ``state.path``, until within ``goal_tol`` of ``stop`` (the real aim; tested first), the
        deadline, then (from the leg's second step on) within ``goal_tol`` of ``target``, ``budget`` steps used,
        or, with ``watch_stuck``, no progress of ``stuck_tol`` towards ``stop`` in ``stuck_window`` steps; or
        ``max_steps`` (``state.k``), a field error or a solver failure. Margins use the distance to
        ``state.goal``. The warm start ``state.u_prev`` carries over from the drive's previous leg. A failed
        step solve without the safety filter ends the leg unless ``ReactiveOptions.escapes`` > 0 (then it is a
        zero step, and the stuck test and the escapes take over)."""
        o, ev, dt = self.opt, self.evaluator, self.opt.dt
        safety, goal, floor = state.safety, state.goal, state.floor
        st = state
        q = st.path[-1].copy()
        k0 = st.k
        best, best_k = np.inf, k0
        u_prev = st.u_prev
        while st.k < o.max_steps:
            k = st.k
            d = float(np.linalg.norm(q - stop))
            if d <= o.goal_tol:
                return Leg(LegEnd.STOP)
            if ev.deadline is not None and time.perf_counter() > ev.deadline:
                return Leg(
                    LegEnd.FAILED, Failure(PlanStatus.TIMEOUT, f"timeout after {o.time_limit_s:g} s ({k} steps)")
                )
            if k == k0:  # the leg's own tests start after its first step; the stuck window starts here
                best, best_k = d, k
            elif np.linalg.norm(q - target) <= o.goal_tol:
                return Leg(LegEnd.TARGET)
            elif budget is not None and k - k0 >= budget:
                return Leg(LegEnd.BUDGET)
            elif watch_stuck:
                if d < best - o.stuck_tol:
                    best, best_k = d, k
                elif k - best_k >= o.stuck_window:
                    if self._join(st, stop, d):
                        return Leg(LegEnd.STOP)
                    return Leg(
                        LegEnd.STUCK,
                        Failure(
                            PlanStatus.STUCK,
                            f"stuck: no progress towards the goal in {o.stuck_window} steps (local minimum), {d:.3g} rad away",
                        ),
                    )
            # One field call: with per-link values the field row is the minimising group's, the others link rows.
            sample = read_field(ev, q, self.link_rows)
            if sample is None:
                return Leg(LegEnd.FAILED, _field_failure(ev, k, o.time_limit_s))
            ctx = self._context(q, goal, floor, sample)
            u0 = np.clip(u_prev, ctx.lb, ctx.ub)
            u, ok, its, blocks = self._step_velocity(q, target, ctx, st, u0)
            st.iterations += its
            if ev.error is not None:
                return Leg(LegEnd.FAILED, _field_failure(ev, k, o.time_limit_s))
            if not ok or not np.all(np.isfinite(u)):
                if ev.deadline is not None and time.perf_counter() > ev.deadline:
                    return Leg(
                        LegEnd.FAILED,
                        Failure(
                            PlanStatus.TIMEOUT,
                            f"timeout after {o.time_limit_s:g} s ({k} steps; {self.solver}: {st.status})",
                        ),
                    )
                if safety is None and o.escapes == 0:
                    return Leg(
                        LegEnd.FAILED,
                        Failure(PlanStatus.SOLVER_FAILED, f"{self.solver} failed in step {k}: {st.status}"),
                    )
                if safety is None:
                    # With escapes (the field preset) a failed step (OSQP's iteration cap, QRQP's false success
                    # on a nearly degenerate step) is a zero step: the stuck test and the escapes take over.
                    u = np.zeros(7)
                    st.n_failed_steps += 1
                else:
                    # The field row and the exact rows contradict each other: the exact rows win; if even they
                    # cannot be met, stay (the stuck test and the escapes take over).
                    fr = FieldRowValue(sample.c, -np.inf, sample.grad)
                    u, ok, _, its2 = self._solve(q, target, ctx, fr, blocks, u0)
                    st.iterations += its2
                    st.n_field_dropped += 1
                    if not ok or not np.all(np.isfinite(u)):
                        u = np.zeros(7)
            if safety is not None:
                u = safety.backtrack(q, np.clip(u, ctx.lb, ctx.ub), dt, self.limits.clip)
            elif st.guard is not None:
                u = st.guard.backtrack(q, np.clip(u, ctx.lb, ctx.ub), dt, self.limits.clip, sample.c)
            q = self.limits.clip(q + dt * np.clip(u, ctx.lb, ctx.ub))
            st.path.append(q.copy())
            st.k += 1
            u_prev = st.u_prev = u
        return Leg(LegEnd.STOP) if float(np.linalg.norm(q - stop)) <= o.goal_tol else Leg(LegEnd.MAX_STEPS, STEP_CAP)

    def _join(self, state: RunState, stop: np.ndarray, d: float) -> bool:
        """End a stuck leg with the straight segment from ``state.path[-1]`` to ``stop`` (7,) rad, ``d`` rad long,
        if ``join_radius`` allows it, the steps fit in ``max_steps`` and the run's segment checker (the safety
        filter, or the field's guard) passes those steps at every one of the judge's samples; appends them to
        ``state.path``. Returns whether it joined."""
        o, guard = self.opt, state.guard
        if guard is None or o.join_radius <= 0 or d > o.join_radius:
            return False
        seg = resample_steps(np.stack([state.path[-1], stop]), o.dt * self.u_max)
        if state.k + len(seg) - 1 > o.max_steps or not guard.path_free(seg):
            return False
        state.path.extend(q.copy() for q in seg[1:])
        state.k += len(seg) - 1
        state.u_prev = np.zeros(7)
        state.n_joins += 1
        return True

    def _approach(self, goal: np.ndarray):
        """The goal's ``Approach`` (``goal_approach``), or None: off, the field reads the goal at or above the
        margin, or no retreat tracks its line."""
        o, ev = self.opt, self.evaluator
        if o.goal_approach <= 0:
            return None
        vg, _ = ev(goal[None])
        if ev.error is not None or not np.isfinite(vg[0]) or float(vg[0]) >= self.margin:
            return None
        return choose_approach(ev, goal, o.goal_approach, self.limits, o.approach_tolerance)

    def _run(self, start: np.ndarray, goal: np.ndarray, oracle, every: int):
        """The drives (and the shortcut) from ``start`` to the clipped ``goal``, the safety filter checking every
        ``every``-th sample of a step. Returns (the start's ``RunState``, the filter, the failure or None, the
        (K, 7) path, the shortcut's (time s, length before rad) or None, and whether the path's unshortcut steps
        pass every sample: always True for ``every`` = 1; a path that does not reach the goal is cut before its
        first step that does not)."""
        o = self.opt
        ev = self.evaluator
        safety = None
        if o.safety:
            safety = SafetyFilter(
                oracle,
                margin=o.safety_margin,
                activation=o.safety_activation,
                max_rows=SAFETY_ROWS,
                check_every=every,
            )
        fwd = RunState(path=[start.copy()], rng=np.random.default_rng(o.seed), goal=goal, safety=safety, guard=safety)
        failure = None
        try:
            vg, _ = ev(goal[None])
            fwd.floor = min(0.0, float(vg[0])) if ev.error is None and np.isfinite(vg[0]) else 0.0
            if o.field_guard:
                fwd.guard = FieldGuard(
                    ev, self.margin, o.guard_fraction, self.lipschitz, o.goal_relax_radius, goal, fwd.floor
                )
            failure = self.connect.drive(
                partial(self.escapes.drive, self), fwd, goal, plain_drive=partial(self._plain.drive, self)
            )
        except FieldDeadlineError:
            failure = Failure(PlanStatus.TIMEOUT, f"timeout after {o.time_limit_s:g} s")
        except SOLVER_ERRORS as exc:  # a solver exception ends this run, never the benchmark
            failure = Failure(PlanStatus.SOLVER_FAILED, f"{self.solver} raised {type(exc).__name__}: {exc}")
        path = np.asarray(fwd.path)
        shortcut, steps = None, None  # steps: the (K - 1,) mask of the path's segments that are control steps
        reached = failure is None and float(np.linalg.norm(path[-1] - goal)) <= o.goal_tol
        if o.shortcut and reached:
            t_sc = time.perf_counter()
            before = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
            checker = fwd.guard if o.field_guard else oracle  # the field alone, or Drake's geometry
            path, steps = shortcut_steps(
                path, checker, o.dt * self.u_max, DENSE_STEP_RAD, return_original=True, every=every
            )
            shortcut = (time.perf_counter() - t_sc, before)
        lazy_ok = True
        if every > 1 and reached:
            lazy_ok = safety.path_free(path, steps)
        elif every > 1:  # a failed run: the robot stops before the first step that the sparse checks missed
            path = safety.free_prefix(path)
        return fwd, safety, failure, path, shortcut, lazy_ok

    def plan(self, start: np.ndarray, goal: np.ndarray, oracle=None) -> PlanResult:
        """Run from ``start`` to ``goal`` ((7,) rad); verify the executed path with ``oracle`` if given."""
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
        self._step.n_fallback = 0
        self._step.n_shortcut = 0
        split0 = _solver_split(self._step)
        if o.shortcut and not o.field_guard and oracle is None:
            raise ValueError(
                "shortcut=True checks the shortcuts with Drake: pass oracle=DrakeOracle.for_problem(problem)"
            )
        every = o.safety_check_every if o.safety else 1
        approach = None
        try:
            approach = self._approach(goal)
            aim = goal if approach is None else approach.pre_goal
            fwd, safety, failure, path, shortcut, lazy_ok = self._run(start, aim, oracle, every)
            if not lazy_ok:  # a step that the sparse checks passed collides: plan again, every sample checked
                ev.clear_cache()  # (the field's cached answers may differ from fresh ones in the last bit)
                fwd, safety, failure, path, shortcut, _ = self._run(start, aim, oracle, 1)
        except FieldDeadlineError:  # in the approach's field call, before any drive
            fwd = RunState(path=[start.copy()], rng=np.random.default_rng(o.seed), goal=goal)
            safety, shortcut = None, None
            failure, path = Failure(PlanStatus.TIMEOUT, f"timeout after {o.time_limit_s:g} s"), start[None]
        finally:
            ev.deadline = None
            ev.soft_fail = False
        if approach is not None and failure is None and np.linalg.norm(path[-1] - aim) <= o.goal_tol:
            tail = approach.path[::-1]  # the hand's straight motion from the pre-goal into the goal
            path = np.vstack([path, tail[1:] if np.array_equal(path[-1], tail[0]) else tail])
        res = PlanResult.unverified(
            path,
            goal_in,
            o.goal_tol,
            plan_time_s=time.perf_counter() - t_start,
            field_time_s=ev.time_s,
            solver_time_s=fwd.solver_time - fwd.field_in_solver,
            steps=len(fwd.path) - 1,  # the control steps solved (the shortcut path has fewer vertices)
            iterations=fwd.iterations,
            planner=self.planner_name,
            solver=self.solver,
            field_name=ev.name,
            n_field_calls=ev.n_calls,
            n_field_configs=ev.n_configs,
            solver_status=fwd.status,
            n_relaxed=fwd.n_relaxed,
        )
        if shortcut is not None:
            res.extra["shortcut_time_s"], res.extra["length_before_shortcut_rad"] = shortcut
        if split0:  # the qpsolvers step's own split of its time (qpsolvers' conversion, the solver)
            res.extra.update({k: v - split0[k] for k, v in _solver_split(self._step).items()})
        res.extra["n_ipopt_fallback"] = self._step.n_fallback
        res.extra["n_ipopt_shortcut"] = self._step.n_shortcut
        if approach is not None:
            res.extra["approach"] = approach.direction
        res.extra["n_escapes"] = fwd.n_escapes
        res.extra["connect_rounds"] = fwd.n_connect_rounds
        if self.link_rows:
            res.extra["link_rows_dropped"] = fwd.n_link_dropped
            res.extra["link_rows_relaxed"] = fwd.n_link_relaxed
        if o.escapes and safety is None:
            res.extra["failed_steps"] = fwd.n_failed_steps
        if o.field_guard and isinstance(fwd.guard, FieldGuard):
            res.extra.update(
                guard_checks=fwd.guard.n_checks,
                guard_refused=fwd.guard.n_refused,
                guard_halvings=fwd.guard.n_halvings,
                guard_uncertified=fwd.guard.n_uncertified,
                guard_samples=fwd.guard.n_samples,
                n_joins=fwd.n_joins,
            )
        if safety is not None:
            res.extra.update(
                safety_rows_added=safety.n_rows_added,
                safety_halvings=safety.n_halvings,
                safety_distances_reused=safety.n_reused,
                n_joins=fwd.n_joins,
                field_row_dropped=fwd.n_field_dropped,
            )
            if every > 1:
                res.extra["safety_replanned"] = not lazy_ok
        if not res.reached_goal:
            if failure is None or failure is STEP_CAP:
                failure = Failure(
                    PlanStatus.GOAL_NOT_REACHED,
                    f"step cap of {o.max_steps} reached, {res.track_error_rad:.3g} rad from the goal",
                )
            res.failure_reason, res.status = failure.reason, failure.status
        return verify(res, oracle, self.limits, timing=o.timing)
