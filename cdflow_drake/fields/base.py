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

    Attributes:
        obstacles: ``motionbenchmaker_data`` obstacles (world frame); used by Drake-based fields.
        points: (M, 3) float64 obstacle surface points (world frame, metres); used by learned fields.
    """

    obstacles: tuple = ()
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @classmethod
    def from_problem(cls, problem, density: float = DEFAULT_DENSITY, seed: int = 0, method: str = "lattice") -> Scene:
        """Obstacles of an MBM problem and their surface points at ``density`` points/m^2 (default
        ``DEFAULT_DENSITY``, on a lattice with a stated covering radius; see ``DEFAULT_DENSITY``). ``seed`` is
        kept for ``method="random"`` (the paper's sampler); the lattice is deterministic."""
        from ..scene import sample_surface_points

        points = sample_surface_points(problem, density=density, seed=seed, method=method)
        return cls(tuple(problem.obstacles), points)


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
