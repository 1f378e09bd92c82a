"""Base class of networks whose signed distance is a chain of layers on the encoded query."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .encoding import QueryEncoding, encode_inputs
from .mlp import Activation, value_and_input_grad
from .serialization import Savable


class DistanceNet(Savable):
    """``c±(q, p) = chain(PE(encode_inputs(q, p)))`` with fast value-and-gradient evaluation.

    Subclasses set ``self.encoding`` (a :class:`QueryEncoding`) and implement :meth:`distance_steps`.
    Shapes: q (..., 7) rad and p (..., 3) m broadcast; distances (...,) rad, gradients (..., 7).
    """

    encoding: QueryEncoding

    def distance_steps(self) -> list[tuple[nn.Linear, Activation | None]]:
        """The distance path after the positional encoding, ending in one output."""
        raise NotImplementedError

    def distance(self, q: Tensor, p: Tensor) -> Tensor:
        """Signed distance c±(q, p), (...,) rad."""
        h = self.encoding(q, p)
        for lin, act in self.distance_steps():
            h = lin(h) if act is None else act(lin(h))
        return h.squeeze(-1)

    def distance_and_grad(self, q: Tensor, p: Tensor, create_graph: bool = False) -> tuple[Tensor, Tensor]:
        """(c± (...,), dc±/dq (..., 7)).

        ``create_graph=False``: a hand-written reverse pass without autograd (fast; outputs carry no graph).
        ``create_graph=True``: autograd, differentiable further (training losses, Hessians).
        """
        if create_graph:
            with torch.enable_grad():
                qb = q.expand(*torch.broadcast_shapes(q.shape[:-1], p.shape[:-1]), 7)
                if not qb.requires_grad:
                    qb = qb.detach().requires_grad_(True)
                d = self.distance(qb, p)
                (g,) = torch.autograd.grad(d.sum(), qb, create_graph=True)
            return d, g
        x = encode_inputs(q, p)
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        d, ge = value_and_input_grad(self.distance_steps(), self.encoding.pe(x))
        g = self.encoding.pe.vjp(x, ge)[:, :7]
        return d.reshape(shape), g.reshape(*shape, 7)

    @torch.no_grad()
    def min_distance_and_grad(self, q: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Scene field ``C(q) = min_p c±(q, p)`` and its gradient (that of the minimising point).

        One forward pass over all pairs keeps the pre-activations; the reverse pass runs only on the minimising
        pair of each configuration, so the cost is about that of the values alone.

        Args:
            q: (B, 7) rad. points: (M, 3) m shared by all configurations, or (B, M, 3) one set per configuration
                (e.g. the candidates left after culling); M >= 1.

        Returns:
            C (B,) rad, dC/dq (B, 7), index of the minimising point in its set (B,) long.
        """
        if points.ndim not in (2, 3) or points.shape[-1] != 3 or (points.ndim == 3 and points.shape[0] != q.shape[0]):
            raise ValueError(f"points must be (M, 3) or (B={q.shape[0]}, M, 3), got {tuple(points.shape)}")
        steps = self.distance_steps()
        pts = points[None] if points.ndim == 2 else points
        x = encode_inputs(q[:, None, :], pts.to(q.dtype))  # (B, M, 9)
        h = self.encoding.pe(x)
        pre = []
        for lin, act in steps:
            a = lin(h)
            pre.append(a)
            h = a if act is None else act(a)
        d_all = h.squeeze(-1)  # (B, M)
        idx = d_all.argmin(dim=1)
        rows = torch.arange(q.shape[0], device=q.device)
        g = torch.ones(q.shape[0], 1, dtype=q.dtype, device=q.device)
        for (lin, act), a in zip(reversed(steps), reversed(pre)):
            if act is not None:
                g = g * act.value_and_derivative(a[rows, idx])[1]
            g = g @ lin.weight
        grad = self.encoding.pe.vjp(x[rows, idx], g)[:, :7]
        return d_all[rows, idx], grad, idx
