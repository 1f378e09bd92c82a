"""Solver names and CasADi solver construction, by name (built once per planner, reused with new data each call).

The solvers themselves are backends (``planners.backends``: one module per solver family, with its options
and quirks); this module keeps the by-name helpers that planners and tests use, and re-exports the shared
pieces (``quiet_stdout``, ``AbortCallback``, ``iteration_count``, ``solve_ok``).
"""

from __future__ import annotations

import casadi as ca

from .backends import get_solver, load_backend
from .backends.common import AbortCallback as AbortCallback
from .backends.common import iteration_count as iteration_count
from .backends.common import nlpsol_extra
from .backends.common import quiet_stdout as quiet_stdout
from .backends.common import solve_ok as solve_ok
from .registry import CASADI_SOLVERS as CASADI_SOLVERS
from .registry import QP_SOLVERS as QP_SOLVERS
from .registry import QPSOLVERS_SOLVERS as QPSOLVERS_SOLVERS
from .registry import SOLVERS as SOLVERS  # the one list of solver names, re-exported
from .registry import check_solver_name as check_solver_name
from .registry import get_planner, planner_names

PLANNERS: tuple[str, ...] = planner_names(takes_field=True)
"""The planners that take a field (the collision constraint); from ``planners.registry``."""
PEER_PLANNERS: tuple[str, ...] = planner_names(takes_field=False)
"""Field-less peers ``plan`` also runs on Drake's exact geometry: drake-kto and OMPL's RRTConnect, BIT* and AORRTC."""
ALL_PLANNERS: tuple[str, ...] = planner_names()

SOLVER_ERRORS: tuple[type[BaseException], ...] = (RuntimeError,)
"""What a solver raises for a failure inside it (CasADi's and Drake's C++ errors reach Python as RuntimeError):
the planners turn these into a failed run (``PlanStatus.SOLVER_FAILED``); anything else is a bug and raises."""


def check_planner_name(name: str) -> str:
    """``name`` if it is a registered planner (``ALL_PLANNERS``), else a ValueError listing the valid ones."""
    return get_planner(name).name


CONIC_SOLVERS: tuple[str, ...] = tuple(s for s in QP_SOLVERS if s in CASADI_SOLVERS)
"""CasADi's QP solvers (``conic``, and ``sqpmethod``'s QP): qrqp, osqp, qpoases."""


def _qp_backend(solver: str):
    if solver not in CONIC_SOLVERS:
        what = " (a qpsolvers step backend, not a CasADi conic)" if solver in QPSOLVERS_SOLVERS else ""
        raise ValueError(f"unknown QP solver {solver!r}{what}; valid QP solvers: {', '.join(CONIC_SOLVERS)}")
    return load_backend(solver)


def qp_options(solver: str, extra: dict | None = None) -> dict:
    """Quiet, non-throwing ``conic``/``qpsol`` options for ``solver`` (qrqp, osqp, qpoases)."""
    return _qp_backend(solver).options(extra)


def make_conic(solver: str, h: ca.Sparsity, a: ca.Sparsity, extra: dict | None = None) -> ca.Function:
    """A CasADi ``conic`` QP solver for the given Hessian and constraint sparsities."""
    return _qp_backend(solver).make_conic(h, a, extra)


def ipopt_options(hessian: str = "limited-memory", extra: dict | None = None) -> dict:
    """Quiet IPOPT options; ``hessian``: ``limited-memory`` or ``exact`` (needs ``FieldCallback(hessian="gauss-newton")``)."""
    return load_backend("ipopt").options(hessian, extra)


def sqp_options(qp_solver: str, hessian: str = "exact", extra: dict | None = None) -> dict:
    """Quiet ``sqpmethod`` options with QP solver ``qp_solver``."""
    return _qp_backend(qp_solver).sqp_options(hessian, extra)


def make_nlpsol(solver: str, nlp: dict, hessian: str, extra: dict | None = None, abort=None) -> ca.Function:
    """IPOPT (``solver="ipopt"``) or ``sqpmethod`` with QP solver ``solver``, from the solver's backend.

    ``abort``: an ``AbortCallback`` checked once per iteration (keep a reference to it while the solver lives).
    """
    get_solver(solver)  # an unknown name: a ValueError listing the valid ones
    return load_backend(solver).make_nlpsol(nlp, hessian, nlpsol_extra(extra, abort))


def make_step(solver: str, **kwargs):
    """The reactive step solver of ``solver`` (``Backend.make_step``'s keyword arguments)."""
    return load_backend(check_solver_name(solver)).make_step(**kwargs)
