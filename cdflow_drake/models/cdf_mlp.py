"""The CDF baseline of Li et al. (2024): an MLP regressing the (here signed) configuration-space distance."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .batch import CDFlowBatch
from .encoding import QueryEncoding
from .field_net import DistanceNet
from .losses import LossWeights, field_losses
from .mlp import MLP, Activation


@dataclass(frozen=True)
class CDFConfig:
    """Architecture of :class:`CDFNet`.

    Attributes:
        hidden: hidden widths. Li et al.: 1024-512-256-128-128 (see :meth:`paper`).
        n_freqs: positional-encoding bands (1 = Li et al.'s ``[x, sin x, cos x]``).
        activation: ``silu`` (default; smooth, so the tension loss and Hessians are meaningful), ``softplus``,
            ``tanh`` or ``relu`` (Li et al.'s choice; its Hessian is zero almost everywhere).
        softplus_beta: sharpness when ``activation == "softplus"``.
    """

    hidden: tuple[int, ...] = (256, 256, 128, 128)
    n_freqs: int = 1
    activation: str = "silu"
    softplus_beta: float = 100.0

    @classmethod
    def paper(cls) -> CDFConfig:
        """Li et al.'s widths (737k parameters in their 10-input form)."""
        return cls(hidden=(1024, 512, 256, 128, 128))

    @classmethod
    def fast(cls) -> CDFConfig:
        """A small network for sub-millisecond scene queries on one CPU core."""
        return cls(hidden=(64, 64, 64))


class CDFNet(DistanceNet):
    """``c±(q, p) = MLP(PE(encode_inputs(q, p)))``.

    Shapes: q (..., 7) rad and p (..., 3) m broadcast; the distance has the broadcast batch shape, in rad.
    See :class:`DistanceNet` for ``distance``, ``distance_and_grad`` and ``min_distance_and_grad``.
    """

    config_class = CDFConfig
    format_version = 1

    def __init__(self, config: CDFConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or CDFConfig()
        self.encoding = QueryEncoding(config.n_freqs)
        self.mlp = MLP(self.encoding.out_features, 1, config.hidden, config.activation, config.softplus_beta)

    def distance_steps(self) -> list[tuple[nn.Linear, Activation | None]]:
        return self.mlp.steps()

    def forward(self, q: Tensor, p: Tensor) -> Tensor:
        """Signed distance, (...,)."""
        return self.distance(q, p)


def cdf_loss(
    model: CDFNet,
    batch: CDFlowBatch,
    weights: LossWeights | None = None,
    tension: str = "hutchinson",
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """Li et al.'s CDF loss on ``batch`` (samples unused): MSE + eikonal + tension + gradient cosine.

    Args:
        weights: default :meth:`LossWeights.li2024` (5 MSE, 0.01 eikonal, 0.01 tension, 0.1 cosine).
        tension: ``hutchinson`` (unbiased ``||H||_F^2``), ``exact`` or ``ones`` (Li et al.'s ``||H 1||^2``).

    Returns:
        dict with ``dist``, ``grad``, ``eik``, ``ten`` (batch means) and ``total``.
    """
    weights = weights or LossWeights.li2024()
    q = batch.q.detach().requires_grad_(True)
    d = model.distance(q, batch.p)
    (g,) = torch.autograd.grad(d.sum(), q, create_graph=True)
    terms = field_losses(d, g, q, batch.y_d, batch.y_g, tension if weights.ten else None, generator,
                         over_weight=weights.dist_over)
    terms["total"] = weights.total(terms)
    return terms
