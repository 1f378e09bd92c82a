"""The training batch shared by the CDF baseline and CDFlow."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from .targets import expected_distance_and_grad


@dataclass
class CDFlowBatch:
    """B queries ``(q, p)`` with targets of the **signed** field ``c±`` and their zero-level-set samples.

    Attributes:
        q: (B, 7) query configurations, rad.
        p: (B, 3) points, world frame, m.
        y_d: (B,) signed distance target ``sign * mean ||q - q'||`` (rad): > 0 when ``p`` is outside the robot at
            ``q``, < 0 inside.
        y_g: (B, 7) gradient target of the signed field, ``sign * mean unit(q - q')`` (norm <= 1; only its
            direction is used, by the cosine loss). Inside points therefore carry ``mean unit(q' - q)``: the
            direction that increases ``c±`` (towards the boundary), consistent with ``grad c±``.
        samples: (B, S, 7) zero-level configurations ``q'`` (padded), or None (CDF baseline).
        mask: (B, S) bool, True where ``samples`` is valid (a variable count per query), or None (all valid).

    Use :meth:`from_samples` to build one from raw sample sets so that the targets follow these conventions.
    """

    q: Tensor
    p: Tensor
    y_d: Tensor
    y_g: Tensor
    samples: Tensor | None = None
    mask: Tensor | None = None

    def __post_init__(self) -> None:
        b = self.q.shape[0]
        want = {"q": (b, 7), "p": (b, 3), "y_d": (b,), "y_g": (b, 7)}
        for name, shape in want.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"CDFlowBatch.{name} must have shape {shape}, got {tuple(getattr(self, name).shape)}")
        if self.samples is not None:
            if self.samples.ndim != 3 or self.samples.shape[0] != b or self.samples.shape[2] != 7:
                raise ValueError(f"CDFlowBatch.samples must be (B={b}, S, 7), got {tuple(self.samples.shape)}")
            if self.mask is not None and tuple(self.mask.shape) != tuple(self.samples.shape[:2]):
                raise ValueError(
                    f"CDFlowBatch.mask must be {tuple(self.samples.shape[:2])}, got {tuple(self.mask.shape)}"
                )
            if self.mask is not None and self.mask.dtype != torch.bool:
                raise ValueError("CDFlowBatch.mask must be a bool tensor")
        elif self.mask is not None:
            raise ValueError("CDFlowBatch.mask given without samples")

    def __len__(self) -> int:
        return self.q.shape[0]

    @classmethod
    def from_samples(
        cls, q: Tensor, p: Tensor, samples: Tensor, sign: Tensor, mask: Tensor | None = None
    ) -> CDFlowBatch:
        """Targets from sample sets (paper eqs. gt_dist, gt_grad) with ``sign`` (B,) = sign of ``s(q, p)``."""
        y_d, y_g = expected_distance_and_grad(q, samples, mask, sign)
        return cls(q, p, y_d, y_g, samples, mask)

    def to(self, *args, **kwargs) -> CDFlowBatch:
        """Like ``Tensor.to`` for the float tensors (the mask keeps its dtype)."""
        q = self.q.to(*args, **kwargs)
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                out[f.name] = None
            elif f.name == "mask":
                out[f.name] = v.to(q.device)
            else:
                out[f.name] = v.to(*args, **kwargs)
        return CDFlowBatch(**out)

    def __getitem__(self, idx) -> CDFlowBatch:
        """Sub-batch by index/slice/bool mask over queries."""
        return CDFlowBatch(
            **{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name)[idx]) for f in fields(self)}
        )
