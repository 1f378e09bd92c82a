"""A torch callable ``(q: Tensor (B, 7)) -> Tensor (B,)`` as a ``SceneField``: the fast path of ``FieldEvaluator``.

``cdflow_drake.constraints.evaluator`` re-exports it.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from .base import FieldResult, Scene, SceneField


def default_torch_threads(batch: int) -> int:
    """Threads for a torch field call of ``batch`` configurations.

    Up to 64 configurations (the reactive planner's one per step, trajectory knots) the call is dominated by
    thread start-up and synchronisation, and on a loaded machine extra threads make it erratic (docs/design.md,
    "Measured facts"), so one thread; larger batches get up to 4 of the machine's cores.
    """
    if batch <= 64:
        return 1
    return max(1, min(4, os.cpu_count() or 1))


class TorchField(SceneField):
    """A torch callable ``(q: Tensor (B, 7)) -> Tensor (B,)`` as a ``SceneField`` (autograd gradient).

    Args:
        fn: the callable (an ``nn.Module`` or a function of torch tensors). Each output value must depend
            on its own row of ``q`` only.
        num_threads: torch intra-op threads inside each call; ``None``: ``default_torch_threads(B)``.
            The previous setting is restored after the call.
        dtype: torch dtype of the input; ``None``: the module's parameter dtype, else float64.
        device: torch device of the input (``"cpu"`` by default).
        name, units: reported name and units of the values (``"rad"`` for configuration-space fields).
    """

    def __init__(
        self,
        fn: Callable,
        *,
        num_threads: int | None = None,
        dtype=None,
        device: str = "cpu",
        name: str = "torch",
        units: str = "rad",
    ) -> None:
        import torch

        super().__init__(Scene())
        self.fn = fn
        self.num_threads = num_threads
        if dtype is None:
            params = list(fn.parameters()) if isinstance(fn, torch.nn.Module) else []
            dtype = params[0].dtype if params else torch.float64
        self.dtype = dtype
        self.device = torch.device(device)
        self.name = name
        self.units = units

    def value_and_grad_fast(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q`` (B, 7) float64 (unchecked) -> ((B,), (B, 7)) float64."""
        import torch

        want = self.num_threads or default_torch_threads(len(q))
        prev = torch.get_num_threads()
        if want != prev:
            torch.set_num_threads(want)
        try:
            with torch.enable_grad():
                qt = torch.as_tensor(q, dtype=self.dtype, device=self.device).requires_grad_(True)
                v = self.fn(qt).reshape(-1)
                if v.shape[0] != q.shape[0]:
                    raise ValueError(f"torch field returned {tuple(v.shape)} values for {q.shape[0]} configurations")
                if v.requires_grad:
                    (g,) = torch.autograd.grad(v.sum(), qt)
                else:
                    g = torch.zeros_like(qt)
            return (
                v.detach().to("cpu", torch.float64).numpy(),
                g.detach().to("cpu", torch.float64).numpy(),
            )
        finally:
            if want != prev:
                torch.set_num_threads(prev)

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        if per_point:
            raise ValueError("a TorchField has no per-point values")
        v, g = self.value_and_grad_fast(q)
        return FieldResult(v, g)
