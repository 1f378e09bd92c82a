"""A scene field as a CasADi ``Callback`` with a Jacobian, for ``nlpsol`` and ``conic``.

``FieldCallback(field, n)`` maps a (7, n) matrix of configurations (column j is configuration j; pass
``vector_input=True`` for a (7n, 1) vector, ``x[7j:7j+7]`` = configuration j) to the (n, 1) field values,
in one batched field call. Its Jacobian is itself a ``Callback`` (``has_jacobian``/``get_jacobian``), with
the block-diagonal sparsity (row j depends on configuration j only); value and Jacobian at the same point
cost one field call (``FieldEvaluator``'s cache).

Second derivatives: by default (``hessian="none"``) the Jacobian has no Jacobian of its own, so solvers
need ``hessian_approximation="limited-memory"`` (IPOPT, ``sqpmethod``). With ``hessian="gauss-newton"``
the Jacobian callback reports a structurally zero Jacobian: an "exact" Hessian of the Lagrangian then
contains the cost's curvature only (the field's curvature is dropped, as in sequential linearisation), which
keeps SQP subproblems convex for OSQP/qpOASES/QRQP when the cost is convex.

Example::

    import casadi as ca, numpy as np
    from cdflow_drake.constraints.casadi import FieldCallback
    from cdflow_drake.fields import JointSpaceBallField

    field = JointSpaceBallField([np.zeros(7)], [1.0])
    C = FieldCallback(field)                       # keep a reference while solvers use it
    q = ca.MX.sym("q", 7)
    target = np.full(7, 0.1)
    nlp = {"x": q, "f": ca.sumsqr(q - target), "g": C(q)}
    S = ca.nlpsol("S", "ipopt", nlp, {"ipopt.hessian_approximation": "limited-memory"})
    sol = S(x0=target, lbg=0.0, ubg=ca.inf)        # the point on the ball nearest to target

For a QP (``conic``) the linearisation is computed outside: ``linearize(field, q)`` gives C(q) and its
gradient, passed as the QP's data (see ``cdflow_drake.planners.reactive``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .evaluator import FieldEvaluator, as_evaluator

HESSIAN_MODES = ("none", "gauss-newton")


def _block_diag_sparsity(n: int) -> ca.Sparsity:
    """(n, 7n): row j has nonzeros in columns 7j..7j+6 (column-major nonzero order = g.ravel() of (n, 7))."""
    cols = np.arange(7 * n)
    rows = np.repeat(np.arange(n), 7)
    return ca.Sparsity.triplet(n, 7 * n, rows.tolist(), cols.tolist())


def _as_configs(arg: ca.DM, n: int) -> np.ndarray:
    """(n, 7) float64 from a (7, n) or (7n, 1) DM (both have the same nonzero order)."""
    return np.asarray(arg.nonzeros(), dtype=np.float64).reshape(n, 7)


class _FieldJacobian(ca.Callback):
    """Jacobian of a ``FieldCallback``: inputs (q, nominal output), output the (n, 7n) block-diagonal Jacobian."""

    def __init__(self, parent: FieldCallback, name: str, opts: dict) -> None:
        ca.Callback.__init__(self)
        self.parent = parent
        self._sp_out = _block_diag_sparsity(parent.n)
        self.construct(name, opts)

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self.parent.sparsity_q if i == 0 else ca.Sparsity.dense(self.parent.n, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self._sp_out

    def eval(self, arg):
        _, g = self.parent.evaluator(_as_configs(arg[0], self.parent.n))
        return [ca.DM(self._sp_out, g.reshape(-1))]

    def has_jacobian(self) -> bool:
        return self.parent.hessian == "gauss-newton"

    def get_jacobian(self, name, inames, onames, opts):
        # Structurally zero second derivatives: the field's curvature is dropped from the Hessian.
        n = self.parent.n
        numel = self._sp_out.numel()
        ins = [
            ca.MX.sym(inames[0], self.parent.sparsity_q),
            ca.MX.sym(inames[1], n, 1),
            ca.MX.sym(inames[2], self._sp_out),
        ]
        outs = [ca.MX(ca.Sparsity(numel, 7 * n)), ca.MX(ca.Sparsity(numel, n))]
        self._zero = ca.Function(name, ins, outs, inames, onames, opts)  # kept alive with self
        return self._zero


class FieldCallback(ca.Callback):
    """C(q) for n configurations as a CasADi function with a sparse Jacobian.

    Args:
        field: a ``SceneField``, ``TorchField``, torch callable, or ``FieldEvaluator`` (shared statistics).
        n: configurations per call (the batch); output (n, 1).
        vector_input: input (7n, 1) instead of (7, n).
        hessian: ``"none"`` (Jacobian only; use limited-memory Hessians) or ``"gauss-newton"`` (zero field
            curvature, so an exact Hessian of the Lagrangian is the cost's).
        name: the CasADi function's name.
        opts: CasADi Callback options.

    Keep the Python object alive while any CasADi function built from it is in use.
    """

    def __init__(
        self,
        field,
        n: int = 1,
        *,
        vector_input: bool = False,
        hessian: str = "none",
        name: str = "field",
        opts: dict | None = None,
    ) -> None:
        ca.Callback.__init__(self)
        if hessian not in HESSIAN_MODES:
            raise ValueError(f"unknown hessian mode {hessian!r}; valid: {', '.join(HESSIAN_MODES)}")
        if int(n) < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.evaluator: FieldEvaluator = as_evaluator(field)
        self.n = int(n)
        self.hessian = hessian
        self.sparsity_q = ca.Sparsity.dense(7 * self.n, 1) if vector_input else ca.Sparsity.dense(7, self.n)
        self._jacs: list[_FieldJacobian] = []  # CasADi holds raw pointers: keep every Jacobian alive
        self.construct(name, dict(opts or {}))

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return "q"

    def get_name_out(self, i: int) -> str:
        return "c"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self.sparsity_q

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.n, 1)

    def eval(self, arg):
        v, _ = self.evaluator(_as_configs(arg[0], self.n))
        return [ca.DM(v)]

    def has_jac_sparsity(self, oind: int, iind: int) -> bool:
        return True

    def get_jac_sparsity(self, oind: int, iind: int, symmetric: bool) -> ca.Sparsity:
        # Row j depends on configuration j only: CasADi keeps the block-diagonal structure through MX graphs.
        return _block_diag_sparsity(self.n)

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name, inames, onames, opts):
        jac = _FieldJacobian(self, name, opts)
        self._jacs.append(jac)
        return jac


def linearize(field, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C(q) (B,) and dC/dq (B, 7) at ``q`` (7,) or (B, 7): the data of a linearised constraint in a QP."""
    ev = as_evaluator(field)
    return ev(np.atleast_2d(np.asarray(q, dtype=np.float64)))
