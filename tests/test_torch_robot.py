"""The torch mirror against Drake: FK, geometry identity, signed distance (>= 10,000 near-surface pairs), gradients."""

import numpy as np
import pytest
import torch

from cdflow_drake.limits import DATASHEET
from cdflow_drake.oracle import DrakeOracle
from cdflow_drake.torch_robot import TorchPanda

torch.set_num_threads(1)

# Geometry fingerprint: if a mesh, hull, pose or joint frame changes, these fail.
EXPECTED_LINKS = ["panda_link0", "panda_link1", "panda_link2", "panda_link3", "panda_link4", "panda_link5",
                  "panda_link6", "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger"]
EXPECTED_MESH_FACES = [200, 300, 300, 300, 300, 300, 200, 200, 200, 32, 32]
EXPECTED_HULL_VERTICES = [102, 152, 152, 152, 152, 152, 102, 102, 102, 18, 18]
EXPECTED_PREFIX = [0, 1, 2, 3, 4, 5, 6, 7, 7, 7, 7]


@pytest.fixture(scope="module")
def oracle():
    return DrakeOracle(())


@pytest.fixture(scope="module")
def robot(oracle):
    return TorchPanda(oracle.system)


def test_structure(robot):
    assert robot.link_names == EXPECTED_LINKS
    assert [len(m.faces) for m in robot.meshes] == EXPECTED_MESH_FACES
    assert [len(h.vertices) for h in robot.hulls] == EXPECTED_HULL_VERTICES
    assert robot.prefix.tolist() == EXPECTED_PREFIX
    np.testing.assert_allclose(robot.lower, DATASHEET.lower)
    np.testing.assert_allclose(robot.upper, DATASHEET.upper)
    assert robot.geometry_hash() == TorchPanda(None).geometry_hash()


def test_fk_matches_drake(robot, oracle):
    rng = np.random.default_rng(0)
    q = DATASHEET.sample(20, rng)
    X = robot.fk(q).numpy()
    plant, ctx = oracle.system.plant, oracle._plant_context
    for b in range(len(q)):
        plant.SetPositions(ctx, oracle.system.model, q[b])
        for i, name in enumerate(robot.link_names):
            Xd = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName(name)).GetAsMatrix4()
            np.testing.assert_allclose(X[b, i], Xd, atol=1e-12)


def _near_surface_pairs(robot, n_q: int, n_p: int, rng):
    """Configurations and, per configuration, points within +-4 cm of random robot surface vertices."""
    q = DATASHEET.sample(n_q, rng)
    X = robot.fk(q).numpy()
    links = rng.integers(1, robot.n_links, size=(n_q, n_p))
    pts = np.zeros((n_q, n_p, 3))
    for b in range(n_q):
        for m in range(n_p):
            V = robot.meshes[links[b, m]].vertices
            v = V[rng.integers(len(V))]
            pts[b, m] = X[b, links[b, m], :3, :3] @ v + X[b, links[b, m], :3, 3] + rng.uniform(-0.04, 0.04, 3)
    return q, pts


def test_signed_distance_matches_drake_10k(robot, oracle):
    rng = np.random.default_rng(1)
    q, pts = _near_surface_pairs(robot, 50, 220, rng)
    s = robot.signed_distance(q, torch.as_tensor(pts)).numpy()
    near = np.abs(s) < 0.05
    assert near.sum() >= 10_000
    d = np.array([oracle.point_distances(q[b], pts[b]) [0] for b in range(len(q))])
    err = np.abs(s - d)[near]
    assert err.max() <= 1e-5, err.max()
    assert (s[near] < 0).mean() > 0.2  # inside and outside both exercised


def test_float32_close(robot):
    rng = np.random.default_rng(2)
    q, pts = _near_surface_pairs(robot, 5, 40, rng)
    r32 = TorchPanda(dtype=torch.float32)
    s64 = robot.signed_distance(q, torch.as_tensor(pts)).numpy()
    s32 = r32.signed_distance(q, torch.as_tensor(pts, dtype=torch.float32)).numpy()
    assert np.abs(s64 - s32).max() < 2e-5


def test_link_distances_shape_and_index(robot):
    rng = np.random.default_rng(3)
    q, pts = _near_surface_pairs(robot, 3, 10, rng)
    d = robot.link_distances(q, torch.as_tensor(pts))
    assert d.shape == (3, 10, robot.n_links)
    s, k = robot.signed_distance(q, torch.as_tensor(pts), return_link=True)
    np.testing.assert_allclose(s.numpy(), d.min(-1).values.numpy())
    assert (k == d.argmin(-1)).all()
    shared = robot.link_distances(q[:1], torch.as_tensor(pts[0]))
    np.testing.assert_allclose(shared.numpy()[0], d.numpy()[0])


def test_gradients_finite_differences(robot):
    rng = np.random.default_rng(4)
    q, pts = _near_surface_pairs(robot, 4, 3, rng)
    qt = torch.tensor(q, requires_grad=True)
    pt = torch.tensor(pts, requires_grad=True)
    s = robot.signed_distance(qt, pt)
    gq, gp = torch.autograd.grad(s.sum(), (qt, pt))
    h = 1e-7
    for j in range(7):
        dq = q.copy()
        dq[:, j] += h
        fd = (robot.signed_distance(dq, torch.as_tensor(pts)) - s.detach()).sum(1) / h
        np.testing.assert_allclose(gq[:, j].numpy(), fd.numpy(), atol=1e-5)
    for j in range(3):
        dp = pts.copy()
        dp[..., j] += h
        fd = (robot.signed_distance(q, torch.as_tensor(dp)) - s.detach()) / h
        np.testing.assert_allclose(gp[..., j].numpy(), fd.numpy(), atol=1e-5)
    # the analytic path used by the sampler
    s2, g2, n2, _ = robot.distance_and_grad(q, pts[:, 0])
    np.testing.assert_allclose(s2.numpy(), s[:, 0].detach().numpy(), atol=1e-12)
    qt2 = torch.tensor(q, requires_grad=True)
    gq2 = torch.autograd.grad(robot.signed_distance(qt2, torch.as_tensor(pts[:, :1])).sum(), qt2)[0]
    np.testing.assert_allclose(g2.numpy(), gq2.numpy(), atol=1e-9)
    assert np.allclose(np.linalg.norm(n2.numpy(), axis=1), 1.0)
