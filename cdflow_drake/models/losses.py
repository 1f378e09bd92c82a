"""Field losses (distance, gradient cosine, eikonal, tension) and the loss weights of the paper's total loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn import functional as F

TENSION_ESTIMATORS = ("hutchinson", "exact", "ones")


@dataclass(frozen=True)
class LossWeights:
    """lambda_1..lambda_5 of the paper's overall loss.

    Defaults: the field weights are Li et al.'s CDF training weights (MSE 5, eikonal 0.01, tension 0.01,
    gradient 0.1) and the NLL weight is 1 (the paper gives no values).
    """

    nll: float = 1.0
    dist: float = 5.0
    grad: float = 0.1
    eik: float = 0.01
    ten: float = 0.01
    dist_over: float = 1.0
    """Expectile weight of over-estimates in ``L_dist`` (see :func:`field_losses`); 1 = the paper's MSE."""

    @classmethod
    def li2024(cls, dist_over: float = 1.0) -> LossWeights:
        """The CDF baseline's weights (no flow term)."""
        return cls(nll=0.0, dist_over=dist_over)

    def total(self, terms: dict[str, Tensor]) -> Tensor:
        """Weighted sum over the terms present (``nll`` also weights a ``fm`` flow-matching term)."""
        w = {"nll": self.nll, "fm": self.nll, "dist": self.dist, "grad": self.grad, "eik": self.eik, "ten": self.ten}
        vals = [w[k] * v for k, v in terms.items() if k in w and w[k] != 0.0]
        if not vals:
            raise ValueError(f"no term of {sorted(terms)} has a non-zero weight")
        return torch.stack(vals).sum()


def hessian_frobenius_sq(
    grad: Tensor, q: Tensor, method: str = "hutchinson", generator: torch.Generator | None = None
) -> Tensor:
    """Per-row ``||d^2 f / dq^2||_F^2`` from ``grad = df/dq`` built with ``create_graph=True``.

    Methods (rows must be independent, i.e. ``grad[b]`` depends on ``q[b]`` only):
        ``exact``: 7 Hessian-vector products with the basis vectors, ``sum_i ||H e_i||^2``.
        ``hutchinson``: one product with ``v ~ N(0, I)``: ``||H v||^2``, unbiased for ``||H||_F^2``.
        ``ones``: Li et al.'s ``||H 1||^2`` (the gradient of ``sum(grad)``); not ``||H||_F^2``.

    Args:
        grad: (B, D). q: (B, D), the tensor ``grad`` was differentiated w.r.t.

    Returns:
        (B,), differentiable w.r.t. the parameters.
    """
    if not grad.requires_grad:  # the gradient does not depend on q (e.g. a linear field): H = 0
        return grad.new_zeros(grad.shape[0])
    if method == "exact":
        eye = torch.eye(grad.shape[-1], dtype=grad.dtype, device=grad.device)
        total = torch.zeros(grad.shape[0], dtype=grad.dtype, device=grad.device)
        for i in range(grad.shape[-1]):
            (hv,) = torch.autograd.grad(grad, q, eye[i].expand_as(grad), create_graph=True, materialize_grads=True)
            total = total + hv.square().sum(-1)
        return total
    if method == "hutchinson":
        v = torch.randn(grad.shape, dtype=grad.dtype, device=grad.device, generator=generator)
    elif method == "ones":
        v = torch.ones_like(grad)
    else:
        raise ValueError(f"unknown tension estimator {method!r}; choose one of {TENSION_ESTIMATORS}")
    (hv,) = torch.autograd.grad(grad, q, v, create_graph=True, materialize_grads=True)
    return hv.square().sum(-1)


def field_losses(
    d_pred: Tensor,
    grad_pred: Tensor,
    q: Tensor,
    y_d: Tensor,
    y_g: Tensor,
    tension: str | None = "hutchinson",
    generator: torch.Generator | None = None,
    over_weight: float = 1.0,
) -> dict[str, Tensor]:
    """Batch means of the paper's regression terms.

    Args:
        d_pred: (B,) predicted signed distance. grad_pred: (B, 7) its gradient w.r.t. ``q`` (``create_graph=True``).
        q: (B, 7) the leaf ``grad_pred`` was taken w.r.t. y_d: (B,), y_g: (B, 7) targets (see ``CDFlowBatch``).
        tension: estimator for ``L_ten`` (see :func:`hessian_frobenius_sq`), None to skip it.
        over_weight: weight of the squared error where ``d > y_d`` (an expectile loss; 1 = plain MSE). Values
            > 1 make the field conservative: over-estimating a distance is what lets a planner into collision.

    Returns:
        ``dist`` = mean w (d - y_d)^2, ``grad`` = mean 1 - cos(grad, y_g), ``eik`` = mean | ||grad|| - 1 |,
        ``ten`` = mean ||H||_F^2 (estimate).
    """
    out = {
        "dist": (torch.where(d_pred > y_d, over_weight, 1.0) * (d_pred - y_d).square()).mean(),
        "grad": (1.0 - F.cosine_similarity(grad_pred, y_g, dim=-1, eps=1e-8)).mean(),
        "eik": (grad_pred.norm(dim=-1) - 1.0).abs().mean(),
    }
    if tension is not None:
        out["ten"] = hessian_frobenius_sq(grad_pred, q, tension, generator).mean()
    return out
