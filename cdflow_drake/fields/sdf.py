"""Task-space SDF baselines from Drake's exact geometry, mapped to joint space with the Jacobian.

``sdf``: whole body, C(q) = min over robot-obstacle pairs of the signed distance (metres),
grad = n^T (J_robot_point), the witness point's translational Jacobian projected on the pair normal.
``sdf-ee``: the same restricted to the end effector (hand and fingers), the paper's Table I baseline.
"""

from __future__ import annotations

import numpy as np

from ..oracle import DrakeOracle
from ..scene import require_geometry
from .base import FieldResult, Scene, SceneField

EE_BODIES = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


class SdfField(SceneField):
    """Drake's exact robot-vs-scene signed distance (m) and its joint-space gradient (m/rad).

    Args:
        scene: needs ``obstacles``.
        max_distance: distances above this (m) are not resolved (the value is capped, gradient zero).
        bodies: restrict to these robot bodies (None: whole body).
    """

    name = "sdf"
    units = "m"

    def __init__(self, scene: Scene, max_distance: float = 1.0, bodies: tuple[str, ...] | None = None) -> None:
        super().__init__(scene)
        require_geometry(scene, f"field {self.name!r}")
        self.max_distance = max_distance
        self.oracle = DrakeOracle(scene.obstacles)
        self.bodies = bodies

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        if per_point:
            raise ValueError(f"field {self.name!r} has no per-point values (it uses the obstacle geometry)")
        r = self.oracle.min_distance(q, max_distance=self.max_distance, bodies=self.bodies)
        return FieldResult(r.distance, r.grad)


class SdfEEField(SdfField):
    """``sdf`` restricted to the end effector (hand and fingers)."""

    name = "sdf-ee"

    def __init__(self, scene: Scene, max_distance: float = 1.0) -> None:
        super().__init__(scene, max_distance=max_distance, bodies=EE_BODIES)
