"""MBM obstacles as anchored Drake collision geometry, and surface point sampling of a scene."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import Box as DrakeBox
from pydrake.geometry import Convex, GeometryId, InMemoryMesh, ProximityProperties
from pydrake.geometry import Cylinder as DrakeCylinder
from pydrake.geometry import Sphere as DrakeSphere
from pydrake.math import RigidTransform, RotationMatrix

from motionbenchmaker_data import Box, Cylinder, MeshObstacle, Obstacle, Problem, Sphere

from .mesh_decomposition import decompose_mesh

MESH_MODES = ("convex", "hull")
"""``convex``: exact convex decomposition of each mesh (default); ``hull``: Drake's single convex hull (wrong
for non-convex meshes, kept to show the difference)."""


def _transform(obstacle: Obstacle) -> RigidTransform:
    x, y, z, w = obstacle.pose.quaternion_xyzw
    from pydrake.common.eigen_geometry import Quaternion

    return RigidTransform(RotationMatrix(Quaternion(w, x, y, z)), obstacle.pose.position)


def _convex_from_vertices(vertices: np.ndarray, name: str) -> Convex:
    lines = "\n".join(f"v {x:.12g} {y:.12g} {z:.12g}" for x, y, z in vertices)
    # Drake computes the hull of the vertices; a face is needed for a valid OBJ.
    return Convex(InMemoryMesh(mesh_file=MemoryFile(lines + "\nf 1 2 3\n", ".obj", name)))


def obstacle_shapes(obstacle: Obstacle, mesh_mode: str = "convex") -> list:
    """Drake shapes (in the obstacle's frame) that together form ``obstacle``."""
    if isinstance(obstacle, Box):
        return [DrakeBox(*obstacle.size)]
    if isinstance(obstacle, Cylinder):
        return [DrakeCylinder(obstacle.radius, obstacle.height)]
    if isinstance(obstacle, Sphere):
        return [DrakeSphere(obstacle.radius)]
    if isinstance(obstacle, MeshObstacle):
        if mesh_mode == "hull":
            return [_convex_from_vertices(obstacle.vertices, obstacle.name + ".obj")]
        if mesh_mode == "convex":
            pieces = decompose_mesh(obstacle.vertices, obstacle.triangles)
            return [_convex_from_vertices(v, f"{obstacle.name}_{k}.obj") for k, v in enumerate(pieces)]
        raise ValueError(f"unknown mesh_mode {mesh_mode!r}; valid: {', '.join(MESH_MODES)}")
    raise TypeError(f"unsupported obstacle type {type(obstacle).__name__}")


def add_obstacles(plant, obstacles: Sequence[Obstacle], mesh_mode: str = "convex") -> tuple[list[GeometryId], list[str]]:
    """Register ``obstacles`` as collision geometry anchored to the world of an unfinalised ``plant``.

    Returns the geometry ids and, for each, the name of its obstacle.
    """
    if mesh_mode not in MESH_MODES:
        raise ValueError(f"unknown mesh_mode {mesh_mode!r}; valid: {', '.join(MESH_MODES)}")
    ids: list[GeometryId] = []
    names: list[str] = []
    world = plant.world_body()
    for obstacle in obstacles:
        X_WO = _transform(obstacle)
        for k, shape in enumerate(obstacle_shapes(obstacle, mesh_mode)):
            gid = plant.RegisterCollisionGeometry(world, X_WO, shape, f"obstacle/{obstacle.name}/{k}", ProximityProperties())
            ids.append(gid)
            names.append(obstacle.name)
    return ids, names


def obstacle_trimesh(obstacle: Obstacle):
    """The obstacle as a world-frame ``trimesh.Trimesh`` (primitives tessellated finely, meshes as given)."""
    import trimesh

    T = obstacle.pose.matrix()
    if isinstance(obstacle, Box):
        return trimesh.creation.box(extents=obstacle.size, transform=T)
    if isinstance(obstacle, Cylinder):
        return trimesh.creation.cylinder(radius=obstacle.radius, height=obstacle.height, sections=64, transform=T)
    if isinstance(obstacle, Sphere):
        m = trimesh.creation.icosphere(subdivisions=3, radius=obstacle.radius)
        m.apply_transform(T)
        return m
    return trimesh.Trimesh(obstacle.world_vertices(), obstacle.triangles, process=False)


SAMPLING_METHODS = ("lattice", "random")
"""``lattice`` (default): each surface triangle covered by rows of points parallel to its longest edge, rows and
points at most the spacing apart (deterministic; every surface point within ``covering_radius(spacing)`` of a
sample). ``random``: area-proportional uniform points (the paper's sampler; at the same count it leaves holes
about 2.5 times as wide)."""


def lattice_spacing(density: float) -> float:
    """The lattice spacing (m) that gives about ``density`` points per m^2 on large faces: 1 / sqrt(density)."""
    return float(1.0 / np.sqrt(density))


def covering_radius(spacing: float) -> float:
    """Upper bound (m) on the distance from a surface point to the nearest lattice point.

    A point between two adjacent rows (at most ``spacing`` apart) projects onto the longer of them, whose points
    are at most ``spacing`` apart: it is within sqrt(spacing^2 + (spacing / 2)^2) of one of them."""
    return float(spacing) * float(np.sqrt(1.25))


def lattice_points(triangles: np.ndarray, spacing: float) -> np.ndarray:
    """Rows of points covering each triangle, parallel to its longest edge, rows and points <= ``spacing`` apart.

    Triangle (A, B, C) with longest edge AB gets rows at t = i / r (i = 0..r, r = ceil(height / spacing)) from AB
    towards C; row i runs from A + t (C - A) to B + t (C - B) with ceil(length / spacing) + 1 evenly spaced points
    (row r is the point C). Skinny triangles get few rows, so the count stays near area / spacing^2 + edges.

    Args:
        triangles: (T, 3, 3) corner coordinates, m.
        spacing: the largest distance between rows and between points on a row, m (> 0).

    Returns:
        (M, 3) points, duplicates on shared edges removed (to 1e-7 m).
    """
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    if len(tri) == 0:
        return np.zeros((0, 3))
    edge_len = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2)  # edge k: corner k -> k + 1
    k = np.argmax(edge_len, axis=1)
    idx = np.arange(len(tri))
    A, B, C = tri[idx, k], tri[idx, (k + 1) % 3], tri[idx, (k + 2) % 3]
    L = edge_len[idx, k]
    area2 = np.linalg.norm(np.cross(B - A, C - A), axis=1)
    height = np.divide(area2, L, out=np.zeros_like(L), where=L > 0)
    rows = np.maximum(1, np.ceil(height / spacing - 1e-9)).astype(np.int64)
    tri_of_row = np.repeat(idx, rows + 1)
    t = (np.arange(len(tri_of_row)) - np.repeat(np.cumsum(rows + 1) - (rows + 1), rows + 1)) / rows[tri_of_row]
    P0 = A[tri_of_row] + t[:, None] * (C - A)[tri_of_row]
    P1 = B[tri_of_row] + t[:, None] * (C - B)[tri_of_row]
    seg = np.linalg.norm(P1 - P0, axis=1)
    n = np.maximum(1, np.ceil(seg / spacing - 1e-9)).astype(np.int64)
    row_of_pt = np.repeat(np.arange(len(n)), n + 1)
    s = (np.arange(len(row_of_pt)) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)) / n[row_of_pt]
    points = P0[row_of_pt] + s[:, None] * (P1 - P0)[row_of_pt]
    _, first = np.unique(np.round(points * 1e7).astype(np.int64), axis=0, return_index=True)
    return points[np.sort(first)]


def sample_surface_points(
    problem_or_obstacles: Problem | Sequence[Obstacle],
    density: float = 300.0,
    seed: int = 0,
    exclude_base_radius: float = 0.0,
    method: str = "lattice",
) -> np.ndarray:
    """Points on the obstacle surfaces, about ``density`` per m^2.

    Args:
        problem_or_obstacles: a problem or its obstacles.
        density: points per square metre (the paper: 300); the lattice's spacing is ``lattice_spacing(density)``.
        seed: random seed of the ``random`` method (the lattice is deterministic).
        exclude_base_radius: drop points within this distance (m) of the base axis below z = 0.14 m
            (points on or in panda_link0 are in collision for every q; 0 keeps all points).
        method: ``lattice`` (default; every surface point within ``covering_radius(lattice_spacing(density))``
            of a sample) or ``random`` (area-proportional uniform points, the paper's); see ``SAMPLING_METHODS``.

    Returns:
        (M, 3) float64 world-frame points (at least one point per obstacle).
    """
    import trimesh

    if density <= 0 or not np.isfinite(density):
        raise ValueError(f"density must be a positive number of points per m^2, got {density}")
    if method not in SAMPLING_METHODS:
        raise ValueError(f"unknown sampling method {method!r}; valid: {', '.join(SAMPLING_METHODS)}")
    obstacles = problem_or_obstacles.obstacles if isinstance(problem_or_obstacles, Problem) else problem_or_obstacles
    rng = np.random.default_rng(seed)
    chunks = []
    for obstacle in obstacles:
        mesh = obstacle_trimesh(obstacle)
        if method == "lattice":
            pts = lattice_points(mesh.triangles, lattice_spacing(density))
        else:
            n = max(1, round(density * mesh.area))
            pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
        chunks.append(np.asarray(pts, dtype=np.float64))
    points = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    if exclude_base_radius > 0:
        r = np.linalg.norm(points[:, :2], axis=1)
        keep = ~((r < exclude_base_radius) & (points[:, 2] < 0.14) & (points[:, 2] > -0.01))
        points = points[keep]
    return points
