"""A numpy copy of a distance network's distance path, for the small batches a planner sends.

One planner step asks for one configuration against ~64 culled points: a few hundred kFLOP, where torch's
per-operator dispatch (~40 operators, several microseconds each) costs more than the arithmetic. This class
runs the same computation (encoding, positional encoding, MLP, argmin, reverse pass of the minimiser) in
float32 numpy. It is a snapshot of the weights when it is built; it agrees with
:meth:`DistanceNet.min_distance_and_grad` to float32 rounding (tested).
"""

from __future__ import annotations

import numpy as np
import torch

from .encoding import Q1REL


def _sigmoid(a: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * a))  # no overflow warnings for large |a|


class NumpyDistanceHead:
    """``c±(q, p)`` of a :class:`~cdflow_drake.models.field_net.DistanceNet` in numpy (the net's float dtype).

    Args:
        net: the network (its ``distance_steps()`` and ``encoding.pe`` are copied).
    """

    def __init__(self, net) -> None:
        steps = net.distance_steps()
        if steps[-1][0].out_features != 1:
            raise ValueError("the distance path must end in one output")
        dt = self.dtype = np.float64 if next(net.parameters()).dtype == torch.float64 else np.float32
        self.weights_t = [lin.weight.detach().cpu().numpy().astype(dt).T.copy() for lin, _ in steps]
        self.weights = [lin.weight.detach().cpu().numpy().astype(dt).copy() for lin, _ in steps]
        self.biases = [
            (lin.bias.detach().cpu().numpy().astype(dt) if lin.bias is not None else dt(0.0)) for lin, _ in steps
        ]
        self.acts = [None if act is None else (act.name, float(act.beta)) for _, act in steps]
        pe = net.encoding.pe
        self.keep = pe.keep.cpu().numpy()
        self.freqs = pe.freqs.cpu().numpy().astype(dt)
        self.n_freqs = int(pe.n_freqs)
        self.in_features = int(pe.in_features)

    @staticmethod
    def _act(name_beta, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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

    def encode(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Raw features ``[q1rel, q2..q7, r, z]`` (B, K, 9) of q (B, 7) with p (B, K, 3) (``encode_inputs``)."""
        q1rel = q[:, None, 0] - np.arctan2(p[..., 1], p[..., 0])
        q1rel = np.pi - np.remainder(np.pi - q1rel, 2.0 * np.pi)
        B, K = p.shape[:2]
        x = np.empty((B, K, 9), dtype=self.dtype)
        x[..., 0] = q1rel
        x[..., 1:7] = q[:, None, 1:]
        x[..., 7] = np.hypot(p[..., 0], p[..., 1])
        x[..., 8] = p[..., 2]
        return x

    def min_distance_and_grad(self, q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``C(q) = min_k c±(q, p_k)``, its gradient and the minimiser, as ``DistanceNet.min_distance_and_grad``.

        Args:
            q: (B, 7) rad. points: (B, K, 3) m, one set per configuration.

        Returns:
            C (B,) rad, dC/dq (B, 7) (float64), index of the minimising point (B,).
        """
        B, K = points.shape[:2]
        x = self.encode(np.asarray(q, dtype=np.float64), np.asarray(points, dtype=np.float64)).reshape(B * K, 9)
        fx = (x[:, None, :] * self.freqs[:, None]).reshape(B * K, -1) if self.n_freqs else None
        parts = [x[:, self.keep]]
        if fx is not None:
            parts += [np.sin(fx), np.cos(fx)]
        h = np.concatenate(parts, axis=1)
        derivs = []
        for Wt, b, act in zip(self.weights_t, self.biases, self.acts, strict=True):
            a = h @ Wt + b
            if act is None:
                h, da = a, None
            else:
                h, da = self._act(act, a)
            derivs.append(da)
        d_all = h.reshape(B, K)
        idx = d_all.argmin(axis=1)
        rows = np.arange(B) * K + idx
        g = np.ones((B, 1), dtype=self.dtype)
        for W, da in zip(reversed(self.weights), reversed(derivs), strict=True):
            if da is not None:
                g = g * da[rows]
            g = g @ W
        # reverse pass of the positional encoding at the minimisers
        xs = x[rows]
        gx = np.zeros((B, self.in_features), dtype=self.dtype)
        n_keep = len(self.keep)
        gx[:, self.keep] = g[:, :n_keep]
        if self.n_freqs:
            F, nk = self.in_features, self.n_freqs
            f = self.freqs[:, None]
            fxs = xs[:, None, :] * f  # (B, nk, F)
            gs = g[:, n_keep : n_keep + nk * F].reshape(B, nk, F)
            gc = g[:, n_keep + nk * F :].reshape(B, nk, F)
            gx += (f * (gs * np.cos(fxs) - gc * np.sin(fxs))).sum(axis=1)
        assert Q1REL == 0  # d q1rel / d q1 = 1; the other joints map one to one
        return d_all[np.arange(B), idx].astype(np.float64), gx[:, :7].astype(np.float64), idx
