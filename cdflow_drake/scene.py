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


def sample_surface_points(
    problem_or_obstacles: Problem | Sequence[Obstacle],
    density: float = 300.0,
    seed: int = 0,
    exclude_base_radius: float = 0.0,
) -> np.ndarray:
    """Area-proportional random points on the obstacle surfaces.

    Args:
        problem_or_obstacles: a problem or its obstacles.
        density: points per square metre (the paper: 300).
        seed: random seed; the same seed gives the same points.
        exclude_base_radius: drop points within this distance (m) of the base axis below z = 0.14 m
            (points on or in panda_link0 are in collision for every q; 0 keeps all points).

    Returns:
        (M, 3) float64 world-frame points, M ~ density * total area (at least one point per obstacle).
    """
    import trimesh

    if density <= 0 or not np.isfinite(density):
        raise ValueError(f"density must be a positive number of points per m^2, got {density}")
    obstacles = problem_or_obstacles.obstacles if isinstance(problem_or_obstacles, Problem) else problem_or_obstacles
    rng = np.random.default_rng(seed)
    chunks = []
    for obstacle in obstacles:
        mesh = obstacle_trimesh(obstacle)
        n = max(1, round(density * mesh.area))
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
        chunks.append(np.asarray(pts, dtype=np.float64))
    points = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    if exclude_base_radius > 0:
        r = np.linalg.norm(points[:, :2], axis=1)
        keep = ~((r < exclude_base_radius) & (points[:, 2] < 0.14) & (points[:, 2] > -0.01))
        points = points[keep]
    return points
