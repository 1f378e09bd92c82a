"""The fused per-link kernel (``NumpyLinkHead`` with numba: one compiled call per planner step) against the numpy
path it replaces, the torch network and finite differences, on the shipped weights and on small random networks;
and the same field values in a process without numba."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from cdflow_drake.compiled import HAVE_NUMBA
from cdflow_drake.fields import Scene
from cdflow_drake.fields.learned import WEIGHTS_DIR, LearnedField, load_network
from cdflow_drake.limits import MBM
from cdflow_drake.models.link_net import N_GROUPS, LinkCDFlowNet, LinkCDFNet, LinkFieldConfig
from cdflow_drake.models.numpy_link_head import NumpyLinkHead

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="needs numba: pip install -e '.[fast]'")
SMALL = LinkFieldConfig(hidden=(16, 16, 16), context_dim=8, cnf_hidden=(16, 16), cnf_n_steps=2, frames=True)
SHIPPED = WEIGHTS_DIR / "cdflow.pt"


@pytest.fixture(scope="module")
def box_field(box_problem):
    """The shipped cdflow weights on problem 1 of box_panda (real MBM scene points)."""
    return LearnedField(Scene.from_problem(box_problem), load_network("cdflow", str(SHIPPED)), "cdflow")


def _random_net(cls, seed: int):
    torch.manual_seed(seed)
    return cls(SMALL).double().eval()


@needs_numba
def test_shipped_weights_kernel_equals_the_numpy_path(box_field, box_problem):
    """float32 weights as shipped: the float64 kernel against the float32 numpy path (values to float32 rounding;
    the minimiser's gradient is float64 in both); then the same weights in float64 on both sides: equal to 1e-9."""
    head = box_field._np_link
    assert head.compiled
    qs = np.concatenate([box_problem.start[None], box_problem.goal[None], MBM.sample(12, np.random.default_rng(0))])
    net64 = copy.deepcopy(box_field.net).double()
    fast64, slow64 = NumpyLinkHead(net64), NumpyLinkHead(net64, compiled=False)
    slow32 = NumpyLinkHead(box_field.net, compiled=False)
    assert fast64.compiled and not slow64.compiled and not slow32.compiled
    P = box_field._points_np
    for B in (1, 4):
        for i in range(0, len(qs) - B + 1, B):
            q = qs[i : i + B]
            idx = box_field._group_candidates(q)
            v, g, k = head.group_values_and_grads(q, P, idx)
            assert v.shape == (B, N_GROUPS) and g.shape == (B, N_GROUPS, 7) and k.shape == (B,)
            np.testing.assert_array_equal(k, v.argmin(axis=1))
            rv, rg = slow32.group_min_and_grad(q, P[idx])
            np.testing.assert_allclose(v, rv, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(g, rg, rtol=1e-4, atol=1e-4 * np.abs(rg).max())
            v64, g64, _ = fast64.group_values_and_grads(q, P, idx)
            rv64, rg64 = slow64.group_min_and_grad(q, P[idx])
            np.testing.assert_allclose(v64, rv64, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(g64, rg64, rtol=1e-9, atol=1e-9 * np.abs(rg64).max())
            # the float32 network's values are its float64 values up to float32 rounding
            np.testing.assert_allclose(v, v64, atol=1e-5)


@needs_numba
@pytest.mark.parametrize("cls", [LinkCDFNet, LinkCDFlowNet])
def test_random_network_kernel_equals_numpy_and_torch(cls, box_field):
    """Small random frames-mode networks (float64): the kernel's per-group values and gradients against the numpy
    path and the torch network on the same candidates; the minimiser-only mode gives the same minimum."""
    net = _random_net(cls, 3)
    fast, slow = NumpyLinkHead(net), NumpyLinkHead(net, compiled=False)
    assert fast.compiled
    P = box_field._points_np
    qs = MBM.sample(6, np.random.default_rng(1))
    for B in (1, 3):
        q = qs[:B]
        idx = box_field._group_candidates(q)
        v, g, k = fast.group_values_and_grads(q, P, idx)
        rv, rg = slow.group_min_and_grad(q, P[idx])
        np.testing.assert_allclose(v, rv, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(g, rg, rtol=1e-9, atol=1e-10)
        if B == 1:  # torch's frames-mode FK per (configuration, point) is slow: 4 candidates per group
            few = np.ascontiguousarray(idx[:, :, :4])
            fv, fg, _ = fast.group_values_and_grads(q, P, few)
            tv, tg = net.group_min_and_grad(torch.as_tensor(q), torch.as_tensor(P[few]))
            np.testing.assert_allclose(fv, tv.numpy(), rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(fg, tg.numpy(), rtol=1e-8, atol=1e-10)
        m, mg = fast.min_over_groups_and_grad(q, P[idx])
        rm, rmg = slow.min_over_groups_and_grad(q, P[idx])
        rows = np.arange(B)
        np.testing.assert_allclose(m, v[rows, k], rtol=0, atol=0)
        np.testing.assert_allclose(mg, g[rows, k], rtol=0, atol=0)
        np.testing.assert_allclose(rm, m, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(rmg, mg, rtol=1e-9, atol=1e-10)
        v1, g1, k1 = fast.group_values_and_grads(q, P, idx, all_groups=False)
        np.testing.assert_array_equal(v1, v)
        np.testing.assert_array_equal(g1[rows, k1], g[rows, k])


@needs_numba
def test_kernel_gradients_match_central_differences(box_field, box_problem):
    """Each group's value over fixed candidates, differentiated numerically (float64 copy of the shipped weights:
    piecewise smooth in q, the minimising candidate unchanged over +-1e-6 rad)."""
    head = NumpyLinkHead(copy.deepcopy(box_field.net).double())
    P = box_field._points_np
    h = 1e-6
    for q in (box_problem.start + 0.05, MBM.sample(1, np.random.default_rng(7))[0]):
        idx = box_field._group_candidates(q[None])
        _, g, _ = head.group_values_and_grads(q[None], P, idx)
        fd = np.zeros((N_GROUPS, 7))
        for i in range(7):
            e = np.zeros(7)
            e[i] = h
            hi = head.group_values_and_grads((q + e)[None], P, idx)[0][0]
            lo = head.group_values_and_grads((q - e)[None], P, idx)[0][0]
            fd[:, i] = (hi - lo) / (2 * h)
        np.testing.assert_allclose(g[0], fd, atol=1e-6 * max(1.0, np.abs(fd).max()))
        assert np.all(g[0, 0, 1:] == 0)  # link1's value depends on q1 only
        assert np.all(g[0, 2, 3:] == 0)  # link3's on q1..q3


def test_other_architectures_fall_back_to_the_numpy_path(box_field):
    """A raw-feature (not frames) network, or unequal hidden widths, runs the numpy path through the same call."""
    torch.manual_seed(0)
    raw = LinkCDFNet(LinkFieldConfig(hidden=(16, 16), frames=False)).double()
    uneven = LinkCDFNet(LinkFieldConfig(hidden=(16, 8), frames=True)).double()
    q = MBM.sample(2, np.random.default_rng(2))
    idx = np.ascontiguousarray(box_field._group_candidates(q)[:, :, :3])  # torch's frames-mode FK is slow
    P = box_field._points_np
    for net in (raw, uneven):
        head = NumpyLinkHead(net)
        assert not head.compiled
        v, g, k = head.group_values_and_grads(q, P, idx)
        tv, tg = net.group_min_and_grad(torch.as_tensor(q), torch.as_tensor(P[idx]))
        np.testing.assert_allclose(v, tv.numpy(), atol=1e-10)
        np.testing.assert_allclose(g, tg.numpy(), atol=1e-8)
        np.testing.assert_array_equal(k, v.argmin(axis=1))


@needs_numba
def test_nan_weights_give_nan_values(box_field):
    """A NaN in the weights reaches the values (the evaluator's NaN check then names the field)."""
    net = _random_net(LinkCDFNet, 4)
    with torch.no_grad():
        net.layers[1].weight[2, 0, 0] = float("nan")
    q = np.zeros((1, 7))
    v, _, k = NumpyLinkHead(net).group_values_and_grads(q, box_field._points_np, box_field._group_candidates(q))
    assert np.isnan(v[0, 2]) and not np.isnan(v[0, 0]) and k[0] == 2


_NO_NUMBA_SCRIPT = """
import json, sys
import numpy as np
import motionbenchmaker_data as mbm
from cdflow_drake.compiled import HAVE_NUMBA
from cdflow_drake.fields import Scene
from cdflow_drake.fields.learned import LearnedField, load_network
assert not HAVE_NUMBA
q = np.asarray(json.loads(sys.argv[2]))
f = LearnedField(Scene.from_problem(mbm.load_problem("box_panda", 1)), load_network("cdflow", sys.argv[1]), "cdflow")
assert not f._np_link.compiled
r = f.evaluate(q, per_link=True)
print(json.dumps({"links": r.links.tolist(), "grads": r.link_grads.tolist(), "value": f.evaluate(q).value.tolist()}))
"""


@needs_numba
def test_without_numba_the_field_gives_the_same_values(box_field, box_problem):
    """``CDFLOW_DRAKE_NO_NUMBA=1``: numpy culling and the numpy head, in a fresh process; the same per-link values
    and gradients as the compiled kernel here (float32 rounding of the numpy head)."""
    q = np.stack([box_problem.start, box_problem.goal, MBM.sample(1, np.random.default_rng(9))[0]])
    env = {**os.environ, "CDFLOW_DRAKE_NO_NUMBA": "1"}
    out = subprocess.run([sys.executable, "-c", _NO_NUMBA_SCRIPT, str(SHIPPED), json.dumps(q.tolist())], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    ref = json.loads(out.stdout.strip().splitlines()[-1])
    r = box_field.evaluate(q, per_link=True)
    np.testing.assert_allclose(r.links, ref["links"], rtol=1e-5, atol=1e-5)
    rg = np.asarray(ref["grads"])
    np.testing.assert_allclose(r.link_grads, rg, rtol=1e-4, atol=1e-4 * np.abs(rg).max())
    np.testing.assert_allclose(box_field.evaluate(q).value, ref["value"], rtol=1e-5, atol=1e-5)
