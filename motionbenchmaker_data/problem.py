"""Typed MotionBenchMaker problems: obstacles with world poses, start, goal and reference path."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_NAMES: tuple[str, ...] = ("panda_finger_joint1", "panda_finger_joint2")
MBM_FINGER_OPENING = 0.065
"""Each finger's position (m) in every MBM start state (beyond the URDF's 0.04 limit); used when a file has none."""
FINGER_RANGE = (0.0, 0.08)
"""Finger positions (m) accepted from a file: a value outside is not MBM's metres (millimetres, say)."""
ARM_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
ARM_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
"""Franka's datasheet limits of panda_joint1..7 (rad)."""
ARM_TOLERANCE = 0.1
"""rad beyond ``ARM_LOWER``/``ARM_UPPER`` a file's joint value may lie (MBM's goals pass joint 4's bound by 0.09)."""


@dataclass(frozen=True)
class Pose:
    """A rigid transform world <- object.

    Attributes:
        position: (3,) translation in metres.
        quaternion_xyzw: (4,) unit quaternion, MoveIt/ROS order (x, y, z, w).
    """

    position: np.ndarray
    quaternion_xyzw: np.ndarray

    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) rotation matrix of the quaternion."""
        x, y, z, w = self.quaternion_xyzw / np.linalg.norm(self.quaternion_xyzw)
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous transform world <- object."""
        T = np.eye(4)
        T[:3, :3] = self.rotation_matrix()
        T[:3, 3] = self.position
        return T


@dataclass(frozen=True)
class Box:
    """Box centred at its pose. size: (3,) full extents [x, y, z] in metres."""

    name: str
    pose: Pose
    size: np.ndarray


@dataclass(frozen=True)
class Cylinder:
    """Cylinder along its local z axis, centred at its pose (metres)."""

    name: str
    pose: Pose
    height: float
    radius: float


@dataclass(frozen=True)
class Sphere:
    """Sphere centred at its pose (metres)."""

    name: str
    pose: Pose
    radius: float


@dataclass(frozen=True)
class MeshObstacle:
    """Triangle mesh in its own frame, placed by its pose; possibly non-convex and open.

    Attributes:
        vertices: (V, 3) float64, metres, object frame.
        triangles: (T, 3) int64 vertex indices.
    """

    name: str
    pose: Pose
    vertices: np.ndarray
    triangles: np.ndarray

    def world_vertices(self) -> np.ndarray:
        """(V, 3) vertices in the world frame."""
        R = self.pose.rotation_matrix()
        return self.vertices @ R.T + self.pose.position


Obstacle = Box | Cylinder | Sphere | MeshObstacle


@dataclass(frozen=True)
class Problem:
    """One MBM planning problem.

    Attributes:
        set_name: e.g. ``"box_panda"``.
        index: 1-based problem number (the NNNN of the file names).
        obstacles: world-frame collision objects.
        start: (7,) arm joint positions, rad.
        goal: (7,) arm joint positions, rad.
        start_fingers: (2,) finger joint positions of the start state, metres.
        path: (K, 7) reference path (waypoints, rad), or None if the set has none.
    """

    set_name: str
    index: int
    obstacles: tuple[Obstacle, ...]
    start: np.ndarray
    goal: np.ndarray
    start_fingers: np.ndarray
    path: np.ndarray | None = field(default=None)

    @property
    def name(self) -> str:
        return f"{self.set_name}/{self.index:04d}"

    def __repr__(self) -> str:
        kinds = ", ".join(sorted({type(o).__name__ for o in self.obstacles}))
        return f"Problem({self.name}, {len(self.obstacles)} obstacles [{kinds}])"
