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


def _block_diag_sparsity(n: int, rows_per: int = 1) -> ca.Sparsity:
    """(n r, 7n) with r = ``rows_per``: rows jr..jr+r-1 have nonzeros in columns 7j..7j+6. Column-major nonzero
    order: for r = 1 that is g.ravel() of the (n, 7) gradients; in general g.transpose(0, 2, 1).ravel() of
    (n, r, 7)."""
    r = int(rows_per)
    cols = np.repeat(np.arange(7 * n), r)
    rows = (np.repeat(np.arange(n), 7 * r) * r) + np.tile(np.arange(r), 7 * n)
    return ca.Sparsity.triplet(n * r, 7 * n, rows.tolist(), cols.tolist())


def _as_configs(arg: ca.DM, n: int) -> np.ndarray:
    """(n, 7) float64 from a (7, n) or (7n, 1) DM (both have the same nonzero order)."""
    return np.asarray(arg.nonzeros(), dtype=np.float64).reshape(n, 7)


class _FieldJacobian(ca.Callback):
    """Jacobian of a ``FieldCallback``: inputs (q, nominal output), output the (n, 7n) block-diagonal Jacobian."""

    def __init__(self, parent: FieldCallback, name: str, opts: dict) -> None:
        ca.Callback.__init__(self)
        self.parent = parent
        self._sp_out = _block_diag_sparsity(parent.n, parent.n_rows)
        self.construct(name, opts)

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self.parent.sparsity_q if i == 0 else ca.Sparsity.dense(self.parent.n * self.parent.n_rows, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self._sp_out

    def eval(self, arg):
        _, g = self.parent.values(_as_configs(arg[0], self.parent.n))
        if self.parent.per_link:
            g = g.transpose(0, 2, 1)  # (n, G, 7) -> (n, 7, G): the column-major nonzero order
        return [ca.DM(self._sp_out, g.reshape(-1))]

    def has_jacobian(self) -> bool:
        return self.parent.hessian == "gauss-newton"

    def get_jacobian(self, name, inames, onames, opts):
        # Structurally zero second derivatives: the field's curvature is dropped from the Hessian.
        n, m = self.parent.n, self.parent.n * self.parent.n_rows
        numel = self._sp_out.numel()
        ins = [
            ca.MX.sym(inames[0], self.parent.sparsity_q),
            ca.MX.sym(inames[1], m, 1),
            ca.MX.sym(inames[2], self._sp_out),
        ]
        outs = [ca.MX(ca.Sparsity(numel, 7 * n)), ca.MX(ca.Sparsity(numel, m))]
        self._zero = ca.Function(name, ins, outs, inames, onames, opts)  # kept alive with self
        return self._zero


class FieldCallback(ca.Callback):
    """C(q) for n configurations as a CasADi function with a sparse Jacobian.

    Args:
        field: a ``SceneField``, ``TorchField``, torch callable, or ``FieldEvaluator`` (shared statistics).
        n: configurations per call (the batch); output (n, 1), or (n G, 1) with ``per_link``.
        vector_input: input (7n, 1) instead of (7, n).
        per_link: one row per link group and configuration (row jG + g: group g of configuration j; fields
            with per-link values, ``FieldEvaluator.has_per_link``) instead of the minimum over groups.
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
        per_link: bool = False,
    ) -> None:
        ca.Callback.__init__(self)
        if hessian not in HESSIAN_MODES:
            raise ValueError(f"unknown hessian mode {hessian!r}; valid: {', '.join(HESSIAN_MODES)}")
        if int(n) < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.evaluator: FieldEvaluator = as_evaluator(field)
        self.n = int(n)
        self.hessian = hessian
        self.per_link = bool(per_link)
        self.n_rows = 1
        if self.per_link:
            if not self.evaluator.has_per_link:
                raise ValueError(
                    f"per_link=True needs a field with per-link values; {self.evaluator.name!r} has none "
                    "(use per_link=False, or a per-link cdf/cdflow)"
                )
            self.n_rows = int(self.evaluator.links(np.zeros((1, 7)))[0].shape[1])
            self.evaluator.clear_cache()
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
        return ca.Sparsity.dense(self.n * self.n_rows, 1)

    def values(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) values and (n, 7) gradients, or with ``per_link`` (n, G) and (n, G, 7); NaN after a failure."""
        if not self.per_link:
            return self.evaluator(q)
        out = self.evaluator.links(q)
        if out is None:  # soft-fail: NaN stops the solver, the planner reads evaluator.error
            return np.full((self.n, self.n_rows), np.nan), np.full((self.n, self.n_rows, 7), np.nan)
        return out

    def eval(self, arg):
        v, _ = self.values(_as_configs(arg[0], self.n))
        return [ca.DM(v.reshape(-1))]

    def has_jac_sparsity(self, oind: int, iind: int) -> bool:
        return True

    def get_jac_sparsity(self, oind: int, iind: int, symmetric: bool) -> ca.Sparsity:
        # Row j depends on configuration j only: CasADi keeps the block-diagonal structure through MX graphs.
        return _block_diag_sparsity(self.n, self.n_rows)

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
