"""A scene field as a Drake ``MathematicalProgram`` constraint ``C(q) >= margin``.

The constraint is a ``PyFunctionConstraint`` whose Python function accepts both float and ``AutoDiffXd``
inputs: for AutoDiffXd it extracts values and derivatives (``ExtractValue`` / ``ExtractGradient``), calls the
field once for all configurations, and chains the field's gradient (torch autograd for learned fields, the
Jacobian for ``sdf``) into the output's derivatives (``InitializeAutoDiff``). N configurations (7N variables)
are evaluated in a single batched field call and give N constraint rows. Works with ``IpoptSolver`` and
``SnoptSolver`` and, through ``add_path_field_constraint``, inside ``KinematicTrajectoryOptimization``.

Example (paste into a Python session with the project installed)::

    import numpy as np
    from pydrake.planning import KinematicTrajectoryOptimization
    from pydrake.solvers import MathematicalProgram, Solve
    from motionbenchmaker_data import load_problem
    from cdflow_drake.constraints.drake import add_field_constraint, add_path_field_constraint
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.limits import MBM

    problem = load_problem("bookshelf_small_panda", 1)
    field = make_field("sdf", Scene.from_problem(problem))    # or "cdf", "cdflow", any SceneField

    # 1. One configuration: the closest collision-free configuration to a target.
    prog = MathematicalProgram()
    q = prog.NewContinuousVariables(7, "q")
    prog.AddBoundingBoxConstraint(MBM.lower, MBM.upper, q)
    prog.AddQuadraticErrorCost(np.eye(7), problem.goal, q)
    add_field_constraint(prog, field, q, margin=0.01)        # C(q) >= 1 cm
    prog.SetInitialGuess(q, problem.start)
    result = Solve(prog)

    # 2. Many configurations in one batched field call (N*7 variables -> N rows).
    Q = prog.NewContinuousVariables(10, 7, "Q")
    add_field_constraint(prog, field, Q, margin=0.01)

    # 3. A path constraint in KinematicTrajectoryOptimization: C >= margin at 25 values of s, one batched
    #    field call on the control points; the margin shrinks to 0 at the goal (MBM goals can be 0.3 mm
    #    from an obstacle).
    from pydrake.trajectories import BsplineTrajectory

    trajopt = KinematicTrajectoryOptimization(7, 12)
    trajopt.AddPositionBounds(MBM.lower, MBM.upper)
    trajopt.AddPathPositionConstraint(problem.start, problem.start, 0)
    trajopt.AddPathPositionConstraint(problem.goal, problem.goal, 1)
    trajopt.AddPathLengthCost(1.0)
    trajopt.AddDurationConstraint(0.5, 5.0)
    s = np.linspace(0.02, 0.98, 25)
    add_path_field_constraint(trajopt, field, margin=0.005 * np.minimum(1.0, (1 - s) / 0.1), s=s)
    line = np.linspace(problem.start, problem.goal, 12)
    trajopt.SetInitialGuess(BsplineTrajectory(trajopt.basis(), [c.reshape(7, 1) for c in line]))
    result = Solve(trajopt.prog())
    path = trajopt.ReconstructTrajectory(result)  # verify it: DrakeOracle.check_path on dense samples

A solver's success is not a collision-free path: the constraint holds at its samples only (and for a
learned field only as well as the field is right); check the path densely with Drake.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import Binding, Constraint, MathematicalProgram, PyFunctionConstraint

from .evaluator import FieldEvaluator, as_evaluator


class FieldConstraintFunction:
    """``x`` (7N,) float or AutoDiffXd -> (N,) field values, chaining gradients for AutoDiffXd.

    ``x`` stacks the N configurations (``x[7j:7j+7]`` is configuration ``j``). If ``weights`` (N, K) is
    given, ``x`` holds K control points instead (``x[7i:7i+7]`` is control point ``i``) and configuration j
    is ``sum_i weights[j, i] * x_i`` (a B-spline evaluated at N parameter values).
    """

    def __init__(self, evaluator: FieldEvaluator, n: int, weights: np.ndarray | None = None) -> None:
        self.evaluator = evaluator
        self.n = int(n)
        self.weights = None if weights is None else np.asarray(weights, dtype=np.float64)
        if self.weights is not None and self.weights.shape[0] != self.n:
            raise ValueError(f"weights must have {self.n} rows, got {self.weights.shape}")
        self.num_vars = 7 * (self.n if self.weights is None else self.weights.shape[1])

    def _configs(self, xv: np.ndarray) -> np.ndarray:
        X = xv.reshape(-1, 7)
        return X if self.weights is None else self.weights @ X

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        if x.dtype != object:
            v, _ = self.evaluator(self._configs(x.astype(np.float64, copy=False)))
            return v.copy()
        xv = ExtractValue(x).reshape(-1)
        dx = ExtractGradient(x)  # (7N or 7K, n_deriv)
        v, g = self.evaluator(self._configs(xv))
        nd = dx.shape[1]
        if self.weights is None:
            dout = np.einsum("jk,jkd->jd", g, dx.reshape(self.n, 7, nd))
        else:
            # dC_j/dx_i = weights[j, i] * g_j  ->  dout_j = sum_i weights[j, i] * g_j . dx_i
            dxi = dx.reshape(-1, 7, nd)  # (K, 7, nd)
            gd = np.einsum("jk,ikd->jid", g, dxi)  # (N, K, nd)
            dout = np.einsum("ji,jid->jd", self.weights, gd)
        return InitializeAutoDiff(v.reshape(-1, 1), dout).reshape(-1)


def _margins(margin, n: int) -> np.ndarray:
    m = np.broadcast_to(np.asarray(margin, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(m)):
        raise ValueError("margin must be finite")
    return m


def field_constraint(
    field,
    n: int = 1,
    margin: float | Sequence[float] = 0.0,
    *,
    weights: np.ndarray | None = None,
    description: str = "",
) -> PyFunctionConstraint:
    """A Drake ``Constraint`` ``C(q_j) >= margin_j`` for N configurations (7N variables), unbound.

    Use it with ``prog.AddConstraint(constraint, vars)`` or, for ``n=1``,
    ``KinematicTrajectoryOptimization.AddPathPositionConstraint(constraint, s)``.
    ``weights`` (N, K): the variables are K control points and configuration j = sum_i weights[j, i] x_i.
    """
    fn = FieldConstraintFunction(as_evaluator(field), n, weights)
    lb = _margins(margin, fn.n)
    desc = description or f"field_{fn.evaluator.name}_ge_margin"
    return PyFunctionConstraint(fn.num_vars, fn, lb, np.full(fn.n, np.inf), desc)


def _as_var_matrix(q_vars) -> tuple[np.ndarray, bool]:
    """(N, 7) object array of Variables and whether the input was a single (7,) set."""
    arr = np.asarray(q_vars, dtype=object)
    single = arr.ndim == 1
    if single:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(
            f"q_vars must be 7 variables, an (N, 7) array or a list of (7,) sets, got shape {np.shape(q_vars)}"
        )
    return arr, single


def add_field_constraint(
    prog: MathematicalProgram,
    field,
    q_vars,
    margin: float | Sequence[float] = 0.0,
    *,
    batched: bool = True,
    description: str = "",
) -> Binding[Constraint] | list[Binding[Constraint]]:
    """Add ``C(q) >= margin`` to ``prog`` for one or many configuration variable sets.

    Args:
        prog: the program.
        field: a ``SceneField``, ``TorchField``, torch callable, or ``FieldEvaluator`` (to share statistics).
        q_vars: 7 decision variables, an (N, 7) array of them, or a list of N (7,) sets.
        margin: scalar or (N,) lower bounds, in the field's units (m for ``sdf``, rad for CDF fields).
        batched: N configurations in one constraint (one field call, N rows); False: N separate constraints.
        description: constraint name shown by Drake.

    Returns:
        The binding (a single set, or ``batched``), else a list of N bindings.
    """
    Q, single = _as_var_matrix(q_vars)
    n = Q.shape[0]
    margins = _margins(margin, n)
    ev = as_evaluator(field)
    if batched or single:
        c = field_constraint(ev, n, margins, description=description)
        return prog.AddConstraint(c, Q.reshape(-1))
    return [prog.AddConstraint(field_constraint(ev, 1, margins[j], description=description), Q[j]) for j in range(n)]


def add_path_field_constraint(
    trajopt,
    field,
    margin: float | Sequence[float] = 0.0,
    s: Sequence[float] | None = None,
    *,
    batched: bool = True,
) -> Binding[Constraint] | list[Binding[Constraint]]:
    """``C(r(s)) >= margin`` on the path of a ``KinematicTrajectoryOptimization`` at parameter values ``s``.

    Args:
        trajopt: the ``KinematicTrajectoryOptimization`` (7 positions).
        field: as for ``add_field_constraint``.
        margin: scalar or per-``s`` margins (e.g. relaxed near s = 1 for MBM goals close to obstacles).
        s: parameter values in [0, 1] (default: 20 evenly spaced, ends excluded).
        batched: one constraint on all control points, one field call for all ``s`` (the B-spline basis is
            evaluated at each s); False: one ``AddPathPositionConstraint`` per s (one field call each).
    """
    if trajopt.num_positions() != 7:
        raise ValueError(f"trajopt must have 7 positions, has {trajopt.num_positions()}")
    s = np.linspace(0.0, 1.0, 22)[1:-1] if s is None else np.asarray(s, dtype=np.float64).reshape(-1)
    if np.any((s < 0) | (s > 1)):
        raise ValueError("s must lie in [0, 1]")
    margins = _margins(margin, len(s))
    ev = as_evaluator(field)
    if not batched:
        return [
            trajopt.AddPathPositionConstraint(field_constraint(ev, 1, margins[j]), float(sj)) for j, sj in enumerate(s)
        ]
    basis = trajopt.basis()
    W = np.stack([np.asarray(basis.EvaluateLinearInControlPoints(float(sj))).reshape(-1) for sj in s])  # (N, K)
    P = trajopt.control_points()  # (7, K)
    c = field_constraint(ev, len(s), margins, weights=W, description="path_field_ge_margin")
    return trajopt.get_mutable_prog().AddConstraint(c, np.asarray(P).T.reshape(-1))
