"""IPOPT: the step under the true field constraint, and the IPOPT ``nlpsol`` of trajectory optimisation.

The step first solves the linearised step (every row linear: a QP, by IPOPT with the exact Hessian, no field
calls) as its warm start and fallback, then the true constraint ``C(q + u dt) >= c + need`` (a
``FieldCallback``) with the linear rows.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ...constraints.casadi import FieldCallback
from .base import StepAnswer, StepProblem
from .common import AbortCallback, iteration_count, nlpsol_extra, quiet_stdout, solve_ok


class IpoptBackend:
    name = "ipopt"
    family = "nlp"

    def options(self, hessian: str = "limited-memory", extra: dict | None = None) -> dict:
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

    def make_nlpsol(self, nlp: dict, hessian: str, extra: dict) -> ca.Function:
        """IPOPT for ``nlp``."""
        with quiet_stdout():
            return ca.nlpsol("nlp_ipopt", "ipopt", nlp, self.options(hessian, extra))

    def make_step(self, *, Q, R, dt: float, n_rows: int, options: dict, evaluator, should_stop, hessian: str,
                  shortcut: bool = True, **_unused) -> IpoptStep:
        """The NLP step with ``n_rows`` linear rows besides the (true) field row."""
        return IpoptStep(evaluator, Q, R, dt, n_rows, hessian, options, should_stop, shortcut=shortcut)


BACKEND = IpoptBackend()


def _nlpsol(nlp: dict, hessian: str, extra: dict, abort=None) -> ca.Function:
    return BACKEND.make_nlpsol(nlp, hessian, nlpsol_extra(extra, abort))


class IpoptStep:
    """The step by IPOPT: the true constraint ``C(q + u dt) >= c + need`` (a ``FieldCallback``) and ``n_extra``
    parametric linear rows; before it, the linearised step as its warm start and fallback.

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
        self.nlp = _nlpsol(nlp, hessian, extra, abort=self._abort)
        ul = ca.SX.sym("u", 7)
        pl = ca.SX.sym("p", 14 + 7 * (1 + n_extra))
        el = pl[:7] + dt * ul - pl[7:14]
        fl = ca.bilin(ca.DM(Q), el, el) + ca.bilin(ca.DM(R), ul, ul)
        gl = ca.vertcat(*[ca.dot(pl[14 + 7 * i : 21 + 7 * i], ul) for i in range(1 + n_extra)])
        self.nlp_lin = _nlpsol({"x": ul, "p": pl, "f": fl, "g": gl}, "exact", {"ipopt.max_iter": 100})

    def reset(self) -> None:
        """A new run (IPOPT keeps no warm start between steps)."""

    def solve(self, problem: StepProblem) -> StepAnswer:
        """The field row (``problem.field``; ``need = -inf``: none) and ``problem``'s linear rows.

        ``problem.margin`` (field units) sets the feasibility tolerance of an unconverged step (1 % of it)."""
        f = problem.field
        if f is None:
            raise ValueError("the IPOPT step needs the field row (its gradient); pass need=-inf to leave it out")
        q, goal, lb, ub = problem.q, problem.target, problem.lb, problem.ub
        c, need, grad = f.c, f.need, f.grad
        n_s = self.n_extra
        k = len(problem.b)
        if k > n_s:
            raise ValueError(f"the IPOPT step was built for {n_s} linear rows, got {k}")
        A = np.zeros((n_s, 7))
        lbs = np.full(n_s, -np.inf)
        A[:k], lbs[:k] = problem.A, problem.b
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
            tol = 1e-2 * problem.margin + 1e-6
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
