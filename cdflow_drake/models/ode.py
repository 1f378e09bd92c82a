"""Fixed-step explicit ODE integrators on tuples of tensors (differentiable by autograd)."""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor

State = tuple[Tensor, ...]
METHODS = ("euler", "midpoint", "rk4")


def odeint(
    f: Callable[[float, State], State], y0: State, t0: float, t1: float, n_steps: int, method: str = "rk4"
) -> State:
    """Integrate ``dy/dt = f(t, y)`` from ``t0`` to ``t1`` (either direction) in ``n_steps`` equal steps.

    Args:
        f: dynamics on a tuple state. y0: initial state.
        method: ``euler`` (1 evaluation per step), ``midpoint`` (2) or ``rk4`` (4).

    Returns:
        The state at ``t1``.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if n_steps < 1:
        raise ValueError("n_steps must be >= 1")
    h = (t1 - t0) / n_steps
    y = y0

    def add(y: State, k: State, c: float) -> State:
        return tuple(a + c * b for a, b in zip(y, k))

    for i in range(n_steps):
        t = t0 + i * h
        k1 = f(t, y)
        if method == "euler":
            y = add(y, k1, h)
        elif method == "midpoint":
            y = add(y, f(t + h / 2, add(y, k1, h / 2)), h)
        else:
            k2 = f(t + h / 2, add(y, k1, h / 2))
            k3 = f(t + h / 2, add(y, k2, h / 2))
            k4 = f(t + h, add(y, k3, h))
            y = tuple(a + (h / 6) * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))
    return y
