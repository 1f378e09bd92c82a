"""Drake ground truth: distances, gradients, collision checks and dense path validation.

Drake has no batch query, so each method loops over configurations in C++-backed calls; this is the
reference everything else is checked against, not a hot path.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable

from .assets import MBM_FINGER_OPENING
from .inputs import check_points, check_q
from .limits import DATASHEET, JointLimits
from .robot import PandaSystem, build_panda


@dataclass
class DistanceResult:
    """Minimum signed distance robot vs scene (or self) for B configurations.

    Attributes:
        distance: (B,) metres; ``max_distance`` where no pair is closer than that.
        grad: (B, 7) d distance / d q (m/rad); zero where no pair is closer than ``max_distance``.
        robot_body: (B,) name of the robot body of the closest pair ('' if none).
        other: (B,) name of the obstacle (or robot body, for self pairs) of the closest pair.
        p_robot: (B, 3) witness point on the robot, world frame.
        p_other: (B, 3) witness point on the other geometry, world frame.
    """

    distance: np.ndarray
    grad: np.ndarray
    robot_body: list[str]
    other: list[str]
    p_robot: np.ndarray
    p_other: np.ndarray


@dataclass
class PathCheck:
    """Dense validation of a piecewise-linear joint path.

    Attributes:
        free: every checked configuration is collision-free (scene and self).
        first_collision: index of the first waypoint whose segment to the next waypoint collides
            (or the colliding waypoint itself), None if free.
        first_collision_q: (7,) the first colliding configuration, None if free.
        min_clearance: minimum robot-vs-scene signed distance over the checked configurations (m),
            capped at ``clearance_cap`` (distances above it are not resolved).
        n_checked: number of configurations checked.
        within_limits: every waypoint lies inside the joint limits.
    """

    free: bool
    first_collision: int | None
    first_collision_q: np.ndarray | None
    min_clearance: float
    n_checked: int
    within_limits: bool


DENSE_STEP_RAD = 0.005
"""Joint step (rad, per joint) between the configurations of the dense path check, the judge (docs/design.md,
"Success and the dense check"); the Drake safety filter and the reactive shortcut check their segments at these
same samples."""


def densify(path: np.ndarray, max_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation with at most ``max_step`` rad per joint between samples.

    Returns ((N, 7) configurations, (N,) index of the waypoint each sample's segment starts at).
    """
    path = check_q(path)
    if len(path) == 1:
        return path.copy(), np.zeros(1, dtype=np.int64)
    if len(path) == 2:  # one segment (the planners' step checks): the same samples, without the index arithmetic
        seg = path[1] - path[0]
        n = max(1, int(np.ceil(np.abs(seg).max() / max_step - 1e-12)))
        t = np.arange(n) / n
        return np.vstack([path[0] + t[:, None] * seg, path[1:]]), np.append(np.zeros(n, dtype=np.int64), 1)
    seg = np.diff(path, axis=0)
    n = np.maximum(1, np.ceil(np.abs(seg).max(axis=1) / max_step - 1e-12).astype(np.int64))
    owner = np.repeat(np.arange(len(seg)), n)
    offsets = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    t = offsets / np.repeat(n, n)
    dense = path[owner] + t[:, None] * seg[owner]
    return np.vstack([dense, path[-1:]]), np.append(owner, len(path) - 1)


class DrakeOracle:
    """Ground-truth geometry queries for the Panda in a scene.

    Args:
        obstacles: MBM obstacles (world frame); empty for the robot alone.
        limits: joint limits for ``PathCheck.within_limits``.
        finger_opening: each finger's opening, metres.
        mesh_mode: see ``cdflow_drake.scene.MESH_MODES``.
    """

    def __init__(
        self,
        obstacles: Sequence = (),
        *,
        limits: JointLimits = DATASHEET,
        finger_opening: float = MBM_FINGER_OPENING,
        mesh_mode: str = "convex",
    ) -> None:
        self.system: PandaSystem = build_panda(
            obstacles, finger_opening=finger_opening, limits=limits, mesh_mode=mesh_mode
        )
        self.limits = limits
        self._context = self.system.create_context()
        self._plant_context = self.system.plant_context(self._context)
        self._sg_context = self.system.scene_graph.GetMyContextFromRoot(self._context)
        self._robot_ids = set(self.system.robot_geometries)
        self._obstacle_name = dict(zip(self.system.obstacle_geometries, self.system.obstacle_names, strict=True))
        inspector = self.system.scene_graph.model_inspector()
        plant = self.system.plant
        self._body = {g: plant.GetBodyFromFrameId(inspector.GetFrameId(g)) for g in self.system.robot_geometries}
        self._X_BG = {g: inspector.GetPoseInFrame(g) for g in self.system.robot_geometries}
        # Looked up once: a query is ~12 us of Drake, and each of these lookups costs about 1 us in Python.
        self._plant, self._model = plant, self.system.model
        self._port = self.system.scene_graph.get_query_output_port()
        self._world = plant.world_frame()
        self._frame = {g: b.body_frame() for g, b in self._body.items()}
        # Geometries posed at their body's origin (all but the right finger's) need no transform of the witness.
        self._at_origin = {g for g, X in self._X_BG.items() if np.array_equal(X.GetAsMatrix4(), np.eye(4))}

    @classmethod
    def for_problem(cls, problem, **kwargs) -> DrakeOracle:
        """Oracle for an MBM problem's scene, with the problem's finger opening."""
        kwargs.setdefault("finger_opening", float(problem.start_fingers[0]))
        return cls(problem.obstacles, **kwargs)

    @classmethod
    def for_scene(cls, scene, **kwargs) -> DrakeOracle:
        """Oracle for a field ``Scene``'s obstacles (``Scene.from_meshes``, ``from_plant``, ``from_problem``; the
        fingers at MBM's opening unless ``finger_opening`` is given). A point-cloud scene (``Scene.from_points``)
        has no geometry to judge with: ValueError."""
        from .scene import require_geometry

        require_geometry(scene, "DrakeOracle")
        return cls(scene.obstacles, **kwargs)

    def _query(self, q: np.ndarray):
        self._plant.SetPositions(self._plant_context, self._model, q)
        return self._port.Eval(self._sg_context)

    def query_object(self, q: np.ndarray):
        """Drake's ``QueryObject`` of the scene with the arm at (7,) ``q`` (rad), for queries this class does not
        wrap (e.g. ``ComputeSignedDistanceToPoint``). Valid until the oracle's next query."""
        return self._query(check_q(q)[0])

    def body_pose(self, q: np.ndarray, body: str):
        """World pose (``RigidTransform``) of the plant body named ``body`` with the arm at (7,) ``q`` (rad)."""
        plant = self.system.plant
        plant.SetPositions(self._plant_context, self.system.model, check_q(q)[0])
        return plant.EvalBodyPoseInWorld(self._plant_context, plant.GetBodyByName(body))

    def _point_jacobian(self, geometry, p_GC: np.ndarray) -> np.ndarray:
        """(3, 7) translational Jacobian of a point fixed on a robot geometry."""
        p_BC = p_GC if geometry in self._at_origin else self._X_BG[geometry].multiply(p_GC)
        w = self._world
        return self._plant.CalcJacobianTranslationalVelocity(
            self._plant_context, JacobianWrtVariable.kQDot, self._frame[geometry], p_BC, w, w
        )

    def _pair_jacobian(self, pair, a_robot: bool, b_robot: bool) -> np.ndarray:
        """Relative Jacobian ``J`` (3, 7) of a pair's witness points: ``d distance / dq = pair.nhat_BA_W @ J``."""
        J = np.zeros((3, 7))
        if a_robot:
            J += self._point_jacobian(pair.id_A, pair.p_ACa)
        if b_robot:
            J -= self._point_jacobian(pair.id_B, pair.p_BCb)
        return J

    def _pair_gradient(self, qo, pair):
        """Normal ``n`` (3,), relative Jacobian ``J`` (3, 7) (``d distance / dq = n @ J``) and witness points."""
        X_WA = qo.GetPoseInWorld(pair.id_A)
        X_WB = qo.GetPoseInWorld(pair.id_B)
        p_WCa, p_WCb = X_WA.multiply(pair.p_ACa), X_WB.multiply(pair.p_BCb)
        J = self._pair_jacobian(pair, pair.id_A in self._robot_ids, pair.id_B in self._robot_ids)
        return pair.nhat_BA_W, J, p_WCa, p_WCb  # d = n . (p_WCa - p_WCb)

    def _close_pairs(self, q: np.ndarray, max_distance: float, include_self: bool, caller: str) -> list[tuple]:
        """(pair, a_is_robot, b_is_robot) for the pairs closer than ``max_distance`` at one (7,) ``q``, ascending
        (stable); robot vs scene, and robot vs itself with ``include_self``."""
        qs = check_q(q)
        if len(qs) != 1:
            raise ValueError(f"{caller} takes one configuration, got {len(qs)}")
        qo = self._query(qs[0])
        robot = self._robot_ids
        kept = []
        for pair in qo.ComputeSignedDistancePairwiseClosestPoints(max_distance):
            a_robot, b_robot = pair.id_A in robot, pair.id_B in robot
            if not (a_robot or b_robot) or (a_robot and b_robot and not include_self):
                continue
            kept.append((pair, a_robot, b_robot))
        kept.sort(key=lambda k: k[0].distance)
        return kept

    def _gradients(self, kept: list[tuple]) -> np.ndarray:
        return np.asarray([k[0].nhat_BA_W @ self._pair_jacobian(*k) for k in kept], dtype=np.float64).reshape(-1, 7)

    def pair_distances(
        self, q: np.ndarray, max_distance: float, include_self: bool = True, keep: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every geometry pair closer than ``max_distance`` (m) at one (7,) ``q`` (the ``keep`` closest, if given):
        distances (K,) in metres, ascending, and their gradients (K, 7) in m/rad; robot vs scene, and robot vs
        itself with ``include_self`` (SRDF-filtered pairs are never reported). Gradients are computed only for
        the pairs returned."""
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be >= 1 pair (or None: all), got {keep}")
        kept = self._close_pairs(q, max_distance, include_self, "pair_distances")[:keep]
        return np.array([k[0].distance for k in kept], dtype=np.float64), self._gradients(kept)

    def scene_pairs(self, q: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Every robot-scene geometry pair closer than ``max_distance`` (m) at one (7,) ``q``, ascending: distances
        (K,) in metres, gradients (K, 7) in m/rad and the robot body of each pair (K names)."""
        kept = self._close_pairs(q, max_distance, False, "scene_pairs")
        bodies = [self._body[k[0].id_A if k[1] else k[0].id_B].name() for k in kept]
        return np.array([k[0].distance for k in kept], dtype=np.float64), self._gradients(kept), bodies

    def min_distance(
        self, q: np.ndarray, max_distance: float = 1.0, include_self: bool = False, bodies: Sequence[str] | None = None
    ) -> DistanceResult:
        """Minimum signed distance robot vs scene (and robot vs itself with ``include_self``).

        Args:
            q: (7,) or (B, 7) configurations, rad.
            max_distance: pairs farther than this (m) are ignored (faster); the result is capped there.
            include_self: also consider the robot's own unfiltered pairs.
            bodies: only pairs that involve these robot bodies (None: all).
        """
        qs = check_q(q)
        mine = self._robot_ids if bodies is None else {g for g, b in self._body.items() if b.name() in set(bodies)}
        if not mine:
            raise ValueError(f"no robot geometry on bodies {bodies}")
        B = len(qs)
        dist = np.full(B, float(max_distance))
        grad = np.zeros((B, 7))
        p_r = np.full((B, 3), np.nan)
        p_o = np.full((B, 3), np.nan)
        bodies = [""] * B
        others = [""] * B
        for b, qb in enumerate(qs):
            qo = self._query(qb)
            best = None
            for pair in qo.ComputeSignedDistancePairwiseClosestPoints(max_distance):
                a_robot, b_robot = pair.id_A in self._robot_ids, pair.id_B in self._robot_ids
                if not (pair.id_A in mine or pair.id_B in mine) or (a_robot and b_robot and not include_self):
                    continue
                if best is None or pair.distance < best.distance:
                    best = pair
            if best is None:
                continue
            n, J, p_WCa, p_WCb = self._pair_gradient(qo, best)
            dist[b] = best.distance
            grad[b] = n @ J
            robot_id, other_id = (best.id_A, best.id_B) if best.id_A in mine else (best.id_B, best.id_A)
            bodies[b] = self._body[robot_id].name()
            others[b] = self._obstacle_name.get(other_id) or self._body[other_id].name()
            p_r[b], p_o[b] = (p_WCa, p_WCb) if best.id_A == robot_id else (p_WCb, p_WCa)
        return DistanceResult(dist, grad, bodies, others, p_r, p_o)

    def point_distances(self, q: np.ndarray, points: np.ndarray, threshold: float = np.inf) -> np.ndarray:
        """(B, M) signed distance (m) from each point to the robot's collision geometry at each q.

        Points farther than ``threshold`` from every robot geometry get ``threshold``.
        """
        qs, pts = check_q(q), check_points(points)
        out = np.full((len(qs), len(pts)), float(threshold) if np.isfinite(threshold) else np.inf)
        for b, qb in enumerate(qs):
            qo = self._query(qb)
            for m, p in enumerate(pts):
                for r in qo.ComputeSignedDistanceToPoint(p, threshold):
                    if r.id_G in self._robot_ids and r.distance < out[b, m]:
                        out[b, m] = r.distance
        return out

    def in_collision(self, q: np.ndarray) -> np.ndarray:
        """(B,) bool: robot vs scene or robot vs itself (SRDF-filtered) in contact or penetrating."""
        qs = check_q(q)
        return np.array([self._query(qb).HasCollisions() for qb in qs])

    def check_path(self, path: np.ndarray, max_step: float = 0.01, clearance_cap: float = 0.05) -> PathCheck:
        """Dense check of a joint path, interpolated linearly with at most ``max_step`` rad per joint.

        Stops at the first collision. ``min_clearance`` uses distance queries capped at ``clearance_cap`` m.
        """
        path = check_q(path)
        dense, owner = densify(path, max_step)
        within = bool(np.all(self.limits.contains(path, tol=1e-6)))
        min_clear = float(clearance_cap)
        for k, qk in enumerate(dense):
            qo = self._query(qk)
            if qo.HasCollisions():
                d = self.min_distance(qk, max_distance=clearance_cap).distance[0]
                return PathCheck(False, int(owner[k]), qk.copy(), float(min(d, 0.0)), k + 1, within)
            for pair in qo.ComputeSignedDistancePairwiseClosestPoints(min_clear):
                if (pair.id_A in self._robot_ids) != (pair.id_B in self._robot_ids):
                    min_clear = min(min_clear, pair.distance)
        return PathCheck(True, None, None, min_clear, len(dense), within)
