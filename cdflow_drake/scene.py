"""MBM obstacles as anchored Drake collision geometry, and surface point sampling of a scene."""

from __future__ import annotations

import io
import os
from collections.abc import Sequence

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import Box as DrakeBox
from pydrake.geometry import Convex, GeometryId, InMemoryMesh, ProximityProperties
from pydrake.geometry import Cylinder as DrakeCylinder
from pydrake.geometry import Sphere as DrakeSphere
from pydrake.math import RigidTransform, RotationMatrix

from motionbenchmaker_data import Box, Cylinder, MeshObstacle, Obstacle, Pose, Problem, Sphere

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


PLANT_SHAPES = ("Box", "Sphere", "Cylinder", "Mesh", "Convex")
"""The Drake shapes ``obstacles_from_plant`` reads: boxes, spheres and cylinders become the primitives of the same
name; a ``Mesh`` becomes a ``MeshObstacle`` with its file's triangles (split by the exact convex decomposition in
Drake fields, where Drake itself would take the mesh's hull); a ``Convex`` becomes a ``MeshObstacle`` of its hull."""


class MeshFileNotFoundError(FileNotFoundError, ValueError):
    """A mesh file that does not exist (a ``FileNotFoundError`` and a ``ValueError``: bad input)."""


def _unique_names(names: Sequence[str]) -> list[str]:
    """``names`` with repeats suffixed ``#2``, ``#3``, ... (Drake needs unique geometry names per frame)."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out


def _identity_pose() -> Pose:
    return Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))


def _checked_mesh(vertices, triangles, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (T, 3) int64 triangles, finite, in range, with some area; else ValueError."""
    V = np.asarray(vertices, dtype=np.float64)
    T = np.asarray(triangles)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 3:
        raise ValueError(f"{what}: vertices must be (V, 3) with V >= 3, got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{what}: vertices contain NaN or inf")
    if T.ndim != 2 or T.shape[1] != 3 or len(T) == 0:
        raise ValueError(f"{what}: needs at least one triangle, (T, 3) vertex indices; got shape {T.shape}")
    T = T.astype(np.int64)
    if T.min() < 0 or T.max() >= len(V):
        raise ValueError(f"{what}: triangle indices outside 0..{len(V) - 1}")
    area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1).sum()
    if not area > 0:
        raise ValueError(f"{what}: the mesh has no surface area")
    return V, T


def _load_trimesh(item, what: str):
    """A ``trimesh.Trimesh`` from a Trimesh, a ``trimesh.Scene`` (its meshes joined) or a file path."""
    import trimesh

    if isinstance(item, trimesh.Trimesh):
        return item
    if isinstance(item, trimesh.Scene):  # its meshes joined, in the scene's frame
        return item.to_geometry() if hasattr(item, "to_geometry") else item.dump(concatenate=True)
    if isinstance(item, str | os.PathLike):
        path = os.fspath(item)
        if not os.path.isfile(path):
            raise MeshFileNotFoundError(f"{what}: mesh file not found: {path}")
        try:
            return trimesh.load(path, force="mesh")
        except Exception as exc:  # trimesh raises many types for unreadable files
            raise ValueError(f"{what}: trimesh cannot read {path} as a triangle mesh ({type(exc).__name__}: {exc})") from None
    raise ValueError(f"{what}: expected a trimesh.Trimesh or a mesh file path, got {type(item).__name__}")


def obstacles_from_meshes(meshes, poses=None, names: Sequence[str] | None = None) -> tuple:
    """Triangle meshes as world-frame ``MeshObstacle``s (possibly non-convex, open or closed).

    Args:
        meshes: one or a sequence of ``trimesh.Trimesh`` objects or file paths trimesh reads (.obj, .stl, .ply,
            .glb, ...), vertices in metres.
        poses: None (meshes already in the world frame), or one (4, 4) homogeneous transform world <- mesh per
            mesh (rigid, or with a positive scale); it is applied to the vertices.
        names: one name per mesh (default: the file's stem, or ``mesh<k>``).

    Returns:
        ``MeshObstacle``s with the identity pose and world-frame vertices.
    """
    items = [meshes] if isinstance(meshes, str | os.PathLike) or not isinstance(meshes, Sequence) else list(meshes)
    if not items:
        raise ValueError("no meshes given: pass trimesh.Trimesh objects or mesh file paths")
    if poses is not None:
        arr = np.asarray(poses, dtype=np.float64)
        if arr.shape == (4, 4):
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[1:] != (4, 4) or len(arr) != len(items):
            raise ValueError(f"poses must be one (4, 4) transform per mesh ({len(items)}), got shape {np.shape(poses)}")
    if names is not None and len(names) != len(items):
        raise ValueError(f"names must be one per mesh ({len(items)}), got {len(names)}")
    default = [
        os.path.splitext(os.path.basename(os.fspath(m)))[0] if isinstance(m, str | os.PathLike) else f"mesh{k}"
        for k, m in enumerate(items)
    ]
    out = []
    for k, (item, name) in enumerate(zip(items, _unique_names(list(names) if names else default), strict=True)):
        what = f"mesh {k} ({name})"
        mesh = _load_trimesh(item, what)
        V, T = _checked_mesh(mesh.vertices, mesh.faces, what)
        if poses is not None:
            X = arr[k]
            if not np.all(np.isfinite(X)) or not np.allclose(X[3], [0, 0, 0, 1]) or not np.linalg.det(X[:3, :3]) > 0:
                raise ValueError(f"{what}: pose must be a finite (4, 4) transform, last row [0, 0, 0, 1], det > 0")
            V = V @ X[:3, :3].T + X[:3, 3]
        out.append(MeshObstacle(name, _identity_pose(), V, T))
    return tuple(out)


def _pose_from_transform(X) -> Pose:
    """``motionbenchmaker_data.Pose`` of a Drake ``RigidTransform``."""
    q = X.rotation().ToQuaternion()
    return Pose(np.asarray(X.translation(), dtype=np.float64).copy(), np.array([q.x(), q.y(), q.z(), q.w()]))


def _mesh_file_trimesh(shape, what: str):
    """The triangles of a Drake ``Mesh`` shape's file (its scale applied), via trimesh."""
    import trimesh

    source = shape.source()
    if source.is_path():
        mesh = _load_trimesh(str(source.path()), what)
    else:
        data = source.in_memory().mesh_file
        try:
            mesh = trimesh.load(io.BytesIO(data.contents()), file_type=source.extension().lstrip("."), force="mesh")
        except Exception as exc:
            raise ValueError(f"{what}: trimesh cannot read the in-memory {source.extension()} mesh ({exc})") from None
    V, T = _checked_mesh(mesh.vertices, mesh.faces, what)
    return V * np.asarray(shape.scale3()), T


def obstacles_from_plant(plant, scene_graph, plant_context=None, exclude_models=None) -> tuple:
    """The anchored collision geometry of a Drake diagram as obstacles (world frame).

    Reads every proximity (collision) geometry of ``scene_graph`` that is anchored to the world frame or sits on
    a body of ``plant`` welded (through weld joints) to the world body; geometry on moving bodies is skipped.

    Args:
        plant: the finalized ``MultibodyPlant`` registered with ``scene_graph`` (None: only the geometry anchored
            directly to the world frame).
        scene_graph: its ``SceneGraph`` (or the ``SceneGraphInspector``, ``scene_graph.model_inspector()``).
        plant_context: the plant's context for the welded bodies' poses (default: a default context).
        exclude_models: model instances whose geometry is skipped; None skips every model instance with a body
            named ``panda_link0`` (the robot itself, whose base is welded to the world).

    Returns:
        Obstacles of the shapes ``PLANT_SHAPES`` (the geometries' names, made unique).

    Raises:
        ValueError: an unsupported shape (named, with the supported ones listed), a plant not finalized, or no
            anchored collision geometry at all.
    """
    from pydrake.geometry import Role
    from pydrake.multibody.tree import ModelInstanceIndex

    inspector = scene_graph.model_inspector() if hasattr(scene_graph, "model_inspector") else scene_graph
    welded = {inspector.world_frame_id(): RigidTransform()}  # frame id -> X_WF
    if plant is not None:
        if not plant.is_finalized():
            raise ValueError("the plant is not finalized: call plant.Finalize() before Scene.from_plant")
        if exclude_models is None:
            models = map(ModelInstanceIndex, range(plant.num_model_instances()))
            exclude_models = [m for m in models if plant.HasBodyNamed("panda_link0", m)]
        excluded = {int(m) for m in exclude_models}
        context = plant_context if plant_context is not None else plant.CreateDefaultContext()
        for body in plant.GetBodiesWeldedTo(plant.world_body()):
            frame = plant.GetBodyFrameIdIfExists(body.index())
            if frame is not None and int(body.model_instance()) not in excluded:
                welded[frame] = plant.EvalBodyPoseInWorld(context, body)
    gids = [g for g in inspector.GetAllGeometryIds(Role.kProximity) if inspector.GetFrameId(g) in welded]
    if not gids:
        raise ValueError("no collision geometry anchored to the world (or on a body welded to it) in this diagram")
    names = _unique_names([inspector.GetName(g) for g in gids])
    out = []
    for g, name in zip(gids, names, strict=True):
        frame = inspector.GetFrameId(g)
        X_WG = welded[frame].multiply(inspector.GetPoseInFrame(g))
        shape = inspector.GetShape(g)
        kind = type(shape).__name__
        pose = _pose_from_transform(X_WG)
        what = f"geometry {name!r} ({kind})"
        if kind == "Box":
            out.append(Box(name, pose, np.array([shape.width(), shape.depth(), shape.height()], dtype=np.float64)))
        elif kind == "Sphere":
            out.append(Sphere(name, pose, float(shape.radius())))
        elif kind == "Cylinder":
            out.append(Cylinder(name, pose, float(shape.length()), float(shape.radius())))
        elif kind == "Mesh":
            V, T = _mesh_file_trimesh(shape, what)
            out.append(MeshObstacle(name, pose, V, T))
        elif kind == "Convex":
            import trimesh

            hull = shape.GetConvexHull()
            pts = np.array([hull.vertex(i) for i in range(hull.num_vertices())], dtype=np.float64)
            h = trimesh.convex.convex_hull(pts)
            V, T = _checked_mesh(h.vertices, h.faces, what)
            out.append(MeshObstacle(name, pose, V, T))
        else:
            raise ValueError(f"{what}: unsupported shape {kind}; supported: {', '.join(PLANT_SHAPES)}")
    return tuple(out)


def require_geometry(scene, who: str) -> None:
    """Raise a ValueError if ``scene`` has no obstacle geometry (a point cloud): ``who`` needs exact shapes."""
    if getattr(scene, "obstacles", ()):
        return
    if len(getattr(scene, "points", ())):
        raise ValueError(
            f"{who} needs the scene's obstacles (exact geometry), and this scene is a point cloud "
            "(Scene.from_points): Drake cannot measure distance to bare points. Build the scene from shapes (Scene.from_meshes, "
            "Scene.from_plant, Scene.from_problem), or use a learned field (cdf, cdflow), which works on points"
        )
    raise ValueError(f"{who} needs the scene's obstacles (Scene.from_problem, Scene.from_meshes, Scene.from_plant)")
