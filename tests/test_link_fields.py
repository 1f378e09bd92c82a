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
    assert ev.links(np.zeros((1, 7)))[0] is vals and ev.n_hits == 1  # the same point: cached, no evaluation
    assert ev.links(np.ones((1, 7))) is None and ev.timed_out
    assert not FieldEvaluator(NullField()).has_per_link


@pytest.mark.parametrize("solver", ["osqp", "ipopt"])
def test_reactive_planner_adds_link_rows(link_weights, box_problem, box_scene, solver):
    f = LearnedField(box_scene, load_network("cdflow", str(link_weights)), "cdflow")
    opts = ReactiveOptions(max_steps=5, link_activation=10.0)
    planner = ReactivePlanner(f, solver, opts)
    assert planner.link_rows
    from cdflow_drake.planners.rows import LinkRows, read_field

    q = box_problem.start
    ctx = planner._context(q, box_problem.goal, 0.0, read_field(planner.evaluator, q, True))
    A, b = LinkRows(activation=10.0).rows(q, ctx)
    assert A.shape == (6, 7) and b.shape == (6,)  # one row per group besides the minimising one
    res = planner.plan(box_problem.start, box_problem.goal)
    assert res.steps >= 1
    off = ReactivePlanner(f, solver, replace(opts, link_rows=False))
    assert not off.link_rows
    with pytest.raises(ValueError, match="per-link values"):
        ReactivePlanner(NullField(), solver, ReactiveOptions(link_rows=True))


def test_per_link_casadi_callback_rows_and_jacobian_match_fd(link_weights, box_problem, box_scene):
    """FieldCallback(per_link=True): row jG + g is group g of configuration j; the block Jacobian is the
    field's per-link gradient (checked against central differences; the network is float32, eps 1e-3)."""
    import casadi as ca

    from cdflow_drake.constraints.casadi import FieldCallback

    f = LearnedField(box_scene, load_network("cdflow", str(link_weights)), "cdflow")
    n = 3
    cb = FieldCallback(f, n, per_link=True)
    G = cb.n_rows
    assert G == 7
    rng = np.random.default_rng(0)
    Q = np.asarray(box_problem.start)[None] + 0.2 * rng.standard_normal((n, 7))
    X = ca.MX.sym("X", 7, n)
    J = np.asarray(ca.Function("J", [X], [ca.jacobian(cb(X), X)])(Q.T))
    v = np.asarray(cb(Q.T)).ravel()
    r = f.evaluate(Q, per_link=True)
    np.testing.assert_array_equal(v, r.links.reshape(-1))
    eps = 1e-3
    fwd, bwd = np.zeros_like(J), np.zeros_like(J)
    for c in range(7 * n):
        j, i = divmod(c, 7)
        dq = np.zeros_like(Q)
        dq[j, i] = eps
        fwd[:, c] = (np.asarray(cb((Q + dq).T)).ravel() - v) / eps
        bwd[:, c] = (v - np.asarray(cb((Q - dq).T)).ravel()) / eps
    smooth = np.abs(fwd - bwd) < 1e-2  # the scene minimum of a group switches points at kinks: skip those
    assert smooth.mean() > 0.8
    np.testing.assert_allclose(J[smooth], (0.5 * (fwd + bwd))[smooth], atol=2e-3)
    for j in range(n):  # block structure: configuration j's rows read configuration j only
        off = np.delete(J[j * G : (j + 1) * G], np.s_[7 * j : 7 * j + 7], axis=1)
        assert not off.any()
    with pytest.raises(ValueError, match="per-link values"):
        FieldCallback(NullField(), n, per_link=True)


def test_trajopt_adds_one_row_per_link_group(link_weights, box_problem, box_scene):
    from cdflow_drake.planners.trajopt import TrajoptPlanner

    f = LearnedField(box_scene, load_network("cdflow", str(link_weights)), "cdflow")
    p = TrajoptPlanner(f, "osqp", n_knots=6, max_iter=3)
    assert p.n_link_rows == 7  # auto: on for per-link fields
    res = p.plan(box_problem.start, box_problem.goal)
    assert res.extra["n_link_rows"] == 7 and res.iterations >= 1
    path = res.path[1:-1]
    if res.failure_reason is None:  # every group of every knot keeps the margin the solver was given
        lo = f.evaluate(path, per_link=True).links.min()
        assert lo >= p.margins(box_problem.start, box_problem.goal)[: len(path)].min() - 1e-4
    assert TrajoptPlanner(f, "osqp", n_knots=6, link_rows=False).n_link_rows == 1
    with pytest.raises(ValueError, match="per-link values"):
        TrajoptPlanner(NullField(), "osqp", n_knots=6, link_rows=True)


def test_zero_level_is_a_quantile_of_the_zero_set_error_and_round_trips(link_weights, box_scene, tmp_path):
    """``zero_level_of``: the quantile of d - c_k on exact labels near 0; ``write_zero_level`` stores it in the
    weights and the field reads it (``SceneField.zero_level``), the network itself unchanged."""
    import shutil

    from cdflow_drake.evaluate import ZERO_BAND, write_zero_level, zero_level_of

    y = torch.linspace(-0.5, 0.5, 1001, dtype=torch.float64)
    d = y - 0.03 + 0.01 * torch.sin(50 * y)  # a head 3 cm short, with a wiggle
    near = y.abs() <= ZERO_BAND
    assert zero_level_of(d, y, 0.5) == pytest.approx(float((d - y)[near].median()), abs=1e-12)
    assert zero_level_of(d, y, 0.25) < zero_level_of(d, y, 0.5) < 0
    path = tmp_path / "cdflow.pt"
    shutil.copy(link_weights, path)
    assert make_field("cdflow", box_scene, weights=str(path)).zero_level == 0.0
    write_zero_level(path, -0.0123, "test")
    f = LearnedField(box_scene, load_network("cdflow", str(path)), "cdflow")
    assert f.zero_level == pytest.approx(-0.0123)
    q = np.zeros((2, 7))
    g = LearnedField(box_scene, load_network("cdflow", str(link_weights)), "cdflow")
    np.testing.assert_array_equal(f.evaluate(q).value, g.evaluate(q).value)
    assert make_field("sdf", box_scene).zero_level == 0.0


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
    doc = json.loads(out.read_text())
    assert doc["meta"]["git"]["commit"] and doc["meta"]["weights"]["cdflow"]["sha256"]
    # per-problem counts as they finish: a rerun without --resume refuses, with --resume runs nothing again
    lines = out.with_suffix(".jsonl").read_text().splitlines()
    assert [json.loads(x)["field"] for x in lines] == ["none", "sdf"]
    args = ["--mbm", "--sets", "box_panda", "--problems", "1", "--fields", "none", "sdf", "--perturb", "2",
            "--no-progress", "--out", str(out)]
    assert main(args) == 2 and "--resume" in capsys.readouterr().err
    out.with_suffix(".jsonl").write_text(lines[0] + "\n" + lines[1][:10])  # a line cut off by a killed run
    assert main([*args, "--resume"]) == 0
    assert json.loads(out.read_text())["results"] == res
    again = out.with_suffix(".jsonl").read_text().splitlines()
    assert again[0] == lines[0] and json.loads(again[1]) == json.loads(lines[1])  # the cut line went, sdf ran again
    assert main(["--mbm", "--fields", "nope"]) == 2
    assert main(["--mbm", "--sets", "nowhere"]) == 2


def test_group_offsets_are_a_high_quantile_per_group_idempotent_and_shift_each_group(link_weights, box_scene,
                                                                                       tmp_path):
    """``group_offsets_of``: per group the quantile of d - c_k near contact (floored at 0); written with
    ``write_zero_level(..., group_offsets)``, the loaded network's group k reads ``c_k - offset_k`` on every path
    (torch and the planners' numpy head), and calibrating the calibrated network gives the same offsets."""
    import shutil

    from cdflow_drake.evaluate import OFFSET_BAND, group_offsets_of, write_zero_level
    from cdflow_drake.limits import MBM

    raw = load_network("cdflow", str(link_weights))
    gen = np.random.default_rng(0)
    n = 7 * 200
    q = torch.as_tensor(MBM.sample(n, gen), dtype=torch.float32)
    p = torch.as_tensor(gen.uniform([0.2, 0.0, 0.0], [0.8, 0.0, 0.9], (n, 3)), dtype=torch.float32)
    group = torch.as_tensor(np.arange(n) % 7 + 1, dtype=torch.int8)
    lo = torch.as_tensor(gen.uniform(-0.08, 0.08, n), dtype=torch.float32)
    held = {"q": q, "p": p, "group": group, "lo": lo, "hi": lo, "exact": torch.ones(n, dtype=torch.bool)}
    with torch.no_grad():
        d = raw.group_distance(q, p, group.long() - 1).double().numpy()
    want = []
    for g in range(1, 8):
        sel = (group.numpy() == g) & (np.abs(lo.numpy()) <= OFFSET_BAND)
        want.append(max(0.0, float(np.quantile(d[sel] - lo.numpy()[sel], 0.9))))
    off = group_offsets_of(raw, held, 0.9)
    np.testing.assert_allclose(off, want, atol=1e-5)
    assert max(off) > 0
    path = tmp_path / "cdflow.pt"
    shutil.copy(link_weights, path)
    write_zero_level(path, -0.01, "test", off)
    cal = load_network("cdflow", str(path))
    np.testing.assert_allclose(cal.group_offsets, off)
    np.testing.assert_allclose(group_offsets_of(cal, held, 0.9), off, atol=1e-5)  # idempotent
    qs = np.asarray(MBM.sample(3, gen))
    a = LearnedField(box_scene, raw, "cdflow").evaluate(qs, per_link=True)
    b = LearnedField(box_scene, cal, "cdflow").evaluate(qs, per_link=True)
    np.testing.assert_allclose(b.links, a.links - np.asarray(off)[None], atol=1e-5)
    np.testing.assert_allclose(b.link_grads, a.link_grads, atol=1e-5)
    np.testing.assert_allclose(b.value, b.links.min(axis=1), atol=1e-6)
    with pytest.raises(ValueError, match=r"group_offsets must be 7"):
        write_zero_level(path, 0.0, "test", [0.01])
    with pytest.raises(ValueError, match=r"quantile must be in \(0, 1\)"):
        group_offsets_of(raw, held, 1.5)
