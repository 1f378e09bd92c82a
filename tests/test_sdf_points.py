"""fields.sdf_points (``sdf-points``): the exact task-space SDF on the learned fields' points, checked against Drake's
``ComputeSignedDistanceToPoint`` point by point; its Jacobian gradient, batches, bad input and one plan."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

import motionbenchmaker_data as mbm_data
from cdflow_drake.compiled import HAVE_NUMBA
from cdflow_drake.constraints.drake import field_constraint
from cdflow_drake.fields import FIELD_NAMES, Scene, make_field
from cdflow_drake.fields.first_order import GROUP_OF_BODY, N_GROUPS
from cdflow_drake.fields.learned import drop_base_points
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.planners import REACTIVE_PRESETS, PlanResult, plan
from cdflow_drake.torch_robot import default_panda


@pytest.fixture(scope="module")
def problem():
    return mbm_data.load_problem("box_panda", 1)


@pytest.fixture(scope="module")
def scene(problem):
    return Scene.from_problem(problem, density=50.0)


@pytest.fixture(scope="module")
def field(scene):
    return make_field("sdf-points", scene)


@pytest.fixture(scope="module")
def oracle(problem):
    return DrakeOracle(problem.obstacles)


@pytest.fixture(scope="module")
def configs(problem):
    """Along the straight line through the box, jittered: free, near and inside."""
    rng = np.random.default_rng(0)
    return np.linspace(problem.start, problem.goal, 6) + 0.03 * rng.standard_normal((6, 7))


def drake_points(oracle: DrakeOracle, q: np.ndarray, points: np.ndarray, threshold: float):
    """Drake's signed distance from each point to the moving links at ``q`` (M,), capped at ``threshold``; per link
    group its minimum over the points (G,) and that point's gradient ``-grad_W . J_v(witness)`` (G, 7)."""
    inspector, plant = oracle.system.scene_graph.model_inspector(), oracle.system.plant
    body = {g: plant.GetBodyFromFrameId(inspector.GetFrameId(g)).name() for g in oracle.system.robot_geometries}
    qo = oracle.query_object(q)
    s = np.full(len(points), threshold)
    per_group, grads = np.full(N_GROUPS, threshold), np.zeros((N_GROUPS, 7))
    for m, p in enumerate(points):
        for r in qo.ComputeSignedDistanceToPoint(p, threshold):
            name = body.get(r.id_G)
            if name is None or name == "panda_link0":
                continue
            s[m] = min(s[m], r.distance)
            k = GROUP_OF_BODY.get(name, N_GROUPS - 1)
            if r.distance < per_group[k]:
                per_group[k] = r.distance
                grads[k] = -np.asarray(r.grad_W) @ oracle._point_jacobian(r.id_G, np.asarray(r.p_GN))
    return s, per_group, grads


def test_registered_with_the_fields(field, scene):
    assert "sdf-points" in FIELD_NAMES and field.name == "sdf-points" and field.units == "m" and field.has_per_link
    np.testing.assert_array_equal(field.points, drop_base_points(scene.points))  # the learned fields' points


def test_value_and_gradient_are_drakes_at_the_closest_point(scene, oracle, configs):
    """Per configuration and link group: the minimum over the points of Drake's ComputeSignedDistanceToPoint (capped
    at 0.4 m), and the gradient -grad_W . J_v(witness) of the minimising point (the witness moves with its link)."""
    field = make_field("sdf-points", scene, max_distance=0.4)
    r = field.evaluate(configs, per_link=True)
    assert np.any(r.links == 0.4) and np.all(r.link_grads[r.links == 0.4] == 0)  # capped groups
    for q, v, links, grads in zip(configs, r.value, r.links, r.link_grads, strict=True):
        s, per_group, drake_grads = drake_points(oracle, q, field.points, field.max_distance)
        np.testing.assert_allclose(links, per_group, rtol=0, atol=1e-9)
        assert v == pytest.approx(s.min(), abs=1e-9)
        np.testing.assert_allclose(grads, drake_grads, rtol=0, atol=1e-9)
    assert np.any(r.value < 0) and np.any(r.value > 0)  # the line enters the box and leaves it
    np.testing.assert_array_equal(r.value, r.links.min(axis=1))


def test_agrees_with_drake_on_random_points_and_configurations(oracle):
    """Points scattered around the arm (inside and outside its links) at random configurations: every group's minimum
    and every point's distance (``per_point``) within 1e-6 m of Drake's."""
    rng = np.random.default_rng(3)
    robot = default_panda(torch.float64)
    for q in oracle.limits.sample(4, rng):
        X = robot.fk(q[None])[0].numpy()
        verts = np.concatenate([m.vertices @ X[i, :3, :3].T + X[i, :3, 3] for i, m in enumerate(robot.meshes) if i > 0])
        pts = verts[rng.choice(len(verts), 150, replace=False)] + rng.normal(scale=0.02, size=(150, 3))
        f = make_field("sdf-points", Scene(points=pts))
        s, per_group, _ = drake_points(oracle, q, f.points, f.max_distance)
        r = f.evaluate(q, per_point=True)
        np.testing.assert_allclose(r.per_point[0], s, rtol=0, atol=1e-6)
        np.testing.assert_allclose(f.evaluate(q, per_link=True).links[0], per_group, rtol=0, atol=1e-6)
        assert np.any(s < 0) and np.any(s > 0)


def _central(field, q, eps):
    e = np.eye(7) * eps
    r = [field.evaluate(np.stack([q + e[j], q - e[j]]), per_link=True).links for j in range(7)]
    return np.stack([(x[0] - x[1]) / (2 * eps) for x in r], axis=-1)  # (G, 7)


def test_gradients_are_central_differences(field, configs):
    """Every link group's gradient against central differences where the field is smooth (C is their minimum)."""
    r = field.evaluate(configs, per_link=True)
    compared = 0
    for q, links, grads in zip(configs, r.links, r.link_grads, strict=True):
        fd, fd_half = _central(field, q, 1e-6), _central(field, q, 5e-7)
        for k in range(N_GROUPS):
            if links[k] >= field.max_distance or np.linalg.norm(fd[k] - fd_half[k]) > 1e-6:
                continue  # capped, or the closest point switches within the step
            np.testing.assert_allclose(grads[k], fd[k], rtol=0, atol=1e-6)
            compared += 1
    assert compared >= 20


def test_batch_is_the_single_calls(field, configs):
    b = field.evaluate(configs, per_link=True)
    single = [field.evaluate(q, per_link=True) for q in configs]
    np.testing.assert_array_equal(b.links, np.concatenate([s.links for s in single]))
    np.testing.assert_array_equal(b.link_grads, np.concatenate([s.link_grads for s in single]))
    plain = field.evaluate(configs)
    np.testing.assert_array_equal(plain.value, b.value)
    np.testing.assert_array_equal(plain.grad, b.grad)


@pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba: pip install -e '.[fast]'")
def test_the_compiled_kernel_and_the_torch_mirror_give_the_same_field(scene, field, configs):
    torch_path = make_field("sdf-points", scene, compiled=False, k=4)  # a small k: the doubling is exercised
    a, b = field.evaluate(configs, per_link=True), torch_path.evaluate(configs, per_link=True)
    np.testing.assert_allclose(a.links, b.links, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.link_grads, b.link_grads, rtol=0, atol=1e-12)


def test_capped_far_away_and_the_hull_is_a_little_closer(field, scene, configs):
    far = make_field("sdf-points", Scene(points=np.array([[3.0, 0.0, 0.5]])))
    r = far.evaluate(configs, per_link=True)
    assert np.all(r.links == far.max_distance) and np.all(r.link_grads == 0)
    hull = make_field("sdf-points", scene, geometry="hull").evaluate(configs).value
    mesh = field.evaluate(configs).value
    assert np.all(hull <= mesh + 1e-12) and np.all(mesh - hull < 1e-3)  # the hull holds the mesh (0.4 mm dents)


def test_bad_input_is_a_clear_error(field, configs, scene):
    bad = configs.copy()
    bad[2, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        field.evaluate(bad)
    with pytest.raises(ValueError, match=r"shape \(7,\) or \(B, 7\)"):
        field.evaluate(configs[:, :5])
    for empty in (Scene(), Scene(points=np.array([[0.0, 0.0, 0.05]]))):  # no points; only the base's
        with pytest.raises(ValueError, match=r"needs obstacle surface points.*Scene\.from_problem\(problem\)"):
            make_field("sdf-points", empty)
    with pytest.raises(ValueError, match="max_distance"):
        make_field("sdf-points", scene, max_distance=0.0)
    with pytest.raises(ValueError, match="unknown geometry"):
        make_field("sdf-points", scene, geometry="sphere")


def test_drake_constraint_float_and_autodiff_are_the_field(field, configs):
    q = configs[:2]
    ref = field.evaluate(q)
    c = field_constraint(field, 2)
    np.testing.assert_allclose(c.Eval(q.reshape(-1)), ref.value, rtol=0, atol=0)
    y = c.Eval(InitializeAutoDiff(q.reshape(-1)))
    np.testing.assert_allclose(ExtractValue(y).ravel(), ref.value, rtol=0, atol=0)
    J = ExtractGradient(y)
    np.testing.assert_allclose(J[0, :7], ref.grad[0], rtol=0, atol=0)
    np.testing.assert_allclose(J[1, 7:], ref.grad[1], rtol=0, atol=0)


@pytest.mark.skipif(not HAVE_NUMBA, reason="the torch path takes ~0.3 s per query at 1500 points/m^2")
def test_the_field_preset_plans_with_it_judged_by_drake():
    """table_pick_panda 1: the reactive planner, field preset, OSQP, the link rows on: a success Drake verifies."""
    problem = mbm_data.load_problem("table_pick_panda", 1)
    res = plan(problem, make_field("sdf-points", Scene.from_problem(problem)), solver="osqp", planner="reactive",
               **REACTIVE_PRESETS["field"])
    assert isinstance(res, PlanResult) and res.verified_by == "drake" and res.field_name == "sdf-points"
    assert res.success and res.collision_free, res.failure_reason
