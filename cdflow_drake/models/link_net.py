"""Per-link-group fields: one value per group of links moved by the same joints, ``C = min_k c_k``.

Link group ``k`` (``sampling.core.link_groups``: panda_link1, ..., panda_link6, then link7 + hand + fingers)
moves with ``q_1..q_k`` only, so its configuration-space distance ``c_k(q, p)`` is exactly invariant to
``q_{k+1..7}``. Head ``k`` sees the raw features ``[q1rel, q2..q7, r, z]`` with ``q_{k+1..7}`` set to zero
before the positional encoding, so that invariance holds by construction, and the scene field is
``min_k c_k`` (exact outside the robot: the distance to a union is the minimum of the distances).

The seven heads are one stack of grouped linear layers (weights (G, in, out), one batched matrix product
per layer for all groups). Shapes: q (..., 7) rad, p (..., 3) m (broadcast); per-group values (..., G) rad.

:class:`LinkCDFNet` is the CDF baseline in this form; :class:`LinkCDFlowNet` adds the paper's conditional
flow over ``u = q' - q``, conditioned on the heads' last hidden features (detached: the flow reads the
shared features but its loss does not move them, so the distance fit is not traded against the likelihood).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .cnf import CNFConfig, ConditionalCNF
from .encoding import Q1REL, PositionalEncoding, encode_inputs
from .mlp import Activation
from .serialization import Savable
from .targets import expected_distance_and_grad

N_GROUPS = 7


@dataclass(frozen=True)
class LinkFieldConfig:
    """Architecture of :class:`LinkCDFNet` / :class:`LinkCDFlowNet`.

    Attributes:
        n_freqs: positional-encoding bands of the raw features.
        hidden: widths of every group's head.
        frames: head k reads the point in link k's body frame, ``p_L = X_k(q)^-1 p`` (forward kinematics of
            ``q_1..q_k``; link7's frame for group 7, whose hand and fingers are welded to it), and ``q_2..q_k``,
            instead of ``[q1rel, q2..qk, r, z]``: near the zero set ``c_k ~ s_k(p_L) / |grad_q s_k|``, a function
            of these inputs that an MLP fits far more easily.
        activation, softplus_beta: head activation (smooth, for the eikonal term and Hessians).
        cnf_*: the flow (LinkCDFlowNet only): context width, dynamics widths, integrator.
    """

    n_freqs: int = 4
    hidden: tuple[int, ...] = (64, 64, 64)
    frames: bool = False  # inputs: the point in the group's link frame and q2..qk (True) or [q1rel, q2..qk, r, z]
    activation: str = "silu"
    softplus_beta: float = 100.0
    context_dim: int = 64
    cnf_hidden: tuple[int, ...] = (128, 128, 128)
    cnf_activation: str = "silu"
    cnf_time_freqs: int = 2
    cnf_n_steps: int = 8
    cnf_method: str = "rk4"
    cnf_trace: str = "exact"


class GroupedLinear(nn.Module):
    """G independent linear maps applied at once: (G, N, in) -> (G, N, out)."""

    def __init__(self, groups: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(groups, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(groups, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


FRAME_LINKS = tuple(f"panda_link{k}" for k in range(1, N_GROUPS + 1))
"""The body frame each group's head reads the point in (``frames`` mode)."""


def frame_masks(n_groups: int = N_GROUPS) -> Tensor:
    """(G, 9) float: ``[p_L (3), q2..q7]`` features of group ``k``: the point always, q2..qk."""
    m = torch.zeros(n_groups, 9)
    for k in range(1, n_groups + 1):
        m[k - 1, :3] = 1.0
        m[k - 1, 3 : 3 + k - 1] = 1.0
    return m


def frame_fk(dtype: torch.dtype):
    """(TorchPanda, link indices of ``FRAME_LINKS``) for the frames mode (a cached robot per dtype)."""
    from ..torch_robot import default_panda

    robot = default_panda(dtype)
    return robot, [robot.link_names.index(n) for n in FRAME_LINKS]


def group_masks(n_groups: int = N_GROUPS) -> Tensor:
    """(G, 9) float: 1 on the raw features group ``k`` (1-based) depends on (q1..qk, r, z), 0 on the rest."""
    m = torch.zeros(n_groups, 9)
    for k in range(1, n_groups + 1):
        m[k - 1, :k] = 1.0
        m[k - 1, 7:] = 1.0
    return m


class LinkCDFNet(Savable):
    """Per-group signed distances ``c_k(q, p)`` and the field ``min_k c_k`` (see the module docstring)."""

    config_class = LinkFieldConfig
    format_version = 1
    per_link = True

    def __init__(self, config: LinkFieldConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or LinkFieldConfig()
        periodic = () if config.frames else (Q1REL,)
        self.pe = PositionalEncoding(9, n_freqs=config.n_freqs, include_input=True, periodic=periodic)
        self.register_buffer("mask", frame_masks() if config.frames else group_masks(), persistent=False)
        widths = [self.pe.out_features, *config.hidden, 1]
        self.layers = nn.ModuleList(GroupedLinear(N_GROUPS, a, b) for a, b in itertools.pairwise(widths))
        self.act = Activation(config.activation, config.softplus_beta)

    # -- forward -----------------------------------------------------------------------------------------------
    def _features(self, x: Tensor, groups: Tensor | None = None) -> Tensor:
        """Raw features (N, 9) -> encoded per group (G, N, E), or (N, E) for one group per row (``groups`` (N,))."""
        if groups is None:
            return self.pe(x[None] * self.mask.to(x.dtype)[:, None, :])
        return self.pe(x * self.mask.to(x.dtype)[groups])

    def _run(self, h: Tensor, keep: bool = False):
        """Layers on (G, N, E); returns the output (G, N) and, with ``keep``, the pre-activations and last hidden."""
        pre = []
        n = len(self.layers)
        for i, lin in enumerate(self.layers):
            a = lin(h)
            if keep:
                pre.append(a)
            h = self.act(a) if i < n - 1 else a
            if i == n - 2:
                last = h
        out = h.squeeze(-1)
        return (out, pre, last) if keep else out

    # -- frames mode: raw features per group from forward kinematics, gradients by autograd ---------------------
    def frame_features(self, q: Tensor, p: Tensor, groups: Tensor | None = None) -> Tensor:
        """Raw ``[p_L, q2..q7]`` features, masked: q (N, 7), p (N, 3) -> (G, N, 9), or (N, 9) for one group per
        row (``groups`` (N,) 0-based). Differentiable w.r.t. q (through the forward kinematics)."""
        robot, links = frame_fk(q.dtype)
        X = robot.fk(q)[:, links]  # (N, G, 4, 4)
        R, t = X[..., :3, :3], X[..., :3, 3]
        if groups is not None:
            rows = torch.arange(len(q))
            R, t = R[rows, groups], t[rows, groups]
            pL = torch.einsum("nji,nj->ni", R, p.to(q.dtype) - t)
            return torch.cat([pL, q[:, 1:]], -1) * self.mask.to(q.dtype)[groups]
        pL = torch.einsum("ngji,ngj->gni", R, p.to(q.dtype)[:, None, :] - t)
        raw = torch.cat([pL, q[None, :, 1:].expand(N_GROUPS, -1, -1)], -1)
        return raw * self.mask.to(q.dtype)[:, None, :]

    def _frame_values(self, q: Tensor, p: Tensor) -> Tensor:
        """(G, N) per-group values of rows q (N, 7), p (N, 3)."""
        return self._run(self.pe(self.frame_features(q, p)))

    def _frame_value_and_grad(self, q: Tensor, p: Tensor, reduce) -> tuple[Tensor, Tensor]:
        """``reduce(values (G, N)) -> (B,)`` and its gradient w.r.t. ``q`` (autograd), for rows q (N, 7), p (N, 3)."""
        with torch.enable_grad():
            qq = q.detach().requires_grad_(True)
            v = reduce(self._frame_values(qq, p))
            (g,) = torch.autograd.grad(v.sum(), qq)
        return v.detach(), g

    def link_distances(self, q: Tensor, p: Tensor) -> Tensor:
        """Per-group signed distances c_k, (..., G) rad."""
        if self.config.frames:
            shape = torch.broadcast_shapes(q.shape[:-1], p.shape[:-1])
            qf, pf = q.expand(*shape, 7).reshape(-1, 7), p.expand(*shape, 3).reshape(-1, 3)
            return self._frame_values(qf, pf).t().reshape(*shape, N_GROUPS)
        x = encode_inputs(q, p)
        shape = x.shape[:-1]
        d = self._run(self._features(x.reshape(-1, 9)))  # (G, N)
        return d.t().reshape(*shape, N_GROUPS)

    def distance(self, q: Tensor, p: Tensor) -> Tensor:
        """``min_k c_k(q, p)``, (...,) rad."""
        return self.link_distances(q, p).min(dim=-1).values

    def forward(self, q: Tensor, p: Tensor) -> Tensor:
        return self.distance(q, p)

    def group_distance(self, q: Tensor, p: Tensor, groups: Tensor) -> Tensor:
        """c_k for one group per row: q (N, 7), p (N, 3), groups (N,) long 0-based -> (N,), autograd-able.

        Rows are grouped and each group's head runs on its own rows (the training path).
        """
        if self.config.frames:
            feats = self.pe(self.frame_features(q, p, groups))
        else:
            feats = self._features(encode_inputs(q, p), groups)
        out = feats.new_empty(feats.shape[0])
        n = len(self.layers)
        for k in torch.unique(groups).tolist():
            rows = torch.nonzero(groups == k).squeeze(1)
            h = feats[rows]
            for i, lin in enumerate(self.layers):
                h = torch.addmm(lin.bias[k], h, lin.weight[k])
                if i < n - 1:
                    h = self.act(h)
            out = out.index_put((rows,), h.squeeze(-1))
        return out

    # -- value and gradient ------------------------------------------------------------------------------------
    def _grad_rows(self, x: Tensor, k: Tensor) -> Tensor:
        """d c_k / d(raw features) for rows x (R, 9) with group k (R,) (0-based): forward and reverse, no autograd."""
        out = torch.zeros_like(x)
        n = len(self.layers)
        for grp in torch.unique(k).tolist():
            rows = torch.nonzero(k == grp).squeeze(1)
            m = self.mask.to(x.dtype)[grp]
            xr = x[rows] * m
            h = self.pe(xr)
            ds = []
            for lin in self.layers[:-1]:
                h, da = self.act.value_and_derivative(torch.addmm(lin.bias[grp], h, lin.weight[grp]))
                ds.append(da)
            g = self.layers[n - 1].weight[grp].t().expand(len(rows), -1)  # (R, H)
            for i in range(n - 2, -1, -1):
                g = (g * ds[i]) @ self.layers[i].weight[grp].t()
            out[rows] = self.pe.vjp(xr, g) * m
        return out

    @torch.no_grad()
    def distance_and_grad(self, q: Tensor, p: Tensor, create_graph: bool = False) -> tuple[Tensor, Tensor]:
        """(min_k c_k (...,), its gradient w.r.t. q (..., 7)) (the minimising group's)."""
        if create_graph:
            raise ValueError("use group_distance with autograd for a differentiable gradient")
        if self.config.frames:
            shape = torch.broadcast_shapes(q.shape[:-1], p.shape[:-1])
            qf, pf = q.expand(*shape, 7).reshape(-1, 7), p.expand(*shape, 3).reshape(-1, 3)
            v, g = self._frame_value_and_grad(qf, pf, lambda d: d.min(dim=0).values)
            return v.reshape(shape), g.reshape(*shape, 7)
        x = encode_inputs(q, p)
        shape = x.shape[:-1]
        x = x.reshape(-1, 9)
        d = self._run(self._features(x))  # (G, N)
        val, k = d.min(dim=0)
        g = self._grad_rows(x, k)[:, :7]
        return val.reshape(shape), g.reshape(*shape, 7)

    @torch.no_grad()
    def link_distances_and_grads(self, q: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Per group, the scene minimum over the points and its gradient.

        Args:
            q: (B, 7) rad. points: (M, 3) shared or (B, M, 3) per configuration.

        Returns:
            c_k (B, G) rad, d c_k / d q (B, G, 7), index of each group's minimising point (B, G).
        """
        B = q.shape[0]
        pts = points[None].expand(B, -1, -1) if points.ndim == 2 else points
        M = pts.shape[1]
        if self.config.frames:
            qf, pf = q[:, None, :].expand(B, M, 7).reshape(-1, 7), pts.reshape(-1, 3)
            vals, grads = [], []
            for k in range(N_GROUPS):
                v, g = self._frame_value_and_grad(qf, pf, lambda d, k=k: d[k].reshape(B, M).min(dim=1).values)
                vals.append(v)
                grads.append(g.reshape(B, M, 7).sum(1))
            d = self._frame_values(qf, pf).reshape(N_GROUPS, B, M)
            return torch.stack(vals, 1), torch.stack(grads, 1), d.min(dim=2).indices.t()
        x = encode_inputs(q[:, None, :], pts.to(q.dtype)).reshape(-1, 9)  # (B M, 9)
        d = self._run(self._features(x)).reshape(N_GROUPS, B, M)
        val, idx = d.min(dim=2)  # (G, B)
        rows = (torch.arange(B)[None, :] * M + idx).reshape(-1)
        k = torch.arange(N_GROUPS).repeat_interleave(B)
        g = self._grad_rows(x[rows], k)[:, :7].reshape(N_GROUPS, B, 7)
        return val.t(), g.transpose(0, 1), idx.t()

    @torch.no_grad()
    def group_min_and_grad(self, q: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """Each group's scene minimum over its own candidate points.

        Args:
            q: (B, 7) rad. points: (G, B, K, 3) m, group k's candidates for each configuration.

        Returns:
            c_k (B, G) rad and d c_k / d q (B, G, 7).
        """
        G, B, K, _ = points.shape
        if G != N_GROUPS or points.shape[1] != q.shape[0]:
            raise ValueError(f"points must be ({N_GROUPS}, B={q.shape[0]}, K, 3), got {tuple(points.shape)}")
        if self.config.frames:
            qf = q[:, None, :].expand(B, K, 7).reshape(-1, 7)
            vals, grads = [], []
            for k in range(G):
                v, g = self._frame_value_and_grad(qf, points[k].reshape(-1, 3),
                                                  lambda d, k=k: d[k].reshape(B, K).min(dim=1).values)
                vals.append(v)
                grads.append(g.reshape(B, K, 7).sum(1))
            return torch.stack(vals, 1), torch.stack(grads, 1)
        vals = q.new_empty(B, G)
        grads = q.new_empty(B, G, 7)
        n = len(self.layers)
        for k in range(G):
            x = encode_inputs(q[:, None, :], points[k].to(q.dtype)).reshape(-1, 9)
            h = self._features(x, torch.full((len(x),), k, dtype=torch.long))
            for i, lin in enumerate(self.layers):
                h = torch.addmm(lin.bias[k], h, lin.weight[k])
                if i < n - 1:
                    h = self.act(h)
            v, j = h.reshape(B, K).min(dim=1)
            vals[:, k] = v
            grads[:, k] = self._grad_rows(x[torch.arange(B) * K + j], torch.full((B,), k, dtype=torch.long))[:, :7]
        return vals, grads

    @torch.no_grad()
    def min_distance_and_grad(self, q: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``C(q) = min_k min_p c_k(q, p)`` and its gradient; (B,), (B, 7), index of the minimising point (B,)."""
        if points.ndim not in (2, 3) or points.shape[-1] != 3 or (points.ndim == 3 and points.shape[0] != q.shape[0]):
            raise ValueError(f"points must be (M, 3) or (B={q.shape[0]}, M, 3), got {tuple(points.shape)}")
        B = q.shape[0]
        pts = points[None].expand(B, -1, -1) if points.ndim == 2 else points
        M = pts.shape[1]
        if self.config.frames:
            qf, pf = q[:, None, :].expand(B, M, 7).reshape(-1, 7), pts.reshape(-1, 3)
            v, g = self._frame_value_and_grad(
                qf, pf, lambda d: d.reshape(N_GROUPS, B, M).permute(1, 0, 2).reshape(B, -1).min(dim=1).values)
            j = self._frame_values(qf, pf).reshape(N_GROUPS, B, M).permute(1, 0, 2).reshape(B, -1).argmin(dim=1)
            return v, g.reshape(B, M, 7).sum(1), j % M
        x = encode_inputs(q[:, None, :], pts.to(q.dtype)).reshape(-1, 9)
        d = self._run(self._features(x)).reshape(N_GROUPS, B, M)
        flat = d.permute(1, 0, 2).reshape(B, -1)  # (B, G M)
        val, j = flat.min(dim=1)
        k, idx = j // M, j % M
        g = self._grad_rows(x[torch.arange(B) * M + idx], k)[:, :7]
        return val, g, idx

    # -- training ----------------------------------------------------------------------------------------------
    def field_losses(self, batch: dict[str, Tensor], weights: LinkLossWeights) -> dict[str, Tensor]:
        """Interval, gradient and eikonal terms on a batch of :mod:`sampling.zero_set` pairs (see :func:`link_losses`)."""
        return link_losses(self, batch, weights)


@dataclass(frozen=True)
class LinkLossWeights:
    """Weights of the per-link losses.

    ``dist``: interval hinge ``over * relu(d - hi)^2 + relu(lo - d)^2`` (the exact rows have ``lo = hi``;
    ``over > 1`` makes over-estimates, which let a planner into collision, dearer). ``grad``: 1 - cosine to
    the projection direction (exact rows). ``eik``: | ||grad|| - 1 | (exact rows). ``flow``: the flow term.
    """

    dist: float = 10.0
    over: float = 4.0
    grad: float = 0.05
    eik: float = 0.02
    flow: float = 1.0


def link_losses(net: LinkCDFNet, batch: dict[str, Tensor], w: LinkLossWeights) -> dict[str, Tensor]:
    """Batch means of the interval, gradient and eikonal terms; ``batch`` holds ``q, p, group (1..7), lo, hi,
    exact, y_g`` tensors (:func:`sampling.zero_set.make_pairs`)."""
    q = batch["q"].detach().requires_grad_(True)
    d = net.group_distance(q, batch["p"], batch["group"].long() - 1)
    (g,) = torch.autograd.grad(d.sum(), q, create_graph=True)
    over = F.relu(d - batch["hi"])
    under = F.relu(batch["lo"] - d)
    terms = {"dist": (w.over * over.square() + under.square()).mean()}
    ex = batch["exact"]
    if ex.any():
        terms["grad"] = (1.0 - F.cosine_similarity(g[ex], batch["y_g"][ex], dim=-1, eps=1e-8)).mean()
        terms["eik"] = (g[ex].norm(dim=-1) - 1.0).abs().mean()
    terms["total"] = sum(getattr(w, k) * v for k, v in terms.items())
    return terms


class LinkCDFlowNet(LinkCDFNet):
    """:class:`LinkCDFNet` plus the paper's conditional CNF over ``u = q' - q`` (Monte-Carlo mode)."""

    def __init__(self, config: LinkFieldConfig | None = None) -> None:
        super().__init__(config)
        cfg = self.config
        self.context_proj = nn.Linear(N_GROUPS * cfg.hidden[-1], cfg.context_dim)
        self.flow = ConditionalCNF(CNFConfig(
            dim=7, context_dim=cfg.context_dim, hidden=cfg.cnf_hidden, activation=cfg.cnf_activation,
            time_freqs=cfg.cnf_time_freqs, n_steps=cfg.cnf_n_steps, method=cfg.cnf_method, trace=cfg.cnf_trace))

    def context(self, q: Tensor, p: Tensor) -> Tensor:
        """Flow context from the heads' last hidden features (detached), (B, C)."""
        if self.config.frames:
            enc = self.pe(self.frame_features(q.reshape(-1, 7), p.reshape(-1, 3)))
        else:
            enc = self._features(encode_inputs(q, p).reshape(-1, 9))
        _, _, last = self._run(enc, keep=True)  # last (G, N, H)
        feats = last.detach().permute(1, 0, 2).reshape(enc.shape[1], -1)
        return F.silu(self.context_proj(feats))

    def log_prob(self, q_prime: Tensor, q: Tensor, p: Tensor, **kwargs) -> Tensor:
        """log p(q' | q, p): (B, 7), (B, 7), (B, 3) -> (B,)."""
        return self.flow.log_prob(q_prime - q, self.context(q, p), **kwargs)

    def sample(self, q: Tensor, p: Tensor, n_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """Collision configurations q' = q + u, (B, n, 7)."""
        return q[:, None, :] + self.flow.sample(self.context(q, p), n_samples, generator=generator)

    @torch.no_grad()
    def mc_distance_and_grad(self, q, p, n_samples: int = 64, generator=None, sign=None, return_samples=False):
        """The paper's Monte-Carlo mode: ``sign * E||u||``, ``sign * E[-u / ||u||]`` over flow samples (sign from the
        heads); with ``return_samples`` also the samples (B, n, 7)."""
        if sign is None:
            sign = torch.where(self.distance(q, p) < 0, -1.0, 1.0).to(q.dtype)
        qs = self.sample(q, p, n_samples, generator)
        d, g = expected_distance_and_grad(q, qs, None, sign)
        return (d, g, qs) if return_samples else (d, g)

    def _flow_rows(self, batch: dict[str, Tensor], noise: float, generator) -> tuple[Tensor, Tensor]:
        """(displacements ``q' - q`` (+ Gaussian ``noise`` rad), flow context) of the batch's exact rows."""
        ex = batch["exact"]
        q, p = batch["q"][ex], batch["p"][ex]
        u = batch["qp"][ex] - q
        if noise:
            u = u + noise * torch.randn(u.shape, dtype=u.dtype, generator=generator)
        return u, self.context(q, p)

    def flow_loss(self, batch: dict[str, Tensor], noise: float = 0.01, generator=None) -> Tensor:
        """Flow matching on the exact rows' displacements ``q' - q`` (plus Gaussian ``noise`` rad)."""
        u, c = self._flow_rows(batch, noise, generator)
        return self.flow.flow_matching_loss(u, c, generator=generator)

    def nll(self, batch: dict[str, Tensor], noise: float = 0.01, generator=None) -> Tensor:
        """The paper's L_NLL (change of variables) on the exact rows."""
        u, c = self._flow_rows(batch, noise, generator)
        return -self.flow.log_prob(u, c, trace="hutchinson", generator=generator).mean()
