"""CDFlow's unified network: a shared encoder feeding a conditional CNF over ``q' - q`` and a distance head.

    c = Encoder(PE(encode_inputs(q, p)))                      context, (..., C)
    d_hat = Head(c)                                           signed distance c±(q, p), rad
    u = q' - q ~ CNF(. | c)                                   displacement to a minimal-distance collision config

The flow models the displacement ``u`` rather than ``q'``: ``u`` is invariant under the joint-1 symmetry (the
context only sees ``q1 - atan2(p_y, p_x)``), it is centred near 0 with scale ~ the distance, and the paper's
Monte-Carlo expectations are direct: ``||q - q'|| = ||u||`` and ``(q - q') / ||q - q'|| = -u / ||u||``.
The flow itself is unsigned; the Monte-Carlo mode takes the sign from the head (``sign(d_hat)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .batch import CDFlowBatch
from .cnf import CNFConfig, ConditionalCNF
from .encoding import QueryEncoding
from .field_net import DistanceNet
from .losses import LossWeights, field_losses
from .mlp import MLP, Activation
from .targets import expected_distance_and_grad


@dataclass(frozen=True)
class CDFlowConfig:
    """Architecture of :class:`CDFlowNet` (flat, JSON-friendly).

    Attributes:
        n_freqs: positional-encoding bands of the input (1 = ``[x, sin x, cos x]``).
        encoder_hidden: shared encoder widths; the last one is the context width C (activation applied).
        head_hidden: distance-head hidden widths after the encoder. The distance path has
            ``len(encoder_hidden) + len(head_hidden)`` hidden layers (paper: 5, as the CDF baseline).
        activation, softplus_beta: encoder/head activation (smooth, for the eikonal/tension terms).
        cnf_*: the flow's dynamics MLP and integrator (see :class:`CNFConfig`); paper: 4 x 1024 ReLU.
    """

    n_freqs: int = 1
    encoder_hidden: tuple[int, ...] = (256, 256)
    head_hidden: tuple[int, ...] = (128, 128, 128)
    activation: str = "silu"
    softplus_beta: float = 100.0
    cnf_hidden: tuple[int, ...] = (256, 256, 256, 256)
    cnf_activation: str = "silu"
    cnf_time_freqs: int = 2
    cnf_n_steps: int = 8
    cnf_method: str = "rk4"
    cnf_trace: str = "exact"

    @classmethod
    def paper(cls) -> CDFlowConfig:
        """Paper sizes: distance path 1024-512-256-128-128, CNF dynamics 4 x 1024 ReLU."""
        return cls(
            encoder_hidden=(1024, 512), head_hidden=(256, 128, 128), cnf_hidden=(1024,) * 4, cnf_activation="relu"
        )

    @classmethod
    def fast(cls) -> CDFlowConfig:
        """Small distance path for sub-millisecond head queries on one CPU core."""
        return cls(encoder_hidden=(64, 64), head_hidden=(64,), cnf_hidden=(128, 128, 128))

    def cnf_config(self) -> CNFConfig:
        return CNFConfig(
            dim=7,
            context_dim=self.encoder_hidden[-1],
            hidden=self.cnf_hidden,
            activation=self.cnf_activation,
            time_freqs=self.cnf_time_freqs,
            n_steps=self.cnf_n_steps,
            method=self.cnf_method,
            trace=self.cnf_trace,
        )


class CDFlowNet(DistanceNet):
    """The unified CDFlow network. Shapes: q (..., 7) rad, p (..., 3) m, broadcast, unless noted (B, .).

    Distance-head methods (``distance``, ``distance_and_grad``, ``min_distance_and_grad``) come from
    :class:`DistanceNet`.
    """

    config_class = CDFlowConfig
    format_version = 1

    def __init__(self, config: CDFlowConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or CDFlowConfig()
        if not config.encoder_hidden:
            raise ValueError("encoder_hidden needs at least one layer (its last width is the context width)")
        c_dim = config.encoder_hidden[-1]
        self.encoding = QueryEncoding(config.n_freqs)
        self.encoder = MLP(
            self.encoding.out_features,
            c_dim,
            config.encoder_hidden[:-1],
            config.activation,
            config.softplus_beta,
            final_activation=True,
        )
        self.head = MLP(c_dim, 1, config.head_hidden, config.activation, config.softplus_beta)
        self.flow = ConditionalCNF(config.cnf_config())

    # -- distance head ---------------------------------------------------------------------------------------------
    def context(self, q: Tensor, p: Tensor) -> Tensor:
        """Shared encoder output, (..., C)."""
        return self.encoder(self.encoding(q, p))

    def distance_steps(self) -> list[tuple[nn.Linear, Activation | None]]:
        return self.encoder.steps() + self.head.steps()

    def forward(self, q: Tensor, p: Tensor) -> Tensor:
        """Head's signed distance d_hat, (...,) rad (``distance_and_grad`` is the fast inference mode)."""
        return self.distance(q, p)

    # -- flow ------------------------------------------------------------------------------------------------------
    def log_prob(self, q_prime: Tensor, q: Tensor, p: Tensor, **kwargs) -> Tensor:
        """log p(q' | q, p), (B, 7), (B, 7), (B, 3) -> (B,); ``kwargs`` go to ``ConditionalCNF.log_prob``."""
        return self.flow.log_prob(q_prime - q, self.context(q, p), **kwargs)

    def sample_displacements(
        self, q: Tensor, p: Tensor, n_samples: int, generator: torch.Generator | None = None
    ) -> Tensor:
        """u = q' - q from the flow, (B, 7), (B, 3) -> (B, n, 7) (follows the grad mode)."""
        return self.flow.sample(self.context(q, p), n_samples, generator=generator)

    def sample(self, q: Tensor, p: Tensor, n_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """Collision configurations q' = q + u, (B, n, 7)."""
        return q[:, None, :] + self.sample_displacements(q, p, n_samples, generator)

    @torch.no_grad()
    def mc_distance_and_grad(
        self,
        q: Tensor,
        p: Tensor,
        n_samples: int = 64,
        generator: torch.Generator | None = None,
        sign: Tensor | None = None,
        return_samples: bool = False,
    ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        """The paper's Monte-Carlo mode: ``sign * E||u||`` and ``sign * E[-u / ||u||]`` over flow samples.

        Args:
            q: (B, 7); p: (B, 3); n_samples: samples per query.
            sign: (B,) +-1; default ``sign(d_hat)`` from the head (+1 where d_hat = 0).
            return_samples: also return the samples.

        Returns:
            d (B,) rad, g (B, 7) (norm <= 1) [, the samples q' (B, n_samples, 7)].
        """
        if sign is None:
            sign = torch.where(self.distance(q, p) < 0, -1.0, 1.0).to(q.dtype)
        qs = self.sample(q, p, n_samples, generator)
        d, g = expected_distance_and_grad(q, qs, None, sign)
        return (d, g, qs) if return_samples else (d, g)

    @torch.no_grad()
    def mc_min_distance_and_grad(
        self, q: Tensor, points: Tensor, n_samples: int = 64, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Scene field in Monte-Carlo mode: the head picks the minimising point, the flow answers there.

        Args:
            q: (B, 7) rad. points: (M, 3) m.

        Returns:
            C (B,) rad, dC/dq (B, 7), index of the point used (B,).
        """
        d_head, _, idx = self.min_distance_and_grad(q, points)
        sign = torch.where(d_head < 0, -1.0, 1.0).to(q.dtype)
        d, g = self.mc_distance_and_grad(q, points[idx].to(q.dtype), n_samples, generator, sign)
        return d, g, idx

    # -- training --------------------------------------------------------------------------------------------------
    def losses(
        self,
        batch: CDFlowBatch,
        weights: LossWeights | None = None,
        tension: str = "hutchinson",
        flow_objective: str = "nll",
        max_samples: int | None = None,
        sample_noise: float = 0.0,
        trace: str | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """The paper's terms and their weighted total on ``batch``.

        Args:
            weights: lambda_1..lambda_5 (default :class:`LossWeights`).
            tension: ``L_ten`` estimator: ``hutchinson`` (``||H v||^2``, v ~ N(0, I), unbiased for ``||H||_F^2``,
                one extra backward), ``exact`` (7 Hessian-vector products) or ``ones`` (Li et al.'s ``||H 1||^2``).
            flow_objective: ``nll`` (paper: ``L_NLL`` by the change of variables) or ``fm`` (flow matching on the
                same samples, reported as ``fm`` and weighted by ``weights.nll``).
            max_samples: use at most this many random valid samples per query in the flow term (cost bound).
            sample_noise: std (rad) of Gaussian noise added to the displacements in the flow term. The
                minimal-distance sets are low-dimensional, so without it the NLL is unbounded below.
            trace: ``exact`` / ``hutchinson`` override for ``log_prob``.

        Returns:
            ``nll`` (per query: ``-mean log p`` over its samples, then the mean over queries with samples; or
            ``fm``), ``dist``, ``grad``, ``eik``, ``ten`` and ``total``. Terms with zero weight are skipped.
        """
        weights = weights or LossWeights()
        if flow_objective not in ("nll", "fm"):
            raise ValueError("flow_objective must be 'nll' or 'fm'")
        q = batch.q.detach().requires_grad_(True)
        c = self.context(q, batch.p)
        d = self.head(c).squeeze(-1)
        terms: dict[str, Tensor] = {}
        if weights.dist or weights.grad or weights.eik or weights.ten:
            (g,) = torch.autograd.grad(d.sum(), q, create_graph=True)
            terms = field_losses(
                d,
                g,
                q,
                batch.y_d,
                batch.y_g,
                tension if weights.ten else None,
                generator,
                over_weight=weights.dist_over,
            )
        if weights.nll:
            if batch.samples is None:
                raise ValueError("the flow term needs batch.samples (set weights.nll = 0 to train the head only)")
            rows, u = self._flow_data(batch, max_samples, generator)
            if sample_noise:
                u = u + sample_noise * torch.randn(u.shape, dtype=u.dtype, device=u.device, generator=generator)
            if flow_objective == "nll":
                lp = self.flow.log_prob(u, c[rows], trace=trace, generator=generator)
                count = torch.bincount(rows, minlength=len(batch)).to(lp.dtype)
                per_query = torch.zeros(len(batch), dtype=lp.dtype, device=lp.device).index_add(0, rows, lp)
                has = count > 0
                terms["nll"] = -(per_query[has] / count[has]).mean()
            else:
                terms["fm"] = self.flow.flow_matching_loss(u, c[rows], generator=generator)
        terms["total"] = weights.total(terms)
        return terms

    def _flow_data(
        self, batch: CDFlowBatch, max_samples: int | None, generator: torch.Generator | None
    ) -> tuple[Tensor, Tensor]:
        """(query index (N,), displacement q' - q (N, 7)) for the valid (optionally subsampled) samples."""
        samples = batch.samples
        mask = batch.mask if batch.mask is not None else torch.ones(samples.shape[:2], dtype=torch.bool)
        mask = mask.to(samples.device)
        if max_samples is not None and max_samples < samples.shape[1]:
            score = torch.rand(mask.shape, generator=generator).to(samples.device)
            score = torch.where(mask, score, torch.full_like(score, -1.0))
            idx = score.topk(max_samples, dim=1).indices  # (B, k)
            samples = samples.gather(1, idx[..., None].expand(-1, -1, 7))
            mask = mask.gather(1, idx)
        rows, cols = mask.nonzero(as_tuple=True)
        if rows.numel() == 0:
            raise ValueError("no valid samples in the batch for the flow term")
        u = samples[rows, cols] - batch.q.detach()[rows]
        return rows, u
