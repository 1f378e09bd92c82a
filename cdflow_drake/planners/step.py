"""One step of the reactive planner, solved by a QP solver (linearised field) or IPOPT (true field).

Both minimise ``(q + u dt - q_goal)^T Q (q + u dt - q_goal) + u^T R u`` over the velocity ``u`` inside the
box ``lb <= u <= ub``, subject to rows ``a . u >= b`` (the linearised field, the Drake safety rows, the
lookahead rows). Built once per planner; each call only passes new data.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..constraints.casadi import FieldCallback
from .solvers import AbortCallback, iteration_count, make_conic, make_nlpsol, quiet_stdout, solve_ok

StepAnswer = tuple[np.ndarray, bool, str, int]
"""(u (7,) rad/s, ok, solver status, iterations)."""


class QPStep:
    """The step as a QP with ``n_rows`` constraint rows (unused rows are left unbounded).

    The answer is checked against the constraints: QRQP can report success at a point that violates them
    (CasADi issue #3141), so QRQP is warm-started with an active-set guess (the previous step's multipliers,
    else: a row is active if the box-clipped unconstrained minimiser violates it) and, after a bad answer,
    retried with other guesses (the bounds the bad answer crossed, the bounds active at the box-clipped
    minimiser; every row active). qpOASES is rebuilt after a failed solve (its hot start needs a solved
    previous QP).
    """

    def __init__(self, solver: str, Q: np.ndarray, R: np.ndarray, dt: float, n_rows: int, options: dict) -> None:
        self.solver, self.Q, self.dt, self.n_rows, self.options = solver, Q, dt, n_rows, options
        self.H = 2.0 * (dt**2 * Q + R)
        self.lam_prev = None
        self.n_fallback = self.n_shortcut = 0  # (IPOPT's counters; a QP step has neither)
        self.qp = self._make()

    def _make(self):
        return make_conic(self.solver, ca.Sparsity.dense(7, 7), ca.Sparsity.dense(self.n_rows, 7), self.options)

    def reset(self) -> None:
        """Forget the warm start (a new run)."""
        self.lam_prev = None

    def solve(self, q, goal, A, b, lb, ub, u0) -> StepAnswer:
        """Rows ``A u >= b`` (A (k, 7), k <= n_rows) and the box, from the primal guess ``u0``."""
        dt, n_rows = self.dt, self.n_rows
        k = len(b)
        Af = np.zeros((n_rows, 7))
        Af[:k] = A
        lba = np.full(n_rows, -np.inf)
        lba[:k] = b
        g = 2.0 * dt * (self.Q @ (q - goal))
        kw = {"h": self.H, "g": g, "a": Af, "lba": lba, "uba": np.inf, "lbx": lb, "ubx": ub, "x0": u0}
        hints: list[dict | None] = [{}]
        if self.solver == "qpoases":
            hints = [{}, {}]  # qpOASES hot-starts from its last QP; after a failed one it needs a fresh instance
        if self.solver == "qrqp":
            u_free_raw = np.linalg.solve(self.H, -g)
            u_free = np.clip(u_free_raw, lb, ub)
            guess = {"lam_a0": np.where(Af @ u_free < lba, -1.0, 0.0), "lam_x0": np.zeros(7)}
            active = np.where(np.isfinite(lba), -1.0, 0.0)
            box = np.where(u_free_raw > ub, 1.0, np.where(u_free_raw < lb, -1.0, 0.0))
            prev = [] if self.lam_prev is None or k > 1 else [self.lam_prev]
            hints = [*prev, guess, None, None, {"lam_a0": active, "lam_x0": box}]
        its = 0
        status = ""
        u = u0
        tol = 1e-5 * (1.0 + float(np.max(np.abs(b))))
        for hint in hints:
            if hint is None:  # guess from the last bad answer
                crossed = np.where(u >= ub - 1e-9, 1.0, np.where(u <= lb + 1e-9, -1.0, 0.0))
                hint = {"lam_a0": np.where(np.isfinite(lba), -1.0, 0.0), "lam_x0": crossed}
            if self.solver == "qpoases":
                with quiet_stdout():  # qpOASES prints some errors whatever its printLevel
                    sol = self.qp(**{**kw, **hint})
            else:
                sol = self.qp(**{**kw, **hint})
            stats = self.qp.stats()
            its += iteration_count(stats)
            status = str(stats.get("return_status", ""))
            u = np.asarray(sol["x"], dtype=np.float64).reshape(7)
            viol = max(float(np.max(b - A @ u)), float(np.max(u - ub)), float(np.max(lb - u)))
            if solve_ok(stats) and np.all(np.isfinite(u)) and viol <= tol:
                if self.solver == "qrqp" and k == 1:
                    self.lam_prev = {
                        "lam_x0": np.sign(np.asarray(sol["lam_x"]).reshape(7)),
                        "lam_a0": np.sign(np.asarray(sol["lam_a"]).reshape(n_rows)),
                    }
                return u, True, status, its
            if solve_ok(stats):
                status = f"{status} but constraints violated by {viol:.3g}"
            elif self.solver == "qpoases":
                self.qp = self._make()
        return u, False, status, its


class IpoptStep:
    """The step by IPOPT: the true constraint ``C(q + u dt) >= c + need`` (a ``FieldCallback``) and ``n_extra``
    parametric linear rows; before it, the linearised step (every row linear: a QP, by IPOPT with the exact
    Hessian, no field calls) as its warm start and fallback.

    Where the closest point switches the scene minimum is non-smooth and IPOPT can cycle at its iteration cap
    (10 here, warm-started); a step that does not converge is used if it is feasible to 1 % of the margin,
    else the linearised step is (``n_fallback`` counts these).

    Shortcut (``shortcut=True``): where the field row is inactive at the linearised step ``u_lin``, ``u_lin``
    also minimises the convex objective over the box and the linear rows alone, a superset of the NLP's
    feasible set; if the true constraint holds at ``u_lin`` (one field call), ``u_lin`` is the NLP's optimum
    and the nonlinear solve is skipped (``n_shortcut`` counts these).

    Args:
        evaluator: the ``FieldEvaluator``. should_stop: checked once per IPOPT iteration (time limit, field error).
        hessian: IPOPT's ``limited-memory`` or ``exact`` (Gauss-Newton field curvature dropped).
        shortcut: skip the nonlinear solve where it cannot change the answer (above).
    """

    def __init__(
        self, evaluator, Q, R, dt: float, n_extra: int, hessian: str, options: dict, should_stop, shortcut: bool = True
    ) -> None:
        self.dt, self.n_extra, self.shortcut = dt, n_extra, shortcut
        self.evaluator = evaluator
        self.n_fallback = 0
        self.n_shortcut = 0
        cb_hess = "gauss-newton" if hessian == "exact" else "none"
        self._callback = FieldCallback(evaluator, 1, hessian=cb_hess, name="field_step")
        u = ca.MX.sym("u", 7)
        p = ca.MX.sym("p", 14 + 7 * n_extra)  # q_k, q_goal, extra rows (row-major)
        qn = p[:7] + dt * u
        e = qn - p[7:14]
        f = ca.bilin(ca.DM(Q), e, e) + ca.bilin(ca.DM(R), u, u)
        rows = [ca.dot(p[14 + 7 * i : 21 + 7 * i], u) for i in range(n_extra)]
        nlp = {"x": u, "p": p, "f": f, "g": ca.vertcat(self._callback(qn), *rows)}
        extra = {
            "ipopt.max_iter": 10,
            "ipopt.tol": 1e-6,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.mu_init": 1e-4,
            **options,
        }
        self._abort = AbortCallback(7, 1 + n_extra, 14 + 7 * n_extra, should_stop)
        self.should_stop = should_stop
        self.nlp = make_nlpsol("ipopt", nlp, hessian, extra, abort=self._abort)
        ul = ca.SX.sym("u", 7)
        pl = ca.SX.sym("p", 14 + 7 * (1 + n_extra))
        el = pl[:7] + dt * ul - pl[7:14]
        fl = ca.bilin(ca.DM(Q), el, el) + ca.bilin(ca.DM(R), ul, ul)
        gl = ca.vertcat(*[ca.dot(pl[14 + 7 * i : 21 + 7 * i], ul) for i in range(1 + n_extra)])
        self.nlp_lin = make_nlpsol("ipopt", {"x": ul, "p": pl, "f": fl, "g": gl}, "exact", {"ipopt.max_iter": 100})

    def reset(self) -> None:
        """A new run (IPOPT keeps no warm start between steps)."""

    def solve(self, q, goal, c, need, grad, rows, lb, ub, margin: float) -> StepAnswer:
        """Field row (value ``c``, gradient ``grad``; ``need = -inf``: no field row) and ``rows`` ``(a, b)``.

        ``margin`` (field units) sets the feasibility tolerance of an unconverged step (1 % of it)."""
        n_s = self.n_extra
        A = np.zeros((n_s, 7))
        lbs = np.full(n_s, -np.inf)
        for i, (a, b) in enumerate(rows):
            A[i], lbs[i] = a, b
        Al = np.zeros((1 + n_s, 7))
        Al[0], Al[1:] = self.dt * grad, A
        lin = self.nlp_lin(
            x0=np.zeros(7),
            p=np.concatenate([q, goal, Al.reshape(-1)]),
            lbx=lb,
            ubx=ub,
            lbg=np.concatenate([[need], lbs]),
            ubg=np.inf,
        )
        stats_l = self.nlp_lin.stats()
        u_lin = np.asarray(lin["x"], dtype=np.float64).reshape(7)
        ok_lin = solve_ok(stats_l) and bool(np.all(np.isfinite(u_lin)))
        its = iteration_count(stats_l)
        if not np.isfinite(need):
            return u_lin, ok_lin, str(stats_l.get("return_status", "")), its
        if self.shortcut and ok_lin and self.dt * float(grad @ u_lin) > need + 1e-6 * (1.0 + abs(need)):
            # The field row is inactive at u_lin and the true constraint holds there: u_lin is the NLP's optimum.
            v, _ = self.evaluator(np.asarray(q + self.dt * u_lin, dtype=np.float64).reshape(1, 7))
            if np.isfinite(v[0]) and v[0] >= c + need:
                self.n_shortcut += 1
                return u_lin, True, str(stats_l.get("return_status", "")), its
        warm = {"x0": u_lin, "lam_x0": lin["lam_x"], "lam_g0": lin["lam_g"]} if ok_lin else {"x0": np.zeros(7)}
        sol = self.nlp(
            **warm,
            p=np.concatenate([q, goal, A.reshape(-1)]),
            lbx=lb,
            ubx=ub,
            lbg=np.concatenate([[c + need], lbs]),
            ubg=np.inf,
        )
        stats = self.nlp.stats()
        u = np.asarray(sol["x"], dtype=np.float64).reshape(7)
        ok, status = solve_ok(stats), str(stats.get("return_status", ""))
        its += iteration_count(stats)
        if not ok and np.all(np.isfinite(u)):
            # An unconverged but feasible step (e.g. the iteration cap on the non-smooth sdf) is used;
            # feasible = within 1 % of the margin (0.1 mm for sdf's 1 cm).
            g = np.asarray(sol["g"]).reshape(-1)
            tol = 1e-2 * margin + 1e-6
            ok = bool(
                g[0] >= c + need - tol
                and np.all(g[1:] >= lbs - 1e-6)
                and np.all(u >= lb - 1e-9)
                and np.all(u <= ub + 1e-9)
            )
        if ok or self.should_stop() or not ok_lin:
            return u, ok, status, its
        self.n_fallback += 1
        return u_lin, True, f"{status}; linearised step used", its
