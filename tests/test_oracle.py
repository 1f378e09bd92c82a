"""Drake ground truth on real geometry: hand-computed distances, gradients, collisions, path checks."""

from __future__ import annotations

import numpy as np
import pytest

from cdflow_drake.limits import DATASHEET, MBM, get_limits
from cdflow_drake.oracle import DrakeOracle, densify
from motionbenchmaker_data import Box, Pose, Sphere

HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
IDENT = np.array([0.0, 0.0, 0.0, 1.0])


def test_robot_has_arm_joints_and_filters():
    o = DrakeOracle(())
    plant = o.system.plant
    assert plant.num_positions() == 7
    assert len(o.system.robot_geometries) == 11  # link0-7, hand, two fingers
    assert not o.in_collision(HOME)[0]
    # the SRDF filters link5-link7 (about 2 cm apart everywhere): no self-collision at any sampled q near home
    rng = np.random.default_rng(0)
    qs = HOME + 0.2 * rng.standard_normal((20, 7))
    assert not o.in_collision(DATASHEET.clip(qs)).any()


def test_floor_distance_matches_hand_computation():
    """A slab whose top face is 0.1 m below the base, arm straight up (q = 0).

    panda_link0 is welded to the world, so Drake filters it against anchored obstacles (it never moves, and
    MBM scenes never touch it). The lowest moving point is then link1's bottom: 0.333 m (joint 1 height) plus
    the lowest vertex of link1.stl (-0.192 m), whatever joint 1's angle.
    """
    import trimesh

    from cdflow_drake.assets import panda_description_dir

    link1_min_z = trimesh.load(panda_description_dir() / "meshes/collision/link1.stl").bounds[0, 2]
    floor = Box("floor", Pose(np.array([0.0, 0.0, -0.6]), IDENT), np.array([3.0, 3.0, 1.0]))
    o = DrakeOracle([floor])
    for q1 in (0.0, 1.0):
        q = np.zeros(7)
        q[0] = q1
        r = o.min_distance(q)
        assert r.distance[0] == pytest.approx(0.1 + 0.333 + link1_min_z, abs=5e-6)  # GJK tolerance
        assert r.robot_body == ["panda_link1"] and r.other == ["floor"]
        np.testing.assert_allclose(r.grad[0], 0.0, atol=1e-6)  # rotating joint 1 keeps the bottom height


def test_sphere_distance_matches_point_distance_minus_radius():
    c, radius = np.array([0.55, 0.1, 0.45]), 0.05
    o = DrakeOracle([Sphere("ball", Pose(c, IDENT), radius)])
    d_point = DrakeOracle(()).point_distances(HOME, c[None])[0, 0]
    assert o.min_distance(HOME).distance[0] == pytest.approx(d_point - radius, abs=1e-6)


def test_gradient_matches_finite_differences(box_problem, box_oracle):
    rng = np.random.default_rng(1)
    for q in [box_problem.start, box_problem.start + 0.1 * rng.standard_normal(7)]:
        r = box_oracle.min_distance(q)
        h = 1e-6
        fd = np.array(
            [
                (box_oracle.min_distance(q + h * e).distance[0] - box_oracle.min_distance(q - h * e).distance[0])
                / (2 * h)
                for e in np.eye(7)
            ]
        )
        np.testing.assert_allclose(r.grad[0], fd, atol=1e-5)


def test_collision_when_sphere_at_hand():
    o0 = DrakeOracle(())
    ctx = o0.system.create_context()
    o0.system.set_q(ctx, HOME)
    plant = o0.system.plant
    p_hand = plant.GetBodyByName("panda_hand").EvalPoseInWorld(o0.system.plant_context(ctx)).translation()
    o = DrakeOracle([Sphere("ball", Pose(p_hand, IDENT), 0.03)])
    assert o.in_collision(HOME)[0]
    assert o.min_distance(HOME).distance[0] < 0


def test_batched_queries_shapes(box_problem, box_oracle):
    qs = np.stack([box_problem.start, box_problem.goal, HOME])
    r = box_oracle.min_distance(qs)
    assert r.distance.shape == (3,) and r.grad.shape == (3, 7) and r.p_robot.shape == (3, 3)
    assert box_oracle.in_collision(qs).shape == (3,)
    pts = np.array([[0.5, 0.0, 0.5], [0.3, 0.2, 0.1]])
    assert box_oracle.point_distances(qs, pts).shape == (3, 2)


def test_densify_respects_step():
    path = np.stack([np.zeros(7), np.full(7, 0.1), np.full(7, 0.1)])
    dense, owner = densify(path, 0.01)
    assert np.abs(np.diff(dense, axis=0)).max() <= 0.01 + 1e-12
    np.testing.assert_allclose(dense[0], path[0])
    np.testing.assert_allclose(dense[-1], path[-1])
    assert owner[0] == 0 and owner[-1] == 2


def test_path_check_finds_first_collision(box_problem, box_oracle):
    ok = box_oracle.check_path(box_problem.path)
    assert ok.free and ok.first_collision is None and ok.min_clearance > 0 and ok.n_checked > 100
    # through the box's base plate: from the start straight down to a configuration below the table
    bad_goal = box_problem.start.copy()
    bad_goal[1] = 1.7
    bad = box_oracle.check_path(np.stack([box_problem.start, box_problem.start, bad_goal]))
    assert not bad.free and bad.first_collision == 1 and bad.min_clearance <= 0
    assert box_oracle.in_collision(bad.first_collision_q)[0]


def test_bad_input_errors(box_oracle):
    with pytest.raises(ValueError, match="shape"):
        box_oracle.min_distance(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        box_oracle.in_collision(np.full(7, np.nan))
    with pytest.raises(ValueError, match="points must have shape"):
        box_oracle.point_distances(HOME, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="valid: datasheet, mbm"):
        get_limits("moveit")


def test_mbm_limits_contain_every_start_and_goal():
    import motionbenchmaker_data as mbm

    qs = np.array([q for s in mbm.list_sets() for p in mbm.iter_problems(s) for q in (p.start, p.goal)])
    assert MBM.contains(qs).all()
    assert (~DATASHEET.contains(qs)).sum() == 3  # table_pick 31/49 and table_under_pick 3 goals: joint 4


def test_pair_distances_are_every_close_pair(box_problem, box_oracle):
    q = np.asarray(box_problem.goal)
    d, g = box_oracle.pair_distances(q, 0.2)
    assert d.ndim == 1 and g.shape == (len(d), 7) and len(d) >= 2
    assert np.all(np.diff(d) >= 0) and np.all(d < 0.2)
    best = box_oracle.min_distance(q, max_distance=0.2, include_self=True)
    assert d[0] == pytest.approx(best.distance[0], abs=1e-12)
    np.testing.assert_allclose(g[0], best.grad[0], atol=1e-12)
    # the closest pair's gradient against central differences of the minimum distance
    eps = 1e-6
    fd = np.array(
        [
            (
                box_oracle.min_distance(q + eps * e, 0.2, include_self=True).distance[0]
                - box_oracle.min_distance(q - eps * e, 0.2, include_self=True).distance[0]
            )
            / (2 * eps)
            for e in np.eye(7)
        ]
    )
    np.testing.assert_allclose(g[0], fd, atol=1e-5)
    assert len(box_oracle.pair_distances(q, 0.2, include_self=False)[0]) <= len(d)
    with pytest.raises(ValueError, match="one configuration"):
        box_oracle.pair_distances(np.stack([q, q]), 0.2)


def test_scene_pairs_are_the_robot_scene_pairs_with_their_bodies(box_problem, box_oracle):
    q = np.asarray(box_problem.goal)
    d, g, bodies = box_oracle.scene_pairs(q, 0.2)
    d_ref, g_ref = box_oracle.pair_distances(q, 0.2, include_self=False)
    np.testing.assert_allclose(d, d_ref, atol=0)
    np.testing.assert_allclose(g, g_ref, atol=1e-12)
    assert len(bodies) == len(d) >= 2 and all(b.startswith("panda_") for b in bodies)
    best = box_oracle.min_distance(q, max_distance=0.2)
    assert bodies[0] == best.robot_body[0]
    with pytest.raises(ValueError, match="one configuration"):
        box_oracle.scene_pairs(np.stack([q, q]), 0.2)
