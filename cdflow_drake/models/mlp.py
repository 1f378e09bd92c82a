"""Plain MLPs with smooth activations and a fast, autograd-free value-and-input-gradient pass."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import Tensor, nn

ACTIVATIONS = ("relu", "silu", "softplus", "tanh")


class Activation(nn.Module):
    """Element-wise activation that also knows its derivative (for the manual backward pass).

    Args:
        name: one of ``relu``, ``silu``, ``softplus``, ``tanh``. ``relu`` has a zero Hessian almost everywhere,
            so tension losses vanish with it; the smooth ones give usable second derivatives. (On CPU torch's
            ``softplus`` with ``beta != 1`` is ~20x slower than ``silu``.)
        beta: sharpness of ``softplus`` (``log(1 + exp(beta x)) / beta``); ignored otherwise.
    """

    def __init__(self, name: str = "silu", beta: float = 100.0) -> None:
        super().__init__()
        if name not in ACTIVATIONS:
            raise ValueError(f"unknown activation {name!r}; choose one of {ACTIVATIONS}")
        self.name = name
        self.beta = float(beta)

    def forward(self, a: Tensor) -> Tensor:
        if self.name == "relu":
            return torch.relu(a)
        if self.name == "silu":
            return nn.functional.silu(a)
        if self.name == "softplus":
            return nn.functional.softplus(a, beta=self.beta)
        return torch.tanh(a)

    def value_and_derivative(self, a: Tensor) -> tuple[Tensor, Tensor]:
        """(act(a), act'(a)), both shaped like ``a``."""
        if self.name == "relu":
            return torch.relu(a), (a > 0).to(a.dtype)
        if self.name == "silu":
            s = torch.sigmoid(a)
            h = a * s
            return h, torch.addcmul(h, s, 1.0 - h)  # s (1 + a (1 - s)) = h + s (1 - h)
        if self.name == "softplus":
            return nn.functional.softplus(a, beta=self.beta), torch.sigmoid(self.beta * a)
        t = torch.tanh(a)
        return t, 1.0 - t * t

    def extra_repr(self) -> str:
        return f"{self.name}" + (f", beta={self.beta}" if self.name == "softplus" else "")


class MLP(nn.Module):
    """Linear layers with an activation after every hidden layer.

    Args:
        in_features: input width F.
        out_features: output width O.
        hidden: hidden widths, e.g. ``(256, 256, 128)``.
        activation: see :class:`Activation`.
        beta: softplus sharpness.
        final_activation: also apply the activation after the last layer (for encoders).

    Shapes: ``(..., F) -> (..., O)``.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden: Sequence[int] = (),
        activation: str = "silu",
        beta: float = 100.0,
        final_activation: bool = False,
    ) -> None:
        super().__init__()
        widths = [in_features, *hidden, out_features]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.act = Activation(activation, beta)
        self.final_activation = final_activation
        self.in_features = in_features
        self.out_features = out_features

    def forward(self, x: Tensor) -> Tensor:
        n = len(self.linears)
        for i, lin in enumerate(self.linears):
            x = lin(x)
            if i < n - 1 or self.final_activation:
                x = self.act(x)
        return x

    def steps(self) -> list[tuple[nn.Linear, Activation | None]]:
        """The layers as ``(linear, activation or None)`` pairs, for :func:`value_and_input_grad`."""
        n = len(self.linears)
        return [(lin, self.act if (i < n - 1 or self.final_activation) else None) for i, lin in enumerate(self.linears)]


def value_and_input_grad(steps: Sequence[tuple[nn.Linear, Activation | None]], x: Tensor) -> tuple[Tensor, Tensor]:
    """Scalar output of a chain of layers and its gradient w.r.t. the input, without autograd.

    A hand-written reverse pass (two matrix products per layer); about twice as fast as autograd for small
    networks and not differentiable itself (use autograd when a graph is needed).

    Args:
        steps: ``(linear, activation or None)`` pairs; the last linear must have one output.
        x: (N, F) input.

    Returns:
        y: (N,) output; dy/dx: (N, F).
    """
    if steps[-1][0].out_features != 1:
        raise ValueError("value_and_input_grad needs a scalar output (last layer with one output)")
    derivs: list[Tensor | None] = []
    h = x
    with torch.no_grad():
        for lin, act in steps:
            a = torch.addmm(lin.bias, h, lin.weight.t()) if lin.bias is not None else h @ lin.weight.t()
            if act is None:
                h = a
                derivs.append(None)
            else:
                h, da = act.value_and_derivative(a)
                derivs.append(da)
        g = torch.ones_like(h)  # dy/dy, (N, 1)
        for (lin, _), da in zip(reversed(steps), reversed(derivs)):
            if da is not None:
                g = g * da
            g = g @ lin.weight
        return h.squeeze(-1), g
