"""What every CasADi backend shares: quiet construction, an abort callback, and reading a solve's stats."""

from __future__ import annotations

import contextlib
import os
import sys

import casadi as ca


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


def nlpsol_extra(extra: dict | None, abort=None) -> dict:
    """``extra`` with the abort callback as ``iteration_callback`` and CasADi's evaluation warnings off.

    NaN from a field callback is how a ``FieldEvaluator`` in soft-fail mode stops the solver (deadline, field
    error, NaN output); the planner reports why, so CasADi's per-evaluation warnings are noise.
    """
    extra = dict(extra or {})
    if abort is not None:
        extra["iteration_callback"] = abort
    extra.setdefault("show_eval_warnings", False)
    return extra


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
