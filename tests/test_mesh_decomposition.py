"""Exact convex decomposition of MBM's non-convex obstacle meshes, checked against triangle-exact distances."""

from __future__ import annotations

import numpy as np
import pytest

import motionbenchmaker_data as mbm
from cdflow_drake import mesh_decomposition as md
from cdflow_drake.mesh_decomposition import decompose_mesh, decomposition_info, verify_decomposition

EXACT = 1e-6  # m; the meshes' own coordinate noise is ~1e-7


# ---- synthetic meshes ---------------------------------------------------------------------------------


def prism(polygon_xy, height: float, drop_top: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward-oriented prism over a simple counter-clockwise polygon (caps ear-clipped)."""
    poly = np.asarray(polygon_xy, dtype=float)
    k = len(poly)
    V = np.vstack([np.c_[poly, np.zeros(k)], np.c_[poly, np.full(k, height)]])
    caps = md._ear_clip(poly)
    F = [t[::-1] for t in caps]  # bottom faces down
    if not drop_top:
        F += [tuple(i + k for i in t) for t in caps]
    for i in range(k):
        j = (i + 1) % k
        F += [(i, j, j + k), (i, j + k, i + k)]
    return V, np.array(F, dtype=np.int64)


L_SHAPE = [(0, 0), (1, 0), (1, 0.2), (0.2, 0.2), (0.2, 1), (0, 1)]
U_SHAPE = [(0, 0), (1, 0), (1, 1), (0.8, 1), (0.8, 0.2), (0.2, 0.2), (0.2, 1), (0, 1)]


def assert_exact(report: dict, tol: float = EXACT) -> None:
    assert report["max_abs_error_outside_closed"] < tol, report
    assert report["max_abs_error_outside_not_hole"] < tol, report
    assert report["wrong_inside"] == 0 and report["wrong_outside"] == 0, report
    assert report["max_surface_gap"] < tol, report
    assert report["n_inside"] > 0 and report["n_outside"] > 0, report


@pytest.mark.parametrize(("shape", "n_pieces"), [(L_SHAPE, 2), (U_SHAPE, 3)])
def test_nonconvex_prisms_split_exactly(shape, n_pieces):
    V, T = prism(shape, 0.3)
    pieces = decompose_mesh(V, T, disk_cache=False)
    assert len(pieces) == n_pieces
    assert_exact(verify_decomposition(V, T, pieces, n_points=800, seed=1), tol=1e-12)
    # Drake's single hull fills the notch: points in it are called inside
    hull = verify_decomposition(V, T, [V], n_points=800, seed=1)
    assert hull["wrong_inside"] > 20 and hull["max_abs_error_outside"] > 0.1


def test_rotated_star_prism_splits_exactly():
    """Not axis-aligned, five reflex edges: thick overlapping pieces, exact to rounding."""
    ang = np.arange(10) * np.pi / 5
    r = np.where(np.arange(10) % 2 == 0, 1.0, 0.4)
    V, T = prism(np.c_[r * np.cos(ang), r * np.sin(ang)], 0.3)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    V = V @ R.T + [0.2, -0.1, 0.5]
    pieces = decompose_mesh(V, T, disk_cache=False)
    assert 5 <= len(pieces) <= 10
    assert_exact(verify_decomposition(V, T, pieces, n_points=800, seed=4), tol=1e-12)


def test_boxes_touching_along_an_edge_stay_solid():
    """Two closed boxes sharing an edge (used by four triangles): two closed shells, not open sheets."""
    a, t = prism([(0, 0), (1, 0), (1, 1), (0, 1)], 1.0)
    V = np.vstack([a, a + np.array([1.0, 1.0, 0.0])])
    T = np.vstack([t, t + len(a)])
    info = decomposition_info(V, T)
    assert info["closed_shells"] == 2 and info["open_triangles"] == 0 and info["pieces"] == 2


def test_planar_hole_is_capped_and_reported():
    """A box with its top face missing bounds the box: the hole is capped, the raw-mesh distance differs
    only at points nearest the cap."""
    V, T = prism([(0, 0), (1, 0), (1, 1), (0, 1)], 0.5, drop_top=True)
    info = decomposition_info(V, T)
    assert info["hole_caps"] == 2 and info["closed_shells"] == 1
    pieces = decompose_mesh(V, T, disk_cache=False)
    assert len(pieces) == 1 and len(pieces[0]) == 8
    r = verify_decomposition(V, T, pieces, n_points=600, seed=2)
    assert_exact(r, tol=1e-12)
    assert r["n_hole_points"] > 0 and r["max_abs_error_outside"] > 0.01  # above the open top


def test_single_sided_panel_becomes_1mm_slab():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    T = np.array([[0, 1, 2], [0, 2, 3]])
    pieces = decompose_mesh(V, T, disk_cache=False)
    assert len(pieces) == 1
    z = np.unique(np.round(pieces[0][:, 2], 12))
    np.testing.assert_allclose(z, [-md.SHEET_THICKNESS / 2, md.SHEET_THICKNESS / 2])
    r = verify_decomposition(V, T, pieces, n_points=500, seed=3)
    assert r["max_abs_error_outside"] == pytest.approx(md.SHEET_THICKNESS / 2, abs=1e-9)
    assert r["max_surface_gap"] == 0.0


def test_duplicate_and_degenerate_triangles_are_ignored():
    """A box plus a copy of one face and two zero-area triangles (as in the kitchen doors): just the box."""
    V, T = prism([(0, 0), (1, 0), (1, 1), (0, 1)], 0.5)
    T2 = np.vstack([T, T[:2], [[0, 1, 1], [2, 2, 3]]])
    info = decomposition_info(V, T2)
    assert info["duplicate_triangles"] == 2 and info["degenerate_triangles"] == 2
    assert info["degenerate_uncovered"] == 0 and info["pieces"] == 1


def test_deterministic_and_disk_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("CDFLOW_CACHE", str(tmp_path))
    V, T = prism(U_SHAPE, 0.25)
    a = decompose_mesh(V, T, disk_cache=True)
    files = list((tmp_path / "mesh_decomposition").glob("*.npz"))
    assert len(files) == 1
    md._MEMORY_CACHE.clear()
    b = decompose_mesh(V, T, disk_cache=True)  # read back from disk
    md._MEMORY_CACHE.clear()
    c = decompose_mesh(V, T, disk_cache=False)  # recomputed
    for x, y, z in zip(a, b, c, strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    a[0][0, 0] = 99.0  # callers get copies
    assert decompose_mesh(V, T)[0][0, 0] != 99.0


# ---- MBM meshes ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitchen():
    return mbm.load_problem("kitchen_panda", 1)


KITCHEN_PIECES = {"cupboard": 6, "cupboard_door_l": 2, "cupboard_door_r": 2, "dishwasher_door": 1,
                  "kitchen_counter": 14}


def test_kitchen_meshes_decompose_exactly(kitchen):
    seen = {}
    for k, o in enumerate(kitchen.obstacles):
        pieces = decompose_mesh(o.vertices, o.triangles)
        seen[o.name] = len(pieces)
        r = verify_decomposition(o.vertices, o.triangles, pieces, n_points=1000, seed=k)
        assert_exact(r)
        # the cupboard and counter have one planar hole each (a missing back panel), capped
        assert (r["n_hole_caps"] > 0) == (o.name in ("cupboard", "kitchen_counter")), o.name
        if o.name in ("cupboard", "kitchen_counter"):
            hull = verify_decomposition(o.vertices, o.triangles, [o.vertices], n_points=1000, seed=k)
            assert hull["wrong_inside"] > 50 and hull["max_abs_error_outside"] > 0.1
    assert seen == KITCHEN_PIECES


def test_kitchen_meshes_are_shared_by_scenes(kitchen):
    ref = {o.name: md.mesh_key(o.vertices, o.triangles) for o in kitchen.obstacles}
    for index in (2, 41, 80):
        p = mbm.load_problem("kitchen_panda", index)
        assert {o.name: md.mesh_key(o.vertices, o.triangles) for o in p.obstacles} == ref


def _exact_scene_distance(problem, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle-exact distance to the scene's meshes, whether inside a closed shell, and whether the nearest
    point is on a capped hole (the raw triangles and the solid differ there)."""
    d_raw = np.full(len(points), np.inf)
    d_closed = np.full(len(points), np.inf)
    inside = np.zeros(len(points), dtype=bool)
    for o in problem.obstacles:
        Vw = o.world_vertices()
        d = md.mesh_distance(points, Vw, o.triangles)
        d_raw = np.minimum(d_raw, d)
        shells, _, _, cleaned = md._closed_shells(Vw, np.asarray(o.triangles))
        caps = cleaned.caps
        if len(caps):
            d = np.minimum(d, md.mesh_distance(points, caps.reshape(-1, 3), np.arange(3 * len(caps)).reshape(-1, 3)))
        d_closed = np.minimum(d_closed, d)
        for shell in shells:
            inside |= np.abs(md.winding_number(points, shell)) > 0.5
    return d_closed, inside, d_closed < d_raw - 1e-9


def _drake_distances(system, points: np.ndarray) -> np.ndarray:
    sg = system.scene_graph
    context = system.create_context()
    query = sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(context))
    obstacles = set(system.obstacle_geometries)
    out = []
    for p in points:
        res = query.ComputeSignedDistanceToPoint(p, np.inf)
        out.append(min(r.distance for r in res if r.id_G in obstacles))
    return np.array(out)


def test_drake_convex_mode_matches_triangle_exact_distance_where_hull_fails(kitchen):
    from cdflow_drake.robot import build_panda

    convex = build_panda(kitchen.obstacles, mesh_mode="convex")
    hull = build_panda(kitchen.obstacles, mesh_mode="hull")
    assert len(convex.obstacle_geometries) == sum(KITCHEN_PIECES.values())
    assert len(hull.obstacle_geometries) == 5

    # a point inside the open cupboard, 8 cm above its floor: free space, but inside Drake's hull
    cupboard = next(o for o in kitchen.obstacles if o.name == "cupboard")
    p_world = (cupboard.pose.matrix() @ np.array([0.75, -0.3, 1.45, 1.0]))[:3]
    d_exact, inside, on_cap = _exact_scene_distance(kitchen, p_world[None])
    assert not inside[0] and not on_cap[0] and 0.07 < d_exact[0] < 0.09
    d_convex = _drake_distances(convex, p_world[None])[0]
    d_hull = _drake_distances(hull, p_world[None])[0]
    assert abs(d_convex - d_exact[0]) < EXACT
    assert d_hull < -0.1  # the single hull calls it inside, 13 cm deep

    # and at random points near the kitchen's surfaces
    rng = np.random.default_rng(7)
    meshes = [(o.world_vertices(), np.asarray(o.triangles)) for o in kitchen.obstacles]
    pts = []
    for V, T in meshes:
        tri = V[T]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        base = md._sample_triangles(tri, area, 40, rng)
        d = rng.standard_normal((40, 3))
        pts.append(base + rng.uniform(0, 0.3, (40, 1)) * d / np.linalg.norm(d, axis=1, keepdims=True))
    pts = np.vstack(pts)
    d_exact, inside, on_cap = _exact_scene_distance(kitchen, pts)
    d_convex = _drake_distances(convex, pts)
    outside = ~inside & ~on_cap
    assert outside.sum() > 100
    np.testing.assert_allclose(d_convex[outside], d_exact[outside], atol=EXACT, rtol=0)
    assert (d_convex[inside] <= EXACT).all()
    d_hull = _drake_distances(hull, pts)
    assert (d_hull[outside] < d_exact[outside] - 0.01).sum() > 20  # the hull is wrong by > 1 cm there


@pytest.mark.slow
def test_table_bars_meshes_decompose_exactly():
    problem = mbm.load_problem("table_bars_panda", 1)  # ~5 s: 6,000 inline vertices of YAML
    counts = {}
    for k, o in enumerate(problem.obstacles):
        pieces = decompose_mesh(o.vertices, o.triangles)
        counts[o.name] = len(pieces)
        r = verify_decomposition(o.vertices, o.triangles, pieces, n_points=500, seed=k)
        assert_exact(r)
        assert r["n_hole_caps"] == 0
    assert counts == {"left_bars": 2, "right_bars": 2, "shelves": 4}
    # the shelves' side walls are subdivided boxes whose vertices wobble by < 1e-6 m: hulls within that
    shelves = next(o for o in problem.obstacles if o.name == "shelves")
    assert 0 < decomposition_info(shelves.vertices, shelves.triangles)["max_hull_excess"] < md.CONVEX_TOL
