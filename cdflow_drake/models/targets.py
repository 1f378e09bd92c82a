"""Expected distance and gradient over a set of zero-level configurations (paper eqs. gt_dist / gt_grad)."""

from __future__ import annotations

import torch
from torch import Tensor


def expected_distance_and_grad(
    q: Tensor, samples: Tensor, mask: Tensor | None = None, sign: Tensor | None = None, eps: float = 1e-12
) -> tuple[Tensor, Tensor]:
    """``E||q - q'||`` and ``E[(q - q') / ||q - q'||]`` over the valid samples, optionally signed.

    Used both for training targets (``y_d``, ``y_g``) and for the Monte-Carlo inference mode.

    Args:
        q: (B, 7) query configurations, rad.
        samples: (B, S, 7) configurations ``q'`` on the zero-level set.
        mask: (B, S) bool, True for valid samples (None: all valid).
        sign: (B,) +-1, sign of the signed field at ``q`` (None: +1). The signed field ``c±`` has value
            ``sign * E||q - q'||`` and gradient ``sign * E[unit(q - q')]``: outside it points away from the
            zero-level set, inside it points towards it (both directions increase ``c±``).
        eps: floor on ``||q - q'||`` in the unit vectors.

    Returns:
        d: (B,) rad; g: (B, 7) (norm <= 1, < 1 where the modes disagree). NaN rows where no sample is valid.
    """
    diff = q[:, None, :] - samples  # (B, S, 7)
    norm = diff.norm(dim=-1)  # (B, S)
    unit = diff / norm.clamp_min(eps)[..., None]
    w = torch.ones_like(norm) if mask is None else mask.to(norm.dtype)
    count = w.sum(-1)
    w = w / count[:, None]  # NaN rows where count == 0
    d = (w * norm).sum(-1)
    g = (w[..., None] * unit).sum(-2)
    if sign is not None:
        s = sign.to(d.dtype)
        d, g = s * d, s[:, None] * g
    return d, g
