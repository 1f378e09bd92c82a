"""A batched, differentiable torch mirror of the Drake Panda: forward kinematics and point signed distance.

Everything is read from the Drake plant (``build_panda``): the joint tree (each joint's fixed frame poses
``frame_on_parent`` / ``frame_on_child``, revolute axes, weld poses), each robot collision geometry's body and
pose in the body frame, and the geometry itself as Drake sees it in proximity queries: every robot geometry is
a ``Mesh`` and Drake treats it as its convex hull, so the hull comes from ``Mesh.GetConvexHull()``.

Signed distance from a point ``p`` to one convex hull (exact, in the geometry frame):

- inside (every face plane value ``w_f = n_f . p - d_f <= 0``): ``s = max_f w_f`` (<= 0);
- outside: ``s`` = distance to the closest point of the hull surface = the minimum of the plane distance over
  faces whose plane projection of ``p`` falls inside the face, and of the point-segment distance over the
  hull's edges (vertices are edge end points).

All of it is linear projections of ``p`` (one matrix product per link: face planes, in-face edge tests and,
per edge, the coordinates along the edge and along two unit vectors perpendicular to it), so squared
distances are sums of squares of small numbers (no cancellation) and the whole batch is a few tensor ops.

``s(q, p)`` for the robot is the minimum over links. Gradients: plain autograd through ``link_distances`` /
``signed_distance`` (w.r.t. ``q`` and ``p``), and a faster analytic path for samplers
(``distance_and_grad``): ``ds/dp`` is the unit normal at the closest feature and, since rotating link ``k``
about joint ``j``'s axis is rotating ``p`` the other way, ``ds/dq_j = -n . (omega_j x (p - o_j))`` for the
joints the closest link depends on.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch
from pydrake.multibody.tree import JointIndex

_BIG = 1.0e3  # metres: a finite "infinity" (keeps autograd free of inf * 0)


@dataclass(frozen=True)
class HullGeometry:
    """One link's convex hull, in the link geometry's frame G (metres).

    Attributes:
        name: body name.
        vertices: (V, 3) hull vertices.
        faces: (F, 3) vertex indices of triangles (outward counter-clockwise).
        normals: (F, 3) unit outward face normals.
        edges: (E, 2) unique undirected edges.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    edges: np.ndarray


def _rot_axis(axis: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation about a unit ``axis`` (3,) by ``theta`` (...,) (Rodrigues)."""
    ax = axis.to(theta.dtype)
    K = torch.zeros(3, 3, dtype=theta.dtype, device=theta.device)
    K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -ax[2], ax[1], ax[2], -ax[0], -ax[1], ax[0]
    eye = torch.eye(3, dtype=theta.dtype, device=theta.device)
    s, c = torch.sin(theta)[..., None, None], torch.cos(theta)[..., None, None]
    return eye + s * K + (1.0 - c) * (K @ K)


def _X(rt) -> np.ndarray:
    """4x4 numpy matrix of a Drake RigidTransform."""
    return np.asarray(rt.GetAsMatrix4(), dtype=np.float64)


def _hull_from_drake(name: str, shape, X_BG: np.ndarray) -> HullGeometry:
    """The hull Drake uses for a Mesh/Convex shape, expressed in the *body* frame."""
    hull = shape.GetConvexHull()
    V = np.array([hull.vertex(i) for i in range(hull.num_vertices())], dtype=np.float64)
    tris, normals = [], []
    for f in range(hull.num_elements()):
        poly = hull.element(f)
        idx = [poly.vertex(j) for j in range(poly.num_vertices())]
        for j in range(1, len(idx) - 1):  # fan triangulation of polygon faces
            tris.append((idx[0], idx[j], idx[j + 1]))
            normals.append(np.asarray(hull.face_normal(f), dtype=np.float64))
    F = np.array(tris, dtype=np.int64)
    N = np.array(normals)
    # Orientation check: (b - a) x (c - a) must point along the outward normal.
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = np.einsum("ij,ij->i", cr, N) < 0
    F[flip] = F[flip][:, [0, 2, 1]]
    R, t = X_BG[:3, :3], X_BG[:3, 3]
    V = V @ R.T + t
    N = N @ R.T
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    E = np.unique(e, axis=0)
    return HullGeometry(name, V, F, N, E)


def _link_tables(h: HullGeometry, F_max: int, E_max: int) -> tuple[np.ndarray, np.ndarray]:
    """(3, K) projection matrix and (K,) offsets for one hull, K = 4 F_max + 3 E_max, padded.

    Column blocks: [0, F) face planes; [F, 4F) in-face edge tests (>= 0 inside), face-major;
    [4F, 4F + 3E) per edge: (coordinate along the unit edge, two perpendicular coordinates).
    """
    V, F, N, E = h.vertices, h.faces, h.normals, h.edges
    K = 4 * F_max + 3 * E_max
    A = np.zeros((3, K))
    b = np.zeros(K)
    nf, ne = len(F), len(E)
    A[:, :nf] = N.T
    b[:nf] = np.einsum("ij,ij->i", N, V[F[:, 0]])
    b[nf:F_max] = _BIG  # padded planes: w = -BIG, never the max
    for j in range(3):
        a, c = V[F[:, j]], V[F[:, (j + 1) % 3]]
        m = np.cross(N, c - a)
        m /= np.linalg.norm(m, axis=1, keepdims=True)
        cols = F_max + 3 * np.arange(nf) + j
        A[:, cols] = m.T
        b[cols] = np.einsum("ij,ij->i", m, a)
    b[F_max + 3 * nf : 4 * F_max] = _BIG  # padded faces: test fails
    a, c = V[E[:, 0]], V[E[:, 1]]
    d = c - a
    length = np.linalg.norm(d, axis=1)
    u = d / length[:, None]
    # two unit vectors perpendicular to u
    ref = np.where(np.abs(u[:, [0]]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    v1 = np.cross(u, ref)
    v1 /= np.linalg.norm(v1, axis=1, keepdims=True)
    v2 = np.cross(u, v1)
    base = 4 * F_max + 3 * np.arange(ne)
    for j, w in enumerate((u, v1, v2)):
        A[:, base + j] = w.T
        b[base + j] = np.einsum("ij,ij->i", w, a)
    pad = 4 * F_max + 3 * np.arange(ne, E_max)
    b[pad + 1] = -_BIG  # padded edges: perpendicular coordinate BIG
    return A, b


class TorchPanda:
    """Batched torch forward kinematics and point signed distance of the Panda, read from a Drake plant.

    Args:
        system: a ``PandaSystem`` (default: ``build_panda(())``); only its robot geometries are used.
        dtype: ``torch.float64`` (default; agrees with Drake to ~1e-9 m) or ``torch.float32``.
        device: torch device.

    Attributes:
        link_names: (L,) body name of each robot collision geometry, in ``system.robot_geometries`` order.
        n_links: L.
        prefix: (L,) int, number of leading arm joints the link's pose depends on (0 for panda_link0).
        hulls: (L,) ``HullGeometry`` in the body frames.
        lower, upper: (7,) joint limits read from the plant.
    """

    def __init__(self, system=None, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> None:
        if system is None:
            from .robot import build_panda

            system = build_panda(())
        self.dtype, self.device = dtype, torch.device(device)
        plant, model = system.plant, system.model
        inspector = system.scene_graph.model_inspector()
        world = plant.world_body()
        arm = [plant.get_joint(j) for j in plant.GetJointIndices(model) if plant.get_joint(j).num_positions() == 1]
        self.joint_names = [j.name() for j in arm]
        self.lower = np.array([j.position_lower_limits()[0] for j in arm])
        self.upper = np.array([j.position_upper_limits()[0] for j in arm])
        q_index = {j.name(): i for i, j in enumerate(arm)}
        # parent joint of every body
        parent_joint = {}
        for ji in range(plant.num_joints()):
            jt = plant.get_joint(JointIndex(ji))
            parent_joint[int(jt.child_body().index())] = jt

        # geometries -> bodies; chain of each body back to the world
        self.link_names, self.hulls, body_of_link = [], [], []
        for g in system.robot_geometries:
            body = plant.GetBodyFromFrameId(inspector.GetFrameId(g))
            X_BG = _X(inspector.GetPoseInFrame(g))
            shape = inspector.GetShape(g)
            if not hasattr(shape, "GetConvexHull"):
                raise TypeError(f"robot geometry on {body.name()} is a {type(shape).__name__}, expected Mesh/Convex")
            self.link_names.append(body.name())
            self.hulls.append(_hull_from_drake(body.name(), shape, X_BG))
            body_of_link.append(int(body.index()))
        self.n_links = len(self.link_names)

        # Kinematic tree as a list of steps (topological): body <- parent via joint.
        # step = (child_body, parent_body, X_PF, X_MC, axis or None, q index or -1, X_FM fixed)
        self._steps: list[tuple] = []
        needed: list[int] = []
        for bidx in body_of_link:
            chain = []
            b = bidx
            while b != int(world.index()):
                chain.append(b)
                b = int(parent_joint[b].parent_body().index())
            for c in reversed(chain):
                if c not in needed:
                    needed.append(c)
        self._body_slot = {int(world.index()): 0}
        for c in needed:
            jt = parent_joint[c]
            X_PF = _X(jt.frame_on_parent().GetFixedPoseInBodyFrame())
            X_CM = _X(jt.frame_on_child().GetFixedPoseInBodyFrame())
            X_MC = np.linalg.inv(X_CM)
            tname = jt.type_name()
            if tname == "revolute":
                axis = np.asarray(jt.revolute_axis(), dtype=np.float64)
                self._steps.append((len(self._body_slot), self._body_slot[int(jt.parent_body().index())], X_PF, X_MC,
                                    axis, q_index[jt.name()], np.eye(4)))
            elif tname == "weld":
                self._steps.append((len(self._body_slot), self._body_slot[int(jt.parent_body().index())], X_PF, X_MC,
                                    None, -1, _X(jt.X_FM())))
            else:
                raise TypeError(f"joint {jt.name()} of type {tname} is not supported")
            self._body_slot[c] = len(self._body_slot)
        self._link_slot = [self._body_slot[b] for b in body_of_link]
        # prefix: highest arm joint index (+1) on the chain of each link
        dep = {0: 0}
        for slot, pslot, _, _, _, qi, _ in self._steps:
            dep[slot] = max(dep[pslot], qi + 1)
        self.prefix = np.array([dep[s] for s in self._link_slot], dtype=np.int64)
        # joint slots: the body frame whose pose gives joint j's axis in world = child body of joint j
        self._joint_step = {qi: k for k, (_, _, _, _, _, qi, _) in enumerate(self._steps) if qi >= 0}

        # distance tables
        self.F_max = max(len(h.faces) for h in self.hulls)
        self.E_max = max(len(h.edges) for h in self.hulls)
        tabs = [_link_tables(h, self.F_max, self.E_max) for h in self.hulls]
        self._A = np.stack([t[0] for t in tabs])  # (L, 3, K)
        self._b = np.stack([t[1] for t in tabs])  # (L, K)
        self._edge_len = np.zeros((self.n_links, self.E_max))
        for i, h in enumerate(self.hulls):
            d = h.vertices[h.edges[:, 1]] - h.vertices[h.edges[:, 0]]
            self._edge_len[i, : len(h.edges)] = np.linalg.norm(d, axis=1)
        L, Fm = self.n_links, self.F_max
        self.V_max = max(len(h.vertices) for h in self.hulls)
        self._N = np.zeros((L, Fm, 3))
        self._d = np.full((L, Fm), _BIG)
        self._tri_v = np.zeros((L, Fm, 3, 3))
        self._tri_m = np.zeros((L, Fm, 3, 3))
        self._verts = np.zeros((L, self.V_max, 3))
        for i, h in enumerate(self.hulls):
            nf = len(h.faces)
            self._N[i, :nf] = h.normals
            self._d[i, :nf] = np.einsum("ij,ij->i", h.normals, h.vertices[h.faces[:, 0]])
            tv = h.vertices[h.faces]  # (F, 3, 3)
            m = np.cross(h.normals[:, None, :], np.roll(tv, -1, axis=1) - tv)
            m /= np.linalg.norm(m, axis=-1, keepdims=True)
            self._tri_v[i, :nf], self._tri_m[i, :nf] = tv, m
            self._tri_v[i, nf:] = tv[0]  # padded faces: copies of face 0 (never selected: plane value -BIG)
            self._tri_m[i, nf:] = m[0]
            self._verts[i] = h.vertices[0]
            self._verts[i, : len(h.vertices)] = h.vertices
        self.n_fallback = 0  # rows that needed the all-features kernel (diagnostics)
        self._centers = np.stack([h.vertices.mean(0) for h in self.hulls])
        self._radii = np.array([np.linalg.norm(h.vertices - h.vertices.mean(0), axis=1).max() for h in self.hulls])
        self._cache: dict = {}
        self.max_elements = 2.0e7  # working-set size (tensor elements) per chunk

    # ------------------------------------------------------------------ helpers
    def _t(self, x, dtype=None) -> torch.Tensor:
        dtype = dtype or self.dtype
        key = (id(x), dtype)
        if isinstance(x, np.ndarray) and key in self._cache:
            return self._cache[key][1]
        t = torch.as_tensor(x, dtype=dtype, device=self.device)
        if isinstance(x, np.ndarray):
            self._cache[key] = (x, t)
        return t

    def geometry_hash(self) -> str:
        """sha256 of every hull (vertices rounded to 0.1 um, faces), link names and joint frames."""
        h = hashlib.sha256()
        for hull in self.hulls:
            h.update(hull.name.encode())
            h.update(np.round(hull.vertices, 7).tobytes())
            h.update(hull.faces.tobytes())
        for _, _, X_PF, X_MC, axis, qi, X_FM in self._steps:
            h.update(np.round(X_PF, 9).tobytes() + np.round(X_MC, 9).tobytes() + np.round(X_FM, 9).tobytes())
            h.update(str(qi).encode() + (np.round(axis, 9).tobytes() if axis is not None else b"w"))
        return h.hexdigest()

    def _as_q(self, q) -> torch.Tensor:
        q = q if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q), dtype=self.dtype, device=self.device)
        if q.dtype != self.dtype:
            q = q.to(self.dtype)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != 7:
            raise ValueError(f"q must have shape (7,) or (B, 7), got {tuple(q.shape)}")
        return q

    def _as_p(self, p, B: int) -> torch.Tensor:
        p = p if isinstance(p, torch.Tensor) else torch.as_tensor(np.asarray(p), dtype=self.dtype, device=self.device)
        if p.dtype != self.dtype:
            p = p.to(self.dtype)
        if p.ndim == 1:
            p = p[None]
        if p.ndim == 2:
            p = p[None].expand(B, -1, -1)
        if p.ndim != 3 or p.shape[-1] != 3 or p.shape[0] != B:
            raise ValueError(f"p must have shape (M, 3) or (B, M, 3) with B = {B}, got {tuple(p.shape)}")
        return p

    # ------------------------------------------------------------------ kinematics
    def body_poses(self, q) -> torch.Tensor:
        """(B, S, 4, 4) world poses of every body slot on the robot's chains (slot 0 = world)."""
        q = self._as_q(q)
        B = q.shape[0]
        eye = torch.eye(4, dtype=q.dtype, device=q.device).expand(B, 4, 4)
        X = [eye]
        for _slot, pslot, X_PF, X_MC, axis, qi, X_FM in self._steps:
            X_WF = X[pslot] @ self._t(X_PF, q.dtype)
            if axis is None:
                X_WM = X_WF @ self._t(X_FM, q.dtype)
            else:
                R = _rot_axis(self._t(axis, q.dtype), q[:, qi])
                top = torch.cat([R, torch.zeros(B, 3, 1, dtype=q.dtype, device=q.device)], dim=2)
                T = torch.cat([top, eye[:, 3:4, :]], dim=1)
                X_WM = X_WF @ T
            X.append(X_WM @ self._t(X_MC, q.dtype))
        return torch.stack(X, dim=1)

    def fk(self, q) -> torch.Tensor:
        """(B, L, 4, 4) world pose of each link (body frame; hull vertices are expressed in it)."""
        return self.body_poses(q)[:, self._link_slot]

    def joint_axes(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """World joint axes: ((B, 7, 3) a point on each axis, (B, 7, 3) unit axis directions)."""
        Xb = self.body_poses(q)
        origins, axes = [], []
        for qi in range(7):
            k = self._joint_step[qi]
            slot, _, _, X_MC, axis, _, _ = self._steps[k]
            X_WM = Xb[:, slot] @ self._t(np.linalg.inv(X_MC), Xb.dtype)
            origins.append(X_WM[:, :3, 3])
            axes.append(X_WM[:, :3, :3] @ self._t(axis, Xb.dtype))
        return torch.stack(origins, 1), torch.stack(axes, 1)

    # ------------------------------------------------------------------ distance
    def _hull_sd(self, pL: torch.Tensor, links: torch.Tensor, need_normal: bool):
        """Signed distance of points ``pL`` (..., Ls, 3), each in its link's frame; ``links`` (Ls,) link ids.

        Returns (s (..., Ls), normal in link frame (..., Ls, 3) or None).
        """
        F, E = self.F_max, self.E_max
        A = self._t(self._A, pL.dtype)[links]  # (Ls, 3, K)
        b = self._t(self._b, pL.dtype)[links]  # (Ls, K)
        lens = self._t(self._edge_len, pL.dtype)[links]  # (Ls, E)
        vals = torch.einsum("...ld,ldk->...lk", pL, A) - b
        w = vals[..., :F]
        wmax, fidx = w.max(dim=-1)
        tests = vals[..., F : 4 * F].unflatten(-1, (F, 3))
        in_face = (tests >= 0).all(dim=-1)
        face_d = torch.where(in_face, w.abs(), torch.full_like(w, _BIG))
        fmin, fmin_idx = face_d.min(dim=-1)
        ed = vals[..., 4 * F :].unflatten(-1, (E, 3))
        t = ed[..., 0]
        over = torch.relu(-t) + torch.relu(t - lens)
        d2 = ed[..., 1] ** 2 + ed[..., 2] ** 2 + over**2
        emin2, emin_idx = d2.min(dim=-1)
        emin = torch.sqrt(emin2.clamp_min(1e-30))
        out = torch.minimum(fmin, emin)
        s = torch.where(wmax > 0, out, wmax)
        if not need_normal:
            return s, None
        # analytic unit normal (ds/dpL)
        Nf = A[..., :F].transpose(-1, -2)  # (Ls, F, 3)
        Ls = pL.shape[-2]
        lidx = torch.arange(Ls, device=pL.device)
        n_in = Nf[lidx, fidx]  # (..., Ls, 3) broadcast gather
        n_face = Nf[lidx, fmin_idx]
        Ae = A[..., 4 * F :].unflatten(-1, (E, 3))  # (Ls, 3, E, 3): [:, :, e, j] = column j of edge e
        cols = Ae[lidx, :, emin_idx]  # (..., Ls, 3, 3): dims (d, j)
        sel = torch.gather(ed, -2, emin_idx[..., None, None].expand(*emin_idx.shape, 1, 3)).squeeze(-2)
        tt = sel[..., 0]
        lsel = torch.gather(lens.expand(*tt.shape, E), -1, emin_idx[..., None]).squeeze(-1)
        tcl = tt - tt.clamp(min=0).minimum(lsel)
        vec = cols[..., 0] * tcl[..., None] + cols[..., 1] * sel[..., 1:2] + cols[..., 2] * sel[..., 2:3]
        n_edge = vec / emin[..., None]
        n_out = torch.where((fmin <= emin)[..., None], n_face, n_edge)
        normal = torch.where((wmax > 0)[..., None], n_out, n_in)
        return s, normal

    def _sd_link(self, pL: torch.Tensor, link: int, need_normal: bool, k: int = 6):
        """Exact signed distance of points ``pL`` (P, 3), in link ``link``'s frame, to its hull.

        Fast certified path: the face planes give the inside case exactly; outside, the closest point among the
        ``k`` faces of largest plane value is certified as the hull's closest point ``x`` when
        ``max_v (p - x) . (v - x) <= tol |p - x|`` over the hull's vertices (then the error is <= tol); rows
        that fail the certificate (rare) use the all-features kernel. Differentiable w.r.t. ``pL``.

        Returns (s (P,), unit normal ds/dpL (P, 3) or None).
        """
        dt = pL.dtype
        N = self._t(self._N, dt)[link]  # (F, 3)
        w = pL @ N.T - self._t(self._d, dt)[link]
        wmax, fidx = w.max(dim=-1)
        k = min(k, self.F_max)
        wtop, top = w.topk(k, dim=-1)  # (P, k)
        tv = self._t(self._tri_v, dt)[link][top]  # (P, k, 3, 3): vertex j of face
        tm = self._t(self._tri_m, dt)[link][top]  # (P, k, 3, 3): in-plane inward normal of edge j
        rel = pL[:, None, None, :] - tv  # (P, k, 3, 3): p - v_j
        tests = (rel * tm).sum(-1)  # (P, k, 3)
        inface = (tests >= 0).all(dim=-1) & (wtop > 0)
        e = torch.roll(tv, -1, dims=2) - tv
        tt = ((rel * e).sum(-1) / (e * e).sum(-1)).clamp(0.0, 1.0)
        dvec = rel - tt[..., None] * e  # p - x on each edge
        d2 = (dvec * dvec).sum(-1)  # (P, k, 3)
        Ntop = N[top]  # (P, k, 3)
        fd2 = torch.where(inface, wtop * wtop, torch.full_like(wtop, _BIG))
        allv = torch.cat([fd2[..., None], d2], dim=-1).flatten(1)  # (P, 4k)
        best2, bi = allv.min(dim=-1)
        fvec = (wtop[..., None] * Ntop)[:, :, None, :]  # p - x for the face-interior candidate
        uvec = torch.cat([fvec, dvec], dim=2).flatten(1, 2)  # (P, 4k, 3)
        u = torch.gather(uvec, 1, bi[:, None, None].expand(-1, 1, 3)).squeeze(1)
        dist = torch.sqrt(best2.clamp_min(1e-30))
        inside = wmax <= 0
        with torch.no_grad():
            x = pL - u
            V = self._t(self._verts, dt)[link]  # (Vm, 3)
            gap = (u @ V.T).max(dim=-1).values - (u * x).sum(-1)
            tol = 1e-9 if dt == torch.float64 else 2e-6
            ok = inside | (gap <= tol * dist.clamp_min(1e-12))
        s = torch.where(inside, wmax, dist)
        normal = None
        if need_normal:
            normal = torch.where(inside[:, None], N[fidx], u / dist[:, None])
        if not bool(ok.all()):
            bad = torch.nonzero(~ok).squeeze(1)
            li = torch.tensor([link], device=pL.device)
            sb, nb = self._hull_sd(pL[bad][:, None, :], li, need_normal)
            s = s.index_put((bad,), sb[:, 0])
            if need_normal:
                normal = normal.index_put((bad,), nb[:, 0])
            self.n_fallback += int(bad.numel())
        return s, normal

    def _points_in_links(self, q: torch.Tensor, p: torch.Tensor, links: torch.Tensor):
        X = self.fk(q)[:, links]  # (B, Ls, 4, 4)
        R, t = X[..., :3, :3], X[..., :3, 3]
        # pL[b, m, l] = R[b,l]^T (p[b,m] - t[b,l])
        pL = torch.einsum("blji,bmlj->bmli", R, p[:, :, None, :] - t[:, None, :, :])
        return pL, R, X

    def _links(self, links) -> torch.Tensor:
        if links is None:
            return torch.arange(self.n_links, device=self.device)
        return torch.as_tensor(links, dtype=torch.long, device=self.device).reshape(-1)

    def _sphere_mask(self, q: torch.Tensor, p: torch.Tensor, li: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
        """(B, M, Ls) bool: links that can be the closest one (bounding-sphere bounds)."""
        X = self.fk(q)[:, li]
        c = torch.einsum("blij,lj->bli", X[..., :3, :3], self._t(self._centers, q.dtype)[li]) + X[..., :3, 3]
        r = self._t(self._radii, q.dtype)[li]
        dc = torch.linalg.norm(p[:, :, None, :] - c[:, None], dim=-1)
        ub = (dc + r).min(dim=-1, keepdim=True).values
        return (dc - r) <= ub + margin

    def link_distances(self, q, p, links=None, cull: bool = False) -> torch.Tensor:
        """(B, M, L) signed distance (m) from each point to each link's hull (autograd-able w.r.t. q and p).

        Args:
            q: (B, 7) or (7,) configurations, rad.
            p: (M, 3) points shared by all configurations, or (B, M, 3) per configuration; world frame, m.
            links: optional subset of link indices (then the last dimension is ``len(links)``).
            cull: skip links that cannot be the closest (their entries are then a large positive number,
                1000 m); ``signed_distance`` uses it.
        """
        q = self._as_q(q)
        p = self._as_p(p, q.shape[0])
        li = self._links(links)
        B, M, Ls = p.shape[0], p.shape[1], len(li)
        pL, _, _ = self._points_in_links(q, p, li)
        mask = self._sphere_mask(q, p, li) if cull else None
        out = torch.full((B * M, Ls), _BIG, dtype=pL.dtype, device=pL.device)
        flat = pL.reshape(B * M, Ls, 3)
        rows_per = max(1, int(self.max_elements // (4 * self.F_max)))
        for j in range(Ls):
            rows = torch.nonzero(mask.reshape(B * M, Ls)[:, j]).squeeze(1) if cull else None
            pj = flat[:, j] if rows is None else flat[rows, j]
            if pj.shape[0] == 0:
                continue
            sj = torch.cat([self._sd_link(pj[i : i + rows_per], int(li[j]), False)[0]
                            for i in range(0, pj.shape[0], rows_per)])
            col = torch.full((B * M,), _BIG, dtype=pL.dtype, device=pL.device) if rows is not None else sj
            if rows is not None:
                col = col.index_put((rows,), sj)
            out = out.index_put((torch.arange(B * M, device=pL.device), torch.full((B * M,), j, device=pL.device)), col)
        return out.reshape(B, M, Ls)

    def signed_distance(self, q, p, links=None, return_link: bool = False):
        """(B, M) signed distance from each point to the robot (min over links), autograd-able.

        With ``return_link``, also (B, M) int64 ``link_index`` of the closest link (index into ``link_names``).
        """
        d = self.link_distances(q, p, links, cull=True)
        s, k = d.min(dim=-1)
        if return_link:
            return s, self._links(links)[k]
        return s

    def link_index(self, q, p, links=None) -> torch.Tensor:
        """(B, M) index (into ``link_names``) of the link closest to each point."""
        with torch.no_grad():
            return self.signed_distance(q, p, links, return_link=True)[1]

    @torch.no_grad()
    def distance_and_grad(self, q, p, links=None, chunk: int = 16384):
        """Fast analytic signed distance and gradients for one point per configuration (no autograd graph).

        Args:
            q: (N, 7) configurations.
            p: (N, 3) one point per configuration.
            links: optional subset of link indices considered (e.g. one link's group for link-prefix problems).

        Returns:
            s (N,), ds/dq (N, 7), ds/dp (N, 3) (unit normal, world frame), link (N,) index of the closest link.
        """
        q = self._as_q(q)
        p = torch.as_tensor(p, dtype=self.dtype, device=self.device).reshape(-1, 3)
        li = self._links(links)
        prefix = self._t(self.prefix)[li].long()
        outs = []
        for i in range(0, q.shape[0], chunk):
            qc, pc = q[i : i + chunk], p[i : i + chunk]
            n = qc.shape[0]
            Xb = self.body_poses(qc)
            X = Xb[:, [self._link_slot[j] for j in li.tolist()]]
            R, t = X[..., :3, :3], X[..., :3, 3]
            pL = torch.einsum("blji,blj->bli", R, pc[:, None, :] - t)
            s_all = torch.full((n, len(li)), _BIG, dtype=q.dtype, device=q.device)
            n_all = torch.zeros((n, len(li), 3), dtype=q.dtype, device=q.device)
            mask = self._sphere_mask(qc, pc[:, None, :], li)[:, 0] if len(li) > 1 else None
            for j in range(len(li)):
                rows = torch.nonzero(mask[:, j]).squeeze(1) if mask is not None else torch.arange(n)
                if rows.numel() == 0:
                    continue
                sj, nj = self._sd_link(pL[rows, j], int(li[j]), True)
                s_all[rows, j] = sj
                n_all[rows, j] = nj
            s, k = s_all.min(dim=-1)
            bi = torch.arange(n, device=q.device)
            nW = torch.einsum("bij,bj->bi", R[bi, k], n_all[bi, k])
            origins, axes = self._axes_from_bodies(Xb)
            # ds/dq_j = -n . (omega_j x (p - o_j)) for j < prefix(link)
            lever = pc[:, None, :] - origins
            dq = -torch.einsum("bi,bji->bj", nW, torch.cross(axes, lever, dim=-1))
            mask7 = torch.arange(7, device=q.device)[None] < prefix[k][:, None]
            outs.append((s, dq * mask7, nW, li[k]))
        return tuple(torch.cat([o[j] for o in outs]) for j in range(4))

    def _axes_from_bodies(self, Xb: torch.Tensor):
        origins, axes = [], []
        for qi in range(7):
            slot, _, _, X_MC, axis, _, _ = self._steps[self._joint_step[qi]]
            X_WM = Xb[:, slot] @ self._t(np.linalg.inv(X_MC), Xb.dtype)
            origins.append(X_WM[:, :3, 3])
            axes.append(X_WM[:, :3, :3] @ self._t(axis, Xb.dtype))
        return torch.stack(origins, 1), torch.stack(axes, 1)

    def bounding_spheres(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """World centres (B, L, 3) and radii (L,) of spheres enclosing each hull (for culling)."""
        X = self.fk(q)
        c = torch.einsum("blij,lj->bli", X[..., :3, :3], self._t(self._centers)) + X[..., :3, 3]
        return c, self._t(self._radii)
