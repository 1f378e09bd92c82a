"""Pictures and replays of plans: a matplotlib 3-D picture of a scene with its plan, and a Meshcat animation.

``plot_plan`` / ``save_plan_png`` draw an MBM scene's obstacles (boxes, cylinders, spheres, meshes) and the
robot along a joint path: the robot's collision hulls (posed by ``TorchPanda`` forward kinematics, the torch
mirror of the Drake plant) at a few frames, the skeleton (joint origins) at every waypoint, the end-effector
trace, and optionally the joint angles along the path. Everything goes into one ``Poly3DCollection`` so that
matplotlib's painter's sort orders robot and obstacle faces together.

``replay_plan`` animates the path in Drake's Meshcat: the Panda diagram (``build_panda``, the oracle's
geometry) gets a ``MeshcatVisualizer`` on the proximity (collision) geometry, the path is published as a
recording (play it with the Animation controls in the browser), and the end-effector trace is drawn as a line.
A time-parameterised plan (``PlanResult.trajectory``: within the Panda's datasheet velocity and acceleration
limits) is recorded at its own times, so the animation plays in real time; the command line replays that one.
The robot's colour is the ("phong", "diffuse") property of its geometries, which the visualizer puts into
each mesh's material (a Meshcat "color" property on the link paths does not survive a browser connecting
later: Meshcat replays a node's properties before its children's objects). The camera looks at the arm's
reach along the path (``frame_camera``). Meshcat serves on localhost only.

Command line (plans a problem, then writes a PNG and/or starts a replay)::

    python -m cdflow_drake.viz --set table_pick --index 4 --field sdf --solver osqp --png docs/plan_table_pick.png
    python -m cdflow_drake.viz --set box --index 1 --meshcat          # prints the URL, keeps serving (real time)
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from motionbenchmaker_data import Box, Cylinder, MeshObstacle, Sphere

TCP_OFFSET = 0.1034  # m along panda_hand's z axis: the point between the fingertips
ROBOT_COLORS = {"start": (0.25, 0.45, 0.85), "goal": (0.90, 0.45, 0.10), "mid": (0.45, 0.45, 0.50)}
OBSTACLE_COLOR = (0.72, 0.62, 0.48)
CAMERA_FOV_DEG = 50.0  # vertical field of view of the Meshcat replay's camera (Meshcat's own default: 75)
_LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


# ------------------------------------------------------------------------------------------- geometry
@lru_cache(maxsize=1)
def _torch_panda():
    import torch

    from .torch_robot import TorchPanda

    return TorchPanda(dtype=torch.float64)


def _as_path(path) -> np.ndarray:
    arr = np.asarray(path, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 7 or len(arr) == 0:
        raise ValueError(f"path must have shape (K, 7) with K >= 1 (rad), got {np.shape(path)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("path contains NaN or inf")
    return arr


def obstacle_polygons(obstacles: Sequence, cylinder_sections: int = 24) -> list[np.ndarray]:
    """World-frame polygons ((n_i, 3) arrays) of MBM obstacles: box faces as quads, cylinders as side quads and
    caps, spheres and meshes as triangles."""
    import trimesh

    polys: list[np.ndarray] = []
    for ob in obstacles:
        T = ob.pose.matrix()
        R, t = T[:3, :3], T[:3, 3]
        if isinstance(ob, Box):
            h = np.asarray(ob.size, dtype=np.float64) / 2
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
            W = corners @ R.T + t
            for face in ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)):
                polys.append(W[list(face)])
        elif isinstance(ob, Cylinder):
            a = np.linspace(0, 2 * np.pi, cylinder_sections, endpoint=False)
            ring = np.stack([ob.radius * np.cos(a), ob.radius * np.sin(a), np.zeros_like(a)], axis=1)
            half = np.array([0.0, 0.0, ob.height / 2])
            lo = (ring - half) @ R.T + t
            hi = (ring + half) @ R.T + t
            for i in range(cylinder_sections):
                j = (i + 1) % cylinder_sections
                polys.append(np.array([lo[i], lo[j], hi[j], hi[i]]))
            polys.append(lo[::-1].copy())
            polys.append(hi.copy())
        elif isinstance(ob, Sphere):
            m = trimesh.creation.icosphere(subdivisions=2, radius=ob.radius)
            polys.extend(list(np.asarray(m.vertices)[m.faces] @ R.T + t))
        elif isinstance(ob, MeshObstacle):
            V = ob.world_vertices()
            polys.extend(list(V[np.asarray(ob.triangles)]))
        else:
            raise TypeError(f"unsupported obstacle type {type(ob).__name__}")
    return polys


def robot_triangles(q: np.ndarray, geometry: str = "hull") -> list[np.ndarray]:
    """World-frame triangles of the robot's collision geometry at one configuration: a list of (F_l, 3, 3)."""
    import torch

    tp = _torch_panda()
    q = _as_path(q)[0]
    with torch.no_grad():
        X = tp.fk(torch.as_tensor(q[None])).numpy()[0]  # (L, 4, 4)
    geos = tp.hulls if geometry == "hull" else tp.meshes
    out = []
    for Xl, g in zip(X, geos):
        V = g.vertices @ Xl[:3, :3].T + Xl[:3, 3]
        out.append(V[g.faces])
    return out


def skeleton(path) -> np.ndarray:
    """(K, 10, 3) polyline of the arm at each waypoint: base, the 7 joint origins, the hand and the TCP."""
    import torch

    tp = _torch_panda()
    P = _as_path(path)
    with torch.no_grad():
        qt = torch.as_tensor(P)
        origins, _ = tp.joint_axes(qt)  # (K, 7, 3)
        X = tp.fk(qt)  # (K, L, 4, 4)
    hand = tp.link_names.index("panda_hand")
    Xh = X[:, hand].numpy()
    tcp = Xh[:, :3, 3] + TCP_OFFSET * Xh[:, :3, 2]
    base = np.zeros((len(P), 1, 3))
    return np.concatenate([base, origins.numpy(), Xh[:, None, :3, 3], tcp[:, None]], axis=1)


def _shade(polys: Sequence[np.ndarray], rgb, alpha: float) -> np.ndarray:
    """(n, 4) RGBA per polygon, Lambert-shaded by a fixed light (two-sided)."""
    cols = np.empty((len(polys), 4))
    base = np.asarray(rgb, dtype=np.float64)
    for i, P in enumerate(polys):
        n = np.cross(P[1] - P[0], P[2] - P[0])
        nn = np.linalg.norm(n)
        lam = abs(n @ _LIGHT) / nn if nn > 0 else 0.5
        cols[i, :3] = np.clip(base * (0.45 + 0.55 * lam), 0, 1)
        cols[i, 3] = alpha
    return cols


def clip_polygon(P: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray | None:
    """A planar polygon (n, 3) clipped to the convex region ``normals @ x <= offsets`` (Sutherland-Hodgman);
    None if nothing is left."""
    poly = np.asarray(P, dtype=np.float64)
    for nrm, off in zip(normals, offsets):
        d = off - poly @ nrm  # >= 0 inside
        if np.all(d >= 0):
            continue
        if np.all(d < 0):
            return None
        out = []
        for i in range(len(poly)):
            j = (i + 1) % len(poly)
            if d[i] >= 0:
                out.append(poly[i])
            if (d[i] >= 0) != (d[j] >= 0):
                out.append(poly[i] + d[i] / (d[i] - d[j]) * (poly[j] - poly[i]))
        poly = np.array(out)
        if len(poly) < 3:
            return None
    return poly


def _clip_region(center_xy: np.ndarray, radius: float, z_lo: float, z_hi: float, sides: int = 32):
    """Half-spaces of a vertical prism with a regular ``sides``-gon section (circumscribing the circle)."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    n = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    off = radius + n[:, :2] @ center_xy
    n = np.vstack([n, [[0, 0, 1], [0, 0, -1]]])
    return n, np.concatenate([off, [z_hi, -z_lo]])


def _frame_indices(n: int, frames: int) -> list[int]:
    if n == 1:
        return [0]
    frames = max(2, min(frames, n))
    return sorted(set(np.linspace(0, n - 1, frames).round().astype(int).tolist()))


# ------------------------------------------------------------------------------------------- matplotlib
def _require_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:
        raise ImportError(f"the plan pictures need matplotlib: pip install -e '.[notebooks]' ({exc})") from None


def plot_plan(
    problem,
    path,
    *,
    frames: int = 4,
    fig=None,
    title: str | None = None,
    joints_panel: bool = True,
    elev: float = 35.0,
    azim: float | None = None,
    crop: float = 0.3,
    obstacle_alpha: float = 0.35,
    robot_alpha: tuple[float, float, float] = (0.75, 0.18, 0.9),
    labels: tuple[str, str] = ("start", "end of path"),
    show_goal: bool = True,
):
    """A matplotlib figure of ``problem``'s scene and the robot along ``path``.

    Args:
        problem: an MBM ``Problem`` (its obstacles, start and goal are drawn).
        path: (K, 7) joint path, rad (e.g. ``PlanResult.path``).
        frames: robot poses drawn as collision hulls (start and end included): start blue, end orange,
            intermediate ones grey and translucent. The skeleton is drawn at every waypoint.
        fig: an existing figure to draw into (default: a new one).
        title: figure title (default: the problem's name and the path length).
        joints_panel: add a second axes with the joint angles along the path (goal as dashed marks).
        elev, azim: camera; ``azim=None`` looks from behind the robot, 5 degrees to the side of the mean
            horizontal direction of the end-effector trace.
        crop: obstacles are cut away outside a vertical prism around the robot's poses, this much (m) wider
            than the robot; the axes cover that prism.
        obstacle_alpha: opacity of obstacle faces.
        robot_alpha: opacity of the (start, intermediate, end) robot poses.
        labels: legend names of the first and last configuration.
        show_goal: mark the end-effector position at ``problem.goal`` (black cross).

    Returns:
        The ``matplotlib.figure.Figure``.
    """
    _require_matplotlib()
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    P = _as_path(path)
    if fig is None:
        fig = plt.figure(figsize=(11, 5.6) if joints_panel else (7, 6), dpi=100)
    if joints_panel:
        gs = fig.add_gridspec(1, 2, width_ratios=(1.6, 1.0), wspace=0.22)
        ax = fig.add_subplot(gs[0], projection="3d")
        axj = fig.add_subplot(gs[1])
    else:
        ax = fig.add_subplot(111, projection="3d")
        axj = None

    idx = _frame_indices(len(P), frames)
    robot_polys: list[np.ndarray] = []
    robot_cols: list[np.ndarray] = []
    for n, k in enumerate(idx):
        if n == len(idx) - 1 and len(idx) > 1:
            rgb, a = ROBOT_COLORS["goal"], robot_alpha[2]
        elif n == 0:
            rgb, a = ROBOT_COLORS["start"], robot_alpha[0]
        else:
            rgb, a = ROBOT_COLORS["mid"], robot_alpha[1]
        tris = [t for link in robot_triangles(P[k]) for t in link]
        robot_polys.extend(tris)
        robot_cols.append(_shade(tris, rgb, a))
    rv = np.concatenate(robot_polys).reshape(-1, 3)
    lo, hi = rv.min(0), rv.max(0)
    center = (lo[:2] + hi[:2]) / 2
    radius = float(np.linalg.norm(rv[:, :2] - center, axis=1).max()) + crop
    z_lo, z_hi = min(lo[2], 0.0) - 0.05, hi[2] + 0.05
    obs = obstacle_polygons(problem.obstacles)
    if obs:  # obstacles above the robot's box, up to ``crop``
        ov = np.concatenate(obs)
        near = ov[np.linalg.norm(ov[:, :2] - center, axis=1) <= radius]
        if len(near):
            z_hi = max(z_hi, min(near[:, 2].max(), hi[2] + crop))
    keep = [c for c in (clip_polygon(p, *_clip_region(center, radius, z_lo, z_hi)) for p in obs) if c is not None]
    lo = np.array([center[0] - radius, center[1] - radius, z_lo])
    hi = np.array([center[0] + radius, center[1] + radius, z_hi])
    ocols = _shade(keep, OBSTACLE_COLOR, obstacle_alpha) if keep else np.zeros((0, 4))
    polys = keep + robot_polys
    cols = np.concatenate([ocols, *robot_cols])
    ecols = np.concatenate(
        [np.tile([0.25, 0.2, 0.15, min(1.0, obstacle_alpha + 0.25)], (len(keep), 1)), np.zeros((len(robot_polys), 4))]
    )
    # One (N, V, 3) array (shorter polygons repeat their last vertex): a single array for the projection.
    nv = max(len(p) for p in polys)
    polys = np.stack([p if len(p) == nv else np.vstack([p, np.repeat(p[-1:], nv - len(p), axis=0)]) for p in polys])
    pc = Poly3DCollection(polys, facecolors=cols, edgecolors=ecols, linewidths=0.3)
    ax.add_collection3d(pc)

    sk = skeleton(P)
    segs = np.concatenate([np.stack([s[:-1], s[1:]], axis=1) for s in sk[:: max(1, len(sk) // 40)]])
    ax.add_collection3d(Line3DCollection(segs, colors=[(0.2, 0.2, 0.2, 0.25)], linewidths=0.6))
    tcp = sk[:, -1]
    ax.plot(*tcp.T, color="crimson", lw=2.2, label="end-effector trace")
    ax.scatter(*tcp[0], color=ROBOT_COLORS["start"], s=30, depthshade=False, label=labels[0])
    ax.scatter(*tcp[-1], color=ROBOT_COLORS["goal"], s=30, depthshade=False, label=labels[1])
    if show_goal:
        goal_tcp = skeleton(problem.goal)[0, -1]
        ax.scatter(*goal_tcp, marker="x", color="k", s=50, depthshade=False, label="goal")

    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo), zoom=1.1)
    if azim is None:
        d = tcp[:, :2].mean(0)
        azim = float(np.degrees(np.arctan2(d[1], d[0]))) - 175.0
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.tick_params(labelsize=7)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.8)

    if axj is not None:
        s = np.arange(len(P))
        for j in range(7):
            line = axj.plot(s, P[:, j], lw=1.5, label=f"q{j + 1}")[0]
            axj.plot([s[-1]], [problem.goal[j]], marker="_", ms=14, mew=2, color=line.get_color())
        for k in idx:
            axj.axvline(k, color="0.8", lw=0.8, zorder=0)
        axj.set_xlabel("waypoint")
        axj.yaxis.tick_right()
        axj.yaxis.set_label_position("right")
        axj.set_ylabel("joint angle (rad)")
        axj.set_title("joints along the path (goal: bars at the end)", fontsize=9)
        axj.legend(ncol=4, fontsize=7, loc="best")
        axj.grid(alpha=0.3)
    if title is None:
        title = f"{problem.name}: {len(P)} waypoints, robot hulls at waypoints {idx}"
    fig.suptitle(title, fontsize=10)
    return fig


def save_plan_png(problem, path, out: str | Path, *, dpi: int = 100, **kwargs) -> Path:
    """``plot_plan`` saved as a PNG (``kwargs`` go to ``plot_plan``). Returns the path written."""
    _require_matplotlib()
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = plot_plan(problem, path, **kwargs)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


# ------------------------------------------------------------------------------------------- Meshcat
def start_meshcat(port: int | None = None):
    """A Drake ``Meshcat`` server on localhost (``port=None``: the first free port from 7000)."""
    from pydrake.geometry import Meshcat, MeshcatParams

    params = MeshcatParams()
    params.host = "localhost"
    params.port = port
    return Meshcat(params)


@dataclass
class Replay:
    """What ``replay_plan`` published.

    Attributes:
        meshcat: the ``Meshcat`` instance (keep it alive: the server stops with it).
        url: the browser address.
        duration_s: length of the recorded animation, seconds.
        n_frames: animation frames recorded.
        times: (K,) time of each waypoint in the animation, seconds (a timed trajectory: of each frame).
        timed: the animation plays a time-parameterised trajectory at its own times (real time).
    """

    meshcat: object
    url: str
    duration_s: float
    n_frames: int
    times: np.ndarray
    timed: bool = False


def waypoint_times(path, speed: float = 1.0) -> np.ndarray:
    """(K,) times (s) of the waypoints when the fastest joint moves at ``speed`` rad/s."""
    P = _as_path(path)
    if speed <= 0:
        raise ValueError("speed must be positive (rad/s)")
    step = np.abs(np.diff(P, axis=0)).max(axis=1) if len(P) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(step / speed)])


def frame_camera(path, *, elevation_deg: float = 30.0, azimuth_deg: float = -120.0) -> tuple[np.ndarray, np.ndarray]:
    """A camera (position, target), each (3,) in the world frame (m), that frames the arm along ``path``.

    The target is the centre of the box around the arm's skeleton (base, joints, hand, TCP) at every waypoint;
    the camera sits 2.2 times that box's half diagonal away (clipped to 1.5-3 m), ``elevation_deg`` above the
    horizontal, at ``azimuth_deg`` about the z axis measured from the direction of the mean end-effector
    position (the default -120: from the robot's right, a little behind it, looking across the arm).
    """
    sk = skeleton(path)  # (K, 10, 3)
    pts = sk.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    target = (lo + hi) / 2
    distance = float(np.clip(2.2 * np.linalg.norm(hi - lo) / 2, 1.5, 3.0))
    reach = sk[:, -1, :2].mean(0)
    az = np.arctan2(reach[1], reach[0]) + np.radians(azimuth_deg)
    el = np.radians(elevation_deg)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return target + distance * direction, target


def _rgba(color) -> tuple[float, float, float, float]:
    c = tuple(float(v) for v in np.ravel(np.asarray(color, dtype=np.float64)))
    if len(c) == 3:
        c = (*c, 1.0)
    if len(c) != 4 or not all(0.0 <= v <= 1.0 for v in c):
        raise ValueError(f"robot_color must be RGB or RGBA in [0, 1], e.g. (0.95, 0.55, 0.15, 1.0); got {color}")
    return c


def _camera_points(camera) -> tuple[np.ndarray, np.ndarray]:
    try:
        eye, target = (np.asarray(v, dtype=np.float64).reshape(3) for v in camera)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"camera must be (position, target), two (3,) points in metres, e.g. ((1.2, -1.2, 1.0), (0.4, 0, 0.4)); "
            f"got {camera!r}"
        ) from exc
    if not (np.all(np.isfinite(eye)) and np.all(np.isfinite(target))) or np.linalg.norm(eye - target) < 1e-6:
        raise ValueError(f"camera position and target must be finite and distinct points, got {camera!r}")
    return eye, target


def _paint_robot(system, rgba: tuple[float, float, float, float]) -> None:
    """Set ("phong", "diffuse") = ``rgba`` on the robot's proximity geometries in ``system``'s SceneGraph model
    (what ``MeshcatVisualizer`` reads for each geometry's material); the obstacles are left as they are."""
    from pydrake.geometry import ProximityProperties, Rgba, RoleAssign

    sg = system.scene_graph
    inspector = sg.model_inspector()
    source = system.plant.get_source_id()
    for gid in system.robot_geometries:
        props = ProximityProperties(inspector.GetProximityProperties(gid))
        if props.HasProperty("phong", "diffuse"):
            props.UpdateProperty("phong", "diffuse", Rgba(*rgba))
        else:
            props.AddProperty("phong", "diffuse", Rgba(*rgba))
        sg.AssignRole(source, gid, props, RoleAssign.kReplace)


def _trajectory_of(path):
    """The Drake trajectory of ``path`` when it is one (a ``timing.TimedPath`` or a Drake ``Trajectory``), else None."""
    traj = getattr(path, "trajectory", path)
    return traj if hasattr(traj, "vector_values") and hasattr(traj, "end_time") else None


def replay_plan(
    problem,
    path,
    meshcat=None,
    *,
    system=None,
    speed: float = 1.0,
    fps: float = 30.0,
    prefix: str = "cdflow",
    show_trace: bool = True,
    robot_color: tuple[float, float, float, float] = (0.95, 0.55, 0.15, 1.0),
    camera: tuple[Sequence[float], Sequence[float]] | None = None,
) -> Replay:
    """Show ``problem``'s scene in Meshcat and publish an animation of the robot along ``path``.

    Args:
        problem: an MBM ``Problem``.
        path: (K, 7) joint path, rad (played with the fastest joint at ``speed``), or a time-parameterised one: a
            ``timing.TimedPath`` (``PlanResult.trajectory``) or a Drake ``Trajectory`` of the 7 joints, played at
            its own times, in real time.
        meshcat: a ``Meshcat`` (default: ``start_meshcat()``, localhost).
        system: a ``PandaSystem`` of the scene not yet used in another diagram (default:
            ``build_panda(problem.obstacles, finger_opening=problem's)``, the geometry ``DrakeOracle`` uses).
            Its robot geometries get ``robot_color`` as their ("phong", "diffuse") proximity property.
        speed: the fastest joint's speed in the animation, rad/s (a (K, 7) path only).
        fps: animation frames per second (a (K, 7) path is interpolated linearly between waypoints; a trajectory
            is sampled at the frames' times).
        prefix: Meshcat path under which everything is drawn (deleted first).
        show_trace: draw the end-effector trace as a red line and start/goal markers.
        robot_color: RGB or RGBA (each in [0, 1]) of the robot's geometry; obstacles keep the grey default.
        camera: (camera position, target), world frame, m (default: ``frame_camera(path)``); the field of view
            is ``CAMERA_FOV_DEG``.

    Returns:
        ``Replay``; open ``replay.url`` and press "play" in the Animation panel.
    """
    from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams, Rgba, Role, Sphere
    from pydrake.math import RigidTransform
    from pydrake.systems.framework import DiagramBuilder

    from .robot import build_panda

    traj = _trajectory_of(path)
    if traj is not None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        t0, t1 = float(traj.start_time()), float(traj.end_time())
        n = max(2, int(np.ceil((t1 - t0) * fps)) + 1)
        t_timed = np.linspace(t0, t1, n)
        P = _as_path(np.asarray(traj.vector_values(t_timed)).T)
    else:
        P = _as_path(path)
    rgba = _rgba(robot_color)
    if camera is None:
        camera = frame_camera(P)
    eye, target = _camera_points(camera)
    if meshcat is None:
        meshcat = start_meshcat()
    if system is None:
        system = build_panda(problem.obstacles, finger_opening=float(problem.start_fingers[0]))
    _paint_robot(system, rgba)
    meshcat.Delete(prefix)
    builder = DiagramBuilder()
    robot = builder.AddSystem(system.diagram)
    params = MeshcatVisualizerParams()
    params.role = Role.kProximity
    params.prefix = f"{prefix}/scene"
    params.default_color = Rgba(0.75, 0.75, 0.75, 1.0)
    vis = MeshcatVisualizer.AddToBuilder(builder, robot.GetOutputPort("scene_graph_query"), meshcat, params)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant = system.plant
    plant_context = plant.GetMyContextFromRoot(context)

    if traj is not None:  # the trajectory's own times: real time
        t_frames = times = t_timed - t_timed[0]
        duration, Q = float(times[-1]), P
    else:
        times = waypoint_times(P, speed)
        duration = float(times[-1])
        n_frames = max(2, int(np.ceil(duration * fps)) + 1) if len(P) > 1 else 1
        t_frames = np.linspace(0.0, duration, n_frames) if len(P) > 1 else np.zeros(1)
        Q = np.stack([np.interp(t_frames, times, P[:, j]) for j in range(7)], axis=1) if len(P) > 1 else P

    plant.SetPositions(plant_context, system.model, P[0])
    diagram.ForcedPublish(context)  # loads the geometry
    meshcat.SetCameraPose(eye, target)
    meshcat.SetProperty("/Cameras/default/rotated/<object>", "fov", CAMERA_FOV_DEG)

    vis.StartRecording(set_transforms_while_recording=False)
    for t, q in zip(t_frames, Q):
        context.SetTime(float(t))
        plant.SetPositions(plant_context, system.model, q)
        diagram.ForcedPublish(context)
    vis.StopRecording()
    vis.PublishRecording()

    if show_trace:
        tcp = skeleton(P)[:, -1]
        meshcat.SetLine(f"{prefix}/trace", tcp.T.copy(), 3.0, Rgba(0.85, 0.1, 0.2, 1.0))
        goal_tcp = skeleton(problem.goal)[0, -1]
        for name, p, rgba in (("start", tcp[0], Rgba(0.25, 0.45, 0.85, 1)), ("goal", goal_tcp, Rgba(0.1, 0.1, 0.1, 1))):
            meshcat.SetObject(f"{prefix}/markers/{name}", Sphere(0.015), rgba)
            meshcat.SetTransform(f"{prefix}/markers/{name}", RigidTransform(p))
    return Replay(meshcat, meshcat.web_url(), duration, len(t_frames), times, traj is not None)


# ------------------------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m cdflow_drake.viz", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--set", default="table_pick", help="MBM set ('box' means box_panda); default table_pick")
    ap.add_argument("--index", type=int, default=4, help="problem number (default 4)")
    ap.add_argument("--field", default="sdf", help="field of the planner (default sdf)")
    ap.add_argument("--solver", default="osqp", help="solver (default osqp)")
    ap.add_argument("--planner", default="reactive", help="planner (default reactive)")
    ap.add_argument("--reference", action="store_true", help="show the dataset's reference path instead of planning")
    ap.add_argument("--png", type=Path, default=None, help="write the picture here")
    ap.add_argument("--frames", type=int, default=4, help="robot poses drawn in the picture (default 4)")
    ap.add_argument("--meshcat", action="store_true", help="replay in Meshcat and keep serving until Ctrl-C")
    ap.add_argument("--port", type=int, default=None, help="Meshcat port (default: first free from 7000)")
    ap.add_argument(
        "--untimed",
        action="store_true",
        help="replay the path with its fastest joint at 1 rad/s instead of the time-parameterised trajectory "
        "(the Panda's datasheet velocity and acceleration limits, in real time)",
    )
    args = ap.parse_args(argv)

    import motionbenchmaker_data as mbm

    set_name = args.set if args.set in mbm.list_sets() else f"{args.set}_panda"
    problem = mbm.load_problem(set_name, args.index)
    res = None
    if args.reference:
        if problem.path is None:
            ap.error(f"{problem.name} has no reference path")
        path, what = problem.path, "reference path"
    else:
        from .fields import Scene, make_field
        from .planners import plan

        res = plan(
            problem, make_field(args.field, Scene.from_problem(problem)), solver=args.solver, planner=args.planner
        )
        print(res)
        path, what = res.path, f"{args.planner}/{args.solver}/{args.field}: success={res.success}"
    if args.png:
        out = save_plan_png(
            problem, path, args.png, frames=args.frames, title=f"{problem.name}, {what} ({len(path)} waypoints)"
        )
        print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB)")
    if args.meshcat:
        shown = path
        if not args.untimed:
            from .limits import MBM
            from .oracle import DrakeOracle
            from .timing import time_parameterize

            oracle = DrakeOracle.for_problem(problem, limits=MBM)
            shown = time_parameterize(path, oracle=oracle) if res is None else res.trajectory(oracle)
            print(
                f"trajectory: {shown.duration_s:.2f} s, peak velocity {shown.peak_velocity:.2f} and acceleration "
                f"{shown.peak_acceleration:.2f} of the limits ({shown.method}, {shown.n_stops} stops)"
            )
        rep = replay_plan(problem, shown, start_meshcat(args.port))
        print(f"Meshcat: {rep.url} (animation {rep.duration_s:.1f} s; press play in 'Animation'); Ctrl-C to stop")
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
