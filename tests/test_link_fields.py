"""Per-link fields in use: SceneField.evaluate(per_link=True), the null field, the evaluator's per-link call,
the reactive planner's per-link rows, the pool-trained preset and the MBM check."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from cdflow_drake.constraints.evaluator import FieldEvaluator
from cdflow_drake.fields import Scene, make_field
from cdflow_drake.fields.learned import LearnedField, load_network
from cdflow_drake.fields.null import NullField
from cdflow_drake.models.link_net import LinkCDFlowNet, LinkFieldConfig
from cdflow_drake.planners.reactive import ReactiveOptions, ReactivePlanner
from cdflow_drake.weights import WEIGHTS_FORMAT, robot_geometry_hash

SMALL = LinkFieldConfig(hidden=(16, 16), context_dim=8, cnf_hidden=(16, 16), cnf_n_steps=2, frames=True)


@pytest.fixture(scope="module")
def link_weights(tmp_path_factory):
    torch.manual_seed(0)
    net = LinkCDFlowNet(SMALL)
    path = tmp_path_factory.mktemp("w") / "cdflow.pt"
    net.save(path, extra={"weights_format": WEIGHTS_FORMAT, "geometry_hash": robot_geometry_hash()})
    return path


@pytest.fixture(scope="module")
def box_scene(box_problem):
    return Scene.from_problem(box_problem)


def test_null_field_is_constant_with_zero_gradient(box_scene):
    f = make_field("none", box_scene)
    r = f.evaluate(np.zeros((3, 7)), per_point=True)
    assert isinstance(f, NullField) and f.units == "rad"
    np.testing.assert_array_equal(r.value, 1.0)
    np.testing.assert_array_equal(r.grad, 0.0)
    assert r.per_point.shape == (3, len(box_scene.points))


def test_per_link_values_min_is_the_field_and_gradients_match_fd(link_weights, box_problem, box_scene):
    f = LearnedField(box_scene, load_network("cdflow", str(link_weights)), "cdflow", k_nearest=None, k_link=10**7)
    assert f.has_per_link
    q = np.stack([box_problem.start, box_problem.goal])
    r = f.evaluate(q, per_link=True)
    assert r.links.shape == (2, 7) and r.link_grads.shape == (2, 7, 7)
    np.testing.assert_allclose(r.value, r.links.min(1), atol=1e-6)
    # with every point a candidate, per-link values are the exact minimum over the scene's points
    np.testing.assert_allclose(r.value, f.evaluate(q).value, atol=1e-5)
    h = 1e-3
    for j in (0, 6):
        fd = np.zeros(7)
        for i in range(7):
            e = np.zeros(7)
            e[i] = h
            fd[i] = (f.evaluate(q[0] + e, per_link=True).links[0, j] - f.evaluate(q[0] - e, per_link=True).links[0, j]) / (2 * h)
        np.testing.assert_allclose(r.link_grads[0, j], fd, atol=2e-3)
    assert np.all(r.link_grads[:, 0, 1:] == 0)  # link1's value depends on q1 only
    with pytest.raises(ValueError, match="not both"):
        f.evaluate(q, per_link=True, per_point=True)


def test_fields_without_per_link_values_say_so(box_scene):
    with pytest.raises(ValueError, match="no per-link values"):
        make_field("none", box_scene).evaluate(np.zeros(7), per_link=True)


def test_numpy_and_torch_paths_agree_for_link_weights(link_weights, box_problem, box_scene):
    net = load_network("cdflow", str(link_weights))
    fast = LearnedField(box_scene, net, "cdflow")
    slow = LearnedField(box_scene, net, "cdflow", numpy_batch=0)
    q = box_problem.start[None] + 0.05
    a, b = fast.evaluate(q), slow.evaluate(q)
    np.testing.assert_allclose(a.value, b.value, atol=1e-5)
    np.testing.assert_allclose(a.grad, b.grad, atol=1e-4)
    la, lb = fast.evaluate(q, per_link=True), slow.evaluate(q, per_link=True)
    np.testing.assert_allclose(la.links, lb.links, atol=1e-5)
    np.testing.assert_allclose(la.link_grads, lb.link_grads, atol=1e-4)


def test_evaluator_links_checks_nan_and_the_deadline(link_weights, box_scene):
    f = LearnedField(box_scene, load_network("cdflow", str(link_weights)), "cdflow")
    ev = FieldEvaluator(f)
    assert ev.has_per_link
    vals, grads = ev.links(np.zeros((1, 7)))
    assert vals.shape == (1, 7) and grads.shape == (1, 7, 7)
    ev.soft_fail, ev.deadline = True, 0.0
    assert ev.links(np.zeros((1, 7))) is None and ev.timed_out
    assert not FieldEvaluator(NullField()).has_per_link


@pytest.mark.parametrize("solver", ["osqp", "ipopt"])
def test_reactive_planner_adds_link_rows(link_weights, box_problem, box_scene, solver):
    f = LearnedField(box_scene, load_network("cdflow", str(link_weights)), "cdflow")
    opts = ReactiveOptions(max_steps=5, link_activation=10.0)
    planner = ReactivePlanner(f, solver, opts)
    assert planner.link_rows
    rows = planner._link_rows(box_problem.start, 0.0, 0.02, -np.ones(7), np.ones(7))
    assert len(rows) == 6 and all(a.shape == (7,) for a, _ in rows)
    res = planner.plan(box_problem.start, box_problem.goal)
    assert res.steps >= 1
    off = ReactivePlanner(f, solver, replace(opts, link_rows=False))
    assert not off.link_rows
    with pytest.raises(ValueError, match="per-link values"):
        ReactivePlanner(NullField(), solver, ReactiveOptions(link_rows=True))


def test_train_link_preset_writes_weights_with_band_metrics(tmp_path):
    from cdflow_drake.sampling.pool import PoolPreset, generate_pool
    from cdflow_drake.train import PRESETS, train

    generate_pool(tmp_path / "pool", PoolPreset(train=400, test=200, chunk=400), workers=1, progress=False)
    preset = replace(PRESETS["link"], steps=6, batch_size=64, checkpoint_every=3, hidden=(8, 8))
    w = train("cdflow", tmp_path / "pool", tmp_path / "run", preset, progress=False)
    card = json.loads((tmp_path / "run" / "cdflow.json").read_text())
    m = card["heldout_metrics"]
    assert {"inside_free_at_margin", "robot_free_at_margin", "robot_sign_agreement", "grad_cosine"} <= set(m)
    assert any(k.startswith("band[") for k in m)
    assert isinstance(load_network("cdflow", str(w)), LinkCDFlowNet)


def test_mbm_check_cli(tmp_path, capsys):
    from cdflow_drake.evaluate import main

    out = tmp_path / "check.json"
    rc = main(["--mbm", "--sets", "box_panda", "--problems", "1", "--fields", "none", "sdf", "--perturb", "2",
               "--no-progress", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())["results"]
    assert res["none"]["free_at_margin"] == 1.0 or res["none"]["colliding"] == 0
    assert res["sdf"]["free_at_margin"] == 0.0 and res["sdf"]["configurations"] > 10
    assert "free@margin" in capsys.readouterr().out
    assert main(["--mbm", "--fields", "nope"]) == 2
    assert main(["--mbm", "--sets", "nowhere"]) == 2
