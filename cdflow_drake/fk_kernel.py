"""The compiled forward kinematics shared by the culler's sphere centres and the per-link head's frames.

The kinematic tree as flat tables per step s (from a ``TorchPanda``): the parent slot ``pslot[s]``; a fixed
step ``X[s+1] = X[pslot] A[s]``; a joint ``X[s+1] = X[pslot] A[s] Rot(q[qi[s]]) C[s]`` with Rodrigues'
``Rot = I + sin(q) K1[s] + (1 - cos(q)) K2[s]``. Slot 0 is the world.
"""

from __future__ import annotations

import math

import numpy as np

from .compiled import njit


@njit
def mul4(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The product of two 4 x 4 matrices (explicit loops: no BLAS call per step)."""
    out = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j] + a[i, 3] * b[3, j]
    return out


@njit
def fill_slots(qb, pslot, joint, A, C, K1, K2, qi, X, T):
    """Every slot's world pose into X (S + 1, 4, 4) for one configuration ``qb`` (7,); T is a (4, 4) scratch with
    T[3, 3] = 1."""
    X[0] = np.eye(4)
    for s in range(pslot.shape[0]):
        P = mul4(X[pslot[s]], A[s])
        if not joint[s]:
            X[s + 1] = P
            continue
        th = qb[qi[s]]
        sn, cs = math.sin(th), 1.0 - math.cos(th)
        for i in range(3):
            for j in range(3):
                T[i, j] = (1.0 if i == j else 0.0) + sn * K1[s, i, j] + cs * K2[s, i, j]
        X[s + 1] = mul4(mul4(P, T), C[s])
