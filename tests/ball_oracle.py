"""A C-space stand-in for ``DrakeOracle`` shared by the safety-filter tests (not a test module)."""

from __future__ import annotations

import numpy as np

from cdflow_drake.planners import FieldOracle


class BallOracle(FieldOracle):
    """Collision = inside a joint-space ball (a C-space obstacle placed between chosen samples)."""

    def in_collision(self, q):
        return self.field.evaluate(np.atleast_2d(q)).value <= 0

    def min_distance(self, q, **_):
        return self.field.evaluate(np.atleast_2d(q))
