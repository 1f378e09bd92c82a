"""The null field ``none``: C(q) = 1 rad everywhere, zero gradient (no collision information at all).

Beside the learned fields in every benchmark table it shows what a planner achieves without a field: under
the ``paper`` preset (the field is the only collision constraint) it is the floor a field must beat, under the
``robust`` preset it shows how much of the success is the Drake safety filter's.
"""

from __future__ import annotations

import numpy as np

from .base import FieldResult, Scene, SceneField

NULL_VALUE = 1.0  # rad: well above every planner margin, so the constraint is never active


class NullField(SceneField):
    """``C(q) = value`` and ``dC/dq = 0`` for every configuration (rad units, like the CDF fields)."""

    name = "none"

    def __init__(self, scene: Scene | None = None, value: float = NULL_VALUE) -> None:
        super().__init__(scene or Scene())
        self.value = float(value)

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        B = len(q)
        M = len(self.scene.points)
        return FieldResult(np.full(B, self.value), np.zeros((B, 7)), np.full((B, M), self.value) if per_point else None)
