"""Exact convex decomposition of MBM's (non-convex, possibly open) obstacle meshes.

Drake registers a mesh obstacle as ``Convex`` shapes, i.e. as the convex hull of each vertex set returned by
:func:`decompose_mesh`. The union of those hulls is the solid the mesh describes, built as follows:

1. *Clean up.* Exactly equal vertices are merged; triangles with a repeated vertex or zero area are set aside
   (they bound nothing); a triangle listed more than once (same three vertices) is kept once. A hole (a loop
   of edges used by one triangle only) whose boundary is planar within ``CONVEX_TOL`` is capped with
   triangles. MBM's kitchen has two such holes, on the inside back walls of the cupboard (an 0.83 x 0.36 m
   rectangle) and of the counter's open cabinet (the whole inner back face): capping them gives the closed
   cabinet, so near them the solid (and Drake's geometry) differs from the raw triangle soup, whose
   distance is larger there (the wall's inside would be reachable through the hole).
2. *Closed shells.* Triangles are grouped into shells across edges shared by exactly two triangles. A shell
   whose every edge is shared by exactly two of its triangles, with non-zero volume, bounds a solid (its
   orientation is made consistent; the sign does not matter).
3. *Convex shells* become one piece, their hull. A shell counts as convex when no vertex lies deeper than
   ``CONVEX_TOL`` (1e-6 m) inside the hull, no edge is reflex by more than ``CONVEX_TOL`` (height of the
   neighbour triangle's far vertex above a triangle's plane) and the hull's extra volume is at most
   ``CONVEX_TOL`` times its area. The tolerance absorbs the meshes' float noise only: table_bars' shelf walls
   are subdivided boxes whose vertices wobble by up to 7.6e-7 m, the kitchen door handles have slightly
   non-planar quads (~1e-7 m), so those hulls are that much larger than the triangles.
4. *Non-convex shells* are split by a BSP on the shell's own triangle planes: starting from the hull, a cell
   that a triangle crosses (by more than ``CONVEX_TOL``) is cut by that triangle's plane, until no triangle
   crosses a cell; such a cell lies inside or outside the solid, which the generalised winding number of its
   centroid decides. BSP cells can be thin wedges (the counter's sink has twisted quads whose two triangles
   differ by ~1e-3 rad), which Drake rejects for point queries ("very pointy needle") and which would cost
   geometries, so each inside cell not yet covered is grown by dropping its cut constraints, newest first,
   while the polytope meets no outside cell in more than a ``MERGE_TOL`` (1e-7 m) sliver. Every inside cell
   lies in a piece and every piece in the solid: the union is the solid, with thick, overlapping pieces.
   Pieces contained in another are dropped; vertices closer than ``MERGE_TOL`` are merged.
5. *Open pieces* (the triangles of non-closed or flat shells): a triangle lying inside one solid piece (all
   three vertices within 1e-9 m) adds nothing and is dropped; any other is thickened to a slab
   ``SHEET_THICKNESS`` (1 mm) thick, centred on the triangle, so the distance to it is 0.5 mm short (and
   points within 0.5 mm of it are inside). In MBM's meshes the only such triangles (the kitchen doors'
   duplicated front panels and zero-area triangles) lie on a closed shell's face: no slab is made.

Accuracy on MBM (``verify_decomposition``, tests/test_mesh_decomposition.py): distances outside the solid
match the triangle-exact distance to within 1.2e-7 m (kitchen) and 6e-7 m (table_bars' noisy shelf walls),
with no point misclassified; differences to the raw triangles occur only at points nearest a capped hole.

The result is deterministic and cached, in memory and on disk under ``cdflow_drake.assets.cache_dir()``,
keyed by a hash of the arrays and of this file (the 80 scenes of a set share their meshes; only the poses
differ). Meant for meshes with at most a few hundred triangles per non-convex shell (the BSP is Python).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

ALGORITHM_VERSION = 1
CONVEX_TOL = 1e-6
"""m: concavity (float noise) up to which a closed shell is its own hull; planarity of capped holes; how far a
triangle must cross a BSP cell to cut it."""
PLANE_TOL = 1e-9
"""m: a point this close to a convex piece lies in it (coverage of open triangles)."""
MERGE_TOL = 1e-7
"""m: how thin a sliver may be for a grown piece to poke into the outside, or a merge to add; vertex merging."""
SHEET_THICKNESS = 1e-3
"""m: thickness of the slab an open (single-sided) triangle that no solid covers becomes."""

_MEMORY_CACHE: OrderedDict[str, tuple[list[np.ndarray], dict]] = OrderedDict()
_MEMORY_CACHE_SIZE = 64


# --------------------------------------------------------------------------------------------------------
# public API


def decompose_mesh(vertices: np.ndarray, triangles: np.ndarray, *, disk_cache: bool = True) -> list[np.ndarray]:
    """Split a mesh into convex pieces; returns each piece's (V_i, 3) vertices (object frame).

    The union of the pieces' convex hulls is the solid the mesh describes (see the module docstring for how
    open and degenerate parts are treated). Deterministic; results are cached by a hash of the arrays.
    """
    pieces, _ = _decompose_cached(vertices, triangles, disk_cache)
    return [p.copy() for p in pieces]


def decomposition_info(vertices: np.ndarray, triangles: np.ndarray) -> dict:
    """How :func:`decompose_mesh` treated a mesh: counts of shells, pieces, BSP cells and open triangles."""
    _, info = _decompose_cached(vertices, triangles, disk_cache=False)
    return dict(info)


def mesh_key(vertices: np.ndarray, triangles: np.ndarray) -> str:
    """Hash of a mesh's arrays and of this module's source (an edited algorithm never reads stale results)."""
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    T = np.ascontiguousarray(triangles, dtype=np.int64)
    h = hashlib.sha256()
    h.update(_source_hash().encode())
    h.update(f"v{ALGORITHM_VERSION}:{V.shape}:{T.shape}:".encode())
    h.update(V.tobytes())
    h.update(T.tobytes())
    return h.hexdigest()[:32]


@lru_cache(maxsize=1)
def _source_hash() -> str:
    try:
        return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
    except OSError:
        return ""


def verify_decomposition(
    vertices: np.ndarray,
    triangles: np.ndarray,
    pieces: list[np.ndarray],
    n_points: int = 2000,
    seed: int = 0,
    max_offset: float = 0.3,
    surface_fraction: float = 0.25,
    tol: float = 1e-7,
) -> dict:
    """Compare the union of the pieces' hulls with the mesh at random points near it (all in one frame).

    Points: a ``surface_fraction`` share on the mesh's triangles (area-weighted), the others displaced from
    random surface points in a uniformly random direction by up to ``max_offset`` metres (so within
    ``max_offset`` of the surface). The reference is the triangle-exact unsigned distance to the mesh (every
    triangle, degenerate ones as segments) and, for inside/outside, the generalised winding number of the
    mesh's closed shells (holes capped; a point is inside when some shell winds around it). The union uses
    scipy's hulls of the pieces: exact distance to the nearest hull outside, per-hull depth inside. Drake is
    not needed.

    Returns a dict with:
        ``n_points``, ``n_surface``, ``n_outside``, ``n_inside``: sample counts (the last two: reference
            classification of the off-surface points);
        ``max_abs_error_outside``: max |union distance - distance to the mesh's triangles as given| over
            reference-outside points (a point the union wrongly calls inside counts with its mesh distance
            plus its depth);
        ``max_abs_error_outside_closed``: the same against the mesh with its planar holes capped (the solid
            the decomposition builds; equal to the above when the mesh has no holes);
        ``n_hole_points``: outside points nearer to a hole's cap than to any triangle (by more than ``tol``):
            the only places where the two references differ;
        ``max_abs_error_outside_not_hole``: the first error over the other outside points;
        ``wrong_inside``, ``wrong_outside``: off-surface points misclassified by more than ``tol`` m;
        ``max_surface_gap``: largest union distance of a surface point (the surface must be covered);
        ``n_pieces``, ``n_hole_caps``.
    """
    V = np.asarray(vertices, dtype=np.float64)
    T = np.asarray(triangles, dtype=np.int64)
    rng = np.random.default_rng(seed)
    tri = V[T]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n_surf = round(n_points * surface_fraction)
    base = _sample_triangles(tri, area, n_points, rng)
    dirs = rng.standard_normal((n_points, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radius = rng.uniform(0.0, max_offset, n_points)
    radius[:n_surf] = 0.0
    pts = base + radius[:, None] * dirs
    surface = np.zeros(n_points, dtype=bool)
    surface[:n_surf] = True

    shells, _, _, cleaned = _closed_shells(V, T)
    d_mesh = mesh_distance(pts, V, T)
    caps = cleaned.caps
    d_caps = mesh_distance(pts, caps.reshape(-1, 3), np.arange(3 * len(caps)).reshape(-1, 3)) if len(caps) else None
    d_closed = d_mesh if d_caps is None else np.minimum(d_mesh, d_caps)
    inside_ref = np.zeros(n_points, dtype=bool)
    for shell in shells:
        inside_ref |= np.abs(winding_number(pts, shell)) > 0.5
    sd_union = union_signed_distance(pts, pieces)

    off = ~surface
    out_ref = off & ~inside_ref
    in_ref = off & inside_ref
    hole = out_ref & (d_closed < d_mesh - tol)

    def max_err(ref, mask):
        return float(np.abs(sd_union[mask] - ref[mask]).max()) if mask.any() else 0.0

    wrong_inside = out_ref & (sd_union < 0) & (d_closed > tol)
    wrong_outside = in_ref & (sd_union > tol)
    return {
        "n_points": int(n_points),
        "n_surface": int(surface.sum()),
        "n_outside": int(out_ref.sum()),
        "n_inside": int(in_ref.sum()),
        "max_abs_error_outside": max_err(d_mesh, out_ref),
        "max_abs_error_outside_closed": max_err(d_closed, out_ref),
        "n_hole_points": int(hole.sum()),
        "max_abs_error_outside_not_hole": max_err(d_mesh, out_ref & ~hole),
        "wrong_inside": int(wrong_inside.sum()),
        "wrong_outside": int(wrong_outside.sum()),
        "max_surface_gap": float(max(0.0, sd_union[surface].max())) if n_surf else 0.0,
        "n_pieces": len(pieces),
        "n_hole_caps": len(caps),
    }


# --------------------------------------------------------------------------------------------------------
# exact geometry helpers (also used by the tests)


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact distance from points ``p`` to triangles ``abc`` (all (N, 3), row-wise); degenerate ones too."""
    d = np.minimum(np.minimum(_point_segment_distance(p, a, b), _point_segment_distance(p, b, c)),
                   _point_segment_distance(p, c, a))
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    ok = nn > 1e-30
    if ok.any():
        po, ao, bo, co, no = p[ok], a[ok], b[ok], c[ok], n[ok]
        # the projection lies inside when it is on the inner side of all three edges
        inside = (
            (np.einsum("ij,ij->i", np.cross(bo - ao, po - ao), no) >= 0)
            & (np.einsum("ij,ij->i", np.cross(co - bo, po - bo), no) >= 0)
            & (np.einsum("ij,ij->i", np.cross(ao - co, po - co), no) >= 0)
        )
        plane = np.abs(np.einsum("ij,ij->i", po - ao, no)) / np.sqrt(nn[ok])
        sub = d[ok]
        sub[inside] = np.minimum(sub[inside], plane[inside])
        d[ok] = sub
    return d


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    ll = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", p - a, ab) / np.where(ll > 0, ll, 1.0)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def mesh_distance(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from each point to the nearest triangle of the mesh."""
    from scipy.spatial import cKDTree

    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    V = np.asarray(vertices, dtype=np.float64)
    tri = V[np.asarray(triangles, dtype=np.int64)]
    centre = tri.mean(axis=1)
    rad = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
    # an upper bound: the distance to the nearest triangle vertex; triangles farther than that are skipped
    ub, _ = cKDTree(tri.reshape(-1, 3)).query(P)
    out = np.empty(len(P))
    tree = cKDTree(centre)
    r_max = float(rad.max())
    chunk = 256
    for s in range(0, len(P), chunk):
        Pc = P[s:s + chunk]
        cand = tree.query_ball_point(Pc, ub[s:s + chunk] + r_max + 1e-12)
        counts = np.array([len(c) for c in cand])
        pi = np.repeat(np.arange(len(Pc)), counts)
        ti = np.concatenate([np.asarray(c, dtype=np.int64) for c in cand])
        d = point_triangle_distance(Pc[pi], tri[ti, 0], tri[ti, 1], tri[ti, 2])
        res = np.full(len(Pc), np.inf)
        np.minimum.at(res, pi, d)
        out[s:s + chunk] = res
    return out


def winding_number(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Generalised winding number of a closed shell ``tri`` (T, 3, 3) around points (N, 3): +-1 inside, 0
    outside (van Oosterom-Strackee solid angles); points outside the shell's bounding box get 0."""
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    w = np.zeros(len(P))
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    todo = np.flatnonzero(((P >= lo) & (P <= hi)).all(axis=1))
    t0, t1, t2 = (tri[:, k].T[:, None, :] for k in range(3))  # (3, 1, T)
    chunk = max(1, 2_000_000 // max(1, len(tri)))
    for s in range(0, len(todo), chunk):
        idx = todo[s:s + chunk]
        q = P[idx].T[:, :, None]  # (3, n, 1)
        ax, ay, az = t0 - q
        bx, by, bz = t1 - q
        cx, cy, cz = t2 - q
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb
               + (bx * cx + by * cy + bz * cz) * la)
        w[idx] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
    return w


def union_signed_distance(points: np.ndarray, pieces: list[np.ndarray]) -> np.ndarray:
    """Signed distance to the union of the pieces' convex hulls (scipy): exact outside; inside, minus the
    largest depth in any one hull (the union's depth is at least that)."""
    from scipy.spatial import ConvexHull

    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    best = np.full(len(P), np.inf)
    for piece in pieces:
        h = ConvexHull(np.asarray(piece, dtype=np.float64))
        eq = h.equations
        off = P @ eq[:, :3].T + eq[:, 3]
        worst = off.max(axis=1)
        sd = np.empty(len(P))
        inside = worst <= 0
        sd[inside] = worst[inside]
        if (~inside).any():
            tri = h.points[h.simplices]
            Po = P[~inside]
            n_t = len(tri)
            pi = np.repeat(np.arange(len(Po)), n_t)
            ti = np.tile(np.arange(n_t), len(Po))
            d = point_triangle_distance(Po[pi], tri[ti, 0], tri[ti, 1], tri[ti, 2]).reshape(len(Po), n_t)
            sd[~inside] = d.min(axis=1)
        best = np.minimum(best, sd)
    return best


# --------------------------------------------------------------------------------------------------------
# decomposition


@dataclass
class _Info:
    closed_shells: int = 0
    convex_shells: int = 0
    bsp_shells: int = 0
    bsp_cells: int = 0
    bsp_inside_cells: int = 0
    open_triangles: int = 0
    open_triangles_covered: int = 0
    slabs: int = 0
    degenerate_triangles: int = 0
    degenerate_uncovered: int = 0
    duplicate_triangles: int = 0
    hole_caps: int = 0
    max_hull_excess: float = 0.0
    pieces: int = 0
    piece_kinds: list = field(default_factory=list)


def _decompose_cached(vertices, triangles, disk_cache: bool) -> tuple[list[np.ndarray], dict]:
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    T = np.ascontiguousarray(triangles, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or T.ndim != 2 or T.shape[1] != 3:
        raise ValueError(f"expected (V, 3) vertices and (T, 3) triangles, got {V.shape} and {T.shape}")
    if T.size and (T.min() < 0 or T.max() >= len(V)):
        raise ValueError("triangle indices out of range")
    key = mesh_key(V, T)
    hit = _MEMORY_CACHE.get(key)
    if hit is not None:
        _MEMORY_CACHE.move_to_end(key)
        return hit
    hit = _load_disk(key) if disk_cache else None
    if hit is None:
        pieces, info_obj = _decompose(V, T)
        info = dict(info_obj.__dict__)
        if disk_cache:
            _save_disk(key, pieces, info)
    else:
        pieces, info = hit
    for p in pieces:
        p.setflags(write=False)
    _MEMORY_CACHE[key] = (pieces, info)
    while len(_MEMORY_CACHE) > _MEMORY_CACHE_SIZE:
        _MEMORY_CACHE.popitem(last=False)
    return pieces, info


def _cache_path(key: str):
    from .assets import cache_dir

    return cache_dir() / "mesh_decomposition" / f"{key}.npz"


def _load_disk(key: str) -> tuple[list[np.ndarray], dict] | None:
    try:
        path = _cache_path(key)
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as z:
            n = int(z["n"])
            return [np.array(z[f"p{i}"], dtype=np.float64) for i in range(n)], json.loads(str(z["info"]))
    except Exception:  # a corrupt or unreadable cache entry is recomputed
        return None


def _save_disk(key: str, pieces: list[np.ndarray], info: dict) -> None:
    try:
        path = _cache_path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, n=len(pieces), info=np.array(json.dumps(info)), **{f"p{i}": p for i, p in enumerate(pieces)})
        tmp.replace(path)
    except (OSError, TypeError, ValueError):  # the cache is an optimisation only
        pass


def _decompose(V: np.ndarray, T: np.ndarray) -> tuple[list[np.ndarray], _Info]:
    info = _Info()
    shells, open_tris, degenerate, cleaned = _closed_shells(V, T)
    info.closed_shells = len(shells)
    info.duplicate_triangles = cleaned.n_duplicates
    info.hole_caps = cleaned.n_caps
    pieces: list[np.ndarray] = []
    kinds: list[str] = []
    for shell in shells:
        excess = _convexity_excess(shell)
        if excess is not None:
            info.convex_shells += 1
            info.max_hull_excess = max(info.max_hull_excess, excess)
            pieces.append(_hull_vertices(shell.reshape(-1, 3)))
            kinds.append("hull")
        else:
            info.bsp_shells += 1
            cells, outside, n_hull, n_cells = _bsp_decompose(shell)
            info.bsp_cells += n_cells
            info.bsp_inside_cells += len(cells)
            for c in _grow_cells(cells, outside, n_hull):
                pieces.append(c)
                kinds.append("bsp")

    # open and degenerate triangles: dropped when a solid piece covers them, else (open ones) slabs
    eqs = [_hull_equations(p) for p in pieces]
    info.open_triangles = len(open_tris)
    info.degenerate_triangles = len(degenerate)
    slabs = []
    for t in open_tris:
        if _covered(t, eqs):
            info.open_triangles_covered += 1
        else:
            slabs.append(_slab(t))
    info.degenerate_uncovered = sum(not _covered(t, eqs) for t in degenerate)
    merged_slabs = _merge_convex(slabs)
    info.slabs = len(merged_slabs)
    pieces.extend(merged_slabs)
    kinds.extend(["slab"] * len(merged_slabs))
    info.pieces = len(pieces)
    info.piece_kinds = kinds
    return pieces, info


@dataclass
class _Cleaned:
    vertices: np.ndarray  # merged vertices
    faces: np.ndarray  # non-degenerate, de-duplicated triangles, caps of planar holes appended
    n_caps: int  # the last n_caps faces close planar holes
    degenerate: list  # (3, 3) arrays of the triangles with no area
    n_duplicates: int

    @property
    def caps(self) -> np.ndarray:
        return self.vertices[self.faces[len(self.faces) - self.n_caps:]]


def _clean(V: np.ndarray, T: np.ndarray) -> _Cleaned:
    """Merge equal vertices, set degenerate triangles aside, drop duplicates, cap planar holes."""
    Vm, inv = np.unique(V, axis=0, return_inverse=True)
    F = inv.reshape(-1)[T]
    tri = Vm[F]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    degen = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2]) | (area2 <= 1e-18)
    degenerate = [Vm[f] for f in F[degen]]
    F = F[~degen]
    _, first = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
    n_dup = len(F) - len(first)
    F = F[np.sort(first)]
    caps = _cap_planar_holes(Vm, F)
    return _Cleaned(Vm, np.vstack([F, caps]) if len(caps) else F, len(caps), degenerate, n_dup)


def _cap_planar_holes(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Triangles closing each hole of the mesh (a loop of edges used by one face only) that is planar
    within ``CONVEX_TOL`` and simple; other holes are left open."""
    if len(F) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    e = np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1).reshape(-1, 2)
    _, einv, ecount = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True, return_counts=True)
    boundary = e[ecount[einv.reshape(-1)] == 1]
    if len(boundary) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    nxt: dict[int, list[int]] = {}
    for u, v in boundary:
        nxt.setdefault(int(u), []).append(int(v))
    if any(len(vs) != 1 for vs in nxt.values()):  # a vertex on two holes: leave them open
        return np.zeros((0, 3), dtype=np.int64)
    caps: list[list[int]] = []
    seen: set[int] = set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        while True:
            w = nxt.get(loop[-1], [None])[0]
            if w is None or w == start or w in seen:
                break
            loop.append(w)
            seen.add(w)
        if w != start or len(loop) < 3:
            continue
        pts = V[loop]
        c = pts.mean(axis=0)
        vt = np.linalg.svd(pts - c)[2]
        n = vt[2]
        if np.abs((pts - c) @ n).max() > CONVEX_TOL:
            continue
        uv = (pts - c) @ vt[:2].T
        tris = _ear_clip(uv)
        if tris is None:
            continue
        # the faces run along the hole as u -> v; the cap must run v -> u, i.e. the loop reversed
        caps.extend([[loop[k] for k in t[::-1]] for t in tris])
    return np.array(caps, dtype=np.int64).reshape(-1, 3)


def _ear_clip(uv: np.ndarray) -> list[tuple[int, int, int]] | None:
    """Triangulate a simple polygon (K, 2), keeping its orientation; None if it is not simple."""
    k = len(uv)
    x, y = uv[:, 0], uv[:, 1]
    ccw = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)) > 0
    idx = list(range(k)) if ccw else list(range(k))[::-1]

    def cross(o, a, b):
        return (uv[a, 0] - uv[o, 0]) * (uv[b, 1] - uv[o, 1]) - (uv[a, 1] - uv[o, 1]) * (uv[b, 0] - uv[o, 0])

    out: list[tuple[int, int, int]] = []
    guard = 0
    while len(idx) > 3 and guard < 10 * k * k:
        guard += 1
        for j in range(len(idx)):
            a, b, c = idx[j - 1], idx[j], idx[(j + 1) % len(idx)]
            if cross(a, b, c) <= 0:
                continue
            if any(cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0
                   for p in idx if p not in (a, b, c)):
                continue
            out.append((a, b, c))
            idx.pop(j)
            break
        else:
            return None
    if len(idx) == 3:
        out.append(tuple(idx))
    return [t if ccw else t[::-1] for t in out]


def _closed_shells(V: np.ndarray, T: np.ndarray):
    """A cleaned-up mesh's closed shells (outward-oriented (F, 3, 3) arrays), its open triangles, its
    degenerate ones (each (3, 3)) and the clean-up record."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    cleaned = _clean(V, T)
    Vm, F = cleaned.vertices, cleaned.faces
    nf = len(F)
    shells: list[np.ndarray] = []
    open_tris: list[np.ndarray] = []
    if nf:
        e = np.sort(np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1).reshape(-1, 2), axis=1)
        _, einv, ecount = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        einv = einv.reshape(-1)
        face_of = np.repeat(np.arange(nf), 3)
        manifold = ecount[einv] == 2
        # pair the two faces of each manifold edge
        order = np.argsort(einv[manifold], kind="stable")
        fm = face_of[manifold][order].reshape(-1, 2)
        adj = coo_matrix((np.ones(len(fm)), (fm[:, 0], fm[:, 1])), shape=(nf, nf))
        n_comp, label = connected_components(adj, directed=False)
        einv3 = einv.reshape(nf, 3)
        for k in range(n_comp):
            faces = np.flatnonzero(label == k)
            # closed: each edge used by exactly two of the shell's own triangles (an edge it shares with
            # another shell, e.g. two boxes touching along an edge, is fine)
            if (np.unique(einv3[faces], return_counts=True)[1] == 2).all():
                oriented = _orient(F[faces])
                shell = Vm[oriented]
                vol = _signed_volume(shell)
                if abs(vol) > 1e-15:
                    if vol < 0:
                        shell = shell[:, ::-1]
                    shells.append(shell)
                    continue
            open_tris.extend(Vm[F[faces]])
    return shells, open_tris, cleaned.degenerate, cleaned


def _orient(F: np.ndarray) -> np.ndarray:
    """Make a closed manifold shell's triangles consistently oriented (BFS over shared edges)."""
    F = F.copy()
    nf = len(F)
    edge_faces: dict[tuple[int, int], list[int]] = {}
    for i, (a, b, c) in enumerate(F):
        for u, v in ((a, b), (b, c), (c, a)):
            edge_faces.setdefault((min(u, v), max(u, v)), []).append(i)
    seen = np.zeros(nf, dtype=bool)
    for start in range(nf):
        if seen[start]:
            continue
        seen[start] = True
        stack = [start]
        while stack:
            i = stack.pop()
            a, b, c = F[i]
            for u, v in ((a, b), (b, c), (c, a)):
                for j in edge_faces[(min(u, v), max(u, v))]:
                    if j == i or seen[j]:
                        continue
                    # neighbour j must traverse the edge as v -> u
                    fj = list(F[j])
                    k = fj.index(u)
                    if fj[(k + 1) % 3] == v:
                        F[j] = F[j][::-1]
                    seen[j] = True
                    stack.append(j)
    return F


def _signed_volume(tri: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def _hull_equations(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    return ConvexHull(points).equations


def _hull_vertices(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    h = ConvexHull(points)
    return np.ascontiguousarray(h.points[np.sort(h.vertices)])


def _convexity_excess(shell: np.ndarray) -> float | None:
    """None if the (outward-oriented, closed) shell is not convex within ``CONVEX_TOL``; else the larger of
    the deepest vertex inside the hull and the highest reflex edge (how much larger than the shell its hull
    is, roughly)."""
    from scipy.spatial import ConvexHull

    pts = shell.reshape(-1, 3)
    h = ConvexHull(pts)
    depth = -(pts @ h.equations[:, :3].T + h.equations[:, 3]).max(axis=1)
    max_depth = float(max(0.0, depth.max()))
    if max_depth > CONVEX_TOL:
        return None
    vol = _signed_volume(shell)
    if h.volume - vol > CONVEX_TOL * h.area:
        return None
    # reflex edges: the far vertex of a neighbour face above this face's plane
    n = np.cross(shell[:, 1] - shell[:, 0], shell[:, 2] - shell[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    keys = np.round(pts, 12)
    _, vid = np.unique(keys, axis=0, return_inverse=True)
    F = vid.reshape(-1, 3)
    e = np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1).reshape(-1, 2)
    far_pts = shell[:, [2, 0, 1]].reshape(-1, 3)  # the vertex opposite each edge, in its own face
    face = np.repeat(np.arange(len(F)), 3)
    lookup = {(int(u), int(v)): i for i, (u, v) in enumerate(e)}
    rev = np.array([lookup.get((int(v), int(u)), -1) for u, v in e])
    if (rev < 0).any():
        return None
    far_pts = far_pts[rev]
    height = np.einsum("ij,ij->i", far_pts - shell[face, 0], n[face])
    if height.max() > CONVEX_TOL:
        return None
    return max(max_depth, float(height.max()))


def _covered(t: np.ndarray, eqs: list[np.ndarray]) -> bool:
    return any((t @ eq[:, :3].T + eq[:, 3]).max() <= PLANE_TOL for eq in eqs)


def _slab(t: np.ndarray) -> np.ndarray:
    n = np.cross(t[1] - t[0], t[2] - t[0])
    n /= np.linalg.norm(n)
    h = 0.5 * SHEET_THICKNESS * n
    return np.concatenate([t + h, t - h])


# ---- BSP of a closed shell on its own face planes


def _plane_dedupe(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep: list[int] = []
    for i in range(len(A)):
        if not any(np.abs(A[i] - A[j]).max() < 1e-12 and abs(b[i] - b[j]) < PLANE_TOL for j in keep):
            keep.append(i)
    return A[keep], b[keep]


def _cell_vertices(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vertices of {x : A x <= b} (bounded), by intersecting every triple of planes."""
    from itertools import combinations

    m = len(A)
    if m > 40:
        return _cell_vertices_qhull(A, b)
    idx = np.array(list(combinations(range(m), 3)))
    M = A[idx]
    det = np.linalg.det(M)
    ok = np.abs(det) > 1e-12
    if not ok.any():
        return np.zeros((0, 3))
    x = np.linalg.solve(M[ok], b[idx[ok]][..., None])[..., 0]
    feasible = (x @ A.T - b).max(axis=1) <= 1e-10
    return _unique_close(x[feasible])


def _cell_vertices_qhull(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.optimize import linprog
    from scipy.spatial import HalfspaceIntersection

    res = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=np.hstack([A, np.ones((len(A), 1))]), b_ub=b,
                  bounds=[(None, None)] * 3 + [(0.0, 1.0)], method="highs")
    if res.status != 0 or res.x[3] <= 1e-12:
        return np.zeros((0, 3))
    hs = HalfspaceIntersection(np.hstack([A, -b[:, None]]), res.x[:3])
    return _unique_close(hs.intersections)


def _unique_close(pts: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    keep: list[int] = []
    for i in range(len(pts)):
        if not any(np.abs(pts[i] - pts[j]).max() <= tol for j in keep):
            keep.append(i)
    return pts[keep]


def _volume(pts: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    if len(pts) < 4:
        return 0.0
    try:
        return float(ConvexHull(pts).volume)
    except QhullError:
        return 0.0


def _clip_polygon(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """Part of a convex polygon (K, 3) with a . x <= b."""
    if len(poly) == 0:
        return poly
    s = poly @ a - b
    if (s <= 0).all():
        return poly
    if (s > 0).all():
        return poly[:0]
    out = []
    k = len(poly)
    for i in range(k):
        p, q = poly[i], poly[(i + 1) % k]
        sp, sq = s[i], s[(i + 1) % k]
        if sp <= 0:
            out.append(p)
        if (sp <= 0) != (sq <= 0):
            out.append(p + (sp / (sp - sq)) * (q - p))
    return np.array(out)


def _crosses_interior(t: np.ndarray, A: np.ndarray, b: np.ndarray) -> bool:
    """Whether triangle ``t`` meets the cell shrunk by ``CONVEX_TOL`` in a positive area."""
    poly = t
    for a_i, b_i in zip(A, b):
        poly = _clip_polygon(poly, a_i, b_i - CONVEX_TOL)
        if len(poly) < 3:
            return False
    n = np.zeros(3)
    for i in range(1, len(poly) - 1):
        n += np.cross(poly[i] - poly[0], poly[i + 1] - poly[0])
    return 0.5 * float(np.linalg.norm(n)) > PLANE_TOL**2


def _bsp_decompose(shell: np.ndarray):
    """BSP of the shell's hull on the shell's face planes.

    Returns the inside cells as ``(A, b, vertices)`` (``A x <= b``, unit rows; the first ``n_hull`` rows are
    the hull's), the outside cells as ``(A, b)``, ``n_hull`` and the number of cells.
    """
    from scipy.spatial import ConvexHull

    normals = np.cross(shell[:, 1] - shell[:, 0], shell[:, 2] - shell[:, 0])
    areas = 0.5 * np.linalg.norm(normals, axis=1)
    normals /= (2.0 * areas)[:, None]
    offsets = np.einsum("ij,ij->i", normals, shell[:, 0])
    h = ConvexHull(shell.reshape(-1, 3))
    A0, b0 = _plane_dedupe(h.equations[:, :3], -h.equations[:, 3])
    order = np.argsort(-areas, kind="stable")  # split by big faces first

    inside_cells: list[np.ndarray] = []
    outside_cells: list[tuple[np.ndarray, np.ndarray]] = []
    n_cells = 0
    stack = [(A0, b0, order)]
    while stack:
        A, b, cand = stack.pop()
        crossing = [i for i in cand if _crosses_interior(shell[i], A, b)]
        if not crossing:
            pts = _cell_vertices(A, b)
            if _volume(pts) <= 1e-15:
                continue
            n_cells += 1
            centroid = pts.mean(axis=0)
            if abs(winding_number(centroid[None], shell)[0]) > 0.5:
                inside_cells.append((A, b, pts))
            else:
                outside_cells.append((A, b))
            continue
        i = crossing[0]
        n_i, d_i = normals[i], offsets[i]
        on_plane = np.abs(shell[crossing] @ n_i - d_i).max(axis=1) <= CONVEX_TOL
        rest = np.array([c for c, on in zip(crossing, on_plane) if not on], dtype=np.int64)
        # push the far side first so the near side is processed first (deterministic either way)
        for sign in (-1.0, 1.0):
            A2 = np.vstack([A, sign * n_i])
            b2 = np.append(b, sign * d_i)
            pts = _cell_vertices(A2, b2)
            if _volume(pts) > 1e-15:
                stack.append((A2, b2, rest))
    return inside_cells, outside_cells, len(A0), n_cells


def _merge_convex(cells: list[np.ndarray]) -> list[np.ndarray]:
    """Greedily merge pieces with disjoint interiors while the union of two is convex; hull vertices out."""
    from scipy.spatial import ConvexHull

    items = [(_hull_vertices(c), _volume(c)) for c in cells]
    items.sort(key=lambda it: -it[1])
    merged = True
    while merged:
        merged = False
        for i in range(len(items)):
            for j in range(i + 1, len(items)):
                pts = np.vstack([items[i][0], items[j][0]])
                h = ConvexHull(pts)
                total = items[i][1] + items[j][1]
                if h.volume - total <= MERGE_TOL * h.area:
                    items[i] = (np.ascontiguousarray(h.points[np.sort(h.vertices)]), total)
                    del items[j]
                    merged = True
                    break
            if merged:
                break
    return [p for p, _ in items]


def _grow_cells(cells, outside, n_hull: int) -> list[np.ndarray]:
    """Cover the inside cells with larger convex pieces that stay inside the solid (they may overlap).

    Each cell not yet covered by a piece is grown by dropping its BSP cut constraints one at a time (the
    hull's rows stay), newest first, as long as the polytope meets no outside cell in more than a sliver
    ``MERGE_TOL`` thin. Every cell lies in a piece and every piece in the solid, so their union is the solid;
    the pieces are thick where the solid is (thin BSP wedges along nearly flat folds disappear). Pieces
    contained in another are dropped.
    """
    out_vertices = [_cell_vertices(A, b) for A, b in outside]

    def fits(A: np.ndarray, b: np.ndarray) -> bool:
        candidates = []
        for (Ao, bo), vo in zip(outside, out_vertices):
            off = vo @ A.T - b  # (vertices of the outside cell, rows of the polytope)
            if (off.min(axis=0) >= -MERGE_TOL).any():  # a facet plane of the polytope separates them
                continue
            if (off.max(axis=1) < -MERGE_TOL).any():  # a vertex of the outside cell lies inside
                return False
            candidates.append((Ao, bo))
        if not candidates:
            return True
        v = _cell_vertices(A, b)
        for Ao, bo in candidates:
            off = v @ Ao.T - bo
            if (off.min(axis=0) >= -MERGE_TOL).any():  # a facet plane of the outside cell separates them
                continue
            if _inradius(np.vstack([A, Ao]), np.concatenate([b, bo])) > MERGE_TOL:
                return False
        return True

    pieces: list[np.ndarray] = []
    for A, b, pts in sorted(cells, key=lambda c: -_volume(c[2])):
        if any(_contains(p, pts) for p in pieces):
            continue
        rows = list(range(len(A)))
        for r in range(len(A) - 1, n_hull - 1, -1):
            trial = [x for x in rows if x != r]
            if fits(A[trial], b[trial]):
                rows = trial
        pieces.append(_cell_vertices(A[rows], b[rows]))
    pieces.sort(key=lambda p: -_volume(p))
    kept: list[np.ndarray] = []
    for p in pieces:
        if not any(_contains(q, p) for q in kept):
            kept.append(p)
    return [_tidy(p) for p in kept]


def _contains(outer: np.ndarray, inner: np.ndarray, tol: float = MERGE_TOL) -> bool:
    """Whether the hull of ``outer`` contains the points ``inner`` (within ``tol``)."""
    eq = _hull_equations(outer)
    return bool((inner @ eq[:, :3].T + eq[:, 3]).max() <= tol)


def _inradius(A: np.ndarray, b: np.ndarray) -> float:
    """Radius of the largest ball in {x : A x <= b} (unit rows), capped at 1; 0 if empty."""
    from scipy.optimize import linprog

    res = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=np.hstack([A, np.ones((len(A), 1))]), b_ub=b,
                  bounds=[(None, None)] * 3 + [(0.0, 1.0)], method="highs")
    return float(res.x[3]) if res.status == 0 else 0.0


def _tidy(p: np.ndarray) -> np.ndarray:
    """Hull vertices of ``p``, with vertices closer than ``MERGE_TOL`` to a kept one merged into it."""
    pts = _hull_vertices(p)
    keep: list[int] = []
    for i in range(len(pts)):
        if all(np.abs(pts[i] - pts[k]).max() > MERGE_TOL for k in keep):
            keep.append(i)
    return pts[keep]


def _sample_triangles(tri: np.ndarray, area: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    k = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    u, v, w = 1 - s, s * (1 - r2), s * r2
    t = tri[k]
    return u[:, None] * t[:, 0] + v[:, None] * t[:, 1] + w[:, None] * t[:, 2]
