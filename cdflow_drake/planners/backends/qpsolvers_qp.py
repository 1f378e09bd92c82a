"""The step QP through qpsolvers: ``qpsolvers.solve_problem(Problem(H, g, G, h, lb=, ub=), solver=name)``.

The same QP as the CasADi QP step (``backends.qp``): the objective ``1/2 u^T H u + g^T u``, the linearised field
row and ``problem``'s rows (``linear.linear_rows``, as ``G u <= h`` with ``G = -A``, ``h = -b``; the unbounded
placeholder row is left out), the velocity box as ``lb``/``ub``; every answer gets the same check
(``linear.accept``). One backend per solver (``backend(name)``), behind one ``StepSolver``; a solver's
``Solution`` gives ``found``, ``x`` and, where the solver reports them, its iterations (``extras``) and its own
split of the time (``build_time``: qpsolvers' conversion to the solver's format, ``solve_time``: the solver),
summed in ``QpsolversStep.build_time_s`` / ``solve_time_s``.

Per solver (``SOLVERS``): the matrices it takes (dense numpy, or scipy CSC for the sparse-only Clarabel and
HiGHS), whether it takes the primal warm start (``initvals``: DAQP and ProxQP here; the others warn and ignore
it) and its options, chosen so that every backend gives the exact step to 1e-6 on planner-shaped steps
(``tests/test_qpsolvers_backends.py``; the step's objective is weakly curved, H ~0.1 against a linear term
~10, so a loose stop moves u by 1e-5 to 1e-4): ProxQP's ``eps_abs`` 1e-3 becomes 1e-7, Clarabel's gap and
feasibility tolerances (1e-8) 1e-10, HiGHS's QP regularisation (1e-7, which moved u by ~2e-6) 1e-12 (the
step's Hessian is positive definite); DAQP, quadprog and PIQP keep their defaults. ProxQP gets its rows scaled
to unit norm (the same feasible set): on unscaled MBM steps (a field row of norm ~0.002-0.02 beside a linear
term of ~16 and the box of 2 rad/s) it reported feasible steps primal infeasible, with or without its
preconditioner; scaled, they solve.

A solver that fails, or raises ``qpsolvers.SolverError``, gives a not-ok step (the planner's failure path),
never an exception; the solvers' warnings about infeasible problems are silenced (the status says it).

Steps only: ``make_nlpsol`` (trajectory optimisation's SQP) needs a CasADi QP plugin and raises ``ValueError``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .base import QP_EXTRA, StepAnswer, StepProblem, get_solver
from .linear import accept, gradient, hessian, linear_rows

try:
    import qpsolvers
except ImportError as exc:  # a core dependency, missing only from a stale environment
    raise ImportError(
        f"the qpsolvers step backends need the qpsolvers package: pip install qpsolvers (or {QP_EXTRA}): {exc}"
    ) from exc


@dataclass(frozen=True)
class QpsolversSolver:
    """How one solver is called through qpsolvers.

    Attributes:
        name: qpsolvers' name (``qpsolvers.available_solvers``; its package is the registry's ``requires``).
        sparse: it takes scipy CSC matrices only (qpsolvers would convert dense ones, with a warning).
        warm: it uses the primal warm start ``initvals``.
        unit_rows: its rows are scaled to unit norm (``G_i / |G_i|``, ``h_i / |G_i|``) before the solve.
        options: keyword options passed to the solver.
    """

    name: str
    sparse: bool = False
    warm: bool = False
    unit_rows: bool = False
    options: dict = field(default_factory=dict)


SOLVERS: dict[str, QpsolversSolver] = {
    s.name: s
    for s in (
        QpsolversSolver("daqp", warm=True),
        QpsolversSolver("proxqp", warm=True, unit_rows=True, options={"eps_abs": 1e-7, "eps_rel": 0.0}),
        QpsolversSolver("quadprog"),
        QpsolversSolver("piqp"),
        QpsolversSolver("clarabel", sparse=True,
                        options={"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}),
        QpsolversSolver("highs", sparse=True, options={"qp_regularization_value": 1e-12}),
    )
}
"""The qpsolvers solvers with a step backend (``planners.backends.base`` registers them as ``qp-<name>``)."""


def _iterations(sol) -> int:
    """The solver's iteration count from the ``Solution``'s extras (1 when it reports none)."""
    extras = sol.extras or {}
    info = extras.get("info")
    it = getattr(info, "iter", None)  # ProxQP, PIQP
    if it is None:
        it = extras.get("iterations")  # quadprog: (iterations, constraints dropped)
        if it is not None:
            it = np.atleast_1d(it)[0]
    return int(it) if it is not None and int(it) >= 0 else 1


def _status(sol) -> str:
    extras = sol.extras or {}
    status = extras.get("status")
    if status is None:
        status = getattr(extras.get("info"), "status", None)
    if status is None:
        return "found" if sol.found else "not found"
    return str(status)


class QpsolversBackend:
    """One qpsolvers solver as a QP step backend (the ``Backend`` protocol, steps only)."""

    family = "qp"

    def __init__(self, solver: QpsolversSolver) -> None:
        self.solver = solver
        self.name = f"qp-{solver.name}"

    def make_step(self, *, Q, R, dt: float, options: dict, **_unused) -> QpsolversStep:
        """The linearised step (any number of rows: qpsolvers takes each step's shapes; NLP-only arguments and
        ``n_rows`` are ignored). ``options``: extra keyword options for the solver."""
        return QpsolversStep(self.solver, Q, R, dt, options)

    def make_nlpsol(self, nlp: dict, hessian: str, extra: dict):
        raise ValueError(
            f"{self.name} is a step backend (qpsolvers has no SQP method): trajectory optimisation takes a CasADi "
            "solver (ipopt, qrqp, osqp, qpoases)"
        )


class QpsolversStep:
    """The step by one qpsolvers solver: the same QP and answer check as ``QPStep``, built anew each call.

    Attributes:
        build_time_s, solve_time_s: the ``Solution``'s build and solve times, summed over this object's solves
            (s; qpsolvers' conversion, then the solver). n_solves: the solves.
    """

    def __init__(self, solver: QpsolversSolver, Q, R, dt: float, options: dict | None = None) -> None:
        self.spec = solver
        self.solver = f"qp-{solver.name}"
        self.Q, self.dt = np.asarray(Q, dtype=np.float64), float(dt)
        self.H = hessian(self.Q, np.asarray(R, dtype=np.float64), self.dt)
        self.options = {**solver.options, **(options or {})}
        if solver.sparse:
            import scipy.sparse as sp

            self._matrix = sp.csc_matrix
        else:
            self._matrix = np.asarray
        self._P = self._matrix(self.H)
        self.n_fallback = self.n_shortcut = 0  # (IPOPT's counters; a QP step has neither)
        self.build_time_s = self.solve_time_s = 0.0
        self.n_solves = 0

    def reset(self) -> None:
        """A new run (the warm start is the step's own ``u0``; nothing is kept between steps)."""

    def solve(self, problem: StepProblem) -> StepAnswer:
        """The field row (linearised), ``problem``'s rows and the box, from the primal guess ``problem.u0``."""
        A, b = linear_rows(problem, self.dt)
        return self.solve_rows(problem.q, problem.target, A, b, problem.lb, problem.ub, problem.u0)

    def solve_rows(self, q, target, A, b, lb, ub, u0) -> StepAnswer:
        """Rows ``A u >= b`` (A (k, 7); rows with ``b = -inf`` are unbounded) and the box ``lb <= u <= ub``."""
        A = np.asarray(A, dtype=np.float64).reshape(-1, 7)
        b = np.asarray(b, dtype=np.float64).reshape(-1)
        rows = np.isfinite(b)
        G, h = None, None
        if rows.any():
            G, h = -A[rows], -b[rows]
            if self.spec.unit_rows:
                norm = np.linalg.norm(G, axis=1)
                norm[norm == 0.0] = 1.0
                G, h = G / norm[:, None], h / norm
            G = self._matrix(G)
        g = gradient(self.Q, self.dt, q, target)
        problem = qpsolvers.Problem(self._P, g, G, h, lb=np.asarray(lb, dtype=np.float64),
                                    ub=np.asarray(ub, dtype=np.float64))
        initvals = np.asarray(u0, dtype=np.float64) if self.spec.warm else None
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "terminated with status PrimalInfeasible": the status says it
                sol = qpsolvers.solve_problem(problem, solver=self.spec.name, initvals=initvals, **self.options)
        except qpsolvers.SolverError as exc:
            self.n_solves += 1
            self.solve_time_s += time.perf_counter() - t0
            return np.asarray(u0, dtype=np.float64), False, f"{self.spec.name} raised SolverError: {exc}", 1
        self.n_solves += 1
        self.build_time_s += float(getattr(sol, "build_time", 0.0) or 0.0)
        self.solve_time_s += float(getattr(sol, "solve_time", 0.0) or 0.0)
        its, status = _iterations(sol), _status(sol)
        if not sol.found or sol.x is None:
            return np.asarray(u0, dtype=np.float64), False, status, its
        u = np.asarray(sol.x, dtype=np.float64).reshape(7)
        passed, viol = accept(A, b, lb, ub, u)
        if not passed:
            return u, False, f"{status} but constraints violated by {viol:.3g}", its
        return u, True, status, its


def backend(name: str) -> QpsolversBackend:
    """The step backend of qpsolvers' solver ``name`` (``SOLVERS``); ``ImportError`` (saying what to install)
    when qpsolvers cannot find it here."""
    if name not in SOLVERS:
        raise ValueError(f"no qpsolvers step backend {name!r}; valid: {', '.join(SOLVERS)}")
    spec = SOLVERS[name]
    if name not in qpsolvers.available_solvers:
        raise ImportError(
            f"qpsolvers finds no {name!r} solver here: pip install {get_solver(f'qp-{name}').requires} (or {QP_EXTRA}); "
            f"qpsolvers finds: {', '.join(qpsolvers.available_solvers) or 'none'}"
        )
    return QpsolversBackend(spec)
