"""A numpy copy of a per-link network's heads (:class:`LinkCDFNet`) for the small batches a planner sends.

One planner step asks for one configuration against 7 groups x 16 culled points: about a million
multiply-adds, where torch's per-operator dispatch (and numpy's, a few dozen small calls) costs more than the
arithmetic. With numba, a frames-mode network runs as one compiled call (``_link_head_compiled``): forward
kinematics, encoding, every group's MLP over its candidates, the minimum per group and the analytic gradient of
each group's minimiser, in float64. Without numba (or another architecture): values of every (group, point)
pair by numpy in the network's dtype, then the gradient of each minimiser by one forward and reverse pass of
that row. A snapshot of the weights when it is built; agrees with the torch network to float32 rounding (tested).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..compiled import HAVE_NUMBA, INSTALL_HINT, njit
from ..fk_kernel import fill_slots, mul4


def _sigmoid(a: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):  # exp(-a) overflows to inf for large negative a: sigmoid 0, as it should be
        return 1.0 / (1.0 + np.exp(-a))


def _silu(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = _sigmoid(a)
    h = a * s
    return h, h + s * (1.0 - h)


@njit
def _frames_compiled(q, pslot, joint, A, C, K1, K2, qi, frame_slots, joint_slots, XCM, axes):
    """Link frames (B, G, 4, 4) and joint origins / axes (B, 7, 3) of q (B, 7) (see ``NumpyFrames``)."""
    B = q.shape[0]
    S = pslot.shape[0]
    G = frame_slots.shape[0]
    F = np.empty((B, G, 4, 4))
    o = np.empty((B, 7, 3))
    w = np.empty((B, 7, 3))
    X = np.empty((S + 1, 4, 4))
    T = np.zeros((4, 4))
    T[3, 3] = 1.0
    for b in range(B):
        fill_slots(q[b], pslot, joint, A, C, K1, K2, qi, X, T)
        for g in range(G):
            F[b, g] = X[frame_slots[g]]
        for j in range(7):
            M = X[joint_slots[j]] @ XCM[j]
            for i in range(3):
                o[b, j, i] = M[i, 3]
                w[b, j, i] = M[i, 0] * axes[j, 0] + M[i, 1] * axes[j, 1] + M[i, 2] * axes[j, 2]
    return F, o, w


@njit
def _grad_rows_compiled(x, g, keep, freqs, W1, b1, Wmid, bmid, wlast, mask):
    """d c_g / d(raw features) (R, 9) of rows x (R, 9) of groups g (R,) through the encoding and a SiLU MLP with
    equal hidden widths: W1 (G, E, H) (masked rows zero), b1 (G, H), Wmid (L, G, H, H), bmid (L, G, H),
    wlast (G, H) (the output layer's weights); float64 arithmetic."""
    R = x.shape[0]
    nk = freqs.shape[0]
    nkeep = keep.shape[0]
    E = W1.shape[1]
    H = W1.shape[2]
    L = Wmid.shape[0]
    out = np.zeros((R, 9))
    e = np.empty(E)
    a = np.empty(H)
    hs = np.empty(H)
    ds = np.empty((L + 1, H))
    gr = np.empty(H)
    ge = np.empty(E)
    for r in range(R):
        k = g[r]
        for i in range(nkeep):
            e[i] = x[r, keep[i]]
        for f in range(nk):
            for c in range(9):
                v = freqs[f] * x[r, c]
                e[nkeep + f * 9 + c] = math.sin(v)
                e[nkeep + nk * 9 + f * 9 + c] = math.cos(v)
        for j in range(H):
            acc = b1[k, j]
            for i in range(E):
                acc += e[i] * W1[k, i, j]
            a[j] = acc
        for layer in range(L + 1):
            for j in range(H):
                sg = 1.0 / (1.0 + math.exp(-a[j])) if a[j] > -60.0 else 0.0
                h = a[j] * sg
                hs[j] = h
                ds[layer, j] = h + sg * (1.0 - h)
            if layer == L:
                break
            for j in range(H):
                acc = bmid[layer, k, j]
                for i in range(H):
                    acc += hs[i] * Wmid[layer, k, i, j]
                a[j] = acc
        for j in range(H):
            gr[j] = wlast[k, j] * ds[L, j]
        for layer in range(L - 1, -1, -1):
            for i in range(H):
                acc = 0.0
                for j in range(H):
                    acc += Wmid[layer, k, i, j] * gr[j]
                hs[i] = acc * ds[layer, i]
            for i in range(H):
                gr[i] = hs[i]
        for i in range(E):
            acc = 0.0
            for j in range(H):
                acc += W1[k, i, j] * gr[j]
            ge[i] = acc
        for i in range(nkeep):
            out[r, keep[i]] += ge[i]
        for f in range(nk):
            for c in range(9):
                v = freqs[f] * x[r, c]
                out[r, c] += freqs[f] * (ge[nkeep + f * 9 + c] * math.cos(v) - ge[nkeep + nk * 9 + f * 9 + c] * math.sin(v))
        for c in range(9):
            if not mask[k, c]:
                out[r, c] = 0.0
    return out


# exp(x) = e(x / 128)^128 with e a degree-14 Taylor polynomial on |x / 128| <= 0.5: branch-free and vectorisable
# (numba's math.exp is a scalar libm call); relative error ~1e-14


@njit(inline="always", fastmath={"contract"}, error_model="numpy")
def _sigmoid1(a):
    """1 / (1 + exp(-a)) (float64); a is clamped to +-64 inside the exponential (sigmoid(-64) = 1.6e-28)."""
    x = a * (-1.0 / 128.0)
    x = x if x < 0.5 else 0.5
    x = x if x > -0.5 else -0.5
    p = 1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x * (1.0 / 24.0 + x * (1.0 / 120.0 + x * (1.0 / 720.0 + x * (
        1.0 / 5040.0 + x * (1.0 / 40320.0 + x * (1.0 / 362880.0 + x * (1.0 / 3628800.0 + x * (1.0 / 39916800.0 + x * (
            1.0 / 479001600.0 + x * (1.0 / 6227020800.0 + x * (1.0 / 87178291200.0))))))))))))))
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return 1.0 / (1.0 + p)


@njit(fastmath={"contract"}, error_model="numpy")
def _silu_rows(A, n):
    """In place on rows 0..n-1 of A (N, H): A <- A sigmoid(A)."""
    H = A.shape[1]
    for r in range(n):
        for j in range(H):
            a = A[r, j]
            A[r, j] = a * _sigmoid1(a)


@njit(fastmath={"reassoc", "contract"}, error_model="numpy")
def _dense(h, n, WT, bias, out):
    """out[r] = WT h[r] + bias for rows 0..n-1: h (N, n_in), WT (J, n_in), bias (J,), out (N, J); four rows at a
    time (dot products summed in any order: vectorised)."""
    J, n_in = WT.shape
    r = 0
    while r + 4 <= n:
        for j in range(J):
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            a3 = 0.0
            for i in range(n_in):
                w = WT[j, i]
                a0 += h[r, i] * w
                a1 += h[r + 1, i] * w
                a2 += h[r + 2, i] * w
                a3 += h[r + 3, i] * w
            bj = bias[j]
            out[r, j] = a0 + bj
            out[r + 1, j] = a1 + bj
            out[r + 2, j] = a2 + bj
            out[r + 3, j] = a3 + bj
        r += 4
    while r < n:
        for j in range(J):
            acc = 0.0
            for i in range(n_in):
                acc += h[r, i] * WT[j, i]
            out[r, j] = acc + bias[j]
        r += 1


@njit(fastmath={"reassoc", "contract"}, error_model="numpy")
def _matvec(M, x, out):
    """out = M x: M (J, n_in), x (n_in,), out (J,)."""
    J, n_in = M.shape
    for j in range(J):
        acc = 0.0
        for i in range(n_in):
            acc += M[j, i] * x[i]
        out[j] = acc


@njit(error_model="numpy")
def _encode(x, n_in, nk, e, off):
    """``[x, sin(2^f x), cos(2^f x)]`` of x[0..n_in-1] into e[off:] (layout: x, sines f-major, cosines), by angle
    doubling from sin x, cos x."""
    for c in range(n_in):
        v = x[c]
        e[off + c] = v
        if nk == 0:
            continue
        s = math.sin(v)
        co = math.cos(v)
        e[off + n_in + c] = s
        e[off + n_in + nk * n_in + c] = co
        for f in range(1, nk):
            s, co = 2.0 * s * co, (co - s) * (co + s)
            e[off + n_in + f * n_in + c] = s
            e[off + n_in + nk * n_in + f * n_in + c] = co


@njit(error_model="numpy")
def _decode_grad(e, ge, n_in, nk, off, out):
    """out[c] = d(ge . encoding)/dx_c for the encoding e[off:] of n_in inputs (``_encode``'s layout)."""
    for c in range(n_in):
        acc = ge[off + c]
        fr = 1.0
        for f in range(nk):
            s = e[off + n_in + f * n_in + c]
            co = e[off + n_in + nk * n_in + f * n_in + c]
            acc += fr * (ge[off + n_in + f * n_in + c] * co - ge[off + n_in + nk * n_in + f * n_in + c] * s)
            fr *= 2.0
        out[c] = acc


@njit(error_model="numpy")
def _link_head_compiled(q, pts, idx, all_groups, pslot, joint, A, C, K1, K2, qi, frame_slots, joint_slots, XCM, axes,
                       qmask, nk, WpT, Wp, WqT, Wq, b1, WmT, Wm, bm, wlast, blast):
    """Frames-mode per-group values, their minimiser's gradients and the minimising group, for q (B, 7) and the
    candidates ``pts[idx]`` (idx (G, B, K) into pts (M, 3), m).

    The kinematic tables as in ``fk_kernel``; frame_slots (G,), joint_slots (7,), XCM (7, 4, 4), axes (7, 3) as in
    ``_frames_compiled``; qmask (G, 6) which of q2..q7 group g reads. First layer split into the point's encoding
    (P = 3 + 6 nk rows: WpT (G, H, P), Wp (G, P, H)) and q2..q7's (Q = 6 + 12 nk rows: WqT (G, H, Q), Wq (G, Q, H)),
    masked rows zero, bias b1 (G, H); hidden layers WmT / Wm (L, G, H, H) (transposed / not), bm (L, G, H); output
    wlast (G, H), blast (G,). Returns values (B, G), gradients (B, G, 7) (every group's when ``all_groups``, else
    only the minimising group's, the rest zero) and the minimising group (B,).
    """
    B = q.shape[0]
    G, _, K = idx.shape
    H = WpT.shape[1]
    P = WpT.shape[2]
    Q = WqT.shape[2]
    L = WmT.shape[0]
    S = pslot.shape[0]
    vals = np.empty((B, G))
    grads = np.zeros((B, G, 7))
    gbest = np.empty(B, np.int64)
    X = np.empty((S + 1, 4, 4))
    T = np.zeros((4, 4))
    T[3, 3] = 1.0
    o = np.empty((7, 3))
    w = np.empty((7, 3))
    eq = np.empty(Q)
    HQ = np.empty((G, H))
    pl = np.empty(3)
    ep = np.empty((K, P))
    Ha = np.empty((K, H))
    Hb = np.empty((K, H))
    best_e = np.empty((G, P))
    best_r = np.empty(G, np.int64)
    a = np.empty(H)
    hs = np.empty(H)
    ds = np.empty((L + 1, H))
    gr = np.empty(H)
    ge_p = np.empty(P)
    ge_q = np.empty(Q)
    gx = np.empty(3)
    gq = np.empty(6)
    for b in range(B):
        fill_slots(q[b], pslot, joint, A, C, K1, K2, qi, X, T)
        for j in range(7):
            M = mul4(X[joint_slots[j]], XCM[j])
            for i in range(3):
                o[j, i] = M[i, 3]
                w[j, i] = M[i, 0] * axes[j, 0] + M[i, 1] * axes[j, 1] + M[i, 2] * axes[j, 2]
        _encode(q[b, 1:], 6, nk, eq, 0)  # q2..q7 (masked per group by the zero rows of Wq)
        for g in range(G):
            F = X[frame_slots[g]]
            _matvec(WqT[g], eq, HQ[g])
            for j in range(H):
                HQ[g, j] += b1[g, j]
            for r in range(K):
                p = pts[idx[g, b, r]]
                dx, dy, dz = p[0] - F[0, 3], p[1] - F[1, 3], p[2] - F[2, 3]
                for c in range(3):  # R^T (p - t)
                    pl[c] = F[0, c] * dx + F[1, c] * dy + F[2, c] * dz
                _encode(pl, 3, nk, ep[r], 0)
            _dense(ep, K, WpT[g], HQ[g], Ha)
            _silu_rows(Ha, K)
            for layer in range(L):
                _dense(Ha, K, WmT[layer, g], bm[layer, g], Hb)
                _silu_rows(Hb, K)
                Ha, Hb = Hb, Ha
            rb = 0
            vb = np.inf
            for r in range(K):
                acc = blast[g]
                for j in range(H):
                    acc += Ha[r, j] * wlast[g, j]
                if acc < vb or acc != acc:  # a NaN is the minimum (as numpy's argmin)
                    vb, rb = acc, r
                    if acc != acc:
                        break
            vals[b, g] = vb
            best_r[g] = rb
            best_e[g] = ep[rb]
        gb = 0
        for g in range(1, G):
            if vals[b, g] < vals[b, gb] or vals[b, g] != vals[b, g]:
                gb = g
                if vals[b, g] != vals[b, g]:
                    break
        gbest[b] = gb
        for g in range(G):
            if not all_groups and g != gb:
                continue
            # the minimising row again, keeping each layer's SiLU derivative, then the reverse pass
            F = X[frame_slots[g]]
            e = best_e[g]
            _matvec(WpT[g], e, a)
            for j in range(H):
                a[j] += HQ[g, j]
            for layer in range(L + 1):
                for j in range(H):
                    s = _sigmoid1(a[j])
                    h = a[j] * s
                    hs[j] = h
                    ds[layer, j] = h + s * (1.0 - h)
                if layer == L:
                    break
                _matvec(WmT[layer, g], hs, a)
                for j in range(H):
                    a[j] += bm[layer, g, j]
            for j in range(H):
                gr[j] = wlast[g, j] * ds[L, j]
            for layer in range(L - 1, -1, -1):
                _matvec(Wm[layer, g], gr, hs)
                for i in range(H):
                    gr[i] = hs[i] * ds[layer, i]
            _matvec(Wp[g], gr, ge_p)
            _matvec(Wq[g], gr, ge_q)
            _decode_grad(e, ge_p, 3, nk, 0, gx)
            _decode_grad(eq, ge_q, 6, nk, 0, gq)
            out = grads[b, g]
            for m in range(6):
                out[m + 1] = gq[m] if qmask[g, m] else 0.0
            # d c / d q_j = gx . d p_L / d q_j = -(R gx) . (w_j x (p - o_j)) = -((p - o_j) x u) . w_j, u = R gx, j <= g
            u0 = F[0, 0] * gx[0] + F[0, 1] * gx[1] + F[0, 2] * gx[2]
            u1 = F[1, 0] * gx[0] + F[1, 1] * gx[1] + F[1, 2] * gx[2]
            u2 = F[2, 0] * gx[0] + F[2, 1] * gx[1] + F[2, 2] * gx[2]
            p = pts[idx[g, b, best_r[g]]]
            for j in range(min(g + 1, 7)):
                r0, r1, r2 = p[0] - o[j, 0], p[1] - o[j, 1], p[2] - o[j, 2]
                out[j] -= (r1 * u2 - r2 * u1) * w[j, 0] + (r2 * u0 - r0 * u2) * w[j, 1] + (r0 * u1 - r1 * u0) * w[j, 2]
    return vals, grads, gbest



def _kernel_tables(head) -> tuple | None:
    """The float64 weight tables of ``link_head_compiled`` for a ``NumpyLinkHead`` in frames mode (None when the
    network does not fit the kernel: not frames mode, unequal hidden widths, other frequencies than 2^k)."""
    if head.frames is None:
        return None
    W = head.W
    widths = {w.shape[2] for w in W[:-1]}
    nk = len(head.freqs)
    if (len(widths) != 1 or len(W) < 2 or W[-1].shape[2] != 1 or list(head.keep) != list(range(9))
            or not np.array_equal(head.freqs, 2.0 ** np.arange(nk)) or not head.mask[:, :3].all()):
        return None
    f64 = np.float64
    p_rows = [0, 1, 2] + [9 + k * 9 + c for k in range(nk) for c in range(3)] + [
        9 + 9 * nk + k * 9 + c for k in range(nk) for c in range(3)]
    q_rows = [3 + m for m in range(6)] + [9 + k * 9 + 3 + m for k in range(nk) for m in range(6)] + [
        9 + 9 * nk + k * 9 + 3 + m for k in range(nk) for m in range(6)]
    W1 = head.W1.astype(f64)  # (G, E, H), masked rows zero (their cosines folded into b1)
    Wp = np.ascontiguousarray(W1[:, p_rows])
    Wq = np.ascontiguousarray(W1[:, q_rows])
    G, H = W1.shape[0], W1.shape[2]
    if len(W) > 2:
        Wm = np.ascontiguousarray(np.stack([w.astype(f64) for w in W[1:-1]]))
        bm = np.ascontiguousarray(np.stack([b[:, 0].astype(f64) for b in head.b[1:-1]]))
    else:
        Wm, bm = np.zeros((0, G, H, H)), np.zeros((0, G, H))
    fr = head.frames
    return (*fr._tab, *fr._fj, np.ascontiguousarray(head.mask[:, 3:]), nk,
            np.ascontiguousarray(Wp.transpose(0, 2, 1)), Wp, np.ascontiguousarray(Wq.transpose(0, 2, 1)), Wq,
            np.ascontiguousarray(head.b1.astype(f64)), np.ascontiguousarray(Wm.transpose(0, 1, 3, 2)), Wm, bm,
            np.ascontiguousarray(W[-1][:, :, 0].astype(f64)), np.ascontiguousarray(head.b[-1][:, 0, 0].astype(f64)))


class NumpyFrames:
    """Forward kinematics of the group frames (``link_net.FRAME_LINKS``) and the joint axes, in numpy (float64).

    Read from a ``TorchPanda``'s kinematic tree; for the few configurations of a planner step.
    """

    def __init__(self, robot, links: list[int]) -> None:
        self.steps = []
        for slot, pslot, X_PF, X_MC, axis, qi, X_FM in robot._steps:
            self.steps.append((slot, pslot, np.asarray(X_PF), np.asarray(X_MC),
                               None if axis is None else np.asarray(axis, dtype=np.float64), qi, np.asarray(X_FM)))
        self.n_slots = 1 + len(self.steps)
        self.frame_slots = [robot._link_slot[i] for i in links]
        self.joint = []  # per arm joint: (child slot, X_CM of that slot, axis in the joint frame)
        for qi in range(7):
            slot, _, _, _, axis, _, _ = robot._steps[robot._joint_step[qi]]
            self.joint.append((slot, np.asarray(robot._X_CM[slot]), np.asarray(axis, dtype=np.float64)))

        # the same tree as flat tables for the compiled kernel
        S = len(self.steps)
        self._tab = (np.zeros(S, np.int64), np.zeros(S, np.bool_), np.zeros((S, 4, 4)), np.tile(np.eye(4), (S, 1, 1)),
                     np.zeros((S, 3, 3)), np.zeros((S, 3, 3)), np.zeros(S, np.int64))
        pslot, joint, A, C, K1, K2, qidx = self._tab
        for k, (_slot, ps, X_PF, X_MC, axis, qi, X_FM) in enumerate(self.steps):
            pslot[k] = ps
            if axis is None:
                A[k] = X_PF @ X_FM @ X_MC
                continue
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            joint[k], A[k], C[k], K1[k], K2[k], qidx[k] = True, X_PF, X_MC, K, K @ K, qi
        self._fj = (np.asarray(self.frame_slots, np.int64), np.array([j[0] for j in self.joint], np.int64),
                    np.stack([j[1] for j in self.joint]), np.stack([j[2] for j in self.joint]))

    def __call__(self, q: np.ndarray):
        """q (B, 7) -> frames R (B, G, 3, 3), t (B, G, 3); joint origins o (B, 7, 3) and unit axes w (B, 7, 3)."""
        if HAVE_NUMBA:
            F, o, w = _frames_compiled(np.ascontiguousarray(q, dtype=np.float64), *self._tab, *self._fj)
            return F[..., :3, :3], F[..., :3, 3], o, w
        B = len(q)
        X = np.empty((self.n_slots, B, 4, 4))
        X[0] = np.eye(4)
        for slot, pslot, X_PF, X_MC, axis, qi, X_FM in self.steps:
            P = X[pslot] @ X_PF
            if axis is None:
                X[slot] = P @ X_FM @ X_MC
                continue
            th = q[:, qi]
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            T = np.zeros((B, 4, 4))
            T[:, :3, :3] = np.eye(3) + np.sin(th)[:, None, None] * K + (1 - np.cos(th))[:, None, None] * (K @ K)
            T[:, 3, 3] = 1.0
            X[slot] = P @ T @ X_MC
        F = X[self.frame_slots].transpose(1, 0, 2, 3)  # (B, G, 4, 4)
        o = np.empty((B, 7, 3))
        w = np.empty((B, 7, 3))
        for j, (slot, X_CM, axis) in enumerate(self.joint):
            M = X[slot] @ X_CM
            o[:, j] = M[:, :3, 3]
            w[:, j] = M[:, :3, :3] @ axis
        return F[..., :3, :3], F[..., :3, 3], o, w


class NumpyLinkHead:
    """Per-group values and gradients of a ``LinkCDFNet`` in numpy. Shapes as in ``LinkCDFNet``.

    Args:
        net: the network (silu activation); its weights are copied.
        compiled: run frames-mode networks (equal hidden widths) through the fused numba kernel
            (``_link_head_compiled``, float64); None: when numba is available; False: the numpy path.
    """

    def __init__(self, net, compiled: bool | None = None) -> None:
        if net.config.activation != "silu":
            raise ValueError("NumpyLinkHead supports the silu activation only")
        if compiled and not HAVE_NUMBA:
            raise RuntimeError(f"NumpyLinkHead(compiled=True) needs numba: {INSTALL_HINT}")
        dt = np.float32 if next(net.parameters()).dtype.itemsize == 4 else np.float64
        self.dtype = dt
        self.W = [lin.weight.detach().cpu().numpy().astype(dt) for lin in net.layers]  # (G, in, out)
        self.b = [lin.bias.detach().cpu().numpy().astype(dt) for lin in net.layers]  # (G, 1, out)
        self.WT = [np.ascontiguousarray(w.transpose(0, 2, 1)) for w in self.W]
        self.mask = net.mask.cpu().numpy().astype(bool)  # (G, 9)
        self.keep = net.pe.keep.cpu().numpy()
        self.freqs = net.pe.freqs.cpu().numpy()
        self.G = self.mask.shape[0]
        self.frames = None
        if net.config.frames:
            from .link_net import frame_fk

            robot, links = frame_fk(torch.float64)
            self.frames = NumpyFrames(robot, links)
            # the first layer split into the point's features (per pair) and q2..q7's (per configuration)
            nk = len(self.freqs)
            p_rows = [0, 1, 2] + [9 + k * 9 + c for k in range(nk) for c in range(3)] + [
                9 + 9 * nk + k * 9 + c for k in range(nk) for c in range(3)]
            q_rows = [i for i in range(self.W[0].shape[1]) if i not in set(p_rows)]
            self.W1p = np.ascontiguousarray(self.W[0][:, p_rows])
            self.W1q = np.ascontiguousarray(self.W[0][:, q_rows])
        # first layer on the unmasked encoding: a masked raw feature is 0 (its kept value and sines 0, cosines 1),
        # so its rows are dropped from W1 and its cosine rows folded into the bias
        nk = len(self.freqs)
        active = np.concatenate([self.mask[:, self.keep], np.tile(self.mask, nk), np.tile(self.mask, nk)], 1)  # (G, E)
        n_lin = len(self.keep) + nk * 9
        cos_masked = ~active.copy()
        cos_masked[:, :n_lin] = False
        W1 = self.W[0] * active[:, :, None]
        self.b1 = (self.b[0][:, 0] + (self.W[0] * cos_masked[:, :, None]).sum(1)).astype(dt)  # (G, H)
        self.W1 = W1.astype(dt)  # (G, E, H), masked rows zero
        self.W1_flat = np.ascontiguousarray(W1.transpose(1, 0, 2).reshape(W1.shape[1], -1))  # (E, G H)
        self.b1_flat = self.b1.reshape(-1)
        self.W1T = np.ascontiguousarray(W1.transpose(0, 2, 1))
        # the compiled single-row gradient (numba; equal hidden widths): float64 copies of the weights
        self._compiled_grad = None
        widths = {w.shape[2] for w in self.W[:-1]}
        if HAVE_NUMBA and len(widths) == 1 and len(self.W) >= 2:
            f64 = np.float64
            Wmid = np.stack([w.astype(f64) for w in self.W[1:-1]]) if len(self.W) > 2 else np.zeros((0, self.G, 1, 1))
            bmid = np.stack([b[:, 0].astype(f64) for b in self.b[1:-1]]) if len(self.W) > 2 else np.zeros((0, self.G, 1))
            self._compiled_grad = (np.asarray(self.keep, np.int64), np.asarray(self.freqs, f64),
                                   np.ascontiguousarray(W1.astype(f64)), self.b1.astype(f64), np.ascontiguousarray(Wmid),
                                   np.ascontiguousarray(bmid), np.ascontiguousarray(self.W[-1][:, :, 0].astype(f64)),
                                   self.mask)
        # the fused one-call kernel (frames mode): float64 copies of the weights
        self._kernel = _kernel_tables(self) if (HAVE_NUMBA if compiled is None else compiled) else None
        self.compiled = self._kernel is not None
        """Whether ``group_values_and_grads`` (and the methods below) run the fused numba kernel."""

    @staticmethod
    def raw(q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Raw features [q1rel, q2..q7, r, z]: q (..., 7), p (..., 3) broadcast -> (..., 9) float64."""
        shape = np.broadcast_shapes(q.shape[:-1], p.shape[:-1])
        q = np.broadcast_to(q, (*shape, 7))
        p = np.broadcast_to(p, (*shape, 3))
        q1 = q[..., 0] - np.arctan2(p[..., 1], p[..., 0])
        q1 = np.pi - np.remainder(np.pi - q1, 2.0 * np.pi)
        r = np.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
        return np.concatenate([q1[..., None], q[..., 1:], r[..., None], p[..., 2:3]], axis=-1)

    def _pe(self, x: np.ndarray) -> np.ndarray:
        """Unmasked encoding ``[x[keep], sin(f x), cos(f x)]``: (..., 9) -> (..., E) in the weights' dtype."""
        fx = (x[..., None, :] * self.freqs[:, None]).reshape(*x.shape[:-1], -1)
        return np.concatenate([x[..., self.keep], np.sin(fx), np.cos(fx)], axis=-1).astype(self.dtype)

    def _hidden(self, h: np.ndarray) -> np.ndarray:
        """Layers after the first: (G, N, H) pre-activations -> (G, N) values."""
        n = len(self.W)
        for i in range(1, n):
            h = h * _sigmoid(h)
            h = np.matmul(h, self.W[i]) + self.b[i]
        return h[..., 0]

    def _forward(self, x: np.ndarray) -> np.ndarray:
        """Every group on shared rows: (N, 9) -> (G, N)."""
        a = self._pe(x) @ self.W1_flat + self.b1_flat  # (N, G H)
        return self._hidden(a.reshape(len(x), self.G, -1).transpose(1, 0, 2))

    def _forward_groups(self, x: np.ndarray) -> np.ndarray:
        """Group k on its own rows: (G, N, 9) -> (G, N)."""
        return self._hidden(np.matmul(self._pe(x), self.W1) + self.b1[:, None, :])

    def _frame_raw(self, q: np.ndarray, points: np.ndarray):
        """Frames mode: values (G, B, K), raw features (G, B K, 9) and the FK of q (B, 7) and per-group points
        (G, B, K, 3). The q2..q7 part of the first layer is computed once per (group, configuration)."""
        R, t, o, w = self.frames(q)
        G, B, K = points.shape[:3]
        rel = points - t.transpose(1, 0, 2)[:, :, None, :]  # (G, B, K, 3)
        pL = np.matmul(rel, R.transpose(1, 0, 2, 3))  # rows of R^T (p - t): (G, B, K, 3)
        qm = q[None, :, 1:] * self.mask[:, None, 3:]  # (G, B, 6)
        fq = (qm[..., None, :] * self.freqs[:, None]).reshape(G, B, -1)
        eq = np.concatenate([qm, np.sin(fq), np.cos(fq)], -1).astype(self.dtype)
        hq = np.matmul(eq, self.W1q) + self.b[0]  # (G, B, H)
        pl = pL.reshape(G, B * K, 3).astype(self.dtype)
        fp = (pl[..., None, :] * self.freqs.astype(self.dtype)[:, None]).reshape(G, B * K, -1)
        ep = np.concatenate([pl, np.sin(fp), np.cos(fp)], -1)
        a = (np.matmul(ep, self.W1p).reshape(G, B, K, -1) + hq[:, :, None, :]).reshape(G, B * K, -1)
        d = self._hidden(a).reshape(G, B, K)
        x = np.concatenate([pL, np.broadcast_to(qm[:, :, None, :], (G, B, K, 6))], -1).reshape(G, B * K, 9)
        return d, x, (R, t, o, w)

    def _frame_grad(self, x: np.ndarray, g: np.ndarray, b: np.ndarray, pts: np.ndarray, fk) -> np.ndarray:
        """Frames mode: d c_g / d q for rows x (R, 9) of groups g (R,), configurations b (R,), points (R, 3)."""
        gx = self._grad_raw(x, g)  # (R, 9)
        R, _, o, w = fk
        out = np.zeros((len(x), 7))
        out[:, 1:] = gx[:, 3:]
        # d c / d q_j = gx_p . d p_L / d q_j,  d p_L / d q_j = -R_k^T (w_j x (p - o_j)) for the joints j <= k
        # that move frame k; gx_p . (R^T v) = (R gx_p) . v and u . (w x r) = (r x u) . w
        u = np.matmul(R[b, g], gx[:, :3, None])[:, :, 0]  # (R, 3): R gx_p
        r = pts[:, None, :] - o[b]  # (R, 7, 3)
        u = u[:, None, :]
        rxu = np.stack([r[..., 1] * u[..., 2] - r[..., 2] * u[..., 1], r[..., 2] * u[..., 0] - r[..., 0] * u[..., 2],
                        r[..., 0] * u[..., 1] - r[..., 1] * u[..., 0]], axis=-1)
        jm = np.arange(7)[None] <= g[:, None]
        out -= (rxu * w[b]).sum(-1) * jm
        return out

    def _grad(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """d c_g / d q for rows x (R, 9) of groups g (R,): (R, 7) float64 (raw-feature mode)."""
        return self._grad_raw(x, g)[:, :7]

    def _grad_raw(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """d c_g / d(raw features) for rows x (R, 9) of groups g (R,): (R, 9) float64."""
        if self._compiled_grad is not None and len(x) <= 64:
            return _grad_rows_compiled(np.ascontiguousarray(x, dtype=np.float64), np.asarray(g, dtype=np.int64),
                                       *self._compiled_grad)
        fx = x[:, None, :] * self.freqs[:, None]  # (R, K, 9)
        h = self._pe(x)[:, None, :]  # (R, 1, E)
        a = np.matmul(h, self.W1[g]) + self.b1[g][:, None, :]
        n = len(self.W)
        ds = []
        for i in range(1, n):
            h, da = _silu(a)
            ds.append(da)
            a = np.matmul(h, self.W[i][g]) + self.b[i][g]
        gr = self.WT[n - 1][g]  # (R, 1, H)
        for i in range(n - 2, 0, -1):
            gr = np.matmul(gr * ds[i], self.WT[i][g])
        gr = np.matmul(gr * ds[0], self.W1T[g])[:, 0].astype(np.float64)  # (R, E)
        nk, F = len(self.freqs), 9
        n_keep = len(self.keep)
        gx = np.zeros((len(x), F))
        gx[:, self.keep] += gr[:, :n_keep]
        gs = gr[:, n_keep : n_keep + nk * F].reshape(-1, nk, F)
        gc = gr[:, n_keep + nk * F :].reshape(-1, nk, F)
        gx += (self.freqs[:, None] * (gs * np.cos(fx) - gc * np.sin(fx))).sum(1)
        return gx * self.mask[g]

    def min_distance_and_grad(self, q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``C = min_k min_p c_k``: q (B, 7), points (B, M, 3) -> (B,), (B, 7), minimising point index (B,)."""
        B, M = points.shape[:2]
        if self.frames is not None:
            d, x, fk = self._frame_raw(q, np.broadcast_to(points[None], (self.G, B, M, 3)))
            flat = d.transpose(1, 0, 2).reshape(B, -1)
            j = flat.argmin(axis=1)
            k, idx = j // M, j % M
            rows = np.arange(B)
            g = self._frame_grad(x[k, rows * M + idx], k, rows, points[rows, idx], fk)
            return flat[rows, j].astype(np.float64), g, idx
        x = self.raw(q[:, None, :], points).reshape(-1, 9)
        d = self._forward(x).reshape(self.G, B, M)
        flat = d.transpose(1, 0, 2).reshape(B, -1)
        j = flat.argmin(axis=1)
        k, idx = j // M, j % M
        rows = np.arange(B)
        g = self._grad(x[rows * M + idx], k)
        return flat[rows, j].astype(np.float64), g, idx

    def group_values_and_grads(self, q: np.ndarray, points: np.ndarray, idx: np.ndarray,
                               all_groups: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each group over its own candidates ``points[idx]``: q (B, 7) rad, points (M, 3) m, idx (G, B, K) ->
        values (B, G) rad, gradients (B, G, 7) and the minimising group (B,). With ``all_groups=False`` only the
        minimising group's gradient is computed (the other rows are zero on the compiled path)."""
        if self._kernel is not None:
            return _link_head_compiled(np.ascontiguousarray(q, dtype=np.float64), points, idx, all_groups,
                                       *self._kernel)
        vals, grads = self.group_min_and_grad(q, points[idx])
        return vals, grads, vals.argmin(axis=1)

    def _kernel_on(self, q: np.ndarray, points: np.ndarray, all_groups: bool):
        """The compiled kernel on per-group candidates points (G, B, K, 3)."""
        G, B, K = points.shape[:3]
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        idx = np.arange(G * B * K, dtype=np.int64).reshape(G, B, K)
        return self.group_values_and_grads(q, pts, idx, all_groups)

    def min_over_groups_and_grad(self, q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``C = min_k min_p c_k`` with each group over its own candidates: q (B, 7), points (G, B, K, 3) ->
        (B,), (B, 7); the gradient of the minimising (group, point) only (frames mode)."""
        if self._kernel is not None:
            vals, grads, k = self._kernel_on(q, points, all_groups=False)
            rows = np.arange(len(q))
            return vals[rows, k], grads[rows, k]
        if self.frames is None:
            vals, grads = self.group_min_and_grad(q, points)
            j = vals.argmin(axis=1)
            rows = np.arange(len(q))
            return vals[rows, j], grads[rows, j]
        _, B, K = points.shape[:3]
        d, x, fk = self._frame_raw(q, points)  # (G, B, K)
        flat = d.transpose(1, 0, 2).reshape(B, -1)
        j = flat.argmin(axis=1)
        k, idx = j // K, j % K
        rows = np.arange(B)
        g = self._frame_grad(x[k, rows * K + idx], k, rows, points[k, rows, idx], fk)
        return flat[rows, j].astype(np.float64), g

    def group_min_and_grad(self, q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each group over its own candidates: q (B, 7), points (G, B, K, 3) -> (B, G), (B, G, 7)."""
        if self._kernel is not None:
            return self._kernel_on(q, points, all_groups=True)[:2]
        G, B, K = points.shape[:3]
        if self.frames is not None:
            d, x, fk = self._frame_raw(q, points)
            j = d.argmin(axis=2)  # (G, B)
            vals = np.take_along_axis(d, j[..., None], axis=2)[..., 0].T.astype(np.float64)
            gi = np.repeat(np.arange(G), B)
            bi = np.tile(np.arange(B), G)
            rows = x[gi, bi * K + j.reshape(-1)]
            pts = points[gi, bi, j.reshape(-1)]
            g = self._frame_grad(rows, gi, bi, pts, fk).reshape(G, B, 7)
            return vals, g.transpose(1, 0, 2)
        x = self.raw(q[None, :, None, :], points).reshape(G, B * K, 9)
        d = self._forward_groups(x).reshape(G, B, K)
        j = d.argmin(axis=2)  # (G, B)
        vals = np.take_along_axis(d, j[..., None], axis=2)[..., 0].T.astype(np.float64)
        rows = x[np.arange(G)[:, None], np.arange(B)[None] * K + j]  # (G, B, 9)
        g = self._grad(rows.reshape(-1, 9), np.repeat(np.arange(G), B)).reshape(G, B, 7)
        return vals, g.transpose(1, 0, 2)
