"""Plan pictures (matplotlib) and the Meshcat replay of ``cdflow_drake.viz``."""

from __future__ import annotations

import urllib.request

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from cdflow_drake import viz

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def problem():
    import motionbenchmaker_data as mbm

    return mbm.load_problem("table_pick_panda", 4)


@pytest.fixture(scope="module")
def short_path(problem):
    return np.linspace(problem.start, problem.goal, 6)


def test_clip_polygon_half_spaces():
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    n = np.array([[1.0, 0, 0]])
    half = viz.clip_polygon(square, n, np.array([0.5]))
    assert half is not None and np.isclose(half[:, 0].max(), 0.5) and np.isclose(half[:, 0].min(), 0.0)
    assert viz.clip_polygon(square, n, np.array([-0.1])) is None  # entirely outside
    np.testing.assert_array_equal(viz.clip_polygon(square, n, np.array([2.0])), square)  # entirely inside
    # the prism around the robot: a point polygon far away is dropped
    normals, offsets = viz._clip_region(np.zeros(2), 1.0, -0.1, 1.0)
    assert viz.clip_polygon(square + np.array([5.0, 0, 0]), normals, offsets) is None


def test_obstacle_polygons(problem):
    from motionbenchmaker_data import Box, Cylinder

    boxes = [o for o in problem.obstacles if isinstance(o, Box)]
    cyls = [o for o in problem.obstacles if isinstance(o, Cylinder)]
    polys = viz.obstacle_polygons(boxes[:1])
    assert len(polys) == 6 and all(p.shape == (4, 3) for p in polys)
    corners = np.unique(np.concatenate(polys).round(9), axis=0)
    assert len(corners) == 8
    # the box's corners are at its half extents in its own frame
    T = boxes[0].pose.matrix()
    local = (corners - T[:3, 3]) @ T[:3, :3]
    np.testing.assert_allclose(np.abs(local), np.tile(np.asarray(boxes[0].size) / 2, (8, 1)), atol=1e-9)
    cp = viz.obstacle_polygons(cyls[:1], cylinder_sections=12)
    assert len(cp) == 12 + 2


def test_skeleton_tcp_matches_drake(problem):
    from cdflow_drake.robot import build_panda

    q = np.stack([problem.start, problem.goal])
    sk = viz.skeleton(q)
    assert sk.shape == (2, 10, 3)
    np.testing.assert_allclose(sk[:, 0], 0.0)
    system = build_panda(())
    ctx = system.create_context()
    plant = system.plant
    for k in range(2):
        system.set_q(ctx, q[k])
        X = plant.CalcRelativeTransform(
            system.plant_context(ctx), plant.world_frame(), plant.GetFrameByName("panda_hand", system.model)
        )
        tcp = X.translation() + viz.TCP_OFFSET * X.rotation().matrix()[:, 2]
        np.testing.assert_allclose(sk[k, -1], tcp, atol=1e-9)
        np.testing.assert_allclose(sk[k, -2], X.translation(), atol=1e-9)


def test_waypoint_times():
    path = np.zeros((3, 7))
    path[1, 2] = 0.5
    path[2, 2] = 0.5
    path[2, 0] = -1.0
    np.testing.assert_allclose(viz.waypoint_times(path, speed=0.5), [0.0, 1.0, 3.0])
    with pytest.raises(ValueError):
        viz.waypoint_times(path, speed=0)


def test_bad_path_shape(problem):
    with pytest.raises(ValueError, match=r"\(K, 7\)"):
        viz.plot_plan(problem, np.zeros((3, 6)))


def test_save_plan_png(problem, short_path, tmp_path):
    out = viz.save_plan_png(problem, short_path, tmp_path / "sub" / "plan.png", frames=2, dpi=60)
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000


def test_plot_plan_axes(problem, short_path):
    import matplotlib.pyplot as plt

    fig = viz.plot_plan(problem, short_path, frames=3, joints_panel=True, title="t")
    try:
        ax3d, axj = fig.axes[:2]
        assert ax3d.name == "3d"
        assert len(axj.get_lines()) >= 7  # one line per joint
        # the robot and the (cut) obstacles are in one polygon collection
        assert len(ax3d.collections) >= 2
    finally:
        plt.close(fig)
    fig = viz.plot_plan(problem, problem.start, joints_panel=False)  # a single configuration
    plt.close(fig)


def test_cli_reference_path_png(tmp_path, capsys):
    out = tmp_path / "ref.png"
    assert viz.main(["--set", "box", "--index", "1", "--reference", "--frames", "2", "--png", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert "wrote" in capsys.readouterr().out


def test_frame_camera_looks_at_the_arm(short_path):
    eye, target = viz.frame_camera(short_path)
    pts = viz.skeleton(short_path).reshape(-1, 3)
    np.testing.assert_allclose(target, (pts.min(0) + pts.max(0)) / 2)
    assert 1.5 <= np.linalg.norm(eye - target) <= 3.0
    assert eye[2] > target[2]  # from above (30 degrees by default)
    np.testing.assert_allclose(np.degrees(np.arcsin((eye - target)[2] / np.linalg.norm(eye - target))), 30.0)
    # a single configuration: still a valid camera (distance clipped to 1.5 m)
    eye1, target1 = viz.frame_camera(short_path[0], elevation_deg=10.0)
    assert np.isclose(np.linalg.norm(eye1 - target1), 1.5)


def test_replay_plan_bad_color_or_camera(problem, short_path):
    with pytest.raises(ValueError, match="robot_color must be RGB or RGBA"):
        viz.replay_plan(problem, short_path, robot_color=(1.0, 0.5, 2.0))
    with pytest.raises(ValueError, match=r"camera must be \(position, target\)"):
        viz.replay_plan(problem, short_path, camera=(1.0, 2.0))
    with pytest.raises(ValueError, match="distinct"):
        viz.replay_plan(problem, short_path, camera=((0.4, 0, 0.4), (0.4, 0, 0.4)))


def test_replay_plan_headless(problem, short_path):
    from pydrake.geometry import Rgba

    from cdflow_drake.robot import build_panda

    try:
        meshcat = viz.start_meshcat()
    except Exception as exc:  # no free port / sockets not allowed
        pytest.skip(f"Meshcat could not start: {type(exc).__name__}: {exc}")
    system = build_panda(problem.obstacles, finger_opening=float(problem.start_fingers[0]))
    color = (0.1, 0.6, 0.3)
    replay = viz.replay_plan(problem, short_path, meshcat, system=system, speed=2.0, fps=10, robot_color=color)
    # the colour is the robot's ("phong", "diffuse"), what MeshcatVisualizer puts in each mesh's material;
    # the obstacles have none (MeshcatVisualizer's grey default)
    inspector = system.scene_graph.model_inspector()
    for gid in system.robot_geometries:
        assert inspector.GetProximityProperties(gid).GetProperty("phong", "diffuse") == Rgba(*color, 1.0)
    for gid in system.obstacle_geometries:
        assert not inspector.GetProximityProperties(gid).HasProperty("phong", "diffuse")
    assert replay.url.startswith("http://localhost:")
    assert replay.times.shape == (len(short_path),) and replay.times[0] == 0.0
    np.testing.assert_allclose(replay.duration_s, replay.times[-1])
    assert replay.n_frames == int(np.ceil(replay.duration_s * 10)) + 1
    assert meshcat.HasPath("cdflow/scene/panda/panda_link3")
    assert meshcat.HasPath("cdflow/trace") and meshcat.HasPath("cdflow/markers/goal")
    assert len(meshcat.StaticHtml()) > 10_000  # the scene, with the recorded animation
    with urllib.request.urlopen(replay.url, timeout=10) as resp:
        assert resp.status == 200
    # a second replay into the same server replaces the first
    viz.replay_plan(problem, short_path[:2], meshcat, show_trace=False)
    assert not meshcat.HasPath("cdflow/trace")


def test_replay_plan_plays_a_timed_trajectory_in_real_time(problem, short_path):
    from cdflow_drake.robot import build_panda
    from cdflow_drake.timing import time_parameterize

    try:
        meshcat = viz.start_meshcat()
    except Exception as exc:  # no free port / sockets not allowed
        pytest.skip(f"Meshcat could not start: {type(exc).__name__}: {exc}")
    timed = time_parameterize(short_path)  # a straight line: the closed-form rest-to-rest profile
    system = build_panda(problem.obstacles, finger_opening=float(problem.start_fingers[0]))
    replay = viz.replay_plan(problem, timed, meshcat, system=system, fps=20)
    assert replay.timed
    np.testing.assert_allclose(replay.duration_s, timed.duration_s)  # real time: the trajectory's own duration
    assert replay.n_frames == int(np.ceil(timed.duration_s * 20)) + 1
    np.testing.assert_allclose(np.diff(replay.times), timed.duration_s / (replay.n_frames - 1))
    replay2 = viz.replay_plan(problem, timed.trajectory, meshcat, fps=20)  # the Drake trajectory itself
    np.testing.assert_allclose(replay2.duration_s, timed.duration_s)
