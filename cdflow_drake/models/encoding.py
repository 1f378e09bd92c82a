"""Input encoding of a query ``(q, p)`` using the joint-1 symmetry, and NeRF-style positional encoding.

Joint 1 rotates the whole arm about the world z axis through the base, so rotating the point ``p`` about z by
``theta`` is the same as shifting ``q_1`` by ``-theta``. Every field here is therefore a function of

    x = [q1rel, q2, ..., q7, r, z],   q1rel = wrap(q1 - atan2(p_y, p_x)),   r = sqrt(p_x^2 + p_y^2),   z = p_z

(radians for the joints, metres for ``r`` and ``z``). ``wrap`` maps to (-pi, pi]. The field is exactly 2 pi-periodic
in ``q1rel`` when the zero-level set is computed with joint 1 unlimited (Li et al. do the same); joint-1 limits
break the symmetry only at the ends of its +-2.90 rad range, which this encoding does not represent: data
generators should let ``q'_1`` run free (or generate at ``q1rel`` and shift, which is the same thing).

To keep that periodicity (and continuity at ``q1rel = +-pi``), :class:`PositionalEncoding` drops the raw value of
periodic channels and keeps only their ``sin(2^k x)``, ``cos(2^k x)`` features (integer frequencies).

On the z axis (``r = 0``) ``atan2(0, 0) = 0``; the field does not depend on ``q1`` there, which the network must
learn. Points on or inside ``panda_link0`` (around the base) are outside the field's domain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

N_RAW = 9  # [q1rel, q2..q7, r, z]
Q1REL = 0  # index of the periodic channel


def wrap_angle(x: Tensor) -> Tensor:
    """Angles wrapped to (-pi, pi]; derivative 1 everywhere (except at the jump)."""
    return math.pi - torch.remainder(math.pi - x, 2.0 * math.pi)


def encode_inputs(q: Tensor, p: Tensor) -> Tensor:
    """Raw symmetric features of a query.

    Args:
        q: (..., 7) joint positions, rad.
        p: (..., 3) point in the world (= panda_link0) frame, m. Leading dims broadcast against ``q``'s,
            e.g. q (B, 1, 7) with p (1, M, 3) gives (B, M, 9).

    Returns:
        (..., 9) features ``[q1rel, q2, ..., q7, r, z]``; d(features)/dq is the identity on the first 7 channels
        and 0 on ``r, z``, so a gradient w.r.t. the first 7 features *is* the gradient w.r.t. ``q``.
    """
    if q.shape[-1] != 7 or p.shape[-1] != 3:
        raise ValueError(f"q must be (..., 7) and p (..., 3), got {tuple(q.shape)} and {tuple(p.shape)}")
    shape = torch.broadcast_shapes(q.shape[:-1], p.shape[:-1])
    q = q.expand(*shape, 7)
    p = p.expand(*shape, 3).to(q.dtype)
    px, py, pz = p.unbind(-1)
    q1rel = wrap_angle(q[..., 0] - torch.atan2(py, px))
    r = torch.sqrt(px * px + py * py)
    return torch.cat([q1rel[..., None], q[..., 1:], r[..., None], pz[..., None]], dim=-1)


class PositionalEncoding(nn.Module):
    """NeRF-style encoding ``[x, sin(2^k x), cos(2^k x)]`` for ``k = 0..n_freqs-1``.

    With ``n_freqs=1`` this is Li et al.'s ``[x, sin x, cos x]``. The raw ``x`` of ``periodic`` channels is left
    out (see the module docstring).

    Args:
        in_features: F.
        n_freqs: K >= 0 frequency bands (0: raw input only).
        include_input: keep the raw (non-periodic) channels.
        periodic: indices of 2 pi-periodic channels.

    Shapes: ``(..., F) -> (..., out_features)`` with layout ``[x[non-periodic], sin (K*F, k-major), cos (K*F)]``.
    """

    def __init__(
        self, in_features: int, n_freqs: int = 1, include_input: bool = True, periodic: Sequence[int] = ()
    ) -> None:
        super().__init__()
        if n_freqs < 0:
            raise ValueError("n_freqs must be >= 0")
        if periodic and n_freqs == 0:
            raise ValueError("periodic channels need n_freqs >= 1 (their raw value is dropped)")
        self.in_features = in_features
        self.n_freqs = n_freqs
        keep = [i for i in range(in_features) if i not in set(periodic)] if include_input else []
        self.register_buffer("keep", torch.tensor(keep, dtype=torch.long), persistent=False)
        self.register_buffer("freqs", 2.0 ** torch.arange(n_freqs, dtype=torch.float64), persistent=False)
        self.out_features = len(keep) + 2 * n_freqs * in_features
        if self.out_features == 0:
            raise ValueError("the encoding would be empty")

    def forward(self, x: Tensor) -> Tensor:
        parts = [x.index_select(-1, self.keep)]
        if self.n_freqs:
            fx = (x[..., None, :] * self.freqs.to(x.dtype)[:, None]).flatten(-2)  # (..., K*F)
            parts += [torch.sin(fx), torch.cos(fx)]
        return torch.cat(parts, dim=-1)

    def vjp(self, x: Tensor, g: Tensor) -> Tensor:
        """``g^T d(encoding)/dx``: (..., out_features) -> (..., F), computed analytically (no autograd)."""
        n_keep = len(self.keep)
        gx = torch.zeros_like(x)
        gx[..., self.keep] = g[..., :n_keep]
        if self.n_freqs:
            f = self.freqs.to(x.dtype)[:, None]  # (K, 1)
            fx = x[..., None, :] * f  # (..., K, F)
            kf = self.n_freqs * self.in_features
            gs = g[..., n_keep : n_keep + kf].unflatten(-1, (self.n_freqs, self.in_features))
            gc = g[..., n_keep + kf :].unflatten(-1, (self.n_freqs, self.in_features))
            gx = gx + (f * (gs * torch.cos(fx) - gc * torch.sin(fx))).sum(-2)
        return gx

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, n_freqs={self.n_freqs}, out_features={self.out_features}"


class QueryEncoding(nn.Module):
    """``(q, p) -> PositionalEncoding(encode_inputs(q, p))`` with ``q1rel`` periodic.

    Shapes: q (..., 7), p (..., 3) (broadcast) -> (..., out_features).
    """

    def __init__(self, n_freqs: int = 1) -> None:
        super().__init__()
        self.pe = PositionalEncoding(N_RAW, n_freqs=n_freqs, include_input=True, periodic=(Q1REL,))
        self.out_features = self.pe.out_features

    def forward(self, q: Tensor, p: Tensor) -> Tensor:
        return self.pe(encode_inputs(q, p))
