"""Contract and correctness tests of ``cdflow_drake.models`` (CPU, seeded, a few seconds each)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from cdflow_drake.models import (
    MLP,
    CDFConfig,
    CDFlowBatch,
    CDFlowConfig,
    CDFlowNet,
    CDFNet,
    CNFConfig,
    ConditionalCNF,
    LossWeights,
    PositionalEncoding,
    cdf_loss,
    encode_inputs,
    expected_distance_and_grad,
    field_losses,
    hessian_frobenius_sq,
    odeint,
    value_and_input_grad,
    wrap_angle,
)
from cdflow_drake.models.encoding import N_RAW

F64 = torch.float64


@pytest.fixture(autouse=True)
def _seed_and_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(n)


# -- small configurations used by the contract tests -------------------------------------------------------------------
def tiny_cdf() -> CDFNet:
    return CDFNet(CDFConfig(hidden=(16, 16)))


def tiny_cdflow(**kw) -> CDFlowNet:
    cfg = dict(encoder_hidden=(16, 12), head_hidden=(16,), cnf_hidden=(16, 16), cnf_n_steps=2)
    cfg.update(kw)
    return CDFlowNet(CDFlowConfig(**cfg))


def tiny_cnf() -> ConditionalCNF:
    return ConditionalCNF(CNFConfig(context_dim=4, hidden=(16, 16), n_steps=2))


def random_queries(b: int, dtype=torch.float32, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(b, 7, generator=g, dtype=F64) * 2 - 1) * 2.5
    p = torch.rand(b, 3, generator=g, dtype=F64) * torch.tensor([1.6, 1.6, 1.2], dtype=F64) - torch.tensor(
        [0.8, 0.8, 0.2], dtype=F64
    )
    return q.to(dtype), p.to(dtype)


def random_batch(b: int, s: int = 5, dtype=torch.float32, seed: int = 0) -> CDFlowBatch:
    q, p = random_queries(b, dtype, seed)
    g = torch.Generator().manual_seed(seed + 1)
    samples = q[:, None] + 0.5 * torch.randn(b, s, 7, generator=g, dtype=F64).to(dtype)
    mask = torch.rand(b, s, generator=g) < 0.7
    mask[:, 0] = True
    sign = torch.where(torch.rand(b, generator=g) < 0.3, -1.0, 1.0).to(dtype)
    return CDFlowBatch.from_samples(q, p, samples, sign, mask)


def model_output(model: nn.Module, b: int, dtype) -> torch.Tensor:
    """One deterministic output tensor per model class (the CNF: exact-trace log-likelihood)."""
    if isinstance(model, ConditionalCNF):
        g = torch.Generator().manual_seed(3)
        x = torch.randn(b, 7, generator=g, dtype=F64).to(dtype)
        c = torch.randn(b, 4, generator=g, dtype=F64).to(dtype)
        with torch.no_grad():
            return model.log_prob(x, c)
    q, p = random_queries(b, dtype)
    with torch.no_grad():
        return model.distance(q, p)


def total_loss(model: nn.Module, dtype=torch.float32) -> torch.Tensor:
    if isinstance(model, ConditionalCNF):
        x = torch.randn(6, 7, dtype=dtype)
        c = torch.randn(6, 4, dtype=dtype)
        return -model.log_prob(x, c).mean() + model.flow_matching_loss(x, c)
    batch = random_batch(6, dtype=dtype)
    if isinstance(model, CDFNet):
        return cdf_loss(model, batch)["total"]
    return model.losses(batch)["total"]


FACTORIES = [tiny_cdf, tiny_cdflow, tiny_cnf]
IDS = ["CDFNet", "CDFlowNet", "ConditionalCNF"]


# -- encoding ----------------------------------------------------------------------------------------------------------
def test_wrap_angle_range():
    x = torch.tensor([-3 * math.pi, -math.pi, -1.0, 0.0, math.pi, 3 * math.pi + 0.5, 7.0], dtype=F64)
    w = wrap_angle(x)
    assert torch.all(w > -math.pi) and torch.all(w <= math.pi)
    assert torch.allclose(torch.sin(w), torch.sin(x)) and torch.allclose(torch.cos(w), torch.cos(x))
    assert w[1] == pytest.approx(math.pi) and w[4] == pytest.approx(math.pi)


def test_encode_inputs_values_and_broadcast():
    q = torch.tensor([[0.3, 0.1, 0.2, -1.0, 0.4, 1.5, 0.7]], dtype=F64)
    p = torch.tensor([[0.0, 2.0, 0.5]], dtype=F64)  # atan2 = pi/2, r = 2
    x = encode_inputs(q, p)
    assert x.shape == (1, N_RAW)
    assert torch.allclose(x[0], torch.tensor([0.3 - math.pi / 2, 0.1, 0.2, -1.0, 0.4, 1.5, 0.7, 2.0, 0.5], dtype=F64))
    qs, ps = random_queries(4, F64)
    assert encode_inputs(qs[:, None], ps[None]).shape == (4, 4, N_RAW)
    with pytest.raises(ValueError):
        encode_inputs(qs[:, :6], ps)


def test_encoding_is_differentiable_wrt_q():
    q, p = random_queries(3, F64)
    q.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda qq: encode_inputs(qq, p), (q,))


def test_joint1_symmetry_and_periodicity():
    """Rotating p about z by theta and shifting q1 by theta leaves the field unchanged; no jump at q1rel = +-pi."""
    net = tiny_cdf().double()
    q, p = random_queries(5, F64)
    theta = 0.7
    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=F64)
    q2 = q.clone()
    q2[:, 0] += theta
    assert torch.allclose(net.distance(q, p), net.distance(q2, p @ rot.T), atol=1e-12)
    phi = torch.atan2(p[:, 1], p[:, 0])
    qa, qb = q.clone(), q.clone()
    qa[:, 0] = phi + math.pi - 1e-9
    qb[:, 0] = phi - math.pi + 1e-9
    assert torch.allclose(net.distance(qa, p), net.distance(qb, p), atol=1e-7)


@pytest.mark.parametrize("n_freqs", [0, 1, 3])
@pytest.mark.parametrize("periodic", [(), (0,)])
def test_positional_encoding_shape_and_vjp(n_freqs, periodic):
    if periodic and n_freqs == 0:
        with pytest.raises(ValueError):
            PositionalEncoding(N_RAW, n_freqs, periodic=periodic)
        return
    pe = PositionalEncoding(N_RAW, n_freqs, periodic=periodic)
    x = torch.randn(6, N_RAW, dtype=F64, requires_grad=True)
    y = pe(x)
    assert y.shape == (6, pe.out_features) == (6, N_RAW - len(periodic) + 2 * n_freqs * N_RAW)
    g = torch.randn_like(y)
    (ref,) = torch.autograd.grad(y, x, g)
    assert torch.allclose(pe.vjp(x.detach(), g), ref, atol=1e-12)


def test_li_encoding_is_x_sin_cos():
    pe = PositionalEncoding(3, 1)
    x = torch.randn(4, 3)
    assert torch.allclose(pe(x), torch.cat([x, torch.sin(x), torch.cos(x)], -1))


# -- MLP fast path -----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("act", ["relu", "silu", "softplus", "tanh"])
def test_value_and_input_grad_matches_autograd(act):
    mlp = MLP(5, 1, (8, 8), act, beta=3.0).double()
    x = torch.randn(10, 5, dtype=F64, requires_grad=True)
    y = mlp(x).squeeze(-1)
    (ref,) = torch.autograd.grad(y.sum(), x)
    y2, g2 = value_and_input_grad(mlp.steps(), x.detach())
    assert torch.allclose(y, y2, atol=1e-12) and torch.allclose(g2, ref, atol=1e-12)


# -- contract tests for every network class ----------------------------------------------------------------------------
@pytest.mark.parametrize("factory", FACTORIES, ids=IDS)
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_output_shapes_and_dtype(factory, dtype):
    model = factory().to(dtype)
    for b in (1, 3, 17):
        out = model_output(model, b, dtype)
        assert out.shape == (b,) and out.dtype == dtype and torch.all(torch.isfinite(out))
    if isinstance(model, ConditionalCNF):
        c = torch.randn(3, 4, dtype=dtype)
        with torch.no_grad():
            assert model.sample(c, 5).shape == (3, 5, 7)
        return
    q, p = random_queries(3, dtype)
    d, g = model.distance_and_grad(q, p)
    assert d.shape == (3,) and g.shape == (3, 7) and g.dtype == dtype
    d, g = model.distance_and_grad(q[:, None], p[None])  # all pairs
    assert d.shape == (3, 3) and g.shape == (3, 3, 7)
    d, g, idx = model.min_distance_and_grad(q, p)
    assert d.shape == (3,) and g.shape == (3, 7) and idx.shape == (3,)
    if isinstance(model, CDFlowNet):
        assert model.context(q, p).shape == (3, 12)
        with torch.no_grad():
            assert model.sample(q, p, 4).shape == (3, 4, 7)
        d, g = model.mc_distance_and_grad(q, p, 4)
        assert d.shape == (3,) and g.shape == (3, 7) and d.dtype == dtype


@pytest.mark.parametrize("factory", FACTORIES, ids=IDS)
def test_every_parameter_gets_a_gradient(factory):
    model = factory()
    total_loss(model).backward()
    for name, prm in model.named_parameters():
        assert prm.grad is not None, name
        assert torch.all(torch.isfinite(prm.grad)), name
        assert prm.grad.abs().sum() > 0, name


@pytest.mark.parametrize("factory", FACTORIES, ids=IDS)
def test_train_and_eval_outputs_equal(factory):
    model = factory()
    model.train()
    a = model_output(model, 7, torch.float32)
    model.eval()
    b = model_output(model, 7, torch.float32)
    assert torch.equal(a, b)


@pytest.mark.parametrize("factory", FACTORIES, ids=IDS)
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_save_load_round_trip(factory, dtype, tmp_path):
    model = factory().to(dtype)
    path = tmp_path / "model.pt"
    model.save(path, extra={"epoch": 3, "note": "x", "loss": [1.0, 0.5]})
    loaded, extra = type(model).load_with_extra(path)
    assert extra == {"epoch": 3, "note": "x", "loss": [1.0, 0.5]}
    assert loaded.config == model.config
    assert next(loaded.parameters()).dtype == dtype
    assert torch.equal(model_output(model, 5, dtype), model_output(loaded, 5, dtype))


def test_load_rejects_other_class_version_and_files(tmp_path, monkeypatch):
    path = tmp_path / "cdf.pt"
    tiny_cdf().save(path)
    with pytest.raises(ValueError, match="holds a CDFNet, not a CDFlowNet"):
        CDFlowNet.load(path)
    monkeypatch.setattr(CDFNet, "format_version", 2)
    with pytest.raises(ValueError, match="format version 1"):
        CDFNet.load(path)
    other = tmp_path / "other.pt"
    torch.save({"a": torch.zeros(1)}, other)
    with pytest.raises(ValueError, match="not a"):
        CDFNet.load(other)
    with pytest.raises(ValueError, match="custom parts"):
        ConditionalCNF(CNFConfig(dim=2, context_dim=0), dynamics=LinearDynamics(torch.eye(2))).save(tmp_path / "c.pt")


def test_configs_are_json_and_presets_build():
    from cdflow_drake.models.serialization import config_from_dict, config_to_dict

    for cfg in (CDFConfig(), CDFConfig.paper(), CDFConfig.fast(), CDFlowConfig(), CDFlowConfig.fast(), CNFConfig()):
        assert config_from_dict(type(cfg), config_to_dict(cfg)) == cfg
    assert CDFNet(CDFConfig.paper()).n_parameters() == 733313  # Li et al.'s widths
    assert CDFlowNet(CDFlowConfig.fast()).flow.config.context_dim == 64


# -- gradients against finite differences -------------------------------------------------------------------------------
@pytest.mark.parametrize("factory", [tiny_cdf, tiny_cdflow], ids=IDS[:2])
@pytest.mark.parametrize("create_graph", [False, True])
def test_distance_grad_vs_central_differences(factory, create_graph):
    model = factory().double()
    q, p = random_queries(6, F64, seed=4)
    d, g = model.distance_and_grad(q, p, create_graph=create_graph)
    assert torch.allclose(d, model.distance(q, p), atol=1e-12)
    h = 1e-6
    fd = torch.zeros_like(q)
    for i in range(7):
        e = torch.zeros(7, dtype=F64)
        e[i] = h
        fd[:, i] = (model.distance(q + e, p) - model.distance(q - e, p)) / (2 * h)
    assert torch.allclose(g.detach(), fd, atol=1e-7, rtol=1e-6)


def test_min_distance_and_grad_is_the_minimum_pair():
    model = tiny_cdf().double()
    q, _ = random_queries(4, F64)
    _, pts = random_queries(30, F64, seed=9)
    d, g, idx = model.min_distance_and_grad(q, pts)
    d_all, g_all = model.distance_and_grad(q[:, None], pts[None])
    assert torch.allclose(d, d_all.min(1).values, atol=1e-12)
    assert torch.allclose(g, g_all[torch.arange(4), idx], atol=1e-12)


def test_min_distance_and_grad_takes_one_point_set_per_configuration():
    model = tiny_cdf().double()
    q, _ = random_queries(3, F64)
    sets = torch.stack([random_queries(5, F64, seed=s)[1] for s in (1, 2, 3)])  # (3, 5, 3)
    d, g, idx = model.min_distance_and_grad(q, sets)
    for b in range(3):
        db, gb, ib = model.min_distance_and_grad(q[b : b + 1], sets[b])
        assert torch.allclose(d[b], db[0], atol=1e-12) and torch.allclose(g[b], gb[0], atol=1e-12) and idx[b] == ib[0]
    with pytest.raises(ValueError, match=r"\(B=3, M, 3\)"):
        model.min_distance_and_grad(q, sets[:2])


# -- field losses --------------------------------------------------------------------------------------------------------
def test_hessian_estimators():
    model = tiny_cdf().double()
    q, p = random_queries(1, F64, seed=5)
    hess = torch.autograd.functional.hessian(lambda qq: model.distance(qq[None], p).sum(), q[0])
    ref = hess.square().sum()
    ones_ref = (hess @ torch.ones(7, dtype=F64)).square().sum()
    n = 4000
    qq = q.expand(n, 7).clone().requires_grad_(True)
    d = model.distance(qq, p.expand(n, 3))
    (g,) = torch.autograd.grad(d.sum(), qq, create_graph=True)
    assert hessian_frobenius_sq(g, qq, "exact")[0].item() == pytest.approx(ref.item(), rel=1e-9)
    assert hessian_frobenius_sq(g, qq, "ones")[0].item() == pytest.approx(ones_ref.item(), rel=1e-9)
    est = hessian_frobenius_sq(g, qq, "hutchinson", torch.Generator().manual_seed(0))
    se = est.std() / math.sqrt(n)
    assert abs(est.mean() - ref) < 4 * se
    with pytest.raises(ValueError):
        hessian_frobenius_sq(g, qq, "bogus")


def test_field_losses_zero_at_perfect_prediction():
    q = torch.randn(4, 7, dtype=F64, requires_grad=True)
    y_g = torch.nn.functional.normalize(torch.randn(4, 7, dtype=F64), dim=-1)
    d = (q * y_g).sum(-1)  # a linear field with unit gradient y_g
    (g,) = torch.autograd.grad(d.sum(), q, create_graph=True)
    t = field_losses(d, g, q, d.detach(), 0.3 * y_g)
    assert t["dist"].item() == pytest.approx(0.0)
    assert t["grad"].item() == pytest.approx(0.0, abs=1e-12)
    assert t["eik"].item() == pytest.approx(0.0, abs=1e-12)
    assert t["ten"].item() == pytest.approx(0.0, abs=1e-12)


def test_expectile_weight_penalises_over_estimates_only():
    q = torch.zeros(2, 7, dtype=F64, requires_grad=True)
    g = torch.ones(2, 7, dtype=F64)
    y = torch.tensor([0.0, 0.0], dtype=F64)
    over, under = torch.tensor([0.1, 0.1], dtype=F64), torch.tensor([-0.1, -0.1], dtype=F64)
    mse = field_losses(over, g, q, y, g, tension=None)["dist"].item()
    assert field_losses(over, g, q, y, g, tension=None, over_weight=5.0)["dist"].item() == pytest.approx(5 * mse)
    assert field_losses(under, g, q, y, g, tension=None, over_weight=5.0)["dist"].item() == pytest.approx(mse)


def test_cdf_loss_matches_li_formula():
    model = tiny_cdf().double()
    batch = random_batch(8, dtype=F64)
    terms = cdf_loss(model, batch, tension="ones")
    q = batch.q.clone().requires_grad_(True)
    d = model.distance(q, batch.p)
    (g,) = torch.autograd.grad(d, q, torch.ones_like(d), create_graph=True)
    (dd,) = torch.autograd.grad(g, q, torch.ones_like(g), create_graph=True)
    ref = (
        5.0 * ((d - batch.y_d) ** 2).mean()
        + 0.01 * (g.norm(dim=-1) - 1).abs().mean()
        + 0.01 * dd.square().sum(-1).mean()
        + 0.1 * (1 - torch.nn.functional.cosine_similarity(g, batch.y_g, dim=1, eps=1e-6)).mean()
    )
    assert set(terms) == {"dist", "grad", "eik", "ten", "total"}
    assert terms["total"].item() == pytest.approx(ref.item(), rel=1e-9)


# -- batch and targets ---------------------------------------------------------------------------------------------------
def test_expected_distance_and_grad_known_set():
    q = torch.zeros(2, 7, dtype=F64)
    e = torch.eye(7, dtype=F64)
    samples = torch.stack([torch.stack([e[0], -e[0], 2 * e[1]]), torch.stack([3 * e[2], e[3], e[3]])])
    mask = torch.tensor([[True, True, False], [True, True, False]])
    d, g = expected_distance_and_grad(q, samples, mask, torch.tensor([1.0, -1.0], dtype=F64))
    assert d.tolist() == pytest.approx([1.0, -2.0])
    assert torch.allclose(g[0], torch.zeros(7, dtype=F64))  # two opposite modes cancel
    assert torch.allclose(g[1], 0.5 * (e[2] + e[3]))  # inside: -mean unit(q - q') = mean unit(q' - q)
    d, _ = expected_distance_and_grad(q, samples, torch.zeros(2, 3, dtype=torch.bool))
    assert torch.all(torch.isnan(d))


def test_batch_sign_convention_and_validation():
    q = torch.zeros(2, 7)
    qp = torch.zeros(2, 1, 7)
    qp[:, 0, 0] = 0.5  # q' - q = +0.5 e1
    b = CDFlowBatch.from_samples(q, torch.ones(2, 3), qp, torch.tensor([1.0, -1.0]))
    assert b.y_d.tolist() == [0.5, -0.5]
    assert b.y_g[0, 0] == -1.0 and b.y_g[1, 0] == 1.0  # outside: away from q'; inside: towards q'
    assert len(b) == 2 and len(b[:1]) == 1
    b64 = random_batch(3).to(F64)
    assert b64.q.dtype == F64 and b64.mask.dtype == torch.bool
    with pytest.raises(ValueError, match="y_d"):
        CDFlowBatch(q, torch.ones(2, 3), torch.zeros(3), torch.zeros(2, 7))
    with pytest.raises(ValueError, match="mask"):
        CDFlowBatch(q, torch.ones(2, 3), torch.zeros(2), torch.zeros(2, 7), qp, torch.ones(2, 2, dtype=torch.bool))


# -- ODE integrator ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("method", "order"), [("euler", 1), ("midpoint", 2), ("rk4", 4)])
def test_odeint_order(method, order):
    y0 = (torch.ones(1, dtype=F64),)
    errs = [abs(odeint(lambda t, y: (-y[0],), y0, 0.0, 1.0, n, method)[0].item() - math.exp(-1)) for n in (10, 20)]
    assert math.log2(errs[0] / errs[1]) == pytest.approx(order, abs=0.2)
    back = odeint(lambda t, y: (-y[0],), (torch.full((1,), math.exp(-1), dtype=F64),), 1.0, 0.0, 50, "rk4")[0]
    assert back.item() == pytest.approx(1.0, abs=1e-8)


# -- CNF likelihood ------------------------------------------------------------------------------------------------------
class LinearDynamics(nn.Module):
    """h(z, t, c) = A z + W c: a flow with a closed-form Gaussian push-forward."""

    def __init__(self, a: torch.Tensor, w: torch.Tensor | None = None) -> None:
        super().__init__()
        self.a = nn.Parameter(a)
        self.w = nn.Parameter(w if w is not None else torch.zeros(a.shape[0], 0, dtype=a.dtype))

    def forward(self, z, t, c):
        return z @ self.a.T + c @ self.w.T


def test_cnf_linear_field_matches_analytic_density():
    g = torch.Generator().manual_seed(0)
    a = 0.4 * torch.randn(7, 7, generator=g, dtype=F64)
    w = torch.randn(7, 3, generator=g, dtype=F64)
    cnf = ConditionalCNF(CNFConfig(dim=7, context_dim=3, n_steps=32), dynamics=LinearDynamics(a, w))
    ea = torch.linalg.matrix_exp(a)
    m = torch.linalg.solve(a, ea - torch.eye(7, dtype=F64))  # int_0^1 e^{A (1 - s)} ds
    c = torch.randn(20, 3, generator=g, dtype=F64)
    z0 = torch.randn(20, 7, generator=g, dtype=F64)
    mean = c @ w.T @ m.T
    with torch.no_grad():
        x = cnf.transform(z0, c)
        assert torch.allclose(x, z0 @ ea.T + mean, atol=1e-6)  # RK4, 32 steps
        assert torch.allclose(cnf.inverse(x, c), z0, atol=1e-6)
        ref = torch.distributions.MultivariateNormal(mean, covariance_matrix=ea @ ea.T).log_prob(x)
        assert torch.allclose(cnf.log_prob(x, c, trace="exact"), ref, atol=1e-4)
        assert torch.allclose(cnf.log_prob(x, c, trace="exact"), ref, atol=1e-6)  # in fact to RK4 accuracy
        # sampling follows the same law
        xs = cnf.sample(c[:1], 20000, generator=g)[0]
    assert torch.allclose(xs.mean(0), mean[0], atol=0.05)
    assert torch.allclose(torch.cov(xs.T), ea @ ea.T, atol=0.1 * (ea @ ea.T).abs().max().item())


def test_exact_trace_matches_jacobian_and_hutchinson_in_expectation():
    cnf = ConditionalCNF(CNFConfig(dim=7, context_dim=4, hidden=(32, 32), n_steps=4)).double()
    z = torch.randn(3, 7, dtype=F64)
    c = torch.randn(3, 4, dtype=F64)
    _, tr = cnf._exact(z, 0.3, c, create_graph=False)
    for i in range(3):
        jac = torch.autograd.functional.jacobian(lambda zz, i=i: cnf.dynamics(zz[None], 0.3, c[i : i + 1])[0], z[i])
        assert tr[i].item() == pytest.approx(jac.trace().item(), rel=1e-10)
    n = 4000
    x = torch.randn(1, 7, dtype=F64).expand(n, 7)
    cc = c[:1].expand(n, 4)
    with torch.no_grad():
        exact = cnf.log_prob(x[:1], cc[:1], trace="exact")
        hutch = cnf.log_prob(x, cc, trace="hutchinson", generator=torch.Generator().manual_seed(1))
    se = hutch.std() / math.sqrt(n)
    assert hutch.std() > 0  # it is an estimate
    assert abs(hutch.mean() - exact[0]) < 4 * se + 1e-9


def test_cnf_trains_by_nll_to_gaussian_mixture_entropy():
    """2-D mixture of two Gaussians: the NLL objective reaches the true entropy within a few hundredths."""
    means = torch.tensor([[-1.0, 0.0], [1.0, 0.0]])
    std = 0.4
    g = torch.Generator().manual_seed(1)

    def sample(n: int) -> torch.Tensor:
        return means[torch.randint(0, 2, (n,), generator=g)] + std * torch.randn(n, 2, generator=g)

    def true_log_prob(x: torch.Tensor) -> torch.Tensor:
        lp = -0.5 * ((x[:, None] - means[None]) ** 2).sum(-1) / std**2 - 2 * math.log(std) - math.log(2 * math.pi)
        return torch.logsumexp(lp + math.log(0.5), dim=1)

    x_val = sample(2000)
    entropy = -true_log_prob(sample(20000)).mean().item()  # ~1.687 nats
    cnf = ConditionalCNF(CNFConfig(dim=2, context_dim=0, hidden=(32, 32), time_freqs=1, n_steps=3))
    with torch.no_grad():
        nll0 = -cnf.log_prob(x_val).mean().item()
    iters = 120
    opt = torch.optim.Adam(cnf.parameters(), lr=2e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters)
    for _ in range(iters):
        loss = -cnf.log_prob(sample(256)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        nll = -cnf.log_prob(x_val).mean().item()
        nll_fine = -cnf.log_prob(x_val, n_steps=32).mean().item()  # the density, not a discretisation artefact
    assert nll0 > entropy + 0.5
    assert nll < entropy + 0.06 and nll_fine < entropy + 0.06
    assert nll_fine > entropy - 0.05  # a valid density cannot beat the entropy (up to sampling error)


def test_flow_matching_loss_decreases():
    cnf = ConditionalCNF(CNFConfig(dim=2, context_dim=1, hidden=(32, 32), n_steps=4))
    g = torch.Generator().manual_seed(2)
    c = torch.randn(512, 1, generator=g)
    x1 = c * torch.tensor([1.0, -1.0]) + 0.1 * torch.randn(512, 2, generator=g)
    opt = torch.optim.Adam(cnf.parameters(), lr=1e-2)
    losses = []
    for _ in range(150):
        loss = cnf.flow_matching_loss(x1, c, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-20:]) / 20 < 0.6 * sum(losses[:5]) / 5
    with torch.no_grad():  # samples follow the context
        xs = cnf.sample(torch.tensor([[1.5]]), 500, generator=g)[0]
    assert torch.allclose(xs.mean(0), torch.tensor([1.5, -1.5]), atol=0.25)


# -- CDFlow: losses and Monte-Carlo mode ----------------------------------------------------------------------------------
def test_cdflow_losses_terms_and_nll_averaging():
    net = tiny_cdflow().double()
    batch = random_batch(5, s=4, dtype=F64)
    batch.mask[2] = False  # a query without samples: excluded from the NLL, kept in the field terms
    w = LossWeights(nll=0.5, dist=2.0, grad=0.3, eik=0.2, ten=0.1)
    terms = net.losses(batch, w, tension="exact")
    assert set(terms) == {"nll", "dist", "grad", "eik", "ten", "total"}
    ref_total = sum(getattr(w, k) * terms[k] for k in ("nll", "dist", "grad", "eik", "ten"))
    assert terms["total"].item() == pytest.approx(ref_total.item(), rel=1e-12)
    with torch.no_grad():  # L_NLL = mean over queries with samples of -mean_s log p(q'_s | q, p)
        per_query = []
        for b in range(5):
            valid = batch.mask[b]
            if valid.any():
                qs = batch.samples[b][valid]
                lp = net.log_prob(qs, batch.q[b].expand_as(qs), batch.p[b].expand(len(qs), 3))
                per_query.append(-lp.mean())
    assert terms["nll"].item() == pytest.approx(torch.stack(per_query).mean().item(), rel=1e-9)


def test_cdflow_loss_options():
    net = tiny_cdflow()
    batch = random_batch(4, s=6)
    t = net.losses(batch, flow_objective="fm", max_samples=2, sample_noise=0.01, trace="hutchinson")
    assert "fm" in t and "nll" not in t and torch.isfinite(t["total"])
    t = net.losses(batch, max_samples=2, trace="hutchinson")
    assert torch.isfinite(t["nll"])
    head_only = LossWeights(nll=0.0)
    no_samples = CDFlowBatch(batch.q, batch.p, batch.y_d, batch.y_g)
    assert "nll" not in net.losses(no_samples, head_only)
    with pytest.raises(ValueError, match="samples"):
        net.losses(no_samples)


class Attract(nn.Module):
    """h(z, t, c) = k (b - z): every flow sample ends at ~b (e^-k of the noise remains)."""

    def __init__(self, b: torch.Tensor, k: float = 20.0) -> None:
        super().__init__()
        self.b, self.k = b, k

    def forward(self, z, t, c):
        return self.k * (self.b - z)


def test_mc_distance_and_grad_known_samples(monkeypatch):
    net = tiny_cdflow(cnf_n_steps=40).double()
    q, p = random_queries(3, F64)
    b = torch.tensor([0.3, -0.4, 0.0, 0.0, 0.0, 0.0, 1.2], dtype=F64)
    net.flow.dynamics = Attract(b)
    sign = torch.tensor([1.0, -1.0, 1.0], dtype=F64)
    d, g = net.mc_distance_and_grad(q, p, 16, sign=sign)
    assert torch.allclose(d, sign * b.norm(), atol=1e-6)  # E||q - q'|| = ||u|| = ||b||
    assert torch.allclose(g, -sign[:, None] * b / b.norm(), atol=1e-6)  # E[(q - q') / ||q - q'||] = -b / ||b||
    d2, g2, qs = net.mc_distance_and_grad(q, p, 16, sign=sign, return_samples=True)
    assert qs.shape == (3, 16, 7) and torch.allclose(qs, q[:, None] + b, atol=1e-6)  # q' = q + u
    assert torch.allclose(d2, d) and torch.allclose(g2, g)
    d_head = net.distance(q, p)
    d, _ = net.mc_distance_and_grad(q, p, 4)  # default sign: the head's
    assert torch.equal(torch.sign(d), torch.where(d_head < 0, -1.0, 1.0).to(F64))

    # an explicit two-mode sample set: the expectations are the sample means
    e = torch.eye(7, dtype=F64)
    fixed = torch.stack([q + 0.5 * e[0], q - 0.5 * e[0], q + 1.0 * e[1], q + 1.0 * e[1]], dim=1)  # (3, 4, 7)
    monkeypatch.setattr(net, "sample", lambda qq, pp, n, generator=None: fixed)
    d, g = net.mc_distance_and_grad(q, p, 4, sign=torch.ones(3, dtype=F64))
    assert torch.allclose(d, torch.full((3,), 0.75, dtype=F64))
    assert torch.allclose(g, (-0.5 * e[1]).expand(3, 7))


def test_mc_min_distance_and_grad_uses_the_head_argmin():
    net = tiny_cdflow(cnf_n_steps=40).double()
    b = torch.tensor([0.0, 0.5, 0.0, 0.0, -0.5, 0.0, 0.0], dtype=F64)
    net.flow.dynamics = Attract(b)
    q, _ = random_queries(3, F64)
    _, pts = random_queries(20, F64, seed=7)
    d, g, idx = net.mc_min_distance_and_grad(q, pts, 8)
    d_head, _, idx_head = net.min_distance_and_grad(q, pts)
    assert torch.equal(idx, idx_head)
    sign = torch.where(d_head < 0, -1.0, 1.0).to(F64)
    assert torch.allclose(d, sign * b.norm(), atol=1e-6)
    assert torch.allclose(g, -sign[:, None] * b / b.norm(), atol=1e-6)
