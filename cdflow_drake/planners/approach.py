"""The goal's approach: a short straight retreat of the hand from a goal in a tight spot, chosen by the field.

MotionBenchMaker's goals are grasps: the fingers a centimetre or two from the object between them and from the
shelf or table around it, closer than a learned field resolves (the shipped ``cdflow`` reads most of them below
zero). A planner that aims at such a goal through joint space swings the fingers into the object on the last
few tenths of a radian. A grasp is reached, as a manipulation planner reaches it, by a straight motion of the
hand: the planner aims at a pre-goal ``distance`` metres back along one of the hand's directions (its
approach axis ``-z`` first, then sideways ``±x``, then along the finger opening ``±y``), the orientation held,
and ends with that retreat reversed. Which direction: the first (in that order) whose pre-goal the field reads
within ``tolerance`` of the best one's; no collision query (the judge checks the whole path afterwards).

The retreat is inverse kinematics of the hand frame alone (Drake's ``MultibodyPlant`` of the Panda, damped
least squares, joints held inside their limits); a retreat that does not track the straight line (a joint limit
in the way) is not a candidate.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..limits import JointLimits

HAND_DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "-z": (0.0, 0.0, -1.0),
    "+x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
}
"""Retreat directions in the ``panda_hand`` frame, in the order of preference: back along the approach axis
(``-z``), sideways out of the fingers' plane (``±x``), along the finger opening (``±y``)."""

WAYPOINT_M = 0.005
"""Spacing of the retreat's waypoints along the hand's line, m."""
TRACK_TOL = 1e-3
"""A retreat tracks its line when every waypoint's pose error (rad + m, the damped least-squares residual) is
below this."""
MAX_JOINT_STEP = 0.2
"""A retreat whose joints jump more than this between waypoints (rad; a flip of the IK) is not a candidate."""


@lru_cache(maxsize=1)
def _hand_kinematics():
    """(plant, context, model instance, hand frame, system) of the Panda alone (no scene), built once per process
    (the system, which owns the plant, is kept with it)."""
    from ..robot import build_panda

    system = build_panda()
    plant = system.plant
    context = plant.CreateDefaultContext()
    return plant, context, system.model, plant.GetBodyByName("panda_hand").body_frame(), system


def hand_pose(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) m and rotation (3, 3) of the ``panda_hand`` frame at (7,) ``q`` rad."""
    plant, ctx, model, hand, _ = _hand_kinematics()
    plant.SetPositions(ctx, model, q)
    X = hand.CalcPoseInWorld(ctx)
    return X.translation().copy(), X.rotation().matrix().copy()


def _hand_jacobian(q: np.ndarray) -> np.ndarray:
    """(6, 7) spatial velocity Jacobian (angular; translational) of the hand frame's origin, world frame."""
    from pydrake.multibody.tree import JacobianWrtVariable

    plant, ctx, model, hand, _ = _hand_kinematics()
    plant.SetPositions(ctx, model, q)
    w = plant.world_frame()
    return plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kQDot, hand, np.zeros(3), w, w)


def _pose_error(q: np.ndarray, target_p: np.ndarray, target_R: np.ndarray) -> np.ndarray:
    """(6,) the rotation (rad, world frame: 0.5 sum_j r_j x t_j of the columns) and translation (m) to the target."""
    p, R = hand_pose(q)
    M = target_R @ R.T
    rot = 0.5 * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return np.concatenate([rot, target_p - p])


def retreat(
    goal: np.ndarray, direction, distance: float, limits: JointLimits, iterations: int = 15, damping: float = 1e-6
) -> tuple[np.ndarray, float]:
    """The joint path of the hand's straight retreat from ``goal`` by ``distance`` m along ``direction`` (3,) of
    the hand frame at the goal, the orientation held.

    Damped least squares at waypoints ``WAYPOINT_M`` apart, each from the previous one's answer; a joint at a
    limit that the step would push beyond is held there for the rest of that waypoint's iterations.

    Returns:
        ((n + 1, 7) path rad from ``goal`` to the pre-goal, the largest pose residual over the waypoints).
    """
    goal = np.asarray(goal, dtype=np.float64).reshape(7)
    v = np.asarray(direction, dtype=np.float64).reshape(3)
    p0, R0 = hand_pose(goal)
    line = R0 @ (v / np.linalg.norm(v))
    n = max(1, int(np.ceil(distance / WAYPOINT_M)))
    lo, hi = limits.lower, limits.upper
    q = limits.clip(goal)
    path = [q.copy()]
    worst = 0.0
    for k in range(1, n + 1):
        target = p0 + line * (distance * k / n)
        free = np.ones(7, dtype=bool)
        err = _pose_error(q, target, R0)
        for _ in range(iterations):
            if np.linalg.norm(err) < 1e-9:
                break
            J = _hand_jacobian(q)[:, free]
            dq = np.zeros(7)
            dq[free] = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
            blocked = ((q <= lo) & (dq < 0)) | ((q >= hi) & (dq > 0))
            if np.any(blocked & free):
                free &= ~blocked
                if not free.any():
                    break
                continue
            q = np.clip(q + dq, lo, hi)
            err = _pose_error(q, target, R0)
        worst = max(worst, float(np.linalg.norm(err)))
        path.append(q.copy())
    return np.asarray(path), worst


@dataclass(frozen=True)
class Approach:
    """The approach chosen for a goal.

    Attributes:
        path: (K, 7) rad, from the goal out to the pre-goal (the plan runs it reversed).
        direction: its name in ``HAND_DIRECTIONS``.
        value: the field at the pre-goal (field units).
        n_candidates: the retreats that tracked their line (of ``len(HAND_DIRECTIONS)``).
    """

    path: np.ndarray
    direction: str
    value: float
    n_candidates: int

    @property
    def pre_goal(self) -> np.ndarray:
        """(7,) rad: where the plan aims before the approach."""
        return self.path[-1]


def choose_approach(
    evaluate, goal: np.ndarray, distance: float, limits: JointLimits, tolerance: float = 0.01
) -> Approach | None:
    """The approach of ``goal`` ((7,) rad): of the retreats by ``distance`` m along ``HAND_DIRECTIONS`` that track
    their line, the first whose pre-goal the field reads within ``tolerance`` (field units) of the best pre-goal's.

    Args:
        evaluate: the field, ``(B, 7) -> (values (B,), ...)`` (a ``FieldEvaluator``), called once with every
            candidate's pre-goal.

    Returns:
        The ``Approach``, or None when no retreat tracks its line.
    """
    paths, names = [], []
    for name, v in HAND_DIRECTIONS.items():
        path, residual = retreat(goal, v, distance, limits)
        if residual < TRACK_TOL and float(np.abs(np.diff(path, axis=0)).max()) < MAX_JOINT_STEP:
            paths.append(path)
            names.append(name)
    if not paths:
        return None
    values, _ = evaluate(np.stack([p[-1] for p in paths]))
    values = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(values)):
        return None
    best = float(values.max())
    k = int(np.flatnonzero(values >= best - tolerance)[0])
    return Approach(paths[k], names[k], float(values[k]), len(paths))
