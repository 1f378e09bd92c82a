"""Contracts every registered field and every registered planner keeps (one test per registry entry).

Fields (``fields.FIELD_NAMES``, each built by ``make_field`` on a real MBM scene): the gradient is the
derivative of the value (central differences, at points where two step sizes agree, i.e. where the field is
smooth), a batch gives what single calls give, and NaN or wrongly shaped input is a clear ``ValueError``.
Planners (``planners.registry``): a known-answer problem is solved with ``PlanStatus.SUCCEEDED``, and a run cut
short by its time limit ends with ``PlanStatus.TIMEOUT``: the field planners on a joint-space ball (``FieldOracle``), the
field-less ones on the MBM problem whose straight line is free.
"""

from __future__ import annotations

import numpy as np
import pytest

import motionbenchmaker_data as mbm_data
from cdflow_drake.fields import FIELD_NAMES, JointSpaceBallField, Scene, make_field
from cdflow_drake.limits import MBM
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.planners import FieldOracle, PlanStatus, plan, registry

LINE_FREE = ("table_pick_panda", 1)
"""Its straight line start -> goal passes Drake's dense check (the known answer of the field-less planners)."""

MONTE_CARLO = {"cdflow-mc"}
"""Fields whose value and gradient are Monte-Carlo estimates: each call draws new flow samples, so the gradient
is not the derivative of the value and a batch is not the single calls (by design, the paper's MC gradient)."""

START = np.array([-1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
GOAL = np.array([1.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
CENTER = np.array([0.0, 0.1, 0.05, -1.5, 0.0, 1.5, 0.0])
RADIUS = 0.4


@pytest.fixture(scope="module")
def problem():
    return mbm_data.load_problem(*LINE_FREE)


@pytest.fixture(scope="module")
def scene(problem):
    return Scene.from_problem(problem, density=50.0, seed=0)


@pytest.fixture(scope="module")
def oracle(problem):
    return DrakeOracle.for_problem(problem, limits=MBM)


@pytest.fixture(scope="module")
def configs(problem):
    """Configurations along the problem's straight line, jittered (the arm near the table: nonzero gradients)."""
    rng = np.random.default_rng(0)
    return np.linspace(problem.start, problem.goal, 5) + 0.05 * rng.standard_normal((5, 7))


def _mc(name: str):
    return pytest.mark.xfail(name in MONTE_CARLO, reason="Monte-Carlo value and gradient", strict=True)


def _central_difference(field, q: np.ndarray, eps: float) -> np.ndarray:
    e = np.eye(7) * eps
    return np.array([(field.evaluate(q + e[j]).value[0] - field.evaluate(q - e[j]).value[0]) / (2 * eps) for j in range(7)])


@pytest.mark.parametrize("name", [pytest.param(n, marks=_mc(n)) for n in FIELD_NAMES])
def test_field_gradient_is_the_derivative_of_its_value(name, scene, configs):
    field = make_field(name, scene)
    res = field.evaluate(configs)
    assert res.value.shape == (len(configs),) and res.grad.shape == (len(configs), 7)
    eps, tol = (1e-3, 1e-2) if field.units == "rad" else (1e-5, 1e-4)  # float32 networks / float64 geometry
    smooth = 0
    for q, g in zip(configs, res.grad, strict=True):
        fd, fd_half = _central_difference(field, q, eps), _central_difference(field, q, eps / 2)
        scale = 1.0 + float(np.linalg.norm(fd))
        if np.linalg.norm(fd - fd_half) > tol * scale:
            continue  # not smooth here (the scene minimum switches within eps)
        smooth += 1
        assert np.linalg.norm(g - fd) <= tol * scale, (q, g, fd)
    assert smooth >= 2, f"{name}: only {smooth} of {len(configs)} points were smooth"
    if name != "none":
        assert np.linalg.norm(res.grad, axis=1).max() > 0.05  # a real gradient was compared, not zeros


@pytest.mark.parametrize("name", [pytest.param(n, marks=_mc(n)) for n in FIELD_NAMES])
def test_field_batch_equals_single_calls(name, scene, configs):
    field = make_field(name, scene)
    batch = field.evaluate(configs)
    single = [field.evaluate(q) for q in configs]
    np.testing.assert_allclose(batch.value, [s.value[0] for s in single], rtol=0, atol=1e-5)
    np.testing.assert_allclose(batch.grad, np.concatenate([s.grad for s in single]), rtol=0, atol=1e-4)


@pytest.mark.parametrize("name", FIELD_NAMES)
def test_field_bad_input_is_a_clear_error(name, scene, configs):
    field = make_field(name, scene)
    bad = configs.copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        field.evaluate(bad)
    with pytest.raises(ValueError, match=r"shape \(7,\) or \(B, 7\)"):
        field.evaluate(configs[:, :6])
    with pytest.raises(ValueError, match=r"shape \(7,\) or \(B, 7\)"):
        field.evaluate(configs[None])


def _field_planner_cases():
    for name in registry.planner_names(takes_field=True):
        for solver in registry.get_planner(name).solvers:
            yield pytest.param(name, solver, id=f"{name}-{solver}")


@pytest.mark.parametrize(("planner", "solver"), list(_field_planner_cases()))
def test_field_planner_known_answer(planner, solver):
    """Around a joint-space ball that blocks the straight line: success, judged by the field itself."""
    field = JointSpaceBallField([CENTER], [RADIUS])
    res = plan((START, GOAL), field, solver=solver, planner=planner, oracle=FieldOracle(field))
    assert res.success and res.status is PlanStatus.SUCCEEDED, res
    assert res.failure_reason is None and res.planner == planner and res.solver == solver
    assert field.evaluate(res.path).value.min() > 0.0 and not FieldOracle(field).check_path(np.stack([START, GOAL])).free
    # Cut short by its time limit: the run ends as a timeout, with the detail beside it.
    cut = plan((START, GOAL), field, solver=solver, planner=planner, oracle=FieldOracle(field), time_limit_s=1e-4)
    assert not cut.success and cut.status is PlanStatus.TIMEOUT and cut.failure_reason.startswith("timeout"), cut


@pytest.mark.parametrize("planner", registry.planner_names(takes_field=False))
def test_fieldless_planner_known_answer(planner, problem, oracle):
    """The MBM problem whose straight line is free: success, judged by Drake's dense check."""
    spec = registry.get_planner(planner)
    try:
        spec.check_available()
    except ImportError as exc:
        pytest.skip(str(exc))
    assert oracle.check_path(np.stack([problem.start, problem.goal])).free  # the premise of the known answer
    fast = {"improve_time_s": 0.5} if "improve_time_s" in registry.option_names(spec.options_class()) else {}
    res = plan(problem, None, planner=planner, oracle=oracle, **fast)
    assert res.success and res.status is PlanStatus.SUCCEEDED, res
    assert (res.planner, res.field_name, res.solver) == (planner, spec.field_column, spec.solvers[0])
    assert res.verified_by == "drake" and np.allclose(res.path[-1], problem.goal, atol=res.goal_tol)
