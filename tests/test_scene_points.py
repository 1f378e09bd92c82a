"""Surface points of a scene: the lattice's covering radius, its count, and the random sampler's holes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from cdflow_drake.scene import (
    SAMPLING_METHODS,
    covering_radius,
    lattice_points,
    lattice_spacing,
    obstacle_trimesh,
    sample_surface_points,
)


def _surface(problem) -> trimesh.Trimesh:
    return trimesh.util.concatenate([obstacle_trimesh(o) for o in problem.obstacles])


def _holes(points: np.ndarray, mesh: trimesh.Trimesh, n: int = 100_000) -> np.ndarray:
    """Distance (m) from n random surface points to the nearest sample."""
    test, _ = trimesh.sample.sample_surface(mesh, n, seed=1)
    return cKDTree(points).query(test)[0]


@pytest.mark.parametrize("density", [300.0, 1500.0])
def test_lattice_covers_the_surface_within_the_bound(box_problem, density):
    points = sample_surface_points(box_problem, density=density)
    bound = covering_radius(lattice_spacing(density))
    holes = _holes(points, _surface(box_problem))
    assert holes.max() <= bound + 1e-9
    assert holes.max() > 0.5 * lattice_spacing(density)  # the bound is not vacuous


def test_lattice_has_smaller_holes_than_random_at_a_similar_count(box_problem):
    lat = sample_surface_points(box_problem, density=1500)
    rnd = sample_surface_points(box_problem, density=1500, method="random", seed=0)
    area = _surface(box_problem).area
    assert 0.9 * 1500 * area < len(lat) < 1.5 * 1500 * area  # near the asked density on MBM's large faces
    mesh = _surface(box_problem)
    assert _holes(lat, mesh).max() < 0.5 * _holes(rnd, mesh).max()


def test_lattice_is_deterministic_and_random_is_seeded(box_problem):
    a = sample_surface_points(box_problem, density=200, seed=0)
    np.testing.assert_array_equal(a, sample_surface_points(box_problem, density=200, seed=5))
    r0 = sample_surface_points(box_problem, density=200, method="random", seed=0)
    np.testing.assert_array_equal(r0, sample_surface_points(box_problem, density=200, method="random", seed=0))
    assert not np.array_equal(r0, sample_surface_points(box_problem, density=200, method="random", seed=1))


def test_lattice_points_of_one_triangle():
    tri = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.5, 0.0]]])
    pts = lattice_points(tri, 0.25)
    assert {tuple(p) for p in tri[0]} <= {tuple(p) for p in pts}  # the corners are kept
    assert len(np.unique(np.round(pts, 9), axis=0)) == len(pts)  # no duplicates
    test = np.random.default_rng(0).dirichlet(np.ones(3), 20_000) @ tri[0]
    assert cKDTree(pts).query(test)[0].max() <= covering_radius(0.25)
    skinny = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.001, 0.0]]])
    assert len(lattice_points(skinny, 0.1)) <= 2 * 11 + 1  # a sliver gets one row, not a 10 x 10 grid


def test_unknown_sampling_method_lists_the_valid_ones(box_problem):
    with pytest.raises(ValueError, match="valid: " + ", ".join(SAMPLING_METHODS)):
        sample_surface_points(box_problem, density=100, method="poisson")
