"""The QP family's shared step: the linearised step as one CasADi ``conic`` with a fixed number of rows.

A QP backend (``osqp``, ``qrqp``, ``qpoases``) subclasses ``QPBackend``: its ``conic_options`` and, where the
solver has quirks, the hooks ``hints`` (the warm starts to try, in order), ``call`` (one solve), ``accepted``
(after a valid answer) and ``failed`` (after a failed solve). Every answer is checked against its rows and
box (``linear.accept``, as the qpsolvers backends' are): a solver that reports success at an infeasible point
does not pass.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import StepAnswer, StepProblem
from .common import iteration_count, quiet_stdout, solve_ok
from .linear import accept, gradient, hessian, linear_rows

Hint = dict | Callable[[np.ndarray], dict]
"""Warm-start arguments for one solve (``lam_a0``, ``lam_x0``, ...), or a function of the last bad answer u."""


@dataclass
class QPData:
    """One step's QP: ``min 1/2 u^T H u + g^T u`` s.t. ``lba <= Af u`` (n_rows, 7) and ``lb <= u <= ub``;
    the first ``k`` rows are used (the others unbounded)."""

    H: np.ndarray
    g: np.ndarray
    Af: np.ndarray
    lba: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    k: int


class QPBackend:
    """A QP solver (CasADi ``conic`` plugin ``name``): options, construction and the quirk hooks (none here)."""

    name = ""
    family = "qp"
    row_chunk = 8
    """A step with more rows than it was built for is rebuilt for the next multiple of this."""

    def conic_options(self) -> dict:
        """The plugin's own quiet options (``error_on_fail`` is added by ``options``)."""
        raise NotImplementedError

    def options(self, extra: dict | None = None) -> dict:
        """Quiet, non-throwing ``conic``/``qpsol`` options, updated by ``extra``."""
        opts = self.conic_options()
        opts["error_on_fail"] = False
        opts.update(extra or {})
        return opts

    def make_conic(self, h: ca.Sparsity, a: ca.Sparsity, extra: dict | None = None) -> ca.Function:
        """A CasADi ``conic`` QP solver for the given Hessian and constraint sparsities."""
        with quiet_stdout():
            return ca.conic(f"qp_{self.name}", self.name, {"h": h, "a": a}, self.options(extra))

    def sqp_options(self, hessian: str = "exact", extra: dict | None = None) -> dict:
        """Quiet ``sqpmethod`` options with this QP solver."""
        opts = {
            "qpsol": self.name,
            "qpsol_options": self.options(),
            "hessian_approximation": hessian,
            "print_time": False,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "error_on_fail": False,
            "max_iter": 100,
            "tol_pr": 1e-6,
            "tol_du": 1e-6,
        }
        opts.update(extra or {})
        return opts

    def make_nlpsol(self, nlp: dict, hessian: str, extra: dict) -> ca.Function:
        """``sqpmethod`` with this QP solver for ``nlp``."""
        with quiet_stdout():
            return ca.nlpsol(f"sqp_{self.name}", "sqpmethod", nlp, self.sqp_options(hessian, extra))

    def make_step(self, *, Q, R, dt: float, n_rows: int, options: dict, **_unused) -> QPStep:
        """The linearised step with ``n_rows`` rows besides the field row (NLP-only arguments are ignored)."""
        return QPStep(self, Q, R, dt, 1 + n_rows, options)

    # -------------------------------------------------------------------------------- quirk hooks
    def hints(self, step: QPStep, data: QPData) -> list[Hint]:
        """The warm starts to try in turn until an answer passes the check."""
        return [{}]

    def call(self, qp: ca.Function, kw: dict) -> dict:
        """One solve."""
        return qp(**kw)

    def accepted(self, step: QPStep, sol: dict, data: QPData) -> None:
        """After an answer that passed the check."""

    def failed(self, step: QPStep) -> None:
        """After a solve the solver itself reports as failed."""


class QPStep:
    """The step as a QP with ``n_rows`` constraint rows (unused rows are left unbounded; more rows than that
    rebuild the solver). Each answer is checked against the rows and the box; the backend's hooks handle its
    solver's quirks."""

    def __init__(self, backend: QPBackend, Q: np.ndarray, R: np.ndarray, dt: float, n_rows: int, options: dict) -> None:
        self.backend, self.solver = backend, backend.name
        self.Q, self.dt, self.n_rows, self.options = Q, dt, n_rows, options
        self.H = hessian(Q, R, dt)
        self.warm = None  # the backend's warm start from the last accepted answer
        self.n_fallback = self.n_shortcut = 0  # (IPOPT's counters; a QP step has neither)
        self.qp = self._make()

    def _make(self):
        return self.backend.make_conic(ca.Sparsity.dense(7, 7), ca.Sparsity.dense(self.n_rows, 7), self.options)

    def reset(self) -> None:
        """Forget the warm start (a new run)."""
        self.warm = None

    def solve(self, problem: StepProblem) -> StepAnswer:
        """The field row (linearised), ``problem``'s rows and the box, from the primal guess ``problem.u0``."""
        A, b = linear_rows(problem, self.dt)
        return self.solve_rows(problem.q, problem.target, A, b, problem.lb, problem.ub, problem.u0)

    def solve_rows(self, q, target, A, b, lb, ub, u0) -> StepAnswer:
        """Rows ``A u >= b`` (A (k, 7)) and the box ``lb <= u <= ub``, from the primal guess ``u0``."""
        k = len(b)
        if k > self.n_rows:
            chunk = self.backend.row_chunk
            self.n_rows = chunk * int(np.ceil(k / chunk))
            self.qp = self._make()
        dt, n_rows = self.dt, self.n_rows
        Af = np.zeros((n_rows, 7))
        Af[:k] = A
        lba = np.full(n_rows, -np.inf)
        lba[:k] = b
        g = gradient(self.Q, dt, q, target)
        data = QPData(self.H, g, Af, lba, lb, ub, k)
        kw = {"h": self.H, "g": g, "a": Af, "lba": lba, "uba": np.inf, "lbx": lb, "ubx": ub, "x0": u0}
        its = 0
        status = ""
        u = u0
        for hint in self.backend.hints(self, data):
            if callable(hint):  # a guess from the last bad answer
                hint = hint(u)
            sol = self.backend.call(self.qp, {**kw, **hint})
            stats = self.qp.stats()
            its += iteration_count(stats)
            status = str(stats.get("return_status", ""))
            u = np.asarray(sol["x"], dtype=np.float64).reshape(7)
            passed, viol = accept(A, b, lb, ub, u)
            if solve_ok(stats) and passed:
                self.backend.accepted(self, sol, data)
                return u, True, status, its
            if solve_ok(stats):
                status = f"{status} but constraints violated by {viol:.3g}"
            else:
                self.backend.failed(self)
        return u, False, status, its
