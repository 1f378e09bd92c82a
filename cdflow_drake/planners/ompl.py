"""The sampling-based peers: OMPL's RRTConnect, BIT* and AORRTC on Drake's exact geometry (``ompl-rrtconnect``,
``ompl-bitstar``, ``ompl-aorrtc``).

What a MotionBenchMaker user would try first: a sampling planner with a collision checker. OMPL's own types
throughout: a 7-D ``RealVectorStateSpace`` bounded by the planner's joint limits (default ``MBM``), a
``SimpleSetup`` with the start and the goal state (exact, no goal region), the planner, then OMPL's own
``simplifySolution``. Collision checking is the problem's ``DrakeOracle``:

- state validity: ``DrakeOracle.in_collision`` (robot vs scene and robot vs itself, the SRDF filters
  included; the pairs the judge uses);
- motion validity: the segment interpolated exactly as the judge does (``oracle.densify`` with
  ``DENSE_STEP_RAD`` rad per joint), every configuration checked, coarse to fine, stopping at the first
  collision. So every segment OMPL accepts is free at the judge's resolution, and the judge
  (``verify``: the same dense Drake check as every other planner) decides ``success``.

``ompl-bitstar`` (BIT*) and ``ompl-aorrtc`` (AORRTC, the asymptotically optimal RRT-Connect, new in OMPL 2)
are asymptotically optimal (path length, ``PathLengthOptimizationObjective``): they keep improving after their
first solution, for ``improve_time_s`` (or until the time limit). Planning may use all of
``time_limit_s``; the simplification gets what is left of it, at most ``simplify_time_s`` (none if nothing is
left: the raw path is judged). OMPL's simplification ends by itself once a pass no longer shortens the path
(1-2 s on MBM problems here); its budget only caps it, and it ends within one pass of the cap.

Seeded: ``ompl.util.RNG.setSeed(seed)`` before any OMPL object of the run is made, so the same seed gives the
same path (within one process too) as long as no clock stops a stage early: RRTConnect stops at its first
solution, and the simplification converges well within the default budget; ``improve_time_s`` of the
optimising planners is a clock, so their paths depend on the machine's speed. Benchmark columns:
``field = "exact"`` (Drake's geometry, no field), ``solver = "ompl"``; ``steps`` = waypoints of the final path,
``iterations`` = BIT*'s iterations (0 for the others), ``plan_time_s`` = setup + planning + simplification
(the oracle's first, warm-up query is not timed). OMPL is an optional dependency (``pip install -e '.[peers]'``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np

from ..limits import MBM, JointLimits, get_limits
from ..oracle import densify
from .registry import resolve_options
from .result import DENSE_STEP_RAD, PlanResult, check_own_oracle, verify
from .status import Failure, PlanStatus

OMPL_PLANNERS: dict[str, str] = {"ompl-rrtconnect": "RRTConnect", "ompl-bitstar": "BITstar", "ompl-aorrtc": "AORRTC"}
"""Planner name -> OMPL geometric planner class."""
OPTIMIZING_PLANNERS: tuple[str, ...] = ("ompl-bitstar", "ompl-aorrtc")
"""The asymptotically optimal ones (they minimise path length and run on after a first solution)."""
OMPL_FIELD = "exact"
"""The ``field`` column of OMPL rows: Drake's exact geometry, no field."""
OMPL_SOLVER = "ompl"
"""The ``solver`` column of OMPL rows."""
MISSING_OMPL = "the OMPL planners need ompl: pip install -e '.[peers]'"


def import_ompl():
    """OMPL's ``(base, geometric, util)`` modules, or an ImportError that says how to install them."""
    try:
        from ompl import base, geometric, util
    except ImportError:
        raise ImportError(MISSING_OMPL) from None
    return base, geometric, util


def check_ompl_planner(name: str) -> str:
    """``name`` if it is an OMPL planner name, else a ValueError listing them."""
    if name not in OMPL_PLANNERS:
        raise ValueError(f"unknown OMPL planner {name!r}; valid: {', '.join(OMPL_PLANNERS)}")
    return name


@dataclass
class OmplOptions:
    """Options of the OMPL planners (units: rad, s).

    Attributes:
        time_limit_s: wall-time limit of the run: planning may use all of it, the simplification gets what is
            left (None: plan until a solution; the optimising planners then need ``improve_time_s``).
        simplify_time_s: the most time OMPL's ``simplifySolution`` gets (0: skip it). It usually ends by itself
            (1-2 s here); a budget that cuts it short makes the path depend on timing.
        improve_time_s: the optimising planners (``OPTIMIZING_PLANNERS``) only: how long they keep improving
            after their first solution (None: until the time limit).
        seed: OMPL's global seed (``ompl.util.RNG.setSeed``), > 0.
        goal_tol: goal tolerance on ``||path[-1] - goal||`` (the path ends at the goal itself; a goal outside
            the joint limits is clipped into them, and the tolerance judges that), rad.
        limits: joint limits of the state space (``JointLimits`` or a name; default ``MBM``).
        timing: time-parameterise a successful path after the judge's check (``PlanResult.trajectory``: the
            Panda's datasheet velocity and acceleration limits, corner blends checked by Drake); not in the plan
            time. Off by default.
    """

    time_limit_s: float | None = 60.0
    simplify_time_s: float = 5.0
    improve_time_s: float | None = 5.0
    seed: int = 1
    goal_tol: float = 0.01
    limits: JointLimits | str = MBM
    timing: bool = False

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def coarse_to_fine(n: int) -> np.ndarray:
    """Indices ``n, 1, ..., n - 1`` of a densified segment ``0..n`` in the order OMPL's discrete motion
    validator uses: the end first, then the interior coarse to fine (multiples of the largest powers of two
    first), so a colliding segment is usually found after a few checks."""
    inner = np.arange(1, n, dtype=np.int64)
    order = inner[np.argsort(-(inner & -inner), kind="stable")]
    return np.concatenate([[n], order]).astype(np.int64)


class DenseSegmentCheck:
    """Is the straight segment ``q0 -> q1`` free at the judge's resolution? (``q0`` assumed free.)

    Interpolates as ``densify(max_step)`` does, checks with ``oracle.in_collision`` in chunks (coarse to fine,
    stopping at the first colliding chunk). Counts segments and configurations checked and the time taken.
    """

    def __init__(self, oracle, max_step: float = DENSE_STEP_RAD, chunk: int = 16) -> None:
        self.oracle = oracle
        self.max_step = float(max_step)
        self.chunk = int(chunk)
        self.n_segments = 0
        self.n_configs = 0
        self.time_s = 0.0

    def __call__(self, q0: np.ndarray, q1: np.ndarray) -> bool:
        t0 = time.perf_counter()
        dense, _ = densify(np.stack([q0, q1]), self.max_step)
        order = coarse_to_fine(len(dense) - 1)
        free = True
        for k in range(0, len(order), self.chunk):
            idx = order[k : k + self.chunk]
            self.n_configs += len(idx)
            if np.any(self.oracle.in_collision(dense[idx])):
                free = False
                break
        self.n_segments += 1
        self.time_s += time.perf_counter() - t0
        return free


@lru_cache(maxsize=1)
def _motion_validator_class():
    """An ``ompl.base.MotionValidator`` that asks a ``DenseSegmentCheck`` (made once ompl is imported)."""
    ob, _, _ = import_ompl()

    class DenseMotionValidator(ob.MotionValidator):
        def __init__(self, si, check: DenseSegmentCheck) -> None:
            super().__init__(si)
            self.check = check

        def checkMotion(self, s1, s2) -> bool:
            return self.check(_to_numpy(s1), _to_numpy(s2))

    return DenseMotionValidator


def _to_numpy(state) -> np.ndarray:
    return np.array(state[0:7], dtype=np.float64)


def _status_failure(status: str, time_limit: float | None) -> Failure:
    """The failure (status, ``failure_reason``) for an OMPL status without an exact solution."""
    low = status.lower()
    if "invalid start" in low:
        return Failure(PlanStatus.SOLVER_FAILED, f"start in collision or outside the joint limits (ompl: {status})")
    if "invalid goal" in low:
        return Failure(PlanStatus.SOLVER_FAILED, f"goal in collision or outside the joint limits (ompl: {status})")
    if time_limit is not None and ("timeout" in low or "approximate" in low):
        return Failure(PlanStatus.TIMEOUT, f"timeout after {time_limit:g} s (ompl: {status})")
    return Failure(PlanStatus.SOLVER_FAILED, f"no path found (ompl: {status})")


class OmplPlanner:
    """An OMPL geometric planner with a ``DrakeOracle`` as its collision checker.

    Args:
        oracle: the problem's ``DrakeOracle`` (state and motion validity, and the judge's dense check).
        planner: ``ompl-rrtconnect``, ``ompl-bitstar`` or ``ompl-aorrtc`` (``OMPL_PLANNERS``).
        options: ``OmplOptions`` (or keyword arguments with the same names).
    """

    def __init__(self, oracle, planner: str = "ompl-rrtconnect", options: OmplOptions | None = None, **kwargs) -> None:
        check_ompl_planner(planner)
        o = self.opt = resolve_options(planner, options, kwargs)
        if not hasattr(oracle, "in_collision"):
            raise ValueError(
                f"{planner} checks collisions with a DrakeOracle (in_collision); got {type(oracle).__name__}: "
                "pass oracle=DrakeOracle.for_problem(problem)"
            )
        if not isinstance(o.seed, int) or isinstance(o.seed, bool) or o.seed <= 0:
            raise ValueError(f"seed must be a positive int (OMPL's RNG refuses 0), got {o.seed!r}")
        if o.time_limit_s is not None and o.time_limit_s <= 0:
            raise ValueError(f"time_limit_s must be > 0 or None, got {o.time_limit_s}")
        if o.simplify_time_s < 0 or (o.improve_time_s is not None and o.improve_time_s < 0):
            raise ValueError("simplify_time_s and improve_time_s must be >= 0")
        if planner in OPTIMIZING_PLANNERS and o.time_limit_s is None and o.improve_time_s is None:
            raise ValueError(f"{planner} never stops without time_limit_s or improve_time_s: set one")
        import_ompl()  # a missing ompl is a setup error, raised here rather than as a failed run
        self.oracle = oracle
        self.planner_name = planner
        self.limits = get_limits(o.limits)

    @classmethod
    def create(cls, name: str, field, solver: str, oracle, options: OmplOptions) -> OmplPlanner:
        """The ``Planner`` protocol's constructor (no field; ``oracle``: the collision checker and the judge)."""
        return cls(oracle, name, options)

    def _setup(self, start: np.ndarray, goal: np.ndarray, check: DenseSegmentCheck, counts: dict):
        """OMPL's SimpleSetup for one run: state space, validity, motion validator, start/goal, planner."""
        ob, og, _ = import_ompl()
        space = ob.RealVectorStateSpace(7)
        bounds = ob.RealVectorBounds(7)
        for j in range(7):
            bounds.setLow(j, float(self.limits.lower[j]))
            bounds.setHigh(j, float(self.limits.upper[j]))
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)

        def valid(state) -> bool:
            counts["states"] += 1
            return not bool(self.oracle.in_collision(_to_numpy(state))[0])

        si.setStateValidityChecker(valid)
        mv = _motion_validator_class()(si, check)
        si.setMotionValidator(mv)
        si.setup()
        ss = og.SimpleSetup(si)
        s, g = si.allocState(), si.allocState()
        for j in range(7):
            s[j], g[j] = float(start[j]), float(goal[j])
        ss.setStartAndGoalStates(s, g)
        if self.planner_name in OPTIMIZING_PLANNERS:
            ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        planner = getattr(og, OMPL_PLANNERS[self.planner_name])(si)
        ss.setPlanner(planner)
        return ss, (space, si, mv, valid, s, g, planner)  # kept alive while OMPL runs

    def plan(self, start: np.ndarray, goal: np.ndarray, oracle=None) -> PlanResult:
        """Plan from ``start`` to ``goal`` ((7,) rad), simplify, and judge with the oracle's dense check
        (``oracle``: None or this planner's own)."""
        check_own_oracle(self.oracle, oracle)
        ob, _, ou = import_ompl()
        o = self.opt
        start = np.asarray(start, dtype=np.float64).reshape(7)
        goal_in = np.asarray(goal, dtype=np.float64).reshape(7)
        goal = self.limits.clip(goal_in)
        self.oracle.in_collision(start)  # warm-up: the oracle's first query builds its geometry caches
        check = DenseSegmentCheck(self.oracle)
        counts = {"states": 0}
        extra: dict = {"seed": o.seed}
        failure = None
        status = ""
        iterations = 0
        path = start.reshape(1, 7)
        solve_time = simplify_time = 0.0
        level = ou.getLogLevel()
        ou.setLogLevel(ou.LOG_NONE)  # OMPL's progress lines, and its note that the seed is set again
        t_start = time.perf_counter()
        try:
            ou.RNG.setSeed(int(o.seed))
            ss, keep = self._setup(start, goal, check, counts)
            solve_deadline = None if o.time_limit_s is None else t_start + o.time_limit_s
            first = []
            # The planner as the stop test sees it; emptied after the solve, since a planner may keep its
            # termination condition, and a cycle through C++ would never be freed.
            watched = [keep[-1]] if self.planner_name in OPTIMIZING_PLANNERS else []

            def stop() -> bool:
                now = time.perf_counter()
                if solve_deadline is not None and now >= solve_deadline:
                    return True
                if watched and math.isfinite(watched[0].bestCost().value()):
                    if not first:
                        first.append(now)
                    return o.improve_time_s is not None and now - first[0] >= o.improve_time_s
                return False

            t_solve = time.perf_counter()
            st = ss.solve(ob.PlannerTerminationCondition(stop))
            solve_time = time.perf_counter() - t_solve
            watched.clear()
            status = st.asString()
            if hasattr(keep[-1], "numIterations"):  # BIT*'s count (RRTConnect has none)
                iterations = int(keep[-1].numIterations())
            if first:
                extra["first_solution_s"] = first[0] - t_start
            if ss.haveExactSolutionPath():
                raw = ss.getSolutionPath()
                extra["raw_waypoints"] = int(raw.getStateCount())
                extra["raw_length_rad"] = float(raw.length())
                budget = o.simplify_time_s
                if o.time_limit_s is not None:
                    budget = min(budget, t_start + o.time_limit_s - time.perf_counter())
                if budget > 0:
                    t_simp = time.perf_counter()
                    ss.simplifySolution(float(budget))
                    simplify_time = time.perf_counter() - t_simp
                sol = ss.getSolutionPath()
                path = np.array([_to_numpy(sol.getState(i)) for i in range(sol.getStateCount())])
            else:
                failure = _status_failure(status, o.time_limit_s)
            ss.clear()
        except RuntimeError as exc:  # OMPL's (and Drake's, in the checks) C++ errors end this run, never the benchmark
            failure = Failure(PlanStatus.SOLVER_FAILED, f"{self.planner_name} raised {type(exc).__name__}: {exc}")
            path = start.reshape(1, 7)
        finally:
            ou.setLogLevel(level)
        plan_time = time.perf_counter() - t_start
        extra.update(
            solve_time_s=solve_time,
            simplify_time_s=simplify_time,
            n_state_checks=counts["states"],
            n_motion_checks=check.n_segments,
            n_motion_configs=check.n_configs,
            motion_check_time_s=check.time_s,
            length_rad=float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()),
        )
        res = PlanResult.unverified(
            path,
            goal_in,
            o.goal_tol,
            plan_time_s=plan_time,
            solver_time_s=solve_time + simplify_time,
            steps=len(path),
            iterations=iterations,
            failure_reason=None if failure is None else failure.reason,
            status=None if failure is None else failure.status,
            planner=self.planner_name,
            solver=OMPL_SOLVER,
            field_name=OMPL_FIELD,
            solver_status=status,
            extra=extra,
        )
        if failure is not None:
            return res
        return verify(res, self.oracle, self.limits, timing=self.opt.timing)


def plan_ompl(problem_or_start_goal, planner: str = "ompl-rrtconnect", field=None, oracle=None, **options) -> PlanResult:
    """One OMPL run: ``plan(problem_or_start_goal, field, planner=planner, oracle=oracle, **options)`` for an OMPL
    ``planner`` (an MBM ``Problem``: its ``DrakeOracle`` is built, ``limits=MBM``, unless given; ``(start, goal)``:
    with an ``oracle``). ``field`` must be None (Drake's geometry is the collision checker)."""
    from .api import plan

    check_ompl_planner(planner)
    return plan(problem_or_start_goal, field, solver=OMPL_SOLVER, planner=planner, oracle=oracle, **options)
