"""research.tools.scene_points: the holes of a scene's surface points, measured (lattice against random)."""

from __future__ import annotations

import pytest

from cdflow_drake.scene import covering_radius, lattice_spacing
from research.tools.scene_points import measure_holes


def test_scene_points_tool_measures_holes(box_problem):
    lat = measure_holes(box_problem, 300, "lattice", probes=20_000)
    rnd = measure_holes(box_problem, 300, "random", probes=20_000)
    assert lat["max_m"] <= covering_radius(lattice_spacing(300)) < rnd["max_m"]
    assert lat["points"] > 0 and lat["area_m2"] == pytest.approx(rnd["area_m2"])
