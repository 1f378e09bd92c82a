"""The field interface: names, input checks, sdf/sdf-ee on Drake geometry, learned fields over point clouds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cdflow_drake.compiled import HAVE_NUMBA
from cdflow_drake.fields import FIELD_NAMES, JointSpaceBallField, Scene, make_field
from cdflow_drake.fields.culling import SphereCuller
from cdflow_drake.fields.learned import LearnedField, drop_base_points, load_network
from cdflow_drake.limits import MBM
from cdflow_drake.models import CDFConfig, CDFlowConfig, CDFlowNet, CDFNet

COMPILED = [False, pytest.param(True, marks=pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba: pip install -e '.[fast]'"))]


@pytest.fixture(scope="module")
def box_scene(box_problem):
    return Scene.from_problem(box_problem, density=100, seed=0)


def _fd_grad(field, q, h=1e-6):
    return np.array([(field(q + h * e)[0] - field(q - h * e)[0]) / (2 * h) for e in np.eye(7)])


def test_unknown_field_lists_valid_names(box_scene):
    with pytest.raises(ValueError, match="valid fields: sdf, sdf-ee, cdf, cdflow, cdflow-mc, none"):
        make_field("cdf2", box_scene)
    assert FIELD_NAMES == ("sdf", "sdf-ee", "cdf", "cdflow", "cdflow-mc", "none", "sdf-points")


def test_bad_q_errors():
    f = JointSpaceBallField(np.zeros((1, 7)), [0.5])
    with pytest.raises(ValueError, match=r"shape \(7,\) or \(B, 7\)"):
        f.evaluate(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="NaN"):
        f.evaluate(np.array([np.nan] * 7))


def test_ball_field_known_values():
    f = JointSpaceBallField(np.zeros((1, 7)), [0.5])
    q = np.zeros(7)
    q[2] = 2.0
    r = f.evaluate(q)
    assert r.value[0] == pytest.approx(1.5)
    np.testing.assert_allclose(r.grad[0], np.eye(7)[2])


def test_sdf_gradient_matches_fd(box_problem, box_scene):
    f = make_field("sdf", box_scene)
    q = box_problem.start
    np.testing.assert_allclose(f.evaluate(q).grad[0], _fd_grad(f, q), atol=1e-5)
    assert f.units == "m"


def test_sdf_ee_only_uses_the_hand(box_problem, box_scene):
    whole, ee = make_field("sdf", box_scene), make_field("sdf-ee", box_scene)
    qs = np.stack([box_problem.start, box_problem.goal])
    assert np.all(ee(qs) >= whole(qs) - 1e-9)
    r = ee.oracle.min_distance(qs, bodies=ee.bodies)
    assert set(r.robot_body) <= {"panda_hand", "panda_leftfinger", "panda_rightfinger"}


def test_sdf_needs_obstacles():
    with pytest.raises(ValueError, match="needs the scene's obstacles"):
        make_field("sdf", Scene(points=np.zeros((3, 3))))


def test_base_points_are_dropped():
    pts = np.array([[0.0, 0.0, 0.05], [0.6, 0.0, 0.4]])  # inside panda_link0, and free space
    np.testing.assert_allclose(drop_base_points(pts), pts[1:])


def test_base_points_sphere_prefilter_matches_brute_force(box_scene):
    """The bounding-sphere prefilter keeps exactly the points the exact distance to every point keeps."""
    import torch

    from cdflow_drake.fields.learned import BASE_MARGIN, _torch_panda

    rng = np.random.default_rng(0)
    pts = np.concatenate([box_scene.points, rng.uniform([-0.3, -0.3, -0.1], [0.3, 0.3, 0.4], size=(500, 3))])
    tp = _torch_panda(torch.float64)
    link0 = [i for i, n in enumerate(tp.link_names) if n == "panda_link0"]
    d = tp.link_distances(torch.zeros(1, 7, dtype=torch.float64), torch.as_tensor(pts), links=link0)
    brute = pts[d[0].min(dim=-1).values.numpy() > BASE_MARGIN]
    kept = drop_base_points(pts)
    assert 0 < len(kept) < len(pts)
    np.testing.assert_array_equal(kept, brute)


@pytest.fixture(scope="module", params=["cdf", "cdflow"])
def learned(request, box_scene):
    torch.manual_seed(0)
    net = (CDFNet(CDFConfig.fast()) if request.param == "cdf" else CDFlowNet(CDFlowConfig.fast())).double().eval()
    return net, LearnedField(box_scene, net, request.param, k_nearest=None)


def test_learned_field_is_min_over_points(learned, box_problem):
    _, field = learned
    qs = np.stack([box_problem.start, box_problem.goal])
    r = field.evaluate(qs, per_point=True)
    assert r.value.shape == (2,) and r.grad.shape == (2, 7) and r.per_point.shape == (2, len(field.points))
    np.testing.assert_allclose(r.value, r.per_point.min(axis=1), atol=1e-10)


def test_learned_field_gradient_matches_fd(learned, box_problem):
    _, field = learned
    q = box_problem.start
    np.testing.assert_allclose(field.evaluate(q).grad[0], _fd_grad(field, q), atol=1e-5)


def test_culling_keeps_the_minimum(box_problem, box_scene):
    torch.manual_seed(0)
    net = CDFNet(CDFConfig.fast()).double().eval()
    full = LearnedField(box_scene, net, "cdf", k_nearest=None)
    culled = LearnedField(box_scene, net, "cdf", k_nearest=len(full.points) - 1)
    qs = np.stack([box_problem.start, box_problem.goal])
    assert np.all(culled(qs) >= full(qs) - 1e-12)


def _brute_scores(culler, pts, qs):
    c = culler.sphere_centres(qs)  # (B, L, 3)
    return (np.linalg.norm(pts[None, :, None] - c[:, None], axis=-1) - culler.radii).min(axis=2)  # (B, M)


def _assert_k_nearest(got, brute, k):
    assert got.shape == (len(brute), k)
    for b in range(len(brute)):
        assert len(set(got[b])) == k
        np.testing.assert_allclose(brute[b, got[b]], np.sort(brute[b])[:k])  # the k best, best first


@pytest.mark.parametrize("batch", [1, 5, 40])
@pytest.mark.parametrize("radius", [0.5, 0.3, 0.05, np.inf])
def test_culler_returns_the_exact_k_nearest_to_the_spheres(box_scene, batch, radius):
    """numpy path, against brute force, whether the bounded search suffices (large radius), never does (0.05 m:
    every row is searched again) or sometimes does (a mix of rows in one batch)."""
    from cdflow_drake.fields.learned import _torch_panda

    pts = np.asarray(box_scene.points)
    culler = SphereCuller(_torch_panda(torch.float64), pts, compiled=False)
    culler.search_radius = radius
    qs = MBM.sample(batch, np.random.default_rng(1))
    brute = _brute_scores(culler, pts, qs)
    for k in (16, 64):
        _assert_k_nearest(culler.nearest(qs, k), brute, k)


@pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba: pip install -e '.[fast]'")
@pytest.mark.parametrize("leaf_size", [4, 32, 10_000])
def test_compiled_culler_returns_the_exact_k_nearest_to_the_spheres(box_scene, leaf_size, monkeypatch):
    """The leaf-bounded scan against brute force and the numpy path: many small leaves (most pruned), the
    default, one leaf holding every point; k from 1 to more than there are points."""
    from cdflow_drake.fields.learned import _torch_panda

    monkeypatch.setattr(SphereCuller, "leaf_size", leaf_size)
    pts = np.asarray(box_scene.points)
    culler = SphereCuller(_torch_panda(torch.float64), pts, compiled=True)
    ref = SphereCuller(_torch_panda(torch.float64), pts, compiled=False)
    qs = np.concatenate([MBM.sample(30, np.random.default_rng(4)), np.zeros((1, 7))])
    brute = _brute_scores(ref, pts, qs)
    for k in (1, 16, 64):
        got = culler.nearest(qs, k)
        _assert_k_nearest(got, brute, k)
        np.testing.assert_array_equal(np.sort(got, axis=1), np.sort(ref.nearest(qs, k), axis=1))
    assert culler.nearest(qs[:2], len(pts) + 5).shape == (2, len(pts))


@pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba: pip install -e '.[fast]'")
@pytest.mark.parametrize("leaf_size", [4, 32, 10_000])
def test_grouped_culler_is_each_groups_own_k_nearest(box_scene, leaf_size, monkeypatch):
    """``nearest_groups`` (one fused compiled pass, no sort of all leaves) against each group's own restricted
    culler on the numpy path and brute force, for every link group."""
    from cdflow_drake.fields.learned import _torch_panda
    from cdflow_drake.sampling.core import link_groups

    monkeypatch.setattr(SphereCuller, "leaf_size", leaf_size)
    tp = _torch_panda(torch.float64)
    pts = np.asarray(box_scene.points)
    culler = SphereCuller(tp, pts, compiled=True)
    groups = link_groups(tp)[1:]
    qs = np.concatenate([MBM.sample(20, np.random.default_rng(5)), np.zeros((1, 7))])
    for k in (1, 16, 40):
        got = culler.nearest_groups(qs, groups, k)
        assert got.shape == (len(groups), len(qs), k)
        for g, links in enumerate(groups):
            ref = SphereCuller(tp, pts, compiled=False).restricted(links)
            _assert_k_nearest(got[g], _brute_scores(ref, pts, qs), k)
            np.testing.assert_array_equal(np.sort(got[g], axis=1), np.sort(ref.nearest(qs, k), axis=1))


def test_mc_field_is_seeded(box_problem, box_scene):
    torch.manual_seed(0)
    net = CDFlowNet(CDFlowConfig.fast()).double().eval()
    a = LearnedField(box_scene, net, "cdflow-mc", mc_samples=8, seed=3).evaluate(box_problem.start)
    b = LearnedField(box_scene, net, "cdflow-mc", mc_samples=8, seed=3).evaluate(box_problem.start)
    np.testing.assert_array_equal(a.grad, b.grad)
    # the samples behind the estimate come back: (B, n, 7), and the head-gradient field has none
    assert a.samples.shape == (1, 8, 7) and np.all(np.isfinite(a.samples))
    u = a.samples[0] - box_problem.start
    np.testing.assert_allclose(a.value[0], np.linalg.norm(u, axis=1).mean() * np.sign(a.value[0]), rtol=1e-9)
    assert LearnedField(box_scene, net, "cdflow").evaluate(box_problem.start).samples is None


def test_missing_weights_name_the_train_command(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"python -m cdflow_drake\.train --field cdf"):
        load_network("cdf", str(tmp_path / "none.pt"))


def test_incompatible_weights_are_refused(tmp_path):
    from cdflow_drake.weights import IncompatibleWeightsError

    net = CDFNet(CDFConfig.fast())
    path = tmp_path / "w.pt"
    net.save(path, extra={"weights_format": 1, "geometry_hash": "another-robot"})
    load_network.cache_clear()
    with pytest.raises(IncompatibleWeightsError, match="different meshes or finger opening"):
        load_network("cdf", str(path))


@pytest.mark.parametrize("compiled", COMPILED)
def test_culler_sphere_centres_match_the_torch_mirror(compiled):
    from cdflow_drake.fields.learned import _torch_panda

    tp = _torch_panda(torch.float64)
    culler = SphereCuller(tp, np.zeros((1, 3)), compiled=compiled)
    qs = MBM.sample(6, np.random.default_rng(2))
    with torch.no_grad():
        c_ref, _ = tp.bounding_spheres(torch.as_tensor(qs))
    np.testing.assert_allclose(culler.sphere_centres(qs), c_ref.numpy(), atol=1e-12)


@pytest.mark.parametrize("kind", ["cdf", "cdflow", "cdflow-relu", "cdflow-softplus", "cdflow-tanh"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("compiled", COMPILED)
def test_numpy_head_matches_torch(kind, dtype, compiled):
    """The numpy copy of the distance path (numpy values, compiled or numpy minimiser gradient) gives the torch
    reverse pass's value, gradient and minimiser, for every activation."""
    from cdflow_drake.models.numpy_head import NumpyDistanceHead

    torch.manual_seed(1)
    act = kind.split("-")[1] if "-" in kind else "silu"
    small = {"n_freqs": 4, "encoder_hidden": (32, 32), "head_hidden": (16,), "activation": act, "softplus_beta": 5.0}
    cfg = CDFConfig.fast() if kind == "cdf" else CDFlowConfig(**small)
    net = (CDFNet(cfg) if kind == "cdf" else CDFlowNet(cfg)).to(dtype).eval()
    rng = np.random.default_rng(0)
    q, pts = rng.uniform(-2.5, 2.5, (5, 7)), rng.uniform(-0.8, 0.8, (5, 40, 3))
    d, g, i = net.min_distance_and_grad(torch.as_tensor(q, dtype=dtype), torch.as_tensor(pts, dtype=dtype))
    head = NumpyDistanceHead(net, compiled=compiled)
    assert head.compiled == compiled
    dn, gn, i_n = head.min_distance_and_grad(q, pts)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_array_equal(i_n, i.numpy())
    np.testing.assert_allclose(dn, d.double().numpy(), atol=tol)
    np.testing.assert_allclose(gn, g.double().numpy(), atol=10 * tol)
    assert dn.dtype == np.float64 and gn.shape == (5, 7)


def test_learned_field_numpy_and_torch_paths_agree(box_problem, box_scene):
    torch.manual_seed(0)
    net = CDFlowNet(CDFlowConfig.fast()).double().eval()
    fast = LearnedField(box_scene, net, "cdflow")  # numpy for batches <= 4
    ref = LearnedField(box_scene, net, "cdflow", numpy_batch=0)
    for qs in (box_problem.start, np.stack([box_problem.start, box_problem.goal])):
        a, b = fast.evaluate(qs), ref.evaluate(qs)
        np.testing.assert_allclose(a.value, b.value, atol=1e-12)
        np.testing.assert_allclose(a.grad, b.grad, atol=1e-10)
    q = box_problem.start
    np.testing.assert_allclose(fast.evaluate(q).grad[0], _fd_grad(fast, q), atol=1e-5)


def test_numba_can_be_switched_off():
    """``CDFLOW_DRAKE_NO_NUMBA=1`` selects the numpy paths (same answers, tested above)."""
    import os
    import subprocess
    import sys

    code = "from cdflow_drake.compiled import HAVE_NUMBA; print(HAVE_NUMBA)"
    env = {**os.environ, "CDFLOW_DRAKE_NO_NUMBA": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_labelled_weights_are_a_field_beside_the_shipped_one(box_problem, box_scene, monkeypatch):
    from cdflow_drake.fields import field_names, labelled_weights, register_weights
    from cdflow_drake.fields.learned import weights_path
    from cdflow_drake.fields.registry import LABELLED_WEIGHTS_ENV

    monkeypatch.delenv(LABELLED_WEIGHTS_ENV, raising=False)  # restored after the test
    assert register_weights("cdflow-copy", weights_path("cdflow")) == "cdflow"
    assert register_weights("cdf-copy", weights_path("cdf")) == "cdf"
    assert labelled_weights()["cdf-copy"] == ("cdf", str(weights_path("cdf").resolve()))
    assert field_names()[: len(FIELD_NAMES)] == FIELD_NAMES and {"cdflow-copy", "cdf-copy"} <= set(field_names())
    q = np.asarray(box_problem.start)[None]
    for label, net in (("cdflow-copy", "cdflow"), ("cdf-copy", "cdf")):
        a, b = make_field(label, box_scene), make_field(net, box_scene)
        assert a.name == label
        ra, rb = a.evaluate(q), b.evaluate(q)
        np.testing.assert_array_equal(ra.value, rb.value)
        np.testing.assert_array_equal(ra.grad, rb.grad)


def test_bad_labelled_weights_name_the_fix(tmp_path, monkeypatch):
    from cdflow_drake.fields import register_weights
    from cdflow_drake.fields.learned import weights_path
    from cdflow_drake.fields.registry import LABELLED_WEIGHTS_ENV

    monkeypatch.delenv(LABELLED_WEIGHTS_ENV, raising=False)
    with pytest.raises(ValueError, match=r"bad weights label 'cdflow': use a new name such as 'cdflow-old'"):
        register_weights("cdflow", weights_path("cdflow"))
    with pytest.raises(FileNotFoundError, match="no weights file at"):
        register_weights("mine", tmp_path / "none.pt")
    with pytest.raises(ValueError, match=r"unknown field 'mine'; valid fields: sdf, .*none"):
        make_field("mine", Scene(points=np.zeros((1, 3))))
    monkeypatch.setenv(LABELLED_WEIGHTS_ENV, "{not json")
    with pytest.raises(ValueError, match="is not JSON"):
        make_field("mine", Scene(points=np.zeros((1, 3))))
