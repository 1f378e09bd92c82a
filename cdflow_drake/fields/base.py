"""The one field interface everything downstream uses: a signed scene field C(q) and its gradient."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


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
    def from_problem(cls, problem, density: float = 300.0, seed: int = 0) -> Scene:
        """Obstacles of an MBM problem and their surface points at ``density`` points/m^2."""
        from ..scene import sample_surface_points

        return cls(tuple(problem.obstacles), sample_surface_points(problem, density=density, seed=seed))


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
    """

    value: np.ndarray
    grad: np.ndarray
    per_point: np.ndarray | None = None
    time_s: float = 0.0
    samples: np.ndarray | None = None


def check_q(q: np.ndarray) -> np.ndarray:
    """``q`` as a (B, 7) float64 array; a clear error for a wrong shape or a NaN/inf."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"q must have shape (7,) or (B, 7) (Panda arm joints, rad), got {np.shape(q)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("q contains NaN or inf; pass finite joint positions (rad)")
    return arr


def check_points(points: np.ndarray) -> np.ndarray:
    """``points`` as a (M, 3) float64 array, finite."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3) (world frame, metres), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("points contain NaN or inf")
    return arr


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

    def evaluate(self, q: np.ndarray, per_point: bool = False) -> FieldResult:
        """C(q) and dC/dq for ``q`` (7,) or (B, 7); ``per_point`` adds the (B, M) per-point values."""
        qq = check_q(q)
        t0 = time.perf_counter()
        res = self._evaluate(qq, per_point)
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
