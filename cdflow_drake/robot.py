"""The Panda in Drake: ``MultibodyPlant`` + ``SceneGraph`` with MBM's obstacles as anchored geometry."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, GeometryId, GeometrySet
from pydrake.multibody.parsing import Parser
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.planning import RobotDiagram, RobotDiagramBuilder
from pydrake.systems.framework import Context

from .assets import ARM_JOINTS, MBM_FINGER_OPENING, disabled_collision_pairs, panda_urdf
from .limits import DATASHEET, JointLimits

ROBOT_LINKS: tuple[str, ...] = (
    *(f"panda_link{i}" for i in range(8)),
    "panda_hand",
    "panda_leftfinger",
    "panda_rightfinger",
)


@dataclass
class PandaSystem:
    """A built Panda diagram and the ids the rest of the project needs.

    Attributes:
        diagram: the ``RobotDiagram`` (plant + scene graph).
        model: the Panda's model instance.
        robot_geometries: collision geometry ids on the robot.
        obstacle_geometries: collision geometry ids of the scene (anchored to the world).
        obstacle_names: name of the MBM obstacle each obstacle geometry came from (same order).
        limits: joint limits used for validity checks.
    """

    diagram: RobotDiagram
    model: ModelInstanceIndex
    robot_geometries: list[GeometryId]
    obstacle_geometries: list[GeometryId] = field(default_factory=list)
    obstacle_names: list[str] = field(default_factory=list)
    limits: JointLimits = DATASHEET

    @property
    def plant(self):
        return self.diagram.plant()

    @property
    def scene_graph(self):
        return self.diagram.scene_graph()

    def create_context(self) -> Context:
        return self.diagram.CreateDefaultContext()

    def plant_context(self, context: Context) -> Context:
        return self.plant.GetMyContextFromRoot(context)

    def set_q(self, context: Context, q: np.ndarray) -> None:
        """Set the 7 arm joints (rad) in a root ``context``."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,):
            raise ValueError(f"q must have shape (7,), got {q.shape}")
        self.plant.SetPositions(self.plant_context(context), self.model, q)

    def body_of(self, geometry: GeometryId) -> str:
        """Name of the body a geometry is attached to."""
        inspector = self.scene_graph.model_inspector()
        return self.plant.GetBodyFromFrameId(inspector.GetFrameId(geometry)).name()


def _apply_srdf_filters(builder: RobotDiagramBuilder, model: ModelInstanceIndex) -> None:
    plant, sg = builder.plant(), builder.scene_graph()
    decl = CollisionFilterDeclaration()
    for a, b in disabled_collision_pairs():
        ga = plant.GetCollisionGeometriesForBody(plant.GetBodyByName(a, model))
        gb = plant.GetCollisionGeometriesForBody(plant.GetBodyByName(b, model))
        if ga and gb:
            decl.ExcludeBetween(GeometrySet(ga), GeometrySet(gb))
    sg.collision_filter_manager().Apply(decl)


def build_panda(
    obstacles: Sequence = (),
    *,
    finger_opening: float = MBM_FINGER_OPENING,
    limits: JointLimits = DATASHEET,
    mesh_mode: str = "convex",
) -> PandaSystem:
    """Build the Panda (base at the origin) and, optionally, a scene's obstacles.

    Args:
        obstacles: ``motionbenchmaker_data`` obstacles (world frame), e.g. ``problem.obstacles``.
        finger_opening: each finger's opening, metres (MBM: 0.065).
        limits: the joint limits the system reports (datasheet or MBM's).
        mesh_mode: how non-convex mesh obstacles become geometry, see ``cdflow_drake.scene.MESH_MODES``.
    """
    from .scene import add_obstacles

    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    (model,) = Parser(plant).AddModels(str(panda_urdf(finger_opening)))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0", model))
    obstacle_ids, obstacle_names = add_obstacles(plant, obstacles, mesh_mode=mesh_mode)
    plant.Finalize()
    _apply_srdf_filters(builder, model)
    robot_ids = [g for link in ROBOT_LINKS for g in plant.GetCollisionGeometriesForBody(plant.GetBodyByName(link, model))]
    diagram = builder.Build()
    q_names = [plant.get_joint(j).name() for j in plant.GetJointIndices(model) if plant.get_joint(j).num_positions() == 1]
    if tuple(q_names) != ARM_JOINTS or plant.num_positions(model) != 7:
        raise RuntimeError(f"unexpected Panda joints {q_names}; expected {ARM_JOINTS}")
    return PandaSystem(diagram, model, robot_ids, obstacle_ids, obstacle_names, limits)
