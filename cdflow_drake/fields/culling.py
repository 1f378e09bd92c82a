"""Culling of a scene point set to the points nearest to the robot's link bounding spheres.

A learned field is evaluated on the ``k`` points nearest to the union of the link bounding spheres
(distance to the closest sphere surface). Two exact implementations of the same selection:

* compiled (numba): the points are grouped into the leaves of a KD-tree (scipy), each leaf bounded by a sphere;
  per configuration the leaves are visited in order of their lower bound and the visit stops once no leaf
  can beat the k-th best point. ~20 us for one configuration against a few thousand points.
* numpy/scipy (without numba): per sphere centre a k-nearest KD-tree query, pooled and ranked.
"""

from __future__ import annotations

import math

import numpy as np

from ..compiled import HAVE_NUMBA, njit
from ..fk_kernel import fill_slots


@njit
def _sphere_centres_compiled(q, pslot, joint, A, C, K1, K2, qi, link_slot, centers):
    """(B, L, 3) world centres; per step s: X[s+1] = X[pslot] A[s] (fixed) or X[pslot] A[s] Rot(q) C[s]."""
    B = q.shape[0]
    S = pslot.shape[0]
    L = link_slot.shape[0]
    out = np.empty((B, L, 3))
    X = np.empty((S + 1, 4, 4))
    T = np.zeros((4, 4))
    T[3, 3] = 1.0
    for b in range(B):
        fill_slots(q[b], pslot, joint, A, C, K1, K2, qi, X, T)
        for l_ in range(L):
            Xl = X[link_slot[l_]]
            for i in range(3):
                out[b, l_, i] = (
                    Xl[i, 0] * centers[l_, 0] + Xl[i, 1] * centers[l_, 1] + Xl[i, 2] * centers[l_, 2] + Xl[i, 3]
                )
    return out


@njit
def _nearest_compiled(pts, perm, c_start, c_end, c_centre, c_radius, cent, radii, k):
    """(B, k) original indices of the k points nearest to the spheres (sorted by score), by a leaf-bounded scan.

    pts (M, 3) are ordered leaf by leaf (leaf c holds pts[c_start[c]:c_end[c]], within c_radius[c] of
    c_centre[c]); perm maps this order back to the caller's indices.
    """
    B, L = cent.shape[0], cent.shape[1]
    n_leaves = c_start.shape[0]
    out = np.empty((B, k), dtype=np.int64)
    lb = np.empty(n_leaves)
    best_s = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    for b in range(B):
        for c in range(n_leaves):
            m = np.inf
            for l_ in range(L):
                dx = c_centre[c, 0] - cent[b, l_, 0]
                dy = c_centre[c, 1] - cent[b, l_, 1]
                dz = c_centre[c, 2] - cent[b, l_, 2]
                v = math.sqrt(dx * dx + dy * dy + dz * dz) - radii[l_]
                if v < m:
                    m = v
            lb[c] = m - c_radius[c]
        order = np.argsort(lb)
        n = 0
        thr = np.inf
        imax = 0
        for oi in range(n_leaves):
            c = order[oi]
            if n == k and lb[c] >= thr:
                break
            n, thr, imax = _scan_leaf(pts, c_start[c], c_end[c], cent, radii, b, 0, L, best_s, best_i, n, k, thr, imax)
        o = np.argsort(best_s)
        for t_ in range(k):
            out[b, t_] = perm[best_i[o[t_]]]
    return out


@njit
def _scan_leaf(pts, j0, j1, cent, radii, b, s0, s1, best_s, best_i, n, k, thr, imax):
    """Offer the points j0..j1 scored against spheres s0..s1 to a top-k list; returns (n, thr, imax)."""
    for j in range(j0, j1):
        s = np.inf
        for l_ in range(s0, s1):
            dx = pts[j, 0] - cent[b, l_, 0]
            dy = pts[j, 1] - cent[b, l_, 1]
            dz = pts[j, 2] - cent[b, l_, 2]
            d2 = dx * dx + dy * dy + dz * dz
            t = min(thr, s) + radii[l_]  # only a sphere that can beat both the k-th best and s matters
            if t <= 0.0 or d2 >= t * t:
                continue
            s = math.sqrt(d2) - radii[l_]
        if n < k:
            best_s[n] = s
            best_i[n] = j
            n += 1
            if n == k:
                imax = np.argmax(best_s[:k])
                thr = best_s[imax]
        elif s < thr:
            best_s[imax] = s
            best_i[imax] = j
            imax = np.argmax(best_s[:k])
            thr = best_s[imax]
    return n, thr, imax


@njit
def _leaf_bounds(ccx, ccy, ccz, c_radius, cent, radii, b, s0, s1, lb):
    """lb[c] = min over spheres s0..s1 of (distance from leaf c's centre to sphere l's surface) - leaf radius:
    a lower bound of any of its points' scores. Leaf centres as coordinate arrays ccx, ccy, ccz (n_leaves,): the
    loop over leaves is branch-free and vectorised (the same IEEE arithmetic, so the same bounds)."""
    n = ccx.shape[0]
    for c in range(n):
        lb[c] = np.inf
    for l_ in range(s0, s1):
        x, y, z, r = cent[b, l_, 0], cent[b, l_, 1], cent[b, l_, 2], radii[l_]
        for c in range(n):
            dx = ccx[c] - x
            dy = ccy[c] - y
            dz = ccz[c] - z
            v = math.sqrt(dx * dx + dy * dy + dz * dz) - r
            m = lb[c]
            lb[c] = v if v < m else m
    for c in range(n):
        lb[c] = lb[c] - c_radius[c]


@njit
def _nearest_groups_compiled(pts, perm, c_start, c_end, ccx, ccy, ccz, c_radius, cent, radii, g_start, g_end, k,
                             n_seed):
    """(G, B, k) original indices of the k points nearest to each group's spheres (spheres g_start[g]..g_end[g]
    of ``cent``), sorted by score. Exact: the ``n_seed`` leaves of smallest lower bound are scanned first, then
    every leaf whose lower bound beats the running k-th best score (no sort of all leaves)."""
    B = cent.shape[0]
    G = g_start.shape[0]
    n_leaves = c_start.shape[0]
    out = np.empty((G, B, k), dtype=np.int64)
    lb = np.empty(n_leaves)
    seed = np.empty(n_seed, dtype=np.int64)
    seed_lb = np.empty(n_seed)
    best_s = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    for b in range(B):
        for g in range(G):
            s0, s1 = g_start[g], g_end[g]
            m_seed = 0
            _leaf_bounds(ccx, ccy, ccz, c_radius, cent, radii, b, s0, s1, lb)
            for c in range(n_leaves):
                v = lb[c]
                # keep the n_seed smallest lower bounds (insertion into a short sorted list)
                if m_seed < n_seed or v < seed_lb[m_seed - 1]:
                    i = m_seed if m_seed < n_seed else n_seed - 1
                    while i > 0 and seed_lb[i - 1] > v:
                        seed_lb[i] = seed_lb[i - 1]
                        seed[i] = seed[i - 1]
                        i -= 1
                    seed_lb[i] = v
                    seed[i] = c
                    if m_seed < n_seed:
                        m_seed += 1
            n, thr, imax = 0, np.inf, 0
            for t_ in range(m_seed):
                c = seed[t_]
                n, thr, imax = _scan_leaf(pts, c_start[c], c_end[c], cent, radii, b, s0, s1, best_s, best_i, n, k,
                                          thr, imax)
                lb[c] = np.inf  # scanned
            for c in range(n_leaves):
                if n == k and lb[c] >= thr:
                    continue
                if lb[c] == np.inf:
                    continue
                n, thr, imax = _scan_leaf(pts, c_start[c], c_end[c], cent, radii, b, s0, s1, best_s, best_i, n, k,
                                          thr, imax)
            o = np.argsort(best_s[:k])
            for t_ in range(k):
                out[g, b, t_] = perm[best_i[o[t_]]]
    return out


def _kdtree_leaves(tree) -> list[tuple[int, int]]:
    """(start, end) ranges of ``tree.indices`` held by each leaf of a scipy ``cKDTree``."""
    leaves, stack = [], [tree.tree]
    while stack:
        node = stack.pop()
        if node.lesser is None:
            leaves.append((node.start_idx, node.end_idx))
        else:
            stack += [node.greater, node.lesser]
    return leaves


class SphereCuller:
    """The points nearest to the robot's link bounding spheres, for B configurations.

    Uses TorchPanda's kinematic tables (read from the Drake plant) in a numpy (or compiled) forward kinematics;
    ~10x (compiled: ~100x) cheaper than the torch FK for the small batches a planner sends.

    Args:
        robot: a ``TorchPanda`` (its kinematic tables and link bounding spheres are copied).
        points: (M, 3) m, world frame.
        compiled: use the numba kernels (default: when numba is available).
    """

    search_radius = 0.5
    """m: the numpy path's KD-tree search is first bounded to this distance from each centre (see ``nearest``)."""

    leaf_size = 32
    """points per leaf of the compiled path's KD-tree grouping."""

    def __init__(self, robot, points: np.ndarray, compiled: bool | None = None) -> None:
        from scipy.spatial import cKDTree

        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.tree = cKDTree(self.points)
        self.compiled = HAVE_NUMBA if compiled is None else bool(compiled)
        if self.compiled and not HAVE_NUMBA:
            raise RuntimeError("compiled=True needs numba: pip install -e '.[fast]'")
        self.link_slot = np.asarray(robot._link_slot, dtype=np.int64)
        self.centers = np.ascontiguousarray(robot._centers, dtype=np.float64)
        self.radii = np.ascontiguousarray(robot._radii, dtype=np.float64)
        # per kinematic step: parent slot, fixed transforms, and for a joint its Rodrigues matrices K, K^2
        self.steps = []
        for _slot, pslot, X_PF, X_MC, axis, qi, X_FM in robot._steps:
            X_PF, X_MC = np.asarray(X_PF, dtype=np.float64), np.asarray(X_MC, dtype=np.float64)
            if axis is None:
                self.steps.append((pslot, X_PF @ np.asarray(X_FM, dtype=np.float64) @ X_MC, None, None, None))
                continue
            a = np.asarray(axis, dtype=np.float64)
            K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            self.steps.append((pslot, X_PF, X_MC, (K, K @ K), qi))
        self._fk_tables = self._tables()
        self._leaves = self._leaf_tables() if self.compiled else None
        self._leaf_xyz = None if self._leaves is None else tuple(np.ascontiguousarray(self._leaves[4][:, i])
                                                                 for i in range(3))

    def restricted(self, links) -> SphereCuller:
        """A culler over the same points that uses only the bounding spheres of ``links`` (link indices)."""
        import copy

        sub = copy.copy(self)
        li = np.asarray(links, dtype=np.int64)
        sub.link_slot = np.ascontiguousarray(self.link_slot[li])
        sub.centers = np.ascontiguousarray(self.centers[li])
        sub.radii = np.ascontiguousarray(self.radii[li])
        sub._fk_tables = sub._tables()
        return sub

    def nearest_groups(self, q: np.ndarray, groups: list[list[int]], k: int) -> np.ndarray:
        """(G, B, k) indices of the k points nearest to each group's spheres (``groups``: link indices per group),
        best first; the same selection as ``restricted(links).nearest(q, k)`` per group, in one pass (compiled:
        one forward kinematics and no sort of all leaves)."""
        k = min(k, len(self.points))
        if not self.compiled:
            return np.stack([self.restricted(links).nearest(q, k) for links in groups])
        key = tuple(tuple(int(i) for i in links) for links in groups)
        cache = self.__dict__.setdefault("_group_tables", {})
        if key not in cache:
            order = np.concatenate([np.asarray(links, dtype=np.int64) for links in groups])
            sizes = np.array([len(links) for links in groups], dtype=np.int64)
            g_end = np.cumsum(sizes)
            cache[key] = (self.restricted(order), g_end - sizes, g_end)  # spheres ordered group by group
        sub, g_start, g_end = cache[key]
        n_seed = max(1, -(-k // self.leaf_size) + 1)
        pts, perm, c_start, c_end, _centre, radius = self._leaves
        ccx, ccy, ccz = self._leaf_xyz
        return _nearest_groups_compiled(pts, perm, c_start, c_end, ccx, ccy, ccz, radius, sub.sphere_centres(q),
                                        sub.radii, g_start, g_end, k, n_seed)

    def _tables(self) -> tuple:
        S = len(self.steps)
        pslot, joint, qi = np.zeros(S, np.int64), np.zeros(S, np.bool_), np.zeros(S, np.int64)
        A, C = np.zeros((S, 4, 4)), np.tile(np.eye(4), (S, 1, 1))
        K1, K2 = np.zeros((S, 3, 3)), np.zeros((S, 3, 3))
        for s, (ps, X_A, X_C, KK, q_index) in enumerate(self.steps):
            pslot[s], A[s] = ps, X_A
            if KK is not None:
                joint[s], C[s], K1[s], K2[s], qi[s] = True, X_C, KK[0], KK[1], q_index
        return pslot, joint, A, C, K1, K2, qi, self.link_slot, self.centers

    def _leaf_tables(self) -> tuple:
        from scipy.spatial import cKDTree

        tree = cKDTree(self.points, leafsize=self.leaf_size)
        perm = np.asarray(tree.indices, dtype=np.int64)
        pts = np.ascontiguousarray(self.points[perm])
        ranges = np.asarray(_kdtree_leaves(tree), dtype=np.int64)
        centre = np.stack([pts[a:b].mean(axis=0) for a, b in ranges])
        radius = np.array(
            [np.linalg.norm(pts[a:b] - c, axis=1).max() for (a, b), c in zip(ranges, centre, strict=True)]
        )
        return pts, perm, ranges[:, 0].copy(), ranges[:, 1].copy(), centre, radius

    def sphere_centres(self, q: np.ndarray) -> np.ndarray:
        """(B, L, 3) world centres for ``q`` (B, 7)."""
        if self.compiled:
            return _sphere_centres_compiled(np.ascontiguousarray(q, dtype=np.float64), *self._fk_tables)
        B = len(q)
        X = [np.broadcast_to(np.eye(4), (B, 4, 4))]
        eye3 = np.eye(3)
        for pslot, X_PF, X_MC, KK, qi in self.steps:
            if KK is None:  # fixed joint: X_PF X_FM X_MC folded into one matrix
                X.append(X[pslot] @ X_PF)
                continue
            th = q[:, qi][:, None, None]
            T = np.zeros((B, 4, 4))
            T[:, :3, :3] = eye3 + np.sin(th) * KK[0] + (1.0 - np.cos(th)) * KK[1]
            T[:, 3, 3] = 1.0
            X.append(((X[pslot] @ X_PF) @ T) @ X_MC)
        Xl = np.stack(X, axis=1)[:, self.link_slot]  # (B, L, 4, 4)
        return np.einsum("blij,lj->bli", Xl[..., :3, :3], self.centers) + Xl[..., :3, 3]

    @staticmethod
    def _rank(score: np.ndarray, pool: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pool entries per row sorted by score, a mask of each point's first (best) entry, and the scores."""
        B = len(score)
        order = np.argsort(score, axis=1, kind="stable")
        ranked = np.take_along_axis(pool, order, axis=1)
        key = (ranked + (np.arange(B) * (M + 1))[:, None]).ravel()  # index M: "no point" of a bounded search
        _, first = np.unique(key, return_index=True)
        keep = np.zeros(key.size, dtype=bool)
        keep[first] = True
        keep = keep.reshape(ranked.shape) & (ranked < M)
        return ranked, keep, np.take_along_axis(score, order, axis=1)

    def nearest(self, q: np.ndarray, k: int) -> np.ndarray:
        """(B, k) indices of the points nearest to the spheres (distance to the closest sphere surface), best first.

        Exact (up to ties) in both paths. The numpy path: every sphere centre's k nearest points (a KD-tree)
        form the pool, each scored by its distance to that sphere's surface; a point in several pools keeps its
        smallest score; the k best are returned. If p is among the k points nearest to the union of spheres, with
        l* its nearest sphere, every point nearer to centre l* than p is also nearer to sphere l*'s surface, so
        p is among l*'s k nearest and is scored there exactly; every other score is an upper bound of the true one.
        """
        k = min(k, len(self.points))
        c = self.sphere_centres(q)  # (B, L, 3)
        if self.compiled:
            return _nearest_compiled(*self._leaves[:4], *self._leaves[4:], c, self.radii, k)
        B, L, _ = c.shape
        M = len(self.points)
        dd, pool = self.tree.query(c.reshape(-1, 3), k=k, distance_upper_bound=self.search_radius)
        score = (dd.reshape(B, L, k) - self.radii[None, :, None]).reshape(B, L * k)
        pool = pool.reshape(B, L * k)
        ranked, keep, ranked_score = self._rank(score, pool, M)
        # The bounded search (much cheaper) is exact for a row if it found k distinct points scoring below what
        # any point outside every centre's search radius can score; other rows are searched again unbounded.
        sure = (keep & (ranked_score < self.search_radius - self.radii.max())).sum(axis=1)
        redo = sure < k
        if np.any(redo):
            dd2, pool2 = self.tree.query(c[redo].reshape(-1, 3), k=k)
            score2 = (dd2.reshape(-1, L, k) - self.radii[None, :, None]).reshape(-1, L * k)
            ranked[redo], keep[redo], _ = self._rank(score2, pool2.reshape(-1, L * k), M)
        rank = np.cumsum(keep, axis=1)
        sel = keep & (rank <= k)
        return ranked[sel].reshape(B, k)
