"""The field as a constraint: Drake (float + AutoDiffXd, IPOPT/SNOPT, KinematicTrajectoryOptimization) and
CasADi (Callback + Jacobian in nlpsol/sqpmethod/conic), checked on problems with a known optimum."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver

from cdflow_drake.constraints import FieldEvaluator, TorchField, as_evaluator
from cdflow_drake.constraints.casadi import FieldCallback, linearize
from cdflow_drake.constraints.drake import add_field_constraint, add_path_field_constraint, field_constraint
from cdflow_drake.fields import JointSpaceBallField
from cdflow_drake.planners.solvers import make_conic, make_nlpsol

CENTER = np.array([0.1, -0.2, 0.3, -1.5, 0.2, 1.4, 0.1])
RADIUS = 0.8
# A target inside the ball: the nearest point with C >= m lies on the sphere of radius RADIUS + m on the ray
# from the centre through the target.
TARGET = CENTER + np.array([0.3, 0.2, -0.1, 0.1, 0.0, 0.05, 0.05])


def ball() -> JointSpaceBallField:
    return JointSpaceBallField([CENTER], [RADIUS])


def projection(target: np.ndarray, margin: float = 0.0) -> np.ndarray:
    d = target - CENTER
    return CENTER + (RADIUS + margin) * d / np.linalg.norm(d)


def fd_grad(f, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(7,) central differences of a scalar function."""
    e = np.eye(7)
    return np.array([(f(q + h * e[i]) - f(q - h * e[i])) / (2 * h) for i in range(7)])


def sample_configs(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return CENTER + rng.normal(scale=0.7, size=(n, 7))


# ---------------------------------------------------------------------------------------------- evaluator


def test_evaluator_caches_and_counts():
    ev = FieldEvaluator(ball())
    q = sample_configs(3)
    v1, g1 = ev(q)
    v2, g2 = ev(q.copy())
    assert ev.n_calls == 1 and ev.n_hits == 1 and ev.n_configs == 3
    assert np.array_equal(v1, v2) and np.array_equal(g1, g2)
    ev(q + 1e-3)
    assert ev.n_calls == 2
    assert as_evaluator(ev) is ev


class _NanBall(JointSpaceBallField):
    """The ball field, NaN beyond q[0] > 1 (a broken network's output)."""

    def _evaluate(self, q, per_point):
        r = super()._evaluate(q, per_point)
        r.value[q[:, 0] > 1.0] = np.nan
        return r


def test_evaluator_names_nan_output_and_soft_fails():
    ev = FieldEvaluator(_NanBall([CENTER], [RADIUS]))
    q = sample_configs(4)
    q[:, 0] = 0.0
    q[1:3, 0] = 2.0
    with pytest.raises(FloatingPointError, match=r"returned NaN for 2 of 4 configurations"):
        ev(q)
    ev.reset_stats()
    ev.soft_fail = True
    v, g = ev(q)
    assert np.isnan(v).all() and np.isnan(g).all() and isinstance(ev.error, FloatingPointError)
    calls = ev.n_calls
    v, _ = ev(q[:1])  # once failed, every later call returns NaN at once, without a field call
    assert np.isnan(v).all() and ev.n_calls == calls


def test_nlp_with_nan_field_reports_the_field():
    """A field's NaN reaches the planner's failure reason, not an unexplained solver status."""
    from cdflow_drake.planners import plan

    start = CENTER + np.array([1.5, 0, 0, 0, 0, 0, 0]) - 1.0
    goal = start + np.array([2.0, 0, 0, 0, 0, 0, 0])
    r = plan((start, goal), _NanBall([CENTER], [RADIUS]), solver="ipopt", planner="trajopt", oracle=False, n_knots=5)
    assert not r.success and "FloatingPointError" in r.failure_reason and "NaN" in r.failure_reason


def test_evaluator_rejects_non_fields():
    with pytest.raises(TypeError, match="SceneField"):
        FieldEvaluator(42)


def torch_ball(q: torch.Tensor) -> torch.Tensor:
    c = torch.as_tensor(CENTER, dtype=q.dtype)
    return torch.linalg.norm(q - c, dim=-1) - RADIUS


def test_torch_field_fast_path_matches_analytic_and_restores_threads():
    prev = torch.get_num_threads()
    tf = TorchField(torch_ball, num_threads=1)
    q = sample_configs(5)
    v, g = tf.value_and_grad_fast(q)
    ref = ball().evaluate(q)
    np.testing.assert_allclose(v, ref.value, atol=1e-12)
    np.testing.assert_allclose(g, ref.grad, atol=1e-12)
    assert torch.get_num_threads() == prev
    # A bare torch callable is wrapped automatically (and an nn.Module's dtype is used).
    mlp = torch.nn.Sequential(torch.nn.Linear(7, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)).float()
    ev = FieldEvaluator(mlp)
    assert isinstance(ev.field, TorchField) and ev.field.dtype == torch.float32
    v, g = ev(q)
    qt = torch.tensor(q, dtype=torch.float32, requires_grad=True)
    out = mlp(qt).sum()
    out.backward()
    np.testing.assert_allclose(g, qt.grad.numpy(), rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------------------------- Drake


def test_drake_constraint_float_and_autodiff_values_and_gradients():
    field = ball()
    q = sample_configs(3, seed=1)
    c = field_constraint(field, n=3, margin=0.0)
    assert c.num_vars() == 21 and c.num_outputs() == 3
    x = q.reshape(-1)
    # float
    np.testing.assert_allclose(c.Eval(x), field(q), atol=1e-12)
    # AutoDiffXd with identity derivatives: the block-diagonal field gradient
    y = c.Eval(InitializeAutoDiff(x))
    np.testing.assert_allclose(ExtractValue(y).ravel(), field(q), atol=1e-12)
    J = ExtractGradient(y)
    assert J.shape == (3, 21)
    g = field.evaluate(q).grad
    for j in range(3):
        np.testing.assert_allclose(J[j, 7 * j : 7 * j + 7], g[j], atol=1e-12)
        np.testing.assert_allclose(J[j, 7 * j : 7 * j + 7], fd_grad(lambda z: field(z)[0], q[j]), atol=1e-6)
        others = np.delete(J[j], np.s_[7 * j : 7 * j + 7])
        assert np.all(others == 0)


def test_drake_autodiff_chains_through_input_derivatives():
    """x = M z: the constraint's derivatives w.r.t. z are grad C . M (chain rule)."""
    field = ball()
    rng = np.random.default_rng(2)
    M = rng.normal(size=(7, 4))
    z = rng.normal(size=4)
    x = CENTER + M @ z
    xa = InitializeAutoDiff(x, M)  # values x, derivatives dx/dz = M
    y = field_constraint(field, 1).Eval(xa)
    np.testing.assert_allclose(ExtractGradient(y)[0], field.evaluate(x).grad[0] @ M, atol=1e-12)


def test_drake_torch_field_gradient_equals_torch_autograd():
    q = sample_configs(2, seed=3)
    y = field_constraint(TorchField(torch_ball), n=2).Eval(InitializeAutoDiff(q.reshape(-1)))
    qt = torch.tensor(q, requires_grad=True)
    torch_ball(qt).sum().backward()
    J = ExtractGradient(y)
    np.testing.assert_allclose(J[0, :7], qt.grad.numpy()[0], atol=1e-12)
    np.testing.assert_allclose(J[1, 7:], qt.grad.numpy()[1], atol=1e-12)


DRAKE_SOLVERS = [
    pytest.param(IpoptSolver, id="drake-ipopt"),
    pytest.param(
        SnoptSolver,
        id="drake-snopt",
        marks=pytest.mark.skipif(not SnoptSolver().available(), reason="SNOPT is not in this drake wheel"),
    ),
]


@pytest.mark.parametrize("solver_cls", DRAKE_SOLVERS)
@pytest.mark.parametrize("margin", [0.0, 0.1])
def test_drake_solvers_project_onto_ball(solver_cls, margin):
    prog = MathematicalProgram()
    q = prog.NewContinuousVariables(7, "q")
    add_field_constraint(prog, ball(), q, margin=margin)
    prog.AddQuadraticErrorCost(np.eye(7), TARGET, q)
    prog.SetInitialGuess(q, TARGET)
    result = solver_cls().Solve(prog)
    assert result.is_success()
    np.testing.assert_allclose(result.GetSolution(q), projection(TARGET, margin), atol=1e-5)


@pytest.mark.parametrize("solver_cls", DRAKE_SOLVERS)
def test_drake_batched_constraint_one_field_call_per_evaluation(solver_cls):
    targets = np.array([CENTER + (k + 1) / 6 * (TARGET - CENTER) * 3 for k in range(5)])  # some inside, some out
    targets[0] = CENTER + 0.05 * np.array([1, 0, 0, 0, 0, 0, 1.0])
    prog = MathematicalProgram()
    Q = prog.NewContinuousVariables(5, 7, "Q")
    ev = FieldEvaluator(ball())
    binding = add_field_constraint(prog, ev, Q, margin=0.05)
    assert binding.evaluator().num_outputs() == 5 and len(binding.variables()) == 35
    for k in range(5):
        prog.AddQuadraticErrorCost(np.eye(7), targets[k], Q[k])
    prog.SetInitialGuess(Q, targets)
    result = solver_cls().Solve(prog)
    assert result.is_success()
    X = result.GetSolution(Q)
    for k in range(5):
        inside = np.linalg.norm(targets[k] - CENTER) < RADIUS + 0.05
        want = projection(targets[k], 0.05) if inside else targets[k]
        np.testing.assert_allclose(X[k], want, atol=1e-5)
    assert ev.n_configs == 5 * ev.n_calls  # every field call evaluated the 5 configurations together
    # unbatched: one binding per configuration
    prog2 = MathematicalProgram()
    Q2 = prog2.NewContinuousVariables(3, 7, "Q")
    bindings = add_field_constraint(prog2, ball(), [Q2[0], Q2[1], Q2[2]], margin=0.0, batched=False)
    assert len(bindings) == 3 and all(b.evaluator().num_outputs() == 1 for b in bindings)


def test_drake_bad_variable_shape():
    prog = MathematicalProgram()
    q = prog.NewContinuousVariables(6, "q")
    with pytest.raises(ValueError, match="7 variables"):
        add_field_constraint(prog, ball(), q)


@pytest.mark.skipif(not SnoptSolver().available(), reason="SNOPT is not in this drake wheel")
@pytest.mark.parametrize("batched", [True, False])
def test_kinematic_trajectory_optimization_path_constraint(batched):
    from pydrake.planning import KinematicTrajectoryOptimization
    from pydrake.trajectories import BsplineTrajectory

    start = CENTER + np.array([-1.2, 0.05, 0, 0, 0, 0, 0])
    goal = CENTER + np.array([1.2, 0, 0.05, 0, 0, 0, 0])
    field = ball()
    trajopt = KinematicTrajectoryOptimization(7, 10)
    trajopt.AddPathPositionConstraint(start, start, 0)
    trajopt.AddPathPositionConstraint(goal, goal, 1)
    trajopt.AddPathLengthCost(1.0)
    trajopt.AddDurationConstraint(0.5, 5.0)
    s = np.linspace(0.0, 1.0, 30)
    ev = FieldEvaluator(field)
    out = add_path_field_constraint(trajopt, ev, margin=0.05, s=s, batched=batched)
    assert isinstance(out, list) != batched and (batched or len(out) == 30)
    line = np.linspace(start, goal, 10)
    trajopt.SetInitialGuess(BsplineTrajectory(trajopt.basis(), [c.reshape(7, 1) for c in line]))
    result = SnoptSolver().Solve(trajopt.prog())
    assert result.is_success()
    traj = trajopt.ReconstructTrajectory(result)
    T = traj.end_time()
    at_s = np.array([traj.value(si * T).ravel() for si in s])
    assert field(at_s).min() >= 0.05 - 1e-4  # the constraint holds at its samples
    dense = np.array([traj.value(t).ravel() for t in np.linspace(0, T, 300)])
    assert field(dense).min() > 0.04  # and between them (the path goes around the ball)
    np.testing.assert_allclose(dense[-1], goal, atol=1e-6)


# ---------------------------------------------------------------------------------------------- CasADi


@pytest.mark.parametrize("vector_input", [False, True])
def test_casadi_callback_value_and_sparse_jacobian(vector_input):
    field = ball()
    n = 3
    q = sample_configs(n, seed=4)
    cb = FieldCallback(field, n, vector_input=vector_input)
    arg = q.reshape(-1) if vector_input else q.T
    np.testing.assert_allclose(np.asarray(cb(arg)).ravel(), field(q), atol=1e-12)
    X = ca.MX.sym("X", *((7 * n, 1) if vector_input else (7, n)))
    J = ca.jacobian(cb(X), X)
    assert J.sparsity().nnz() == 7 * n  # block-diagonal
    Jf = ca.Function("J", [X], [J])
    Jv = np.asarray(ca.densify(Jf(arg)))
    g = field.evaluate(q).grad
    for j in range(n):
        np.testing.assert_allclose(Jv[j, 7 * j : 7 * j + 7], g[j], atol=1e-12)
        np.testing.assert_allclose(Jv[j, 7 * j : 7 * j + 7], fd_grad(lambda z: field(z)[0], q[j]), atol=1e-6)


def test_casadi_torch_callback_gradient_equals_torch_autograd():
    q = sample_configs(2, seed=5)
    cb = FieldCallback(TorchField(torch_ball), 2)
    X = ca.MX.sym("X", 7, 2)
    Jv = np.asarray(ca.densify(ca.Function("J", [X], [ca.jacobian(cb(X), X)])(q.T)))
    qt = torch.tensor(q, requires_grad=True)
    torch_ball(qt).sum().backward()
    np.testing.assert_allclose(Jv[0, :7], qt.grad.numpy()[0], atol=1e-12)
    np.testing.assert_allclose(Jv[1, 7:], qt.grad.numpy()[1], atol=1e-12)


NLP_CASES = [
    ("ipopt", "limited-memory"),
    ("ipopt", "exact"),
    ("qrqp", "exact"),
    ("qrqp", "limited-memory"),
    ("osqp", "exact"),
    ("qpoases", "exact"),
    ("qpoases", "limited-memory"),
]


@pytest.mark.parametrize(("solver", "hessian"), NLP_CASES)
def test_casadi_nlp_projection_known_optimum(solver, hessian):
    """min ||q - t||^2 s.t. C(q) >= m, batched over 3 targets: IPOPT (nlpsol) or sqpmethod with each QP solver.

    ``exact`` uses FieldCallback(hessian="gauss-newton"): the Hessian is the cost's (the field's curvature
    is dropped), so the SQP subproblems are convex (needed by OSQP)."""
    margin = 0.1
    targets = np.array([TARGET, CENTER + 0.5 * (TARGET - CENTER), CENTER + np.full(7, 0.6)])
    ev = FieldEvaluator(ball())
    cb = FieldCallback(ev, 3, hessian="gauss-newton" if hessian == "exact" else "none")
    X = ca.MX.sym("X", 7, 3)
    nlp = {"x": ca.vec(X), "f": ca.sumsqr(X - targets.T), "g": cb(X)}
    S = make_nlpsol(solver, nlp, hessian)
    sol = S(x0=targets.reshape(-1), lbg=margin, ubg=np.inf)
    assert S.stats()["success"], S.stats()["return_status"]
    got = np.asarray(sol["x"]).reshape(3, 7)
    for k in range(3):
        inside = np.linalg.norm(targets[k] - CENTER) < RADIUS + margin
        want = projection(targets[k], margin) if inside else targets[k]
        np.testing.assert_allclose(got[k], want, atol=2e-5)
    assert ev.n_hits > 0  # value and Jacobian at the same point share one field call


@pytest.mark.parametrize("solver", ["qrqp", "osqp", "qpoases"])
def test_casadi_conic_with_outside_linearisation(solver):
    """One QP on the linearised field: min ||q - t||^2 s.t. C(q0) + g0 . (q - q0) >= 0 (analytic answer)."""
    field = ball()
    q0 = CENTER + np.array([0.2, 0.1, 0.0, 0.0, 0.1, 0.0, 0.0])
    (c0,), (g0,) = linearize(field, q0)
    S = make_conic(solver, ca.Sparsity.dense(7, 7), ca.Sparsity.dense(1, 7))
    sol = S(h=2 * np.eye(7), g=-2 * TARGET, a=g0[None], lba=g0 @ q0 - c0, uba=np.inf, lbx=-10, ubx=10)
    lhs = c0 + g0 @ (TARGET - q0)
    want = TARGET + max(0.0, -lhs) / (g0 @ g0) * g0
    np.testing.assert_allclose(np.asarray(sol["x"]).ravel(), want, atol=1e-5)


def test_sdf_field_gradients_pass_through_unchanged(box_problem):
    """Drake and CasADi wrappers of the real ``sdf`` field give exactly the field's own value and gradient."""
    from cdflow_drake.fields import Scene, make_field

    field = make_field("sdf", Scene.from_problem(box_problem))
    q = np.stack([box_problem.start, 0.5 * (box_problem.start + box_problem.goal)])
    ref = field.evaluate(q)
    y = field_constraint(field, 2).Eval(InitializeAutoDiff(q.reshape(-1)))
    J = ExtractGradient(y)
    np.testing.assert_allclose(ExtractValue(y).ravel(), ref.value)
    np.testing.assert_allclose(J[0, :7], ref.grad[0])
    np.testing.assert_allclose(J[1, 7:], ref.grad[1])
    cb = FieldCallback(field, 2)
    X = ca.MX.sym("X", 7, 2)
    Jc = np.asarray(ca.densify(ca.Function("J", [X], [ca.jacobian(cb(X), X)])(q.T)))
    np.testing.assert_allclose(Jc[0, :7], ref.grad[0])
    np.testing.assert_allclose(Jc[1, 7:], ref.grad[1])
