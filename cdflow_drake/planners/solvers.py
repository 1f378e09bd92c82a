"""Solver names and CasADi solver construction (built once per planner, reused with new data each call)."""

from __future__ import annotations

import contextlib
import os
import sys

import casadi as ca

from .registry import QP_SOLVERS, get_planner, planner_names
from .registry import SOLVERS as SOLVERS  # the one list of solver names, re-exported
from .registry import check_solver_name as check_solver_name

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


@contextlib.contextmanager
def quiet_stdout():
    """Silence C-level stdout (qpOASES prints a licence banner whenever an instance is created)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real file descriptor (e.g. some notebook frontends)
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def qp_options(solver: str, extra: dict | None = None) -> dict:
    """Quiet, non-throwing ``conic``/``qpsol`` options for ``solver`` (qrqp, osqp, qpoases)."""
    if solver == "qrqp":
        opts = {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 1000}
    elif solver == "osqp":
        opts = {
            "osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 10000, "polish": False},
            "warm_start_primal": True,
            "warm_start_dual": False,
        }
    elif solver == "qpoases":
        opts = {"printLevel": "none", "sparse": False}
    else:
        raise ValueError(f"unknown QP solver {solver!r}; valid QP solvers: {', '.join(QP_SOLVERS)}")
    opts["error_on_fail"] = False
    opts.update(extra or {})
    return opts


def make_conic(solver: str, h: ca.Sparsity, a: ca.Sparsity, extra: dict | None = None) -> ca.Function:
    """A CasADi ``conic`` QP solver for the given Hessian and constraint sparsities."""
    with quiet_stdout():
        return ca.conic(f"qp_{solver}", solver, {"h": h, "a": a}, qp_options(solver, extra))


def ipopt_options(hessian: str = "limited-memory", extra: dict | None = None) -> dict:
    """Quiet IPOPT options; ``hessian``: ``limited-memory`` or ``exact`` (needs ``FieldCallback(hessian="gauss-newton")``)."""
    opts = {
        "print_time": False,
        "error_on_fail": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.hessian_approximation": hessian,
        "ipopt.tol": 1e-7,
        "ipopt.acceptable_tol": 1e-5,
    }
    opts.update(extra or {})
    return opts


def sqp_options(qp_solver: str, hessian: str = "exact", extra: dict | None = None) -> dict:
    """Quiet ``sqpmethod`` options with QP solver ``qp_solver``."""
    opts = {
        "qpsol": qp_solver,
        "qpsol_options": qp_options(qp_solver),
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


class AbortCallback(ca.Callback):
    """An ``nlpsol`` ``iteration_callback`` that stops the solver (``User_Requested_Stop``) when ``should_stop()``.

    Used for time limits (``sqpmethod`` has none of its own) and to stop at once after a field error.
    """

    def __init__(self, nx: int, ng: int, np_: int, should_stop) -> None:
        ca.Callback.__init__(self)
        self._dims = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "f": 1, "lam_p": np_}
        self.should_stop = should_stop
        self.construct("abort_check", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = self._dims.get(ca.nlpsol_out(i), 0)
        return ca.Sparsity.dense(n, 1) if n else ca.Sparsity(0, 0)

    def eval(self, arg):
        return [1 if self.should_stop() else 0]


def make_nlpsol(solver: str, nlp: dict, hessian: str, extra: dict | None = None, abort=None) -> ca.Function:
    """IPOPT (``solver="ipopt"``) or ``sqpmethod`` with QP solver ``solver``.

    ``abort``: an ``AbortCallback`` checked once per iteration (keep a reference to it while the solver lives).
    """
    extra = dict(extra or {})
    if abort is not None:
        extra["iteration_callback"] = abort
    # NaN from a field callback is how a ``FieldEvaluator`` in soft-fail mode stops the solver (deadline, field
    # error, NaN output); the planner reports why, so CasADi's per-evaluation warnings are noise.
    extra.setdefault("show_eval_warnings", False)
    with quiet_stdout():
        if solver == "ipopt":
            return ca.nlpsol("nlp_ipopt", "ipopt", nlp, ipopt_options(hessian, extra))
        return ca.nlpsol(f"sqp_{solver}", "sqpmethod", nlp, sqp_options(solver, hessian, extra))


def iteration_count(stats: dict) -> int:
    """Iterations from a CasADi solver's stats (1 when the plugin does not report a count, e.g. OSQP)."""
    it = stats.get("iter_count", -1)
    return int(it) if it is not None and it >= 0 else 1


def solve_ok(stats: dict) -> bool:
    """The solve succeeded (or ended at an acceptable point)."""
    if stats.get("success"):
        return True
    status = str(stats.get("return_status", ""))
    return status in ("Solved_To_Acceptable_Level", "solved inaccurate")
