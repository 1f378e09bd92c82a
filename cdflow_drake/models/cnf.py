"""Conditional continuous normalizing flow (Neural ODE ``dz/dt = h(z, t, c)``) with exact or Hutchinson traces.

Convention: ``z(0) ~ N(0, I)`` (base) and ``x = z(1)`` (data). Log-likelihood by the instantaneous change of
variables, integrated backwards from ``x`` at ``t = 1``:

    log p(x | c) = log N(z(0); 0, I) - int_0^1 tr(dh/dz)(z(t), t, c) dt.

Both directions use the same fixed-step integrator (RK4 by default), so ``sample`` and ``log_prob`` describe the
same (discretised) flow up to the integrator's error. In CDFlow the data ``x`` is the displacement
``u = q' - q`` of a zero-level configuration from the query (see ``cdflow.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .mlp import MLP
from .ode import odeint
from .serialization import Savable

TRACES = ("exact", "hutchinson")


@dataclass(frozen=True)
class CNFConfig:
    """Architecture and integration settings of :class:`ConditionalCNF`.

    Attributes:
        dim: D, the data dimension (7 for the Panda).
        context_dim: C, width of the conditioning vector (0: unconditional).
        hidden: dynamics MLP widths (paper: 4 x 1024 ReLU, see :meth:`paper`).
        activation: dynamics activation.
        time_freqs: K, time features ``[t, sin(k pi t), cos(k pi t)]``, k = 1..K.
        n_steps: integrator steps over t in [0, 1].
        method: ``rk4``, ``midpoint`` or ``euler``.
        trace: default trace of ``dh/dz`` in ``log_prob``: ``exact`` (D products, batched) or ``hutchinson``
            (one Gaussian probe per trajectory, unbiased).
    """

    dim: int = 7
    context_dim: int = 128
    hidden: tuple[int, ...] = (256, 256, 256, 256)
    activation: str = "silu"
    time_freqs: int = 2
    n_steps: int = 8
    method: str = "rk4"
    trace: str = "exact"

    @classmethod
    def paper(cls, context_dim: int = 128) -> CNFConfig:
        return cls(context_dim=context_dim, hidden=(1024, 1024, 1024, 1024), activation="relu")


class TimeEmbedding(nn.Module):
    """``t -> [t, sin(k pi t), cos(k pi t)]_{k=1..K}``; (N, 1) -> (N, 1 + 2K)."""

    def __init__(self, n_freqs: int) -> None:
        super().__init__()
        self.register_buffer("k", math.pi * torch.arange(1, n_freqs + 1, dtype=torch.float64), persistent=False)
        self.out_features = 1 + 2 * n_freqs

    def forward(self, t: Tensor) -> Tensor:
        kt = t * self.k.to(t.dtype)
        return torch.cat([t, torch.sin(kt), torch.cos(kt)], dim=-1)


class MLPDynamics(nn.Module):
    """``h(z, t, c) = MLP([z, emb(t), c])``.

    Shapes: z (N, D), t float or (N,) or (N, 1), c (N, C) -> (N, D). The last layer starts at 0.1x its default
    scale so the untrained flow is close to the identity (every parameter still receives gradients).
    """

    def __init__(
        self, dim: int, context_dim: int, hidden: tuple[int, ...], activation: str = "silu", time_freqs: int = 2
    ) -> None:
        super().__init__()
        self.time = TimeEmbedding(time_freqs)
        self.net = MLP(dim + self.time.out_features + context_dim, dim, hidden, activation)
        with torch.no_grad():
            self.net.linears[-1].weight.mul_(0.1)
            self.net.linears[-1].bias.mul_(0.1)

    def forward(self, z: Tensor, t: float | Tensor, c: Tensor) -> Tensor:
        t = torch.as_tensor(t, dtype=z.dtype, device=z.device)
        t = t.reshape(-1, 1).expand(z.shape[0], 1)
        return self.net(torch.cat([z, self.time(t), c], dim=-1))


class ConditionalCNF(Savable):
    """Conditional CNF over R^D.

    Args:
        config: architecture/integration settings.
        dynamics: optional custom ``h(z, t, c)`` module (tests, analytic flows); such a model cannot be saved.
    """

    config_class = CNFConfig
    format_version = 1

    def __init__(self, config: CNFConfig | None = None, dynamics: nn.Module | None = None) -> None:
        super().__init__()
        self.config = config = config or CNFConfig()
        if config.trace not in TRACES:
            raise ValueError(f"unknown trace {config.trace!r}; choose one of {TRACES}")
        self._custom = dynamics is not None
        self.dynamics = dynamics or MLPDynamics(
            config.dim, config.context_dim, config.hidden, config.activation, config.time_freqs
        )

    def saveable(self) -> bool:
        return not self._custom

    # -- helpers ---------------------------------------------------------------------------------------------------
    def _context(self, context: Tensor | None, n: int, like: Tensor) -> Tensor:
        if context is None:
            if self.config.context_dim:
                raise ValueError(f"this flow needs a context of width {self.config.context_dim}")
            return like.new_zeros(n, 0)
        if context.shape != (n, self.config.context_dim):
            raise ValueError(f"context must be ({n}, {self.config.context_dim}), got {tuple(context.shape)}")
        return context

    def base_log_prob(self, z: Tensor) -> Tensor:
        """log N(z; 0, I), (N, D) -> (N,)."""
        return -0.5 * (z.square().sum(-1) + z.shape[-1] * math.log(2.0 * math.pi))

    def _exact(self, z: Tensor, t: float, c: Tensor, create_graph: bool) -> tuple[Tensor, Tensor]:
        """h and tr(dh/dz) exactly: one pass on D stacked copies, one backward with basis vectors."""
        n, d = z.shape
        zr = z.repeat(d, 1) if create_graph else z.detach().repeat(d, 1)
        if not zr.requires_grad:
            zr.requires_grad_(True)
        hr = self.dynamics(zr, t, c.repeat(d, 1))
        basis = torch.eye(d, dtype=z.dtype, device=z.device).repeat_interleave(n, dim=0)  # block i = e_i
        (rows,) = torch.autograd.grad(hr, zr, basis, create_graph=create_graph)  # block i = e_i^T J
        tr = (rows * basis).sum(-1).reshape(d, n).sum(0)
        return hr[:n], tr

    def _hutchinson(self, z: Tensor, t: float, c: Tensor, v: Tensor, create_graph: bool) -> tuple[Tensor, Tensor]:
        """h and v^T (dh/dz) v."""
        zi = z if (create_graph and z.requires_grad) else z.detach().requires_grad_(True)
        h = self.dynamics(zi, t, c)
        (vj,) = torch.autograd.grad(h, zi, v, create_graph=create_graph)
        return h, (vj * v).sum(-1)

    # -- public API ------------------------------------------------------------------------------------------------
    def log_prob(
        self,
        x: Tensor,
        context: Tensor | None = None,
        trace: str | None = None,
        n_steps: int | None = None,
        method: str | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """log p(x | c), (B, D) and (B, C) -> (B,) nats.

        Differentiable w.r.t. the parameters (and ``x``, ``context``) when grad mode is on; under
        ``torch.no_grad()`` the traces are still computed (locally with grad) but no graph is kept.
        ``trace="hutchinson"`` draws one ``N(0, I)`` probe per row, fixed along the trajectory.
        """
        trace = trace or self.config.trace
        if trace not in TRACES:
            raise ValueError(f"unknown trace {trace!r}; choose one of {TRACES}")
        c = self._context(context, x.shape[0], x)
        create_graph = torch.is_grad_enabled()
        v = torch.randn(x.shape, dtype=x.dtype, device=x.device, generator=generator) if trace == "hutchinson" else None

        def f(t: float, state: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
            with torch.enable_grad():
                h, tr = (
                    self._exact(state[0], t, c, create_graph)
                    if v is None
                    else self._hutchinson(state[0], t, c, v, create_graph)
                )
            return (h, tr) if create_graph else (h.detach(), tr.detach())

        z0, a = odeint(
            f, (x, x.new_zeros(x.shape[0])), 1.0, 0.0, n_steps or self.config.n_steps, method or self.config.method
        )
        return self.base_log_prob(z0) + a  # a = -int_0^1 tr dt

    def transform(
        self, z0: Tensor, context: Tensor | None = None, n_steps: int | None = None, method: str | None = None
    ) -> Tensor:
        """Base to data, t: 0 -> 1. (N, D), (N, C) -> (N, D)."""
        c = self._context(context, z0.shape[0], z0)
        (x,) = odeint(
            lambda t, s: (self.dynamics(s[0], t, c),),
            (z0,),
            0.0,
            1.0,
            n_steps or self.config.n_steps,
            method or self.config.method,
        )
        return x

    def inverse(
        self, x: Tensor, context: Tensor | None = None, n_steps: int | None = None, method: str | None = None
    ) -> Tensor:
        """Data to base, t: 1 -> 0. (N, D), (N, C) -> (N, D)."""
        c = self._context(context, x.shape[0], x)
        (z,) = odeint(
            lambda t, s: (self.dynamics(s[0], t, c),),
            (x,),
            1.0,
            0.0,
            n_steps or self.config.n_steps,
            method or self.config.method,
        )
        return z

    def sample(
        self,
        context: Tensor | None,
        n: int,
        generator: torch.Generator | None = None,
        n_steps: int | None = None,
        method: str | None = None,
    ) -> Tensor:
        """``n`` samples per context row: (B, C) -> (B, n, D) (``context=None``: B = 1).

        Follows the caller's grad mode (wrap in ``torch.no_grad()`` for inference).
        """
        p = next(self.parameters(), None)
        dtype = context.dtype if context is not None else (p.dtype if p is not None else torch.get_default_dtype())
        device = context.device if context is not None else (p.device if p is not None else None)
        b = 1 if context is None else context.shape[0]
        z0 = torch.randn(b * n, self.config.dim, dtype=dtype, device=device, generator=generator)
        c = None if context is None else context.repeat_interleave(n, dim=0)
        return self.transform(z0, c, n_steps, method).reshape(b, n, self.config.dim)

    def flow_matching_loss(
        self,
        x1: Tensor,
        context: Tensor | None = None,
        sigma_min: float = 1e-4,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Conditional optimal-transport flow matching (Lipman et al. 2023), a simulation-free objective.

        ``x_t = (1 - (1 - sigma_min) t) x0 + t x1``, ``x0 ~ N(0, I)``, ``t ~ U(0, 1)``; regresses ``h(x_t, t, c)``
        on ``x1 - (1 - sigma_min) x0``. Returns the mean over rows of the squared error summed over dims.
        """
        c = self._context(context, x1.shape[0], x1)
        x0 = torch.randn(x1.shape, dtype=x1.dtype, device=x1.device, generator=generator)
        t = torch.rand(x1.shape[0], 1, dtype=x1.dtype, device=x1.device, generator=generator)
        xt = (1.0 - (1.0 - sigma_min) * t) * x0 + t * x1
        target = x1 - (1.0 - sigma_min) * x0
        return (self.dynamics(xt, t, c) - target).square().sum(-1).mean()
