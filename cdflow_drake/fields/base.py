"""The one field interface everything downstream uses: a signed scene field C(q) and its gradient."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..inputs import check_points, check_q  # noqa: F401 (re-exported: fields.base.check_q)

DEFAULT_DENSITY = 1500.0
"""Obstacle surface points per m^2 of ``Scene.from_problem``, on the deterministic lattice of
``scene.lattice_points`` (spacing ``1 / sqrt(density)`` = 2.6 cm; the paper's 300: 5.8 cm). The worst case: no
surface point is farther than ``scene.covering_radius`` (2.9 cm at 1500) from a scene point; measured on problem 1
of every MBM set, the largest hole is 1.5-2.2 cm (random points at the same density: 4.3-4.9 cm), with 1.1-2.1
times as many points. A convex link of radius ``rho`` sinks about ``r^2 / (2 rho)`` into a hole of radius ``r``:
under 5 mm for the 5 cm links at 2.2 cm; a finger's corner can reach about ``r``, which the planners' margin and
the field's own conservative bias must absorb (docs/fields.md, "Scene points")."""


@dataclass(frozen=True)
class Scene:
    """What a field needs to know of the world.

    Build one with ``from_problem`` (an MBM problem), ``from_meshes`` (trimesh objects or mesh files),
    ``from_plant`` (the anchored collision geometry of a Drake diagram), ``from_obstacles`` (obstacle objects) or
    ``from_points`` (a point cloud: no exact geometry, so only the learned fields take it).

    Attributes:
        obstacles: ``motionbenchmaker_data`` obstacles (world frame); used by Drake-based fields and
            ``DrakeOracle.for_scene``. Empty for a point cloud.
        points: (M, 3) float64 obstacle surface points (world frame, metres); used by learned fields.
        normals: (M, 3) float64 unit normals at ``points`` when given to ``from_points``, else None
            (kept for the caller; the shipped fields use the points only).
    """

    obstacles: tuple = ()
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    normals: np.ndarray | None = None

    @property
    def is_point_cloud(self) -> bool:
        """True for a scene of bare points (no obstacle geometry for Drake)."""
        return not self.obstacles and len(self.points) > 0

    @classmethod
    def from_problem(cls, problem, density: float = DEFAULT_DENSITY, seed: int = 0, method: str = "lattice") -> Scene:
        """Obstacles of an MBM problem and their surface points at ``density`` points/m^2 (default
        ``DEFAULT_DENSITY``, on a lattice with a stated covering radius; see ``DEFAULT_DENSITY``). ``seed`` is
        kept for ``method="random"`` (the paper's sampler); the lattice is deterministic."""
        return cls.from_obstacles(problem.obstacles, density=density, seed=seed, method=method)

    @classmethod
    def from_obstacles(
        cls, obstacles, density: float = DEFAULT_DENSITY, seed: int = 0, method: str = "lattice"
    ) -> Scene:
        """``motionbenchmaker_data`` obstacles (``Box``, ``Cylinder``, ``Sphere``, ``MeshObstacle``; world-frame
        poses, metres) and their surface points, sampled as ``from_problem`` samples them."""
        from ..scene import sample_surface_points

        obstacles = tuple(obstacles)
        return cls(obstacles, sample_surface_points(obstacles, density=density, seed=seed, method=method))

    @classmethod
    def from_points(cls, points, normals=None) -> Scene:
        """A point cloud: (N, 3) obstacle surface points (world frame, metres), optionally (N, 3) normals.

        The learned fields (``cdf``, ``cdflow``, ``cdflow-mc``) take it as is; Drake-based fields (``sdf``,
        ``sdf-ee``, ``cdf-first-order``) and ``DrakeOracle.for_scene`` refuse it (no exact geometry). Normals are
        scaled to unit length. Raises ValueError for a wrong shape, an empty cloud, NaN/inf or zero normals.
        """
        arr = np.asarray(points, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3) (world frame, metres), got {arr.shape}")
        if len(arr) == 0:
            raise ValueError("the point cloud is empty: a scene needs at least one obstacle point")
        bad = ~np.all(np.isfinite(arr), axis=1)
        if bad.any():
            raise ValueError(f"points contain NaN or inf ({int(bad.sum())} of {len(arr)} rows, first at row "
                             f"{int(np.argmax(bad))}); drop or fill them first")
        n = None
        if normals is not None:
            n = np.asarray(normals, dtype=np.float64)
            if n.shape != arr.shape:
                raise ValueError(f"normals must have the points' shape {arr.shape}, got {n.shape}")
            norm = np.linalg.norm(n, axis=1)
            if not np.all(np.isfinite(norm)) or not np.all(norm > 0):
                raise ValueError("normals must be finite and non-zero")
            n = n / norm[:, None]
        return cls((), arr.copy(), n)

    @classmethod
    def from_meshes(
        cls,
        meshes,
        poses=None,
        names=None,
        density: float = DEFAULT_DENSITY,
        seed: int = 0,
        method: str = "lattice",
    ) -> Scene:
        """Triangle meshes as obstacles, sampled as ``from_problem`` samples a problem's.

        Args:
            meshes: one or a sequence of ``trimesh.Trimesh`` objects or mesh file paths (.obj, .stl, .ply, ...),
                vertices in metres; non-convex meshes are split exactly into convex pieces for Drake.
            poses: None (already in the world frame) or one (4, 4) transform world <- mesh per mesh.
            names: one obstacle name per mesh (default: the file's stem or ``mesh<k>``).
            density, seed, method: as ``from_problem``.

        Raises ValueError (a missing file: ``scene.MeshFileNotFoundError``, also a FileNotFoundError) for bad input.
        """
        from ..scene import obstacles_from_meshes

        return cls.from_obstacles(obstacles_from_meshes(meshes, poses, names), density=density, seed=seed, method=method)

    @classmethod
    def from_plant(
        cls,
        plant,
        scene_graph,
        plant_context=None,
        exclude_models=None,
        density: float = DEFAULT_DENSITY,
        seed: int = 0,
        method: str = "lattice",
    ) -> Scene:
        """The collision geometry anchored to the world of a Drake ``MultibodyPlant`` + ``SceneGraph`` (geometry on
        the world body or on bodies welded to it; boxes, spheres, cylinders, meshes and convex shapes), sampled as
        ``from_problem`` samples a problem's.

        Args:
            plant: the finalized ``MultibodyPlant`` (None: the geometry anchored to the world frame only).
            scene_graph: its ``SceneGraph`` (or its ``model_inspector()``).
            plant_context: context for the welded bodies' poses (default: the plant's default context).
            exclude_models: model instances to skip (None: those with a body ``panda_link0``, the robot).
            density, seed, method: as ``from_problem``.

        See ``scene.obstacles_from_plant`` (and ``scene.PLANT_SHAPES``) for how each shape is read.
        """
        from ..scene import obstacles_from_plant

        obstacles = obstacles_from_plant(plant, scene_graph, plant_context, exclude_models)
        return cls.from_obstacles(obstacles, density=density, seed=seed, method=method)


@dataclass
class FieldResult:
    """Field values for B configurations.

    Attributes:
        value: (B,) signed scene field C(q) (rad for configuration-space fields, m for ``sdf``).
        grad: (B, 7) dC/dq.
        per_point: (B, M) per-point values c±(q, p) when asked for, else None.
        time_s: wall time of the evaluation, seconds.
        samples: (B, n, 7) the flow's collision configurations q' behind a Monte-Carlo estimate
            (``cdflow-mc``: candidates touching the minimising point, rad), else None.
        links: (B, G) per-link-group scene values ``c_k(q) = min_p c_k(q, p)`` when asked for (``per_link``;
            groups: panda_link1..panda_link6, then link7 + hand + fingers), else None; ``value`` is their minimum.
        link_grads: (B, G, 7) their gradients, with ``links``.
    """

    value: np.ndarray
    grad: np.ndarray
    per_point: np.ndarray | None = None
    time_s: float = 0.0
    samples: np.ndarray | None = None
    links: np.ndarray | None = None
    link_grads: np.ndarray | None = None


class SceneField(ABC):
    """A signed scene field bound to a scene.

    Subclasses implement ``_evaluate``; callers use ``evaluate`` (input checks + timing).
    """

    name: str = "field"
    units: str = "rad"

    def __init__(self, scene: Scene) -> None:
        self.scene = scene

    @abstractmethod
    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        """q: (B, 7) float64, already checked."""

    zero_level: float = 0.0
    """The value the field takes, on average, where the true distance is zero (field units). 0 for exact
    fields; a learned field trained to under-estimate (safe at the planners' margin) reports its held-out
    median offset on the zero set (``cdflow_drake.evaluate --calibrate``), so that a projection onto contact
    (the button task) can aim at this level instead of 0."""

    has_per_link: bool = False
    """Whether ``evaluate(q, per_link=True)`` gives per-link-group values (fields that override ``_evaluate_links``)."""

    def _evaluate_links(self, q: np.ndarray) -> FieldResult:
        """Per-link-group values (``FieldResult.links``, ``link_grads``); q (B, 7), already checked."""
        raise NotImplementedError

    def evaluate(self, q: np.ndarray, per_point: bool = False, per_link: bool = False) -> FieldResult:
        """C(q) and dC/dq for ``q`` (7,) or (B, 7); ``per_point`` adds the (B, M) per-point values, ``per_link``
        the (B, G) per-link-group values and their gradients (fields with ``has_per_link``)."""
        qq = check_q(q)
        if per_link and not self.has_per_link:
            raise ValueError(f"field {self.name!r} has no per-link values; per-link-group weights of cdf/cdflow "
                             "(python -m cdflow_drake.train --preset link) have them")
        if per_link and per_point:
            raise ValueError("ask for per_point or per_link, not both")
        t0 = time.perf_counter()
        res = self._evaluate_links(qq) if per_link else self._evaluate(qq, per_point)
        res.time_s = time.perf_counter() - t0
        return res

    def value_and_grad(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((B,), (B, 7)) float64."""
        r = self.evaluate(q)
        return r.value, r.grad

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """(B,) values."""
        return self.evaluate(q).value


class JointSpaceBallField(SceneField):
    """Analytic test field: C(q) = min_i ||q - c_i|| - r_i (balls in joint space). Known answers for tests."""

    name = "ball"

    def __init__(self, centers: Sequence[Sequence[float]], radii: Sequence[float]) -> None:
        super().__init__(Scene())
        self.centers = np.atleast_2d(np.asarray(centers, dtype=np.float64))
        self.radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        if self.centers.shape[1] != 7 or len(self.radii) != len(self.centers):
            raise ValueError("centers must be (K, 7) and radii (K,)")

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        diff = q[:, None, :] - self.centers[None]  # (B, K, 7)
        norm = np.linalg.norm(diff, axis=-1)  # (B, K)
        vals = norm - self.radii
        k = np.argmin(vals, axis=1)
        b = np.arange(len(q))
        grad = diff[b, k] / np.maximum(norm[b, k], 1e-12)[:, None]
        return FieldResult(vals[b, k], grad, vals if per_point else None)
