"""``sdf-points``: the task-space SDF on the learned fields' input, the scene's surface points.

``C(q) = min_{p in P} s(q, p)``: the robot's exact signed distance to the nearest scene point (metres, positive
outside), with ``P`` the points a learned field sees (``Scene.points`` less the base's, ``learned.drop_base_points``).
``s`` is the distance to the link meshes that Drake's ``QueryObject.ComputeSignedDistanceToPoint`` measures, from
the torch mirror of the Drake Panda (``torch_robot.TorchPanda``, agreeing with Drake to ~1e-15 m). The gradient
is ``-n . (omega_j x (p - o_j))`` for the joints ``j`` the closest link depends on (``n`` the unit normal at the
closest point on the link, ``omega_j`` and ``o_j`` joint ``j``'s world axis and a point on it): the witness point
moves with the link. Per link group (the learned fields' seven: panda_link1..panda_link6, then link7 + hand +
fingers) the same minimum over that group's links; ``C`` is their minimum.

The minimum is exact, not a k-nearest estimate. The compiled path (numba, ``cdflow_drake.compiled``) visits the
culling tree's leaves (``SphereCuller``) in order of their lower bound per link group and stops when no leaf can
beat the best point so far; a point is bounded from below by its link's bounding sphere, box and hull planes (the
mesh lies inside its convex hull, the hull inside the box and the sphere), and only a point that passes all three
gets the exact mesh distance (the mirror's triangles and pseudo-normals, Ericson's closest-point test). Without
numba the same minimum comes from the torch mirror: the ``k`` points nearest to each group's spheres
(``SphereCuller.nearest_groups``), bounded below by the hull planes and above by the nearest surface vertex, the
exact distance (``TorchPanda._sd_link``) of those that can be the minimum, and ``k`` doubled until no point outside
the ``k`` can beat it. Values above ``max_distance`` are not resolved: they read ``max_distance`` with a zero
gradient, as ``sdf``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..compiled import HAVE_NUMBA, INSTALL_HINT, njit
from ..fk_kernel import fill_slots, mul4
from ..torch_robot import default_panda
from .base import FieldResult, Scene, SceneField, check_points, check_q
from .culling import SphereCuller
from .learned import drop_base_points


@njit
def _point_mesh(px, py, pz, t0, t1, tri, tN, td, tc, tr, pseudo, out):
    """Exact signed distance of the point (px, py, pz) to triangles t0..t1 (a link's surface, its frame), as
    ``TorchPanda._sd_chunk``: triangles bounded by ``max(|plane value|, |p - c_t| - r_t)``, Ericson's region test,
    the sign from the closest feature's pseudo-normal. Writes (s, unit ds/dp) into out (4,)."""
    best, bd, bt, br = np.inf, np.inf, -1, 0
    bu0 = bu1 = bu2 = 0.0
    tiny = 2.2250738585072014e-308
    for t in range(t0, t1):
        w = abs(tN[t, 0] * px + tN[t, 1] * py + tN[t, 2] * pz - td[t])
        dc = math.sqrt((px - tc[t, 0]) ** 2 + (py - tc[t, 1]) ** 2 + (pz - tc[t, 2]) ** 2) - tr[t]
        lb = w if w > dc else dc
        if lb > bd + 1e-9:
            continue
        ax, ay, az = tri[t, 0, 0], tri[t, 0, 1], tri[t, 0, 2]
        abx, aby, abz = tri[t, 1, 0] - ax, tri[t, 1, 1] - ay, tri[t, 1, 2] - az
        acx, acy, acz = tri[t, 2, 0] - ax, tri[t, 2, 1] - ay, tri[t, 2, 2] - az
        apx, apy, apz = px - ax, py - ay, pz - az
        bpx, bpy, bpz = px - tri[t, 1, 0], py - tri[t, 1, 1], pz - tri[t, 1, 2]
        cpx, cpy, cpz = px - tri[t, 2, 0], py - tri[t, 2, 1], pz - tri[t, 2, 2]
        d1, d2 = abx * apx + aby * apy + abz * apz, acx * apx + acy * apy + acz * apz
        d3, d4 = abx * bpx + aby * bpy + abz * bpz, acx * bpx + acy * bpy + acz * bpz
        d5, d6 = abx * cpx + aby * cpy + abz * cpz, acx * cpx + acy * cpy + acz * cpz
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        if d1 <= 0 and d2 <= 0:
            ux, uy, uz, reg = apx, apy, apz, 4
        elif d3 >= 0 and d4 <= d3:
            ux, uy, uz, reg = bpx, bpy, bpz, 5
        elif vc <= 0 and d1 >= 0 and d3 <= 0:
            den = d1 - d3
            s = d1 / (den if abs(den) > tiny else tiny)
            ux, uy, uz, reg = apx - s * abx, apy - s * aby, apz - s * abz, 1
        elif d6 >= 0 and d5 <= d6:
            ux, uy, uz, reg = cpx, cpy, cpz, 6
        elif vb <= 0 and d2 >= 0 and d6 <= 0:
            den = d2 - d6
            s = d2 / (den if abs(den) > tiny else tiny)
            ux, uy, uz, reg = apx - s * acx, apy - s * acy, apz - s * acz, 3
        elif va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0:
            den = (d4 - d3) + (d5 - d6)
            s = (d4 - d3) / (den if abs(den) > tiny else tiny)
            bcx, bcy, bcz = tri[t, 2, 0] - tri[t, 1, 0], tri[t, 2, 1] - tri[t, 1, 1], tri[t, 2, 2] - tri[t, 1, 2]
            ux, uy, uz, reg = bpx - s * bcx, bpy - s * bcy, bpz - s * bcz, 2
        else:
            den = va + vb + vc
            den = den if abs(den) > tiny else tiny
            v, w_ = vb / den, vc / den
            ux, uy, uz, reg = apx - v * abx - w_ * acx, apy - v * aby - w_ * acy, apz - v * abz - w_ * acz, 0
        d2_ = ux * ux + uy * uy + uz * uz
        if d2_ <= best:  # ties: the last triangle, as the torch mirror
            best, bd, bt, br, bu0, bu1, bu2 = d2_, math.sqrt(d2_), t, reg, ux, uy, uz
    dist = math.sqrt(max(best, 1e-30))
    pn = pseudo[bt, br]
    sign = 1.0 if bu0 * pn[0] + bu1 * pn[1] + bu2 * pn[2] >= 0 else -1.0
    out[0] = sign * dist
    if dist > 1e-12:
        out[1], out[2], out[3] = sign * bu0 / dist, sign * bu1 / dist, sign * bu2 / dist
    else:
        out[1], out[2], out[3] = pn[0], pn[1], pn[2]


@njit
def _scan_leaf(j0, j1, pts, X, frame_slots, cw, s_rad, box_lo, box_hi, a0, a1, t_start, t_end, tri, tN, td, tc, tr,
               pseudo, h_start, h_end, hN, hd, st, bn, out):
    """Offer the points j0..j1 to the running minimum over links a0..a1: st = (best s, point, link), bn its world
    normal. A point reaches the exact distance only past three lower bounds of it: the link's bounding sphere, its
    box and its hull planes (the mesh lies inside the hull, inside the box, inside the sphere)."""
    for j in range(j0, j1):
        px, py, pz = pts[j, 0], pts[j, 1], pts[j, 2]
        for a in range(a0, a1):
            best = st[0]
            if math.sqrt((px - cw[a, 0]) ** 2 + (py - cw[a, 1]) ** 2 + (pz - cw[a, 2]) ** 2) - s_rad[a] >= best:
                continue
            F = X[frame_slots[a]]
            dx, dy, dz = px - F[0, 3], py - F[1, 3], pz - F[2, 3]
            lx = F[0, 0] * dx + F[1, 0] * dy + F[2, 0] * dz  # R^T (p - t)
            ly = F[0, 1] * dx + F[1, 1] * dy + F[2, 1] * dz
            lz = F[0, 2] * dx + F[1, 2] * dy + F[2, 2] * dz
            ex = max(box_lo[a, 0] - lx, lx - box_hi[a, 0])
            ey = max(box_lo[a, 1] - ly, ly - box_hi[a, 1])
            ez = max(box_lo[a, 2] - lz, lz - box_hi[a, 2])
            inside = max(ex, max(ey, ez))
            if inside > 0.0:
                inside = math.sqrt(max(ex, 0.0) ** 2 + max(ey, 0.0) ** 2 + max(ez, 0.0) ** 2)
            if inside >= best:
                continue
            far = False
            for h in range(h_start[a], h_end[a]):
                if hN[h, 0] * lx + hN[h, 1] * ly + hN[h, 2] * lz - hd[h] >= best:
                    far = True
                    break
            if far:
                continue
            _point_mesh(lx, ly, lz, t_start[a], t_end[a], tri, tN, td, tc, tr, pseudo, out)
            if out[0] < best:
                st[0], st[1], st[2] = out[0], j, a
                for i in range(3):  # the normal in world
                    bn[i] = F[i, 0] * out[1] + F[i, 1] * out[2] + F[i, 2] * out[3]


@njit
def _group_minima_compiled(q, pslot, joint, A, C, K1, K2, qi, frame_slots, joint_slots, XCM, axes, prefix, s_cent,
                           s_rad, box_lo, box_hi, g_start, g_end, t_start, t_end, tri, tN, td, tc, tr, pseudo, h_start,
                           h_end, hN, hd, pts, perm, c_start, c_end, ccx, ccy, ccz, c_rad, max_distance):
    """Per-group minima of the exact signed distance over the points (``pts`` leaf-ordered, ``perm`` to the caller's
    indices; leaf c holds pts[c_start[c]:c_end[c]] within c_rad[c] of (ccx, ccy, ccz)[c]).

    Links a = 0..n-1 (group g: a in g_start[g]..g_end[g]) with body slot frame_slots[a], joint prefix prefix[a],
    bounding sphere (s_cent[a], s_rad[a]), box box_lo[a]..box_hi[a], triangles t_start[a]..t_end[a] and hull planes
    h_start[a]..h_end[a], all in its frame. Per group, the leaf of smallest sphere bound is scanned first, then, in
    order of their bound, the leaves whose bound is below the minimum found. Returns values (B, G) (``max_distance``
    where no point is closer), gradients (B, G, 7), the minimising point (B, G) (-1: none) and link (B, G)."""
    B, G, NL = q.shape[0], g_start.shape[0], s_rad.shape[0]
    S, n_leaves = pslot.shape[0], c_start.shape[0]
    vals = np.full((B, G), max_distance)
    grads = np.zeros((B, G, 7))
    where = np.full((B, G), -1, np.int64)
    link = np.full((B, G), -1, np.int64)
    X = np.empty((S + 1, 4, 4))
    T = np.zeros((4, 4))
    T[3, 3] = 1.0
    o = np.empty((7, 3))
    w = np.empty((7, 3))
    cw = np.empty((NL, 3))
    lb = np.empty((G, n_leaves))
    cand = np.empty(n_leaves, np.int64)
    cand_lb = np.empty(n_leaves)
    out = np.empty(4)
    st = np.empty(3)
    bn = np.zeros(3)
    for b in range(B):
        fill_slots(q[b], pslot, joint, A, C, K1, K2, qi, X, T)
        for j in range(7):
            M = mul4(X[joint_slots[j]], XCM[j])
            for i in range(3):
                o[j, i] = M[i, 3]
                w[j, i] = M[i, 0] * axes[j, 0] + M[i, 1] * axes[j, 1] + M[i, 2] * axes[j, 2]
        for a in range(NL):
            F = X[frame_slots[a]]
            for i in range(3):
                cw[a, i] = F[i, 0] * s_cent[a, 0] + F[i, 1] * s_cent[a, 1] + F[i, 2] * s_cent[a, 2] + F[i, 3]
        for c in range(n_leaves):
            for g in range(G):
                m = np.inf
                for a in range(g_start[g], g_end[g]):
                    v = math.sqrt((ccx[c] - cw[a, 0]) ** 2 + (ccy[c] - cw[a, 1]) ** 2 + (ccz[c] - cw[a, 2]) ** 2) - s_rad[a]
                    m = v if v < m else m
                lb[g, c] = m - c_rad[c]
        for g in range(G):
            a0, a1 = g_start[g], g_end[g]
            st[0], st[1], st[2] = max_distance, -1, -1
            c0 = np.argmin(lb[g])
            if lb[g, c0] < st[0]:
                _scan_leaf(c_start[c0], c_end[c0], pts, X, frame_slots, cw, s_rad, box_lo, box_hi, a0, a1, t_start,
                           t_end, tri, tN, td, tc, tr, pseudo, h_start, h_end, hN, hd, st, bn, out)
            n = 0
            for c in range(n_leaves):
                if c != c0 and lb[g, c] < st[0]:
                    cand[n], cand_lb[n] = c, lb[g, c]
                    n += 1
            order = np.argsort(cand_lb[:n])
            for i in range(n):
                c = cand[order[i]]
                if lb[g, c] >= st[0]:
                    break
                _scan_leaf(c_start[c], c_end[c], pts, X, frame_slots, cw, s_rad, box_lo, box_hi, a0, a1, t_start,
                           t_end, tri, tN, td, tc, tr, pseudo, h_start, h_end, hN, hd, st, bn, out)
            bj, ba = int(st[1]), int(st[2])
            if bj < 0:
                continue
            vals[b, g], where[b, g], link[b, g] = st[0], perm[bj], ba
            for j in range(prefix[ba]):  # ds/dq_j = -n . (w_j x (p - o_j))
                rx, ry, rz = pts[bj, 0] - o[j, 0], pts[bj, 1] - o[j, 1], pts[bj, 2] - o[j, 2]
                cx = w[j, 1] * rz - w[j, 2] * ry
                cy = w[j, 2] * rx - w[j, 0] * rz
                cz = w[j, 0] * ry - w[j, 1] * rx
                grads[b, g, j] = -(bn[0] * cx + bn[1] * cy + bn[2] * cz)
    return vals, grads, where, link

GEOMETRIES = ("mesh", "hull")
"""``mesh``: the link OBJ surfaces (Drake's ``ComputeSignedDistanceToPoint``); ``hull``: their convex hulls (Drake's
robot collision geometry, up to ~0.4 mm outside the mesh)."""
_SLACK = 1e-9  # m: rounding allowance of the bounds


class SdfPointsField(SceneField):
    """The robot's exact signed distance to the scene's surface points (m) and its joint-space gradient (m/rad).

    Args:
        scene: needs ``points`` (``Scene.from_problem(problem)``); the points within 1 cm of panda_link0 are dropped.
        max_distance: distances above this (m) are not resolved (the value is capped, gradient zero).
        geometry: ``mesh`` (default, Drake's point distance) or ``hull`` (see ``GEOMETRIES``).
        compiled: the numba kernel (default: when numba is available); False: the torch mirror.
        k: the torch path's first candidate count per configuration and link group (doubled until certified).
        threads: torch intra-op threads during the torch path's evaluation.

    Attributes:
        points: (M, 3) the points the field measures (the learned fields' points), m.
        groups: link indices (``TorchPanda.link_names``) of each of the seven groups.
    """

    name = "sdf-points"
    units = "m"
    has_per_link = True

    def __init__(self, scene: Scene, max_distance: float = 1.0, geometry: str = "mesh", compiled: bool | None = None,
                 k: int = 32, threads: int = 1) -> None:
        super().__init__(scene)
        pts = drop_base_points(check_points(scene.points))
        if len(pts) == 0:
            raise ValueError(
                f"field {self.name!r} needs obstacle surface points outside the robot base (Scene.points has "
                f"{len(scene.points)}, none beyond 1 cm of panda_link0); build the scene with Scene.from_problem(problem)"
            )
        if not max_distance > 0:
            raise ValueError(f"max_distance must be > 0 m, got {max_distance}")
        if int(k) != k or k < 1:
            raise ValueError(f"k must be an integer >= 1 (candidate points per link group), got {k}")
        if geometry not in GEOMETRIES:
            raise ValueError(f"unknown geometry {geometry!r}; valid: {', '.join(GEOMETRIES)}")
        self.compiled = HAVE_NUMBA if compiled is None else bool(compiled)
        if self.compiled and not HAVE_NUMBA:
            raise RuntimeError(f"compiled=True needs numba: {INSTALL_HINT}")
        from ..models.numpy_link_head import NumpyFrames
        from ..sampling.core import link_groups

        self.max_distance, self.k, self.geometry, self.threads = float(max_distance), int(k), geometry, int(threads)
        self.robot = tp = default_panda(torch.float64)
        self.points = pts
        self._pts_t = torch.as_tensor(pts, dtype=torch.float64)
        self._culler = SphereCuller(tp, pts, compiled=self.compiled)
        self.groups = link_groups(tp)[1:]
        self._moving = [li for g in self.groups for li in g]
        # one pair (group, link) per moving link, group by group
        self._pair_group = np.array([g for g, links in enumerate(self.groups) for _ in links], dtype=np.int64)
        self._pair_link = np.array(self._moving, dtype=np.int64)
        self._slots = [tp._link_slot[li] for li in self._moving]
        self._prefix = np.asarray(tp.prefix, dtype=np.int64)
        if self.compiled:
            frames = NumpyFrames(tp, self._moving)
            sizes = np.array([len(g) for g in self.groups], dtype=np.int64)
            surf = [tp._np_tables[(geometry, li)] for li in self._moving]
            hull = [tp._np_tables[("hull", li)] for li in self._moving]
            t_end = np.cumsum([len(t["tri"]) for t in surf])
            h_end = np.cumsum([len(t["N"]) for t in hull])
            cat = [np.ascontiguousarray(np.concatenate([t[key] for t in surf]), dtype=np.float64)
                   for key in ("tri", "N", "d", "c", "r", "pseudo")]
            leaves = self._culler._leaves
            self._tables = (
                *frames._tab, *frames._fj, self._prefix[self._moving].copy(),
                np.ascontiguousarray(tp._centers[self._moving]), np.ascontiguousarray(tp._radii[self._moving]),
                np.stack([tp.hulls[li].vertices.min(axis=0) for li in self._moving]),
                np.stack([tp.hulls[li].vertices.max(axis=0) for li in self._moving]),
                np.cumsum(sizes) - sizes, np.cumsum(sizes), t_end - np.diff(t_end, prepend=0), t_end, *cat,
                h_end - np.diff(h_end, prepend=0), h_end, np.ascontiguousarray(np.concatenate([t["N"] for t in hull])),
                np.ascontiguousarray(np.concatenate([t["d"] for t in hull])),
                leaves[0], leaves[1], leaves[2], leaves[3], *self._culler._leaf_xyz, leaves[5],
            )
        # the torch path: each link's hull planes (the lower bound) and surface vertices (the upper bound)
        self._planes, self._vertices = [], []
        for li in self._moving:
            h = tp._np_tables[("hull", li)]
            self._planes.append((torch.as_tensor(h["N"].T.copy()), torch.as_tensor(h["d"])))
            self._vertices.append(torch.as_tensor((tp.meshes[li] if geometry == "mesh" else tp.hulls[li]).vertices))

    # ------------------------------------------------------------------ evaluation
    def _groups_pass(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-group values (B, G) capped at ``max_distance``, gradients (B, G, 7) and whether each is certified
        (B, G) from the ``k`` candidates per group."""
        tp, G, B = self.robot, len(self.groups), len(q)
        idx = self._culler.nearest_groups(q, self.groups, k)  # (G, B, k), best sphere score first
        cent = self._culler.sphere_centres(q)  # (B, L, 3)
        radii = self._culler.radii
        last = self.points[idx[:, :, -1]]  # (G, B, 3): every other point scores at least this one
        kth = np.stack([np.min(np.linalg.norm(last[g][:, None] - cent[:, links], axis=-1) - radii[links], axis=1)
                        for g, links in enumerate(self.groups)], axis=1)  # (B, G)
        qt = torch.as_tensor(q, dtype=torch.float64)
        Xb = tp.body_poses(qt)
        idx_t = torch.from_numpy(idx)
        n_pairs = len(self._pair_link)
        pL, lb = [], []
        ub = torch.full((B, G), float("inf"), dtype=torch.float64)
        for j in range(n_pairs):
            g = int(self._pair_group[j])
            X = Xb[:, self._slots[j]]
            R, t = X[:, :3, :3], X[:, :3, 3]
            pj = torch.einsum("bji,bkj->bki", R, self._pts_t[idx_t[g]] - t[:, None])  # (B, k, 3) in the link frame
            N, d = self._planes[j]
            lb.append((pj @ N - d).max(dim=-1).values)  # the hull's largest plane value: <= s
            ub[:, g] = torch.minimum(ub[:, g], torch.cdist(pj, self._vertices[j][None]).min(dim=-1).values.min(dim=1).values)
            pL.append(pj)
        thr = torch.clamp(ub, max=self.max_distance) + _SLACK  # (B, G)
        S = torch.full((n_pairs, B, k), float("inf"), dtype=torch.float64)
        Nrm = torch.zeros((n_pairs, B, k, 3), dtype=torch.float64)
        for j in range(n_pairs):
            rows = torch.nonzero(lb[j] <= thr[:, int(self._pair_group[j]), None])
            if len(rows) == 0:
                continue
            s, n = tp._sd_link(pL[j][rows[:, 0], rows[:, 1]], int(self._pair_link[j]), True, self.geometry)
            S[j, rows[:, 0], rows[:, 1]] = s
            Nrm[j, rows[:, 0], rows[:, 1]] = n
        # the minimum per group over its pairs and candidates
        vals = np.full((B, G), self.max_distance)
        grads = np.zeros((B, G, 7))
        origins, axes = tp._axes_from_bodies(Xb)
        rows_b = torch.arange(B)
        for g in range(G):
            js = np.flatnonzero(self._pair_group == g)
            Sg = S[js].permute(1, 0, 2).reshape(B, -1)  # (B, pairs * k)
            smin, a = Sg.min(dim=1)
            jj, kk = torch.as_tensor(js)[a // k], a % k
            hit = smin < self.max_distance
            if not bool(hit.any()):
                continue
            n_link = Nrm[jj, rows_b, kk]  # (B, 3)
            slots = torch.as_tensor(self._slots)[jj]
            R = Xb[rows_b, slots, :3, :3]
            nW = torch.einsum("bij,bj->bi", R, n_link)
            p = self._pts_t[idx_t[g][rows_b, kk]]
            dq = -torch.einsum("bi,bji->bj", nW, torch.cross(axes, p[:, None, :] - origins, dim=-1))
            mask = torch.arange(7)[None] < torch.as_tensor(self._prefix)[torch.as_tensor(self._pair_link)[jj]][:, None]
            h = hit.numpy()
            vals[h, g] = smin.numpy()[h]
            grads[h, g] = (dq * mask).numpy()[h]
        sure = (kth >= vals - _SLACK) | (k >= len(self.points))
        return vals, grads, sure

    def _group_values(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-group values (B, G) and gradients (B, G, 7), exact (certified), capped at ``max_distance``."""
        if self.compiled:
            v, g, _, _ = _group_minima_compiled(np.ascontiguousarray(q, dtype=np.float64), *self._tables,
                                                self.max_distance)
            return v, g
        B, G = len(q), len(self.groups)
        vals, grads = np.empty((B, G)), np.empty((B, G, 7))
        todo, k = np.arange(B), min(self.k, len(self.points))
        prev = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            with torch.no_grad():
                while len(todo):
                    v, g, sure = self._groups_pass(q[todo], k)
                    ok = sure.all(axis=1)
                    vals[todo[ok]], grads[todo[ok]] = v[ok], g[ok]
                    todo, k = todo[~ok], min(2 * k, len(self.points))
        finally:
            torch.set_num_threads(prev)
        return vals, grads

    def _evaluate_links(self, q: np.ndarray) -> FieldResult:
        V, Gr = self._group_values(q)
        j = V.argmin(axis=1)
        rows = np.arange(len(q))
        return FieldResult(V[rows, j], Gr[rows, j], links=V, link_grads=Gr)

    def point_distances(self, q: np.ndarray) -> np.ndarray:
        """(B, M) signed distance (m) from each of the field's points to the moving links at ``q`` (7,) or (B, 7),
        capped at ``max_distance`` (the torch mirror, every point)."""
        q = check_q(q)
        out = np.empty((len(q), len(self.points)))
        prev = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            with torch.no_grad():
                for i, qi in enumerate(torch.as_tensor(q, dtype=torch.float64)):
                    s = self.robot.signed_distance(qi[None], self._pts_t, links=self._moving, geometry=self.geometry)
                    out[i] = s[0].clamp(max=self.max_distance).numpy()
        finally:
            torch.set_num_threads(prev)
        return out

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        r = self._evaluate_links(q)
        return FieldResult(r.value, r.grad, self.point_distances(q) if per_point else None)
