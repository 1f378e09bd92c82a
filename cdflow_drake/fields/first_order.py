"""``cdf-first-order``: the configuration-space distance to first order, from Drake's exact geometry (a reference).

Near contact the CDF of a robot-obstacle pair is ``c = s / |grad_q s| + O(c^2)`` (``s`` the pair's signed distance,
m; ``grad_q s`` its joint-space gradient, m/rad; ``docs/design.md``, "What limits a learned field's accuracy"). This
field takes that value for every robot-obstacle pair Drake reports within ``max_distance``, keeps the smallest per
link group (the learned fields' groups: panda_link1..panda_link6, then link7 + hand + fingers) and overall, and
gives the unit direction ``grad_q s / |grad_q s|`` as the gradient: the CDF's own to first order.

It is what a learned field that made no error near contact would give a planner's rows (where the rows are active,
within a step of the margin), so a Table II row of it bounds what field accuracy alone can add to a planner. It is
not a CDF far from contact (no minimisation over the zero set: ``benchmarks.button_exact`` does that) and not a
smooth function: its gradient is the first-order one, not the derivative of ``s / |grad s|`` (which adds a
curvature term proportional to ``s``; the two agree at contact). Pairs farther than ``max_distance`` and groups
with none read ``FAR`` rad with a zero gradient (the null field's value).
"""

from __future__ import annotations

import numpy as np

from ..oracle import DrakeOracle
from ..scene import require_geometry
from .base import FieldResult, Scene, SceneField
from .null import NULL_VALUE

FAR = NULL_VALUE
"""rad: the value of a link group with no obstacle within ``max_distance``."""
N_GROUPS = 7
GROUP_OF_BODY = {f"panda_link{k}": k - 1 for k in range(1, 7)}
"""Bodies of groups 0-5; every other moving body (link7, hand, fingers) is group 6; panda_link0 never moves."""


class FirstOrderCdfField(SceneField):
    """``min`` over robot-obstacle pairs of ``s / |grad_q s|`` (rad), per link group and overall.

    Args:
        scene: needs ``obstacles`` (``Scene.from_problem(problem)``).
        max_distance: pairs farther than this (m) are not queried.
        finger_opening: m per finger (MBM's 0.065 by default, as ``DrakeOracle``).
    """

    name = "cdf-first-order"
    units = "rad"
    has_per_link = True

    def __init__(self, scene: Scene, max_distance: float = 0.3) -> None:
        super().__init__(scene)
        require_geometry(scene, f"field {self.name!r}")
        if not max_distance > 0:
            raise ValueError(f"max_distance must be > 0 m, got {max_distance}")
        self.oracle = DrakeOracle(scene.obstacles)
        self.max_distance = float(max_distance)

    def _groups_at(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(7,) per-group values (rad, at most ``FAR``) and (7, 7) unit gradients at one (7,) configuration."""
        vals = np.full(N_GROUPS, FAR)
        grads = np.zeros((N_GROUPS, 7))
        d, g, bodies = self.oracle.scene_pairs(q, self.max_distance)
        k = np.array([-1 if b == "panda_link0" else GROUP_OF_BODY.get(b, N_GROUPS - 1) for b in bodies], dtype=int)
        n = np.linalg.norm(g, axis=1)
        ok = (k >= 0) & (n > 1e-9)
        c, k, u = d[ok] / n[ok], k[ok], g[ok] / n[ok, None]
        order = np.lexsort((c, k))  # by group, then value: the first of each group is its minimum
        first = order[np.r_[True, k[order][1:] != k[order][:-1]]] if len(order) else order
        near = first[c[first] < FAR]
        vals[k[near]], grads[k[near]] = c[near], u[near]
        return vals, grads

    def _evaluate_links(self, q: np.ndarray) -> FieldResult:
        V = np.empty((len(q), N_GROUPS))
        G = np.empty((len(q), N_GROUPS, 7))
        for i, qi in enumerate(q):
            V[i], G[i] = self._groups_at(qi)
        j = V.argmin(axis=1)
        rows = np.arange(len(q))
        return FieldResult(V[rows, j], G[rows, j], links=V, link_grads=G)

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        if per_point:
            raise ValueError(f"field {self.name!r} has no per-point values (it uses the obstacle geometry)")
        r = self._evaluate_links(q)
        return FieldResult(r.value, r.grad)
