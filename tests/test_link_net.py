"""Contract tests of the per-link-group networks (LinkCDFNet, LinkCDFlowNet) and their numpy copy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cdflow_drake.models.link_net import (
    N_GROUPS,
    LinkCDFlowNet,
    LinkCDFNet,
    LinkFieldConfig,
    LinkLossWeights,
    link_losses,
)
from cdflow_drake.models.numpy_link_head import NumpyLinkHead

F64 = torch.float64
SMALL = LinkFieldConfig(hidden=(16, 16), context_dim=8, cnf_hidden=(16, 16), cnf_n_steps=2)
CLASSES = [LinkCDFNet, LinkCDFlowNet]


def queries(n: int, seed: int = 0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(n, 7, generator=g, dtype=dtype) - 0.5) * 4.0
    p = torch.rand(n, 3, generator=g, dtype=dtype) * torch.tensor([1.2, 1.2, 1.2], dtype=dtype) - 0.3
    return q, p


def batch(n: int, seed: int = 0):
    q, p = queries(n, seed)
    g = torch.Generator().manual_seed(seed + 1)
    exact = torch.rand(n, generator=g) < 0.6
    lo = torch.rand(n, generator=g, dtype=F64) * 0.4 - 0.1
    hi = torch.where(exact, lo, lo + 0.3)
    return {"q": q, "p": p, "group": torch.randint(1, 8, (n,), generator=g), "lo": lo, "hi": hi, "exact": exact,
            "y_g": torch.nn.functional.normalize(torch.randn(n, 7, generator=g, dtype=F64), dim=1),
            "qp": q + 0.1 * torch.randn(n, 7, generator=g, dtype=F64)}


@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_shapes_dtype_and_min_over_groups(cls, dtype):
    torch.manual_seed(0)
    net = cls(SMALL).to(dtype)
    q, p = queries(5, dtype=dtype)
    L = net.link_distances(q, p)
    assert L.shape == (5, N_GROUPS) and L.dtype == dtype
    assert torch.equal(net.distance(q, p), L.min(-1).values)
    assert net.link_distances(q[:, None], p[None]).shape == (5, 5, N_GROUPS)
    d, g = net.distance_and_grad(q, p)
    assert d.shape == (5,) and g.shape == (5, 7) and g.dtype == dtype
    v, gr, idx = net.min_distance_and_grad(q, p)
    assert v.shape == (5,) and gr.shape == (5, 7) and idx.shape == (5,)


@pytest.mark.parametrize("cls", CLASSES)
def test_group_k_is_invariant_to_the_later_joints(cls):
    torch.manual_seed(1)
    net = cls(SMALL).double()
    q, p = queries(6)
    base = net.link_distances(q, p)
    for j in range(7):  # move joint j+1 only: groups 1..j must not change, group j+1 may
        q2 = q.clone()
        q2[:, j] += 0.7
        moved = net.link_distances(q2, p)
        assert torch.equal(moved[:, :j], base[:, :j]), j
        assert not torch.allclose(moved[:, j], base[:, j])


@pytest.mark.parametrize("cls", CLASSES)
def test_gradients_match_central_differences(cls):
    torch.manual_seed(2)
    net = cls(SMALL).double()
    q, p = queries(4, seed=3)
    _d, g = net.distance_and_grad(q, p)
    h = 1e-6
    fd = torch.zeros_like(q)
    for i in range(7):
        e = torch.zeros(7, dtype=F64)
        e[i] = h
        fd[:, i] = (net.distance(q + e, p) - net.distance(q - e, p)) / (2 * h)
    assert torch.allclose(g, fd, atol=1e-7)
    pts = queries(20, seed=4)[1]
    vals, grads, _ = net.link_distances_and_grads(q, pts)
    fdl = torch.zeros_like(grads)
    for i in range(7):
        e = torch.zeros(7, dtype=F64)
        e[i] = h
        up = net.link_distances(q[:, None] + e, pts[None]).min(1).values
        dn = net.link_distances(q[:, None] - e, pts[None]).min(1).values
        fdl[:, :, i] = (up - dn) / (2 * h)
    assert torch.allclose(grads, fdl, atol=1e-7)
    assert torch.allclose(vals, net.link_distances(q[:, None], pts[None]).min(1).values)


def test_scene_minimum_and_per_group_candidates_agree_with_brute_force():
    torch.manual_seed(3)
    net = LinkCDFNet(SMALL).double()
    q, _ = queries(3)
    pts = queries(25, seed=5)[1]
    v, _g, _idx = net.min_distance_and_grad(q, pts)
    all_pairs = net.link_distances(q[:, None], pts[None])  # (B, M, G)
    assert torch.allclose(v, all_pairs.amin(dim=(1, 2)))
    cand = pts[None, None].expand(N_GROUPS, 3, -1, -1)
    vals, grads = net.group_min_and_grad(q, cand)
    ref_v, ref_g, _ = net.link_distances_and_grads(q, pts)
    assert torch.allclose(vals, ref_v) and torch.allclose(grads, ref_g)
    with pytest.raises(ValueError, match="points must be"):
        net.min_distance_and_grad(q, pts[:, :2])


@pytest.mark.parametrize("cls", CLASSES)
def test_losses_train_every_parameter_and_save_round_trip(cls, tmp_path):
    torch.manual_seed(4)
    net = cls(SMALL).double()
    b = batch(64)
    terms = link_losses(net, b, LinkLossWeights())
    loss = terms["total"] + (net.flow_loss(b) if cls is LinkCDFlowNet else 0.0)
    loss.backward()
    for name, prm in net.named_parameters():
        assert prm.grad is not None and torch.isfinite(prm.grad).all(), name
        assert prm.grad.abs().sum() > 0, name
    path = tmp_path / "net.pt"
    net.save(path, extra={"a": 1})
    loaded, extra = cls.load_with_extra(path)
    q, p = queries(5)
    assert extra == {"a": 1} and torch.equal(loaded.distance(q, p), net.distance(q, p))


def test_interval_loss_is_zero_inside_the_interval_and_dearer_above():
    net = LinkCDFNet(SMALL).double()
    b = batch(32)
    with torch.no_grad():
        d = net.group_distance(b["q"], b["p"], b["group"] - 1)
    inside = {**b, "lo": d - 0.01, "hi": d + 0.01, "exact": torch.zeros(32, dtype=torch.bool)}
    assert float(link_losses(net, inside, LinkLossWeights())["dist"].detach()) == 0.0
    above = {**inside, "lo": d - 0.2, "hi": d - 0.1}
    below = {**inside, "lo": d + 0.1, "hi": d + 0.2}
    w = LinkLossWeights(over=4.0)
    assert float(link_losses(net, above, w)["dist"].detach()) == pytest.approx(4 * float(link_losses(net, below, w)["dist"].detach()))


def test_flow_samples_mc_mode_and_nll():
    torch.manual_seed(5)
    net = LinkCDFlowNet(SMALL).double()
    q, p = queries(3)
    with torch.no_grad():
        qs = net.sample(q, p, 6, generator=torch.Generator().manual_seed(0))
    assert qs.shape == (3, 6, 7)
    d, _g, s = net.mc_distance_and_grad(q, p, 6, generator=torch.Generator().manual_seed(0), return_samples=True)
    assert torch.allclose(s, qs)
    sign = torch.where(net.distance(q, p) < 0, -1.0, 1.0).double()
    assert torch.allclose(d, sign * (q[:, None] - qs).norm(dim=-1).mean(1))
    assert torch.isfinite(net.nll(batch(16)))


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_numpy_head_matches_torch(dtype):
    torch.manual_seed(6)
    net = LinkCDFNet(SMALL).to(dtype)
    head = NumpyLinkHead(net)
    q, _ = queries(3, dtype=dtype)
    pts = queries(40, seed=7, dtype=dtype)[1]
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    v, g, _idx = net.min_distance_and_grad(q, pts)
    nv, ng, _nidx = head.min_distance_and_grad(q.double().numpy(), np.broadcast_to(pts.double().numpy(), (3, 40, 3)))
    np.testing.assert_allclose(nv, v.double().numpy(), atol=tol)
    np.testing.assert_allclose(ng, g.double().numpy(), atol=tol)
    cand = pts[None, None].expand(N_GROUPS, 3, -1, -1)
    tv, tg = net.group_min_and_grad(q, cand)
    hv, hg = head.group_min_and_grad(q.double().numpy(), cand.double().numpy())
    np.testing.assert_allclose(hv, tv.double().numpy(), atol=tol)
    np.testing.assert_allclose(hg, tg.double().numpy(), atol=tol)
