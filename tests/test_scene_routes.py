"""Scenes from a point cloud, meshes and a Drake plant (docs/scenes.md), and the top-level API ``cdflow_drake``.

The mesh and plant routes rebuild box_panda problem 1's obstacles and must give the ``from_problem`` scene's
points, learned-field values and Drake distances; the point-cloud route given those points, the same field values.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from pydrake.geometry import Box as DrakeBox
from pydrake.geometry import Capsule, ProximityProperties
from pydrake.math import RigidTransform
from pydrake.multibody.tree import SpatialInertia
from pydrake.planning import RobotDiagramBuilder

import cdflow_drake as cd
from cdflow_drake.robot import build_panda
from cdflow_drake.scene import MeshFileNotFoundError, obstacle_shapes, obstacle_trimesh

ROOT = Path(__file__).resolve().parents[1]

DOCUMENTED = {
    "Scene", "SceneField", "FieldResult", "FIELD_NAMES", "make_field", "plan", "PlanResult", "REACTIVE_PRESETS",
    "TRAJOPT_PRESETS", "add_field_constraint", "DrakeOracle", "MBM", "DATASHEET", "load_problem",
}


@pytest.fixture(scope="module")
def problem():
    return cd.load_problem("box_panda", 1)


@pytest.fixture(scope="module")
def ref_scene(problem):
    return cd.Scene.from_problem(problem)


@pytest.fixture(scope="module")
def ref_field(ref_scene):
    return cd.make_field("cdflow", ref_scene)


@pytest.fixture(scope="module")
def qs(problem):
    rng = np.random.default_rng(0)
    mid = 0.5 * (problem.start + problem.goal)  # collides
    return np.vstack([problem.start, problem.goal, mid, cd.MBM.lower + rng.random((3, 7)) * (cd.MBM.upper - cd.MBM.lower)])


def _same_scene(scene, ref, field_ref, qs):
    """Same points (to 1e-12 m) and the same cdflow values (to 1e-9 rad) as ``ref``."""
    assert scene.points.shape == ref.points.shape
    assert np.abs(scene.points - ref.points).max() < 1e-12
    np.testing.assert_allclose(cd.make_field("cdflow", scene)(qs), field_ref(qs), rtol=0, atol=1e-9)


def _hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance (m) from a point of either set to the other set."""
    from scipy.spatial import cKDTree

    return max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())


def test_import_is_light_and_exports_the_documented_names():
    code = "import sys, cdflow_drake as cd; print(sorted(cd.__all__)); print([m for m in ('pydrake', 'torch', 'casadi') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    names, heavy = out.stdout.strip().splitlines()
    assert DOCUMENTED <= set(eval(names)) and heavy == "[]"
    from cdflow_drake.constraints.drake import add_field_constraint
    from cdflow_drake.fields import Scene, make_field
    from cdflow_drake.oracle import DrakeOracle
    from cdflow_drake.planners import REACTIVE_PRESETS, TRAJOPT_PRESETS, plan

    assert (cd.Scene, cd.make_field, cd.DrakeOracle, cd.plan) == (Scene, make_field, DrakeOracle, plan)
    assert (cd.REACTIVE_PRESETS, cd.TRAJOPT_PRESETS, cd.add_field_constraint) == (
        REACTIVE_PRESETS, TRAJOPT_PRESETS, add_field_constraint)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        cd.nope  # noqa: B018
    public = {n for n in dir(cd) if not n.startswith("_")}
    assert DOCUMENTED <= public and not public & {"annotations", "lazy", "lazy_exports"}  # no import machinery


def test_point_cloud_of_the_problems_points_gives_the_same_field(ref_scene, ref_field, qs):
    cloud = cd.Scene.from_points(ref_scene.points)
    assert cloud.is_point_cloud and cloud.normals is None and not ref_scene.is_point_cloud
    _same_scene(cloud, ref_scene, ref_field, qs)
    for name in ("sdf", "cdf-first-order"):
        with pytest.raises(ValueError, match=r"point cloud.*learned field"):
            cd.make_field(name, cloud)
    with pytest.raises(ValueError, match=r"DrakeOracle needs .*point cloud.*Scene\.from_meshes"):
        cd.DrakeOracle.for_scene(cloud)


def test_mesh_route_gives_the_problems_scene(problem, ref_scene, ref_field, qs, tmp_path):
    world = [obstacle_trimesh(o) for o in problem.obstacles]
    _same_scene(cd.Scene.from_meshes(world), ref_scene, ref_field, qs)
    # the boxes in their own frames, placed by poses, one read back from a file (boxes: a posed cylinder's cap
    # triangles tie on their longest edge, and float rounding of the pose can move their lattice by a spacing)
    boxes = [o for o in problem.obstacles if type(o).__name__ == "Box"]
    box_scene = cd.Scene.from_obstacles(boxes)
    local = [obstacle_trimesh(o).apply_transform(np.linalg.inv(o.pose.matrix())) for o in boxes]
    path = tmp_path / "side_back.ply"
    local[1].export(path)
    scene = cd.Scene.from_meshes([local[0], str(path), *local[2:]], poses=[o.pose.matrix() for o in boxes])
    assert [o.name for o in scene.obstacles][:3] == ["mesh0", "side_back", "mesh2"]
    assert _hausdorff(scene.points, box_scene.points) < 1e-7  # the file keeps its vertices to ~1e-8 m
    np.testing.assert_allclose(cd.make_field("cdflow", scene)(qs), cd.make_field("cdflow", box_scene)(qs), rtol=0, atol=1e-6)
    # Drake on box meshes (their exact convex decomposition) = Drake on the boxes
    mesh_oracle = cd.DrakeOracle.for_scene(cd.Scene.from_meshes([obstacle_trimesh(o) for o in boxes]))
    d_ref = cd.DrakeOracle(boxes).min_distance(qs).distance
    np.testing.assert_allclose(mesh_oracle.min_distance(qs).distance, d_ref, rtol=0, atol=1e-9)


def _plant_with_welded_shelf(obstacles):
    """A plant of its own (no robot) holding ``obstacles`` on a body welded to the world at a tilted pose."""
    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    shelf = plant.AddRigidBody("shelf", SpatialInertia.SolidBoxWithMass(1.0, 0.1, 0.1, 0.1))
    X_WB = RigidTransform(RigidTransform(np.array([0.1, -0.2, 0.3])).rotation().MakeZRotation(0.4), [0.1, -0.2, 0.3])
    plant.WeldFrames(plant.world_frame(), shelf.body_frame(), X_WB)
    for o in obstacles:
        X_WO = RigidTransform(o.pose.matrix())
        plant.RegisterCollisionGeometry(shelf, X_WB.inverse().multiply(X_WO), obstacle_shapes(o)[0], o.name,
                                        ProximityProperties())
    plant.Finalize()
    return plant, builder.Build()


def test_plant_route_gives_the_problems_scene_fields_and_judge(problem, ref_scene, ref_field, qs):
    system = build_panda(problem.obstacles)  # the robot (base welded to the world) is skipped
    scene = cd.Scene.from_plant(system.plant, system.scene_graph)
    assert [(o.name, type(o)) for o in scene.obstacles] == [(f"obstacle/{o.name}/0", type(o)) for o in problem.obstacles]
    _same_scene(scene, ref_scene, ref_field, qs)
    oracle = cd.DrakeOracle.for_scene(scene)
    ref_oracle = cd.DrakeOracle.for_problem(problem)
    np.testing.assert_allclose(oracle.min_distance(qs).distance, ref_oracle.min_distance(qs).distance, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cd.make_field("sdf", scene)(qs), cd.make_field("sdf", ref_scene)(qs), rtol=0, atol=1e-9)

    boxes = [o for o in problem.obstacles if type(o).__name__ == "Box"]  # as in the mesh route's posed check
    plant, diagram = _plant_with_welded_shelf(boxes)
    welded = cd.Scene.from_plant(plant, diagram.scene_graph())
    assert _hausdorff(welded.points, cd.Scene.from_obstacles(boxes).points) < 1e-9
    d = cd.DrakeOracle.for_scene(welded).min_distance(qs).distance
    np.testing.assert_allclose(d, cd.DrakeOracle(boxes).min_distance(qs).distance, rtol=0, atol=1e-9)

    # a plan judged by Drake: the plant scene's field and oracle give the problem's own plan
    field = cd.make_field("cdflow", scene)
    mine = cd.plan((problem.start, problem.goal), field, solver="osqp", oracle=cd.DrakeOracle.for_scene(scene, limits=cd.MBM))
    ref = cd.plan(problem, ref_field, solver="osqp", planner="reactive")
    assert mine.collision_free is not None and (mine.success, mine.steps) == (ref.success, ref.steps)
    np.testing.assert_allclose(mine.path, ref.path, rtol=0, atol=1e-9)


def test_plant_route_reads_meshes_convex_and_spheres(problem, tmp_path):
    from pydrake.geometry import Convex, Mesh, Sphere

    box = next(o for o in problem.obstacles if o.name == "base")
    m = obstacle_trimesh(box).copy().apply_transform(np.linalg.inv(box.pose.matrix()))
    (tmp_path / "base.obj").write_text(trimesh.exchange.obj.export_obj(m, include_normals=False, include_texture=False))
    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    X = RigidTransform(box.pose.matrix())
    for name, shape in [("mesh", Mesh(str(tmp_path / "base.obj"))), ("convex", Convex(str(tmp_path / "base.obj"), 2.0)),
                        ("ball", Sphere(0.05))]:
        plant.RegisterCollisionGeometry(plant.world_body(), X, shape, name, ProximityProperties())
    plant.Finalize()
    scene = cd.Scene.from_plant(plant, builder.Build().scene_graph())
    mesh, convex, ball = scene.obstacles
    assert type(mesh).__name__ == type(convex).__name__ == "MeshObstacle" and type(ball).__name__ == "Sphere"
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), box.size, atol=1e-7)
    np.testing.assert_allclose(np.ptp(convex.vertices, axis=0), 2 * box.size, atol=1e-7)
    assert ball.radius == 0.05 and np.allclose(ball.pose.position, box.pose.position)


def test_the_docs_examples_run():
    """Every python block of docs/scenes.md, in order, as one script."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "scenes.md").read_text(), re.S)
    assert len(blocks) == 4
    ns: dict = {}
    exec(compile("\n".join(blocks), "docs/scenes.md", "exec"), ns)
    assert ns["cloud"].is_point_cloud and np.allclose(np.linalg.norm(ns["cloud"].normals, axis=1), 1.0)
    assert [o.name for o in ns["meshes"].obstacles] == ["table", "post"]
    d_mesh = cd.DrakeOracle.for_scene(ns["meshes"]).min_distance(ns["start"]).distance
    d_plant = cd.DrakeOracle.for_scene(ns["scene"]).min_distance(ns["start"]).distance
    np.testing.assert_allclose(d_mesh, d_plant, atol=1e-9)
    assert [o.name for o in ns["scene"].obstacles] == ["table", "post"]
    r = ns["result"]
    assert r.success and r.collision_free and np.linalg.norm(r.path[-1] - ns["goal"]) <= 0.01
    assert not ns["oracle"].check_path(np.vstack([ns["start"], ns["goal"]])).free  # the straight line collides


GOOD = np.array([[0.5, 0.0, 0.3], [0.5, 0.1, 0.3]])


@pytest.mark.parametrize(
    "points, normals, match",
    [
        (np.zeros((0, 3)), None, "empty"),
        (np.zeros((4, 2)), None, r"shape \(N, 3\)"),
        (np.zeros(3), None, r"shape \(N, 3\)"),
        (np.array([[0.5, 0.0, 0.3], [np.nan, 0.0, 0.0]]), None, "NaN or inf.*row 1"),
        (np.array([[0.5, np.inf, 0.3]]), None, "NaN or inf"),
        (GOOD, np.zeros((3, 3)), r"normals must have the points' shape \(2, 3\)"),
        (GOOD, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), "finite and non-zero"),
    ],
)
def test_bad_points_raise(points, normals, match):
    with pytest.raises(ValueError, match=match):
        cd.Scene.from_points(points, normals)


def test_bad_meshes_raise(tmp_path):
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match=r"mesh file not found: .*missing\.obj") as err:
        cd.Scene.from_meshes([box, tmp_path / "missing.obj"])
    assert isinstance(err.value, FileNotFoundError) and isinstance(err.value, MeshFileNotFoundError)
    (tmp_path / "junk.obj").write_text("not a mesh\n")
    with pytest.raises(ValueError, match=r"mesh 0 \(junk\)"):
        cd.Scene.from_meshes(tmp_path / "junk.obj")
    with pytest.raises(ValueError, match=r"expected a trimesh\.Trimesh or a mesh file path, got ndarray"):
        cd.Scene.from_meshes([np.zeros((3, 3))])
    with pytest.raises(ValueError, match="no meshes given"):
        cd.Scene.from_meshes([])
    with pytest.raises(ValueError, match="NaN or inf"):
        cd.Scene.from_meshes(trimesh.Trimesh(np.full((3, 3), np.nan), [[0, 1, 2]], process=False))
    with pytest.raises(ValueError, match="no surface area"):
        cd.Scene.from_meshes(trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False))
    with pytest.raises(ValueError, match=r"one \(4, 4\) transform per mesh \(2\)"):
        cd.Scene.from_meshes([box, box], poses=[np.eye(4)])
    with pytest.raises(ValueError, match="det > 0"):
        cd.Scene.from_meshes(box, poses=np.diag([1.0, 1.0, -1.0, 1.0]))


def test_bad_plants_raise():
    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(), Capsule(0.05, 0.2), "pole", ProximityProperties())
    with pytest.raises(ValueError, match="not finalized"):
        cd.Scene.from_plant(plant, builder.scene_graph())
    plant.Finalize()
    diagram = builder.Build()
    with pytest.raises(ValueError, match=r"'pole' .*unsupported shape Capsule; supported: Box, Sphere, Cylinder, Mesh, Convex"):
        cd.Scene.from_plant(plant, diagram.scene_graph())
    empty = RobotDiagramBuilder(time_step=0.0)
    empty.plant().AddRigidBody("free", SpatialInertia.SolidBoxWithMass(1.0, 0.1, 0.1, 0.1))
    body = empty.plant().GetBodyByName("free")
    empty.plant().RegisterCollisionGeometry(body, RigidTransform(), DrakeBox(0.1, 0.1, 0.1), "moving", ProximityProperties())
    empty.plant().Finalize()
    with pytest.raises(ValueError, match="no collision geometry anchored"):
        cd.Scene.from_plant(empty.plant(), empty.Build().scene_graph())
