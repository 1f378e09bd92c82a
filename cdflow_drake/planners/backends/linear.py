"""What every QP step shares, CasADi's or qpsolvers': the step's linear rows and the check of an answer.

Light on purpose (numpy only): the qpsolvers backends use it without CasADi.
"""

from __future__ import annotations

import numpy as np

from .base import StepProblem


def linear_rows(problem: StepProblem, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The step's rows ``A u >= b``: the linearised field row first (if any), then ``problem``'s rows; one
    unbounded row when there are none."""
    rows_a, rows_b = [], []
    f = problem.field
    if f is not None and np.isfinite(f.need):
        rows_a.append(dt * f.grad)
        rows_b.append(f.need)
    rows_a += list(problem.A)
    rows_b += list(problem.b)
    if not rows_b:
        rows_a, rows_b = [np.zeros(7)], [-np.inf]
    return np.asarray(rows_a), np.asarray(rows_b, dtype=np.float64)


def hessian(Q: np.ndarray, R: np.ndarray, dt: float) -> np.ndarray:
    """The step objective's Hessian ``H`` (7, 7): the objective is ``1/2 u^T H u + g^T u`` plus a constant."""
    return 2.0 * (dt**2 * Q + R)


def gradient(Q: np.ndarray, dt: float, q: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The step objective's linear term ``g`` (7,) from ``q`` towards ``target``."""
    return 2.0 * dt * (Q @ (q - target))


def violation(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray, u: np.ndarray) -> float:
    """How far ``u`` is outside the rows ``A u >= b`` and the box (<= 0: inside)."""
    return max(float(np.max(b - A @ u)), float(np.max(u - ub)), float(np.max(lb - u)))


def tolerance(b: np.ndarray) -> float:
    """The violation an answer may have: 1e-5, relative to the largest finite right-hand side."""
    finite = np.abs(b[np.isfinite(b)])
    return 1e-5 * (1.0 + (float(np.max(finite)) if finite.size else 0.0))


def accept(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray, u: np.ndarray) -> tuple[bool, float]:
    """Whether ``u`` is finite and meets the rows and the box to ``tolerance(b)``, and its violation."""
    if not np.all(np.isfinite(u)):
        return False, float("inf")
    viol = violation(A, b, lb, ub, u)
    return viol <= tolerance(b), viol
