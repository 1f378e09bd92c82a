"""A numpy copy of a distance network's distance path, for the small batches a planner sends.

One planner step asks for one configuration against ~64 culled points: a few hundred kFLOP, where torch's
per-operator dispatch (~40 operators, several microseconds each) costs more than the arithmetic. This class
runs the same computation (encoding, positional encoding, MLP, argmin, reverse pass of the minimiser) in
the network's float dtype: the values of all points by numpy (BLAS matrix products, SIMD activations), then
the gradient of each configuration's minimiser by a compiled (numba) forward and reverse pass of that one row
in float64 (numpy without numba). It is a snapshot of the weights when it is built; it agrees with
:meth:`DistanceNet.min_distance_and_grad` to float32 rounding (tested).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..compiled import HAVE_NUMBA, njit
from .encoding import Q1REL

_ACT_CODES = {None: 0, "silu": 1, "relu": 2, "softplus": 3, "tanh": 4}


Q_FEATURES = np.arange(1, 7)
"""Raw features that depend on q only (``q2..q7``): equal for every point of one configuration."""


@njit
def _rows_grad_compiled(xs, keep, freqs, Wts, bs, scales, acts, betas):
    """d(output)/d(raw features) (B, F) at raw features ``xs`` (B, F): forward, then reverse, per row.

    Layer i's pre-activation is ``scales[i] * (h @ Wts[i] + bs[i])``; weights in the net's dtype (the products
    are BLAS gemv); features and the result in float64.
    """
    B, F = xs.shape
    nk = freqs.shape[0]
    n_keep = keep.shape[0]
    nl = len(Wts)
    width = 0
    for i in range(nl):
        width = max(width, Wts[i].shape[1])
    dt = Wts[0].dtype
    da = np.zeros((nl, width), dtype=dt)
    out = np.zeros((B, F))
    D0 = n_keep + 2 * nk * F
    for b in range(B):
        h = np.empty(D0, dtype=dt)
        for i in range(n_keep):
            h[i] = xs[b, keep[i]]
        for f in range(nk):
            for j in range(F):
                v = freqs[f] * xs[b, j]
                h[n_keep + f * F + j] = math.sin(v)
                h[n_keep + nk * F + f * F + j] = math.cos(v)
        for i in range(nl):
            a = np.dot(h, Wts[i]) + bs[i]
            code, beta, sc = acts[i], betas[i], scales[i]
            for j in range(a.shape[0]):
                v = sc * a[j]
                if code == 1:  # silu
                    s = 1.0 / (1.0 + math.exp(-v)) if v >= 0.0 else math.exp(v) / (1.0 + math.exp(v))
                    hv = v * s
                    a[j], da[i, j] = hv, sc * (hv + s * (1.0 - hv))
                elif code == 2:  # relu
                    a[j], da[i, j] = max(v, 0.0), sc if v > 0.0 else 0.0
                elif code == 3:  # softplus
                    z = beta * v
                    a[j] = (max(z, 0.0) + math.log1p(math.exp(-abs(z)))) / beta
                    da[i, j] = sc * (1.0 / (1.0 + math.exp(-z)) if z >= 0.0 else math.exp(z) / (1.0 + math.exp(z)))
                elif code == 4:  # tanh
                    t = math.tanh(v)
                    a[j], da[i, j] = t, sc * (1.0 - t * t)
                else:
                    a[j], da[i, j] = v, sc
            h = a
        g = np.ones(1, dtype=dt)
        for i in range(nl - 1, -1, -1):
            g = np.dot(Wts[i], g * da[i, : g.shape[0]])
        for i in range(n_keep):
            out[b, keep[i]] += g[i]
        for f in range(nk):
            for j in range(F):
                v = freqs[f] * xs[b, j]
                out[b, j] += freqs[f] * (
                    g[n_keep + f * F + j] * math.cos(v) - g[n_keep + nk * F + f * F + j] * math.sin(v)
                )
    return out


@njit
def _encode_compiled(q, points, nk, q_feat, p_feat, q_keep, p_keep, hq, hp):
    """Raw features x (B, K, 9) (``NumpyDistanceHead.encode``); fills the encodings hq (B, ·) of the q-only
    features and hp (B*K, ·) of the per-point ones (``NumpyDistanceHead._pe`` layout, ``nk`` frequencies
    1, 2, 4, ...)."""
    B, K = points.shape[0], points.shape[1]
    x = np.empty((B, K, 9))
    for b in range(B):
        for k in range(K):
            px, py = points[b, k, 0], points[b, k, 1]
            q1rel = q[b, 0] - math.atan2(py, px)
            x[b, k, 0] = math.pi - ((math.pi - q1rel) % (2.0 * math.pi))
            for j in range(1, 7):
                x[b, k, j] = q[b, j]
            x[b, k, 7] = math.sqrt(px * px + py * py)
            x[b, k, 8] = points[b, k, 2]
    for h, feat, keep, rows in ((hq, q_feat, q_keep, 1), (hp, p_feat, p_keep, K)):
        nf, nkeep = feat.shape[0], keep.shape[0]
        for b in range(B):
            for k in range(rows):
                r = b * rows + k
                for i in range(nkeep):
                    h[r, i] = x[b, k, feat[keep[i]]]
                for j in range(nf):  # frequencies 1, 2, 4, ...: double-angle formulas, two calls per feature
                    v = x[b, k, feat[j]]
                    sn, cs = math.sin(v), math.cos(v)
                    for f in range(nk):
                        h[r, nkeep + f * nf + j] = sn
                        h[r, nkeep + (nk + f) * nf + j] = cs
                        sn, cs = 2.0 * sn * cs, (cs - sn) * (cs + sn)
    return x


def _sigmoid(a: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * a))  # no overflow warnings for large |a|


class NumpyDistanceHead:
    """``c±(q, p)`` of a :class:`~cdflow_drake.models.field_net.DistanceNet` in numpy (the net's float dtype).

    Two exact rewrites save time in the batched forward: the first layer's q-only columns (``Q_FEATURES``'
    encoding) are multiplied once per configuration, not once per point; a silu layer's weights are stored
    halved (a power of two: no rounding), so ``silu(a) = a' + a' tanh(a')`` with ``a' = a / 2`` takes three
    array passes.

    Args:
        net: the network (its ``distance_steps()`` and ``encoding.pe`` are copied).
        compiled: the minimisers' gradients by the numba kernel (default: when numba is available).
    """

    def __init__(self, net, compiled: bool | None = None) -> None:
        steps = net.distance_steps()
        if steps[-1][0].out_features != 1:
            raise ValueError("the distance path must end in one output")
        self.compiled = HAVE_NUMBA if compiled is None else bool(compiled)
        if self.compiled and not HAVE_NUMBA:
            raise RuntimeError("compiled=True needs numba: pip install -e '.[fast]'")
        dt = self.dtype = np.float64 if next(net.parameters()).dtype == torch.float64 else np.float32
        self.acts = [None if act is None else (act.name, float(act.beta)) for _, act in steps]
        half = [a is not None and a[0] == "silu" for a in self.acts]
        sc = [0.5 if h else 1.0 for h in half]  # exact scalings
        self.weights_t, self.biases = [], []  # (in, out) C-contiguous, pre-scaled; (out,)
        for (lin, _), c in zip(steps, sc, strict=True):
            W = lin.weight.detach().cpu().double().numpy()
            b = lin.bias.detach().cpu().double().numpy() if lin.bias is not None else np.zeros(len(W))
            self.weights_t.append(np.ascontiguousarray(c * W.T, dtype=dt))
            self.biases.append(np.ascontiguousarray(c * b, dtype=dt))
        self.half = half
        pe = net.encoding.pe
        self.keep = pe.keep.cpu().numpy().astype(np.int64)
        self.freqs = pe.freqs.cpu().numpy().astype(dt)
        self.n_freqs = int(pe.n_freqs)
        self.in_features = int(pe.in_features)
        if self.in_features != 9:
            raise ValueError(f"expected the 9 raw features of encode_inputs, got {self.in_features}")
        if not np.array_equal(pe.freqs.cpu().numpy(), 2.0 ** np.arange(self.n_freqs)):
            raise ValueError("the positional encoding's frequencies must be 1, 2, 4, ...")
        # first layer split into q-only and per-point columns
        F = self.in_features
        col_feature = np.concatenate([self.keep, np.tile(np.arange(F), 2 * self.n_freqs)])
        q_col = np.isin(col_feature, Q_FEATURES)
        self.q_feat = Q_FEATURES[Q_FEATURES < F]
        self.p_feat = np.setdiff1d(np.arange(F), self.q_feat)
        self._keep_of = {
            "q": np.flatnonzero(np.isin(self.q_feat, self.keep)),
            "p": np.flatnonzero(np.isin(self.p_feat, self.keep)),
            "all": self.keep,
        }
        W0 = self.weights_t[0]
        self._W0q = np.ascontiguousarray(W0[q_col])
        self._W0p = np.ascontiguousarray(W0[~q_col])
        self._rows = (  # the per-row gradient kernel's tables (the same weight arrays: one copy in cache)
            self.keep,
            pe.freqs.cpu().double().numpy(),
            tuple(self.weights_t),
            tuple(self.biases),
            np.array([1.0 / c for c in sc]),
            np.array([_ACT_CODES[a[0] if a else None] for a in self.acts], dtype=np.int64),
            np.array([a[1] if a else 1.0 for a in self.acts]),
        )

    @staticmethod
    def _act(name_beta, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(activation, its derivative) of pre-activations ``a``."""
        name, beta = name_beta
        if name == "silu":
            s = _sigmoid(a)
            h = a * s
            return h, h + s * (1.0 - h)
        if name == "relu":
            return np.maximum(a, 0.0), (a > 0).astype(a.dtype)
        if name == "softplus":
            return np.logaddexp(0.0, beta * a) / beta, _sigmoid(beta * a)
        t = np.tanh(a)
        return t, 1.0 - t * t

    @staticmethod
    def _value(name_beta, a: np.ndarray) -> np.ndarray:
        """The activation of ``a`` (a temporary, overwritten); for silu ``a`` holds half the pre-activation."""
        name, beta = name_beta
        if name == "silu":
            t = np.tanh(a)
            t *= a
            t += a
            return t
        if name == "relu":
            return np.maximum(a, 0.0, out=a)
        if name == "softplus":
            return np.logaddexp(0.0, beta * a) / beta
        return np.tanh(a, out=a)

    def encode(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Raw features ``[q1rel, q2..q7, r, z]`` (B, K, 9) of q (B, 7) with p (B, K, 3) (``encode_inputs``)."""
        q1rel = q[:, None, 0] - np.arctan2(p[..., 1], p[..., 0])
        q1rel = np.pi - np.remainder(np.pi - q1rel, 2.0 * np.pi)
        B, K = p.shape[:2]
        x = np.empty((B, K, 9))
        x[..., 0] = q1rel
        x[..., 1:7] = q[:, None, 1:]
        x[..., 7] = np.hypot(p[..., 0], p[..., 1])
        x[..., 8] = p[..., 2]
        return x

    def _pe(self, x: np.ndarray, features: str) -> np.ndarray:
        """Encoding columns of raw features ``"q"`` (``q_feat``), ``"p"`` (``p_feat``) or ``"all"``, in the
        encoding's order, from their values x (N, n_features)."""
        x = x.astype(self.dtype, copy=False)
        keep = x[:, self._keep_of[features]]
        if not self.n_freqs:
            return np.ascontiguousarray(keep)
        fx = (x[:, None, :] * self.freqs[:, None]).reshape(len(x), -1)
        return np.concatenate([keep, np.sin(fx), np.cos(fx)], axis=1)

    def values(self, x: np.ndarray, encoded: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(B, K) outputs at raw features x (B, K, F): values only (no derivatives kept).

        ``encoded``: the q-only (B, ·) and per-point (B*K, ·) encodings, if already computed."""
        B, K, _ = x.shape
        if encoded is None:
            hq = self._pe(x[:, 0, self.q_feat], "q")  # (B, ·): one row per configuration
            hp = self._pe(x[..., self.p_feat].reshape(B * K, -1), "p")
        else:
            hq, hp = encoded
        a = (hp @ self._W0p).reshape(B, K, -1)
        a += (hq @ self._W0q + self.biases[0])[:, None, :]
        a = a.reshape(B * K, -1)
        h = a if self.acts[0] is None else self._value(self.acts[0], a)
        for Wt, b, act in zip(self.weights_t[1:], self.biases[1:], self.acts[1:], strict=True):
            a = h @ Wt
            a += b
            h = a if act is None else self._value(act, a)
        return h.reshape(B, K)

    def rows_grad(self, xs: np.ndarray) -> np.ndarray:
        """(B, F) float64 gradient of the output w.r.t. the raw features at rows xs (B, F)."""
        xs = np.ascontiguousarray(xs, dtype=np.float64)
        if self.compiled:
            return _rows_grad_compiled(xs, *self._rows)
        h = self._pe(xs, "all")
        derivs = []
        for Wt, b, act, half in zip(self.weights_t, self.biases, self.acts, self.half, strict=True):
            a = h @ Wt + b
            if half:
                a = 2.0 * a
            h, da = (a, None) if act is None else self._act(act, a)
            derivs.append(da)
        g = np.ones((len(xs), 1), dtype=self.dtype)
        for Wt, da, half in zip(reversed(self.weights_t), reversed(derivs), reversed(self.half), strict=True):
            if da is not None:
                g = g * da
            g = g @ Wt.T
            if half:
                g = 2.0 * g
        gx = np.zeros((len(xs), self.in_features), dtype=self.dtype)
        n_keep = len(self.keep)
        gx[:, self.keep] = g[:, :n_keep]
        if self.n_freqs:  # reverse pass of the positional encoding
            F, nk = self.in_features, self.n_freqs
            f = self.freqs[:, None]
            fxs = xs.astype(self.dtype)[:, None, :] * f  # (B, nk, F)
            gs = g[:, n_keep : n_keep + nk * F].reshape(-1, nk, F)
            gc = g[:, n_keep + nk * F :].reshape(-1, nk, F)
            gx += (f * (gs * np.cos(fxs) - gc * np.sin(fxs))).sum(axis=1)
        return gx.astype(np.float64)

    def min_distance_and_grad(self, q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``C(q) = min_k c±(q, p_k)``, its gradient and the minimiser, as ``DistanceNet.min_distance_and_grad``.

        Args:
            q: (B, 7) rad. points: (B, K, 3) m, one set per configuration.

        Returns:
            C (B,) rad, dC/dq (B, 7) (float64), index of the minimising point (B,).
        """
        B, K = points.shape[:2]
        q, points = np.asarray(q, dtype=np.float64), np.asarray(points, dtype=np.float64)
        if self.compiled:
            hq = np.empty((B, self._W0q.shape[0]), dtype=self.dtype)
            hp = np.empty((B * K, self._W0p.shape[0]), dtype=self.dtype)
            x = _encode_compiled(
                q, points, self.n_freqs, self.q_feat, self.p_feat, self._keep_of["q"], self._keep_of["p"], hq, hp
            )
            d_all = self.values(x, (hq, hp))
        else:
            x = self.encode(q, points)
            d_all = self.values(x)
        idx = d_all.argmin(axis=1)
        rows = np.arange(B)
        gx = self.rows_grad(x[rows, idx])
        assert Q1REL == 0  # d q1rel / d q1 = 1; the other joints map one to one
        return d_all[rows, idx].astype(np.float64), gx[:, :7], idx
