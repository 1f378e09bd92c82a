"""A batched, differentiable torch mirror of the Drake Panda: forward kinematics and point signed distance.

Everything is read from the Drake plant (``build_panda``): the joint tree (each joint's fixed frame poses
``frame_on_parent`` / ``frame_on_child``, revolute axes, weld poses), each robot collision geometry's body and
pose in the body frame, and the geometry itself.

Two geometries per link, because Drake itself uses two:

- ``mesh``: the triangle surface of the link's OBJ file. This is what Drake's
  ``QueryObject.ComputeSignedDistanceToPoint`` measures for a ``Mesh`` (its ``MeshDistanceBoundary``: exact
  distance to the triangles, sign from angle-weighted pseudo-normals). The Panda OBJs are *nearly* convex:
  16-52 triangles per link are dented inwards by up to ~0.4 mm relative to the hull.
- ``hull``: ``Mesh.GetConvexHull()``, what Drake uses for robot-vs-obstacle pairs and collision checks.

``link_distances`` / ``signed_distance`` use the mesh (they agree with Drake's point query to ~1e-15 m);
``geometry="hull"`` gives the hull. Per point and link, in the link frame, all batched tensor ops: a lower
bound per triangle, ``max(|plane value|, |p - c_t| - r_t)`` (its bounding sphere), and an upper bound, the
exact distance to the triangle of smallest bound; the exact closest point (Ericson's region test) is then
computed only for the triangles whose bound is below it (a handful near the surface), and the sign comes
from the pseudo-normal of the closest feature, as in Drake.

``s(q, p)`` for the robot is the minimum over links (bounding spheres cull links that cannot be the minimum).
Gradients: plain autograd through ``link_distances`` / ``signed_distance`` (w.r.t. ``q`` and ``p``), and a
faster analytic path for samplers (``distance_and_grad``): ``ds/dp`` is the unit normal at the closest
point and, since rotating link ``k`` about joint ``j``'s axis is rotating ``p`` the other way,
``ds/dq_j = -n . (omega_j x (p - o_j))`` for the joints the closest link depends on.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from pydrake.multibody.tree import JointIndex

_BIG = 1.0e3  # metres: a finite "infinity" (keeps autograd free of inf * 0)
GEOMETRIES = ("mesh", "hull")


@dataclass(frozen=True)
class LinkGeometry:
    """A triangle surface in a link's body frame (metres).

    Attributes:
        name: body name.
        vertices: (V, 3).
        faces: (F, 3) vertex indices, counter-clockwise seen from outside.
        normals: (F, 3) unit outward face normals.
        pseudo: (F, 7, 3) unit pseudo-normals of each triangle's regions: face, edges (ab, bc, ca),
            vertices (a, b, c); edge = sum of the two adjacent face normals, vertex = angle-weighted.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    pseudo: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _surface(name: str, V: np.ndarray, F: np.ndarray) -> LinkGeometry:
    """Triangle surface with outward orientation, normals and pseudo-normals."""
    F = np.asarray(F, dtype=np.int64).copy()
    tv = V[F]
    vol = np.einsum("ij,ij->i", tv[:, 0], np.cross(tv[:, 1], tv[:, 2])).sum() / 6.0
    if vol < 0:
        F = F[:, [0, 2, 1]]
        tv = V[F]
    n = _unit(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]))
    # edge pseudo-normals
    edge_n: dict[tuple[int, int], np.ndarray] = {}
    for f, tri in enumerate(F):
        for j in range(3):
            key = tuple(sorted((int(tri[j]), int(tri[(j + 1) % 3]))))
            edge_n[key] = edge_n.get(key, 0.0) + n[f]
    vert_n = np.zeros_like(V)
    for j in range(3):
        a, b, c = tv[:, j], tv[:, (j + 1) % 3], tv[:, (j + 2) % 3]
        cosang = np.einsum("ij,ij->i", _unit(b - a), _unit(c - a)).clip(-1, 1)
        np.add.at(vert_n, F[:, j], np.arccos(cosang)[:, None] * n)
    vert_n = _unit(vert_n)
    pseudo = np.zeros((len(F), 7, 3))
    pseudo[:, 0] = n
    for j in range(3):
        pseudo[:, 1 + j] = _unit(np.array([edge_n[tuple(sorted((int(t[j]), int(t[(j + 1) % 3]))))] for t in F]))
        pseudo[:, 4 + j] = vert_n[F[:, j]]
    return LinkGeometry(name, V, F, n, pseudo)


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


def _read_obj(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of an OBJ file as Drake reads them (``v`` and ``f`` records, fan-triangulated)."""
    V, F = [], []
    with open(path) as fh:
        for line in fh:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                V.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(t.split("/")[0]) for t in parts[1:]]
                idx = [i - 1 if i > 0 else len(V) + i for i in idx]
                F.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1))
    return np.array(V, dtype=np.float64), np.array(F, dtype=np.int64)


def _geometries_from_drake(name: str, shape, X_BG: np.ndarray) -> tuple[LinkGeometry, LinkGeometry]:
    """(mesh, hull) of a Drake Mesh/Convex shape, expressed in the *body* frame."""
    R, t = X_BG[:3, :3], X_BG[:3, 3]
    scale = np.asarray(shape.scale3() if hasattr(shape, "scale3") else [shape.scale()] * 3, dtype=np.float64)
    hull = shape.GetConvexHull()
    HV = np.array([hull.vertex(i) for i in range(hull.num_vertices())], dtype=np.float64)
    HF = []
    for f in range(hull.num_elements()):
        poly = hull.element(f)
        idx = [poly.vertex(j) for j in range(poly.num_vertices())]
        HF.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1))
    MV, MF = _read_obj(str(shape.source().path()))
    MV = MV * scale
    return _surface(name, MV @ R.T + t, MF), _surface(name, HV @ R.T + t, np.array(HF))


def _closest_on_triangles(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor):
    """Closest points of triangles to points (Ericson's region test), batched.

    p: (..., 3) broadcast against a, b, c: (..., K, 3). Returns (p - x (..., K, 3), region (..., K) int:
    0 face, 1 ab, 2 bc, 3 ca, 4 a, 5 b, 6 c).
    """
    p = p.unsqueeze(-2)
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    tiny = torch.finfo(p.dtype).tiny
    # region masks, in Ericson's order of precedence
    rA = (d1 <= 0) & (d2 <= 0)
    rB = (d3 >= 0) & (d4 <= d3)
    rAB = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    rC = (d6 >= 0) & (d5 <= d6)
    rAC = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    rBC = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    den = va + vb + vc
    den = torch.where(den.abs() > tiny, den, torch.full_like(den, tiny))
    v_f, w_f = vb / den, vc / den
    t_ab = d1 / torch.where((d1 - d3).abs() > tiny, d1 - d3, torch.full_like(d1, tiny))
    t_ac = d2 / torch.where((d2 - d6).abs() > tiny, d2 - d6, torch.full_like(d2, tiny))
    e_bc = (d4 - d3) + (d5 - d6)
    t_bc = (d4 - d3) / torch.where(e_bc.abs() > tiny, e_bc, torch.full_like(e_bc, tiny))
    # p - x for each region, selected back to front
    r = ap - v_f[..., None] * ab - w_f[..., None] * ac
    region = torch.zeros(r.shape[:-1], dtype=torch.long, device=p.device)
    for mask, vec, code in (
        (rBC, bp - t_bc[..., None] * (c - b), 2),
        (rAC, ap - t_ac[..., None] * ac, 3),
        (rC, cp, 6),
        (rAB, ap - t_ab[..., None] * ab, 1),
        (rB, bp, 5),
        (rA, ap, 4),
    ):
        r = torch.where(mask[..., None], vec, r)
        region = torch.where(mask, code, region)
    return r, region


@lru_cache(maxsize=2)
def default_panda(dtype: torch.dtype = torch.float64) -> TorchPanda:
    """A shared ``TorchPanda`` of the default (MBM) Panda, one per dtype."""
    return TorchPanda(dtype=dtype)


class TorchPanda:
    """Batched torch forward kinematics and point signed distance of the Panda, read from a Drake plant.

    Args:
        system: a ``PandaSystem`` (default: ``build_panda(())``); only its robot geometries are used.
        dtype: ``torch.float64`` (default; agrees with Drake's point query to ~1e-12 m) or ``torch.float32``
            (~1e-6 m).
        device: torch device.

    Attributes:
        link_names: (L,) body name of each robot collision geometry, in ``system.robot_geometries`` order.
        n_links: L.
        prefix: (L,) int, number of leading arm joints the link's pose depends on (0 for panda_link0).
        meshes: (L,) ``LinkGeometry``, the OBJ surfaces (Drake's point-distance geometry), body frames.
        hulls: (L,) ``LinkGeometry``, the convex hulls (Drake's collision geometry), body frames.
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
        parent_joint = {}
        for ji in range(plant.num_joints()):
            jt = plant.get_joint(JointIndex(ji))
            parent_joint[int(jt.child_body().index())] = jt

        self.link_names, self.meshes, self.hulls, body_of_link = [], [], [], []
        for g in system.robot_geometries:
            body = plant.GetBodyFromFrameId(inspector.GetFrameId(g))
            X_BG = _X(inspector.GetPoseInFrame(g))
            shape = inspector.GetShape(g)
            if not hasattr(shape, "GetConvexHull"):
                raise TypeError(f"robot geometry on {body.name()} is a {type(shape).__name__}, expected Mesh/Convex")
            mesh, hull = _geometries_from_drake(body.name(), shape, X_BG)
            self.link_names.append(body.name())
            self.meshes.append(mesh)
            self.hulls.append(hull)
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

        self._X_CM = {slot: np.linalg.inv(X_MC) for slot, _, _, X_MC, _, _, _ in self._steps}
        self._build_tables()
        self.max_rows = 1024  # rows per chunk of the distance kernel (keeps temporaries in cache)
        self.n_pairs = 0  # (row, triangle) pairs evaluated exactly (diagnostics)
        self.n_rows = 0
        self._cache: dict = {}

    def _build_tables(self) -> None:
        """Per link and geometry: triangles, planes, bounding spheres and pseudo-normals (unpadded)."""
        self._np_tables = {}
        for gname, geos in (("mesh", self.meshes), ("hull", self.hulls)):
            for i, g in enumerate(geos):
                tv = g.vertices[g.faces]  # (F, 3, 3)
                c = tv.mean(1)
                self._np_tables[(gname, i)] = {
                    "tri": tv,
                    "N": g.normals,
                    "d": np.einsum("ij,ij->i", g.normals, tv[:, 0]),
                    "c": c,
                    "c2": (c * c).sum(1),
                    "r": np.linalg.norm(tv - c[:, None], axis=-1).max(1),
                    "pseudo": g.pseudo,
                }
        self._tables: dict = {}
        self._centers = np.stack([h.vertices.mean(0) for h in self.hulls])
        self._radii = np.array([np.linalg.norm(h.vertices - h.vertices.mean(0), axis=1).max() for h in self.hulls])

    def _tab(self, geometry: str, link: int, dtype: torch.dtype) -> dict:
        key = (geometry, link, dtype)
        if key not in self._tables:
            if (geometry, link) not in self._np_tables:
                raise ValueError(f"unknown geometry {geometry!r}; valid: {', '.join(GEOMETRIES)}")
            self._tables[key] = {k: torch.as_tensor(v, device=self.device, dtype=dtype)
                                 for k, v in self._np_tables[(geometry, link)].items()}
        return self._tables[key]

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
        """sha256 of every mesh and hull (vertices rounded to 0.1 um, faces), link names and joint frames."""
        h = hashlib.sha256()
        for geo in (*self.meshes, *self.hulls):
            h.update(geo.name.encode())
            h.update(np.round(geo.vertices, 7).tobytes())
            h.update(geo.faces.tobytes())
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
        return self._axes_from_bodies(self.body_poses(q))

    # ------------------------------------------------------------------ distance
    def _sd_link(self, pL: torch.Tensor, link: int, need_normal: bool, geometry: str = "mesh", far: float = 0.0):
        """Exact signed distance of points ``pL`` (P, 3), in link ``link``'s body frame, to its surface.

        Lower bounds per triangle ``lb_t = max(|plane value|, |p - c_t| - r_t)`` (bounding sphere); the
        triangle of smallest bound gives an upper bound ``ub`` (its exact distance); the exact closest point is
        then searched only among the triangles with ``lb_t <= ub`` (usually a handful), as flat (row, triangle)
        pairs. Sign: the pseudo-normal of the closest feature (face, edge or vertex), as Drake does.
        Differentiable w.r.t. ``pL``.

        ``far > 0`` (optimisers' fast mode): rows whose largest hull plane value exceeds ``far`` in magnitude
        (points at least ``far`` from the hull) get that plane value and its normal instead (a lower bound of
        the distance, exact inside the hull and in the face regions); closer rows stay exact.

        Returns (s (P,), unit normal ds/dpL (P, 3) or None).
        """
        if far > 0:
            T = self._tab("hull", link, pL.dtype)
            wmax, fstar = (pL @ T["N"].T - T["d"]).max(dim=-1)
            near = wmax.abs() < far
            s = wmax.clone()
            n = T["N"][fstar] if need_normal else None
            rows = torch.nonzero(near).squeeze(1)
            if rows.numel():
                sn, nn = self._sd_link(pL[rows], link, need_normal, geometry)
                s[rows] = sn
                if need_normal:
                    n[rows] = nn
            return s, n
        out_s, out_n = [], []
        for i in range(0, pL.shape[0], self.max_rows):
            s, n = self._sd_chunk(pL[i : i + self.max_rows], link, need_normal, geometry)
            out_s.append(s)
            out_n.append(n)
        if not out_s:
            return pL.new_zeros((0,)), (pL.new_zeros((0, 3)) if need_normal else None)
        return torch.cat(out_s), (torch.cat(out_n) if need_normal else None)

    def _sd_chunk(self, pL: torch.Tensor, link: int, need_normal: bool, geometry: str):
        T = self._tab(geometry, link, pL.dtype)
        P = pL.shape[0]
        slack = 1e-9 if pL.dtype == torch.float64 else 1e-4
        with torch.no_grad():
            pd = pL.detach()
            w = pd @ T["N"].T - T["d"]
            dc2 = (pd * pd).sum(1, keepdim=True) - 2.0 * (pd @ T["c"].T) + T["c2"]
            lb = torch.maximum(w.abs(), torch.sqrt(dc2.clamp_min(0.0)) - T["r"]) - slack
            t0 = lb.argmin(dim=-1)
            tri0 = T["tri"][t0]
            r0, _ = _closest_on_triangles(pd, tri0[:, None, 0], tri0[:, None, 1], tri0[:, None, 2])
            ub = torch.sqrt((r0[:, 0] * r0[:, 0]).sum(-1))
            rows, tris = torch.nonzero(lb <= ub[:, None] + slack, as_tuple=True)
        tri = T["tri"][tris]
        r, reg = _closest_on_triangles(pL[rows], tri[:, None, 0], tri[:, None, 1], tri[:, None, 2])
        r, reg = r[:, 0], reg[:, 0]
        d2 = (r * r).sum(-1)
        with torch.no_grad():
            best = torch.full((P,), float("inf"), dtype=pL.dtype, device=pL.device)
            best = best.scatter_reduce(0, rows, d2.detach(), reduce="amin")
            is_best = d2.detach() <= best[rows]
            pair = torch.arange(rows.numel(), device=pL.device)
            pick = torch.full((P,), -1, dtype=torch.long, device=pL.device)
            pick = pick.scatter_reduce(0, rows[is_best], pair[is_best], reduce="amax")
        u = r[pick]
        dist = torch.sqrt(d2[pick].clamp_min(1e-30))
        pn = T["pseudo"][tris[pick], reg[pick]]
        sign = torch.where((u * pn).sum(-1) >= 0, 1.0, -1.0).to(pL.dtype)
        s = sign * dist
        n = None
        if need_normal:
            n = torch.where((dist > 1e-12)[:, None], sign[:, None] * u / dist[:, None], pn)
        self.n_pairs += int(rows.numel())
        self.n_rows += P
        return s, n

    def _points_in_links(self, q: torch.Tensor, p: torch.Tensor, links: torch.Tensor):
        X = self.fk(q)[:, links]  # (B, Ls, 4, 4)
        R, t = X[..., :3, :3], X[..., :3, 3]
        pL = torch.einsum("blji,bmlj->bmli", R, p[:, :, None, :] - t[:, None, :, :])
        return pL, R, X

    def _links(self, links) -> torch.Tensor:
        if links is None:
            return torch.arange(self.n_links, device=self.device)
        return torch.as_tensor(links, dtype=torch.long, device=self.device).reshape(-1)

    def _sphere_mask(self, X: torch.Tensor, p: torch.Tensor, li: torch.Tensor) -> torch.Tensor:
        """(B, M, Ls) bool: links that can be the closest one (bounding-sphere bounds); X (B, Ls, 4, 4)."""
        c = torch.einsum("blij,lj->bli", X[..., :3, :3], self._t(self._centers, X.dtype)[li]) + X[..., :3, 3]
        r = self._t(self._radii, X.dtype)[li]
        dc = torch.linalg.norm(p[:, :, None, :] - c[:, None], dim=-1)
        ub = (dc + r).min(dim=-1, keepdim=True).values
        return (dc - r) <= ub

    def link_distances(self, q, p, links=None, geometry: str = "mesh", cull: bool = False) -> torch.Tensor:
        """(B, M, L) signed distance (m) from each point to each link (autograd-able w.r.t. q and p).

        Args:
            q: (B, 7) or (7,) configurations, rad.
            p: (M, 3) points shared by all configurations, or (B, M, 3) per configuration; world frame, m.
            links: optional subset of link indices (then the last dimension is ``len(links)``).
            geometry: ``mesh`` (default, Drake's ``ComputeSignedDistanceToPoint``) or ``hull``.
            cull: skip links that cannot be the closest (their entries are then 1000 m);
                ``signed_distance`` uses it.
        """
        q = self._as_q(q)
        p = self._as_p(p, q.shape[0])
        li = self._links(links)
        B, M, Ls = p.shape[0], p.shape[1], len(li)
        pL, _, X = self._points_in_links(q, p, li)
        flat = pL.reshape(B * M, Ls, 3)
        mask = self._sphere_mask(X, p, li).reshape(B * M, Ls) if cull else None
        cols = []
        for j in range(Ls):
            if mask is None:
                cols.append(self._sd_link(flat[:, j], int(li[j]), False, geometry)[0])
                continue
            rows = torch.nonzero(mask[:, j]).squeeze(1)
            col = torch.full((B * M,), _BIG, dtype=pL.dtype, device=pL.device)
            if rows.numel():
                col = col.index_put((rows,), self._sd_link(flat[rows, j], int(li[j]), False, geometry)[0])
            cols.append(col)
        return torch.stack(cols, dim=-1).reshape(B, M, Ls)

    def signed_distance(self, q, p, links=None, return_link: bool = False, geometry: str = "mesh"):
        """(B, M) signed distance from each point to the robot (min over links), autograd-able.

        With ``return_link``, also (B, M) int64 ``link_index`` of the closest link (index into ``link_names``).
        """
        d = self.link_distances(q, p, links, geometry=geometry, cull=True)
        s, k = d.min(dim=-1)
        if return_link:
            return s, self._links(links)[k]
        return s

    def link_index(self, q, p, links=None, geometry: str = "mesh") -> torch.Tensor:
        """(B, M) index (into ``link_names``) of the link closest to each point."""
        with torch.no_grad():
            return self.signed_distance(q, p, links, return_link=True, geometry=geometry)[1]

    @torch.no_grad()
    def distance_and_grad(self, q, p, links=None, geometry: str = "mesh", far: float = 0.0, chunk: int = 8192):
        """Fast analytic signed distance and gradients for one point per configuration (no autograd graph).

        Args:
            q: (N, 7) configurations.
            p: (N, 3) one point per configuration.
            links: optional subset of link indices considered (e.g. one link's group for link-prefix problems).
            geometry: ``mesh`` (Drake's point-query geometry) or ``hull``.
            far: > 0 for optimisers: points farther than ``far`` (m) from a link get its hull plane bound
                (see ``_sd_link``); the result is exact wherever ``|s| < far``.

        Returns:
            s (N,), ds/dq (N, 7), ds/dp (N, 3) (unit normal, world frame), link (N,) index of the closest link.
        """
        q = self._as_q(q)
        p = torch.as_tensor(p, dtype=self.dtype, device=self.device).reshape(-1, 3)
        li = self._links(links)
        prefix = self._t(self.prefix)[li].long()
        slots = [self._link_slot[j] for j in li.tolist()]
        outs = []
        for i in range(0, q.shape[0], chunk):
            qc, pc = q[i : i + chunk], p[i : i + chunk]
            n = qc.shape[0]
            Xb = self.body_poses(qc)
            X = Xb[:, slots]
            R, t = X[..., :3, :3], X[..., :3, 3]
            pL = torch.einsum("blji,blj->bli", R, pc[:, None, :] - t)
            s_all = torch.full((n, len(li)), _BIG, dtype=q.dtype, device=q.device)
            n_all = torch.zeros((n, len(li), 3), dtype=q.dtype, device=q.device)
            mask = self._sphere_mask(X, pc[:, None, :], li)[:, 0] if len(li) > 1 else None
            for j in range(len(li)):
                rows = torch.nonzero(mask[:, j]).squeeze(1) if mask is not None else torch.arange(n)
                if rows.numel() == 0:
                    continue
                sj, nj = self._sd_link(pL[rows, j], int(li[j]), True, geometry, far)
                s_all[rows, j] = sj
                n_all[rows, j] = nj
            s, k = s_all.min(dim=-1)
            bi = torch.arange(n, device=q.device)
            nW = torch.einsum("bij,bj->bi", R[bi, k], n_all[bi, k])
            origins, axes = self._axes_from_bodies(Xb)
            lever = pc[:, None, :] - origins
            dq = -torch.einsum("bi,bji->bj", nW, torch.cross(axes, lever, dim=-1))
            mask7 = torch.arange(7, device=q.device)[None] < prefix[k][:, None]
            outs.append((s, dq * mask7, nW, li[k]))
        return tuple(torch.cat([o[j] for o in outs]) for j in range(4))

    def _axes_from_bodies(self, Xb: torch.Tensor):
        origins, axes = [], []
        for qi in range(7):
            slot, _, _, _, axis, _, _ = self._steps[self._joint_step[qi]]
            X_WM = Xb[:, slot] @ self._t(self._X_CM[slot], Xb.dtype)
            origins.append(X_WM[:, :3, 3])
            axes.append(X_WM[:, :3, :3] @ self._t(axis, Xb.dtype))
        return torch.stack(origins, 1), torch.stack(axes, 1)

    def bounding_spheres(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """World centres (B, L, 3) and radii (L,) of spheres enclosing each link (for culling)."""
        X = self.fk(q)
        c = torch.einsum("blij,lj->bli", X[..., :3, :3], self._t(self._centers, X.dtype)) + X[..., :3, 3]
        return c, self._t(self._radii, X.dtype)
