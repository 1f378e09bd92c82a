"""Constraint rows of one step (mink's ``Limit`` pattern): each provider gives ``rows(q, ctx) -> (A, b)``,
the rows ``A u >= b`` (A (k, 7), b (k,)) on the velocity ``u`` (rad/s) of the step from ``q``.

The step is the objective plus the union of its providers' rows plus the velocity/joint-limit box
(``backends.StepProblem``). Providers here read the field: ``FieldRow`` (the linearised field row of the
group that holds the scene minimum), ``LinkRows`` (one row per other link group near the margin) and
``LookaheadRow`` (the field re-linearised at the tentative next configuration); the Drake exact-distance rows
are ``planners.safety.SafetyFilter``. Providers linearised at a tentative configuration ``qn = q + u dt``
have ``rows_at(qn, u, ctx)``: rows in the step's ``u``, linearised about ``u``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .backends.base import FieldRowValue

Rows = tuple[np.ndarray, np.ndarray]
"""(A (k, 7), b (k,)): the rows ``A u >= b``."""

N_LINK_ROWS = 6
"""Per-link rows besides the field row: one for each of the other link groups (7 groups)."""


def no_rows() -> Rows:
    """No rows: (0, 7) and (0,)."""
    return np.zeros((0, 7)), np.zeros(0)


def rows_from(pairs: list[tuple[np.ndarray, float]]) -> Rows:
    """Rows from a list of ``(a (7,), b)``."""
    if not pairs:
        return no_rows()
    return np.asarray([a for a, _ in pairs], dtype=np.float64), np.asarray([b for _, b in pairs], dtype=np.float64)


def stack_rows(*blocks: Rows) -> Rows:
    """The union of some providers' rows, in order."""
    blocks = tuple(blk for blk in blocks if len(blk[1]))
    if not blocks:
        return no_rows()
    return np.concatenate([blk[0] for blk in blocks]), np.concatenate([blk[1] for blk in blocks])


@dataclass
class StepContext:
    """What the providers of one step read.

    Attributes:
        dt: the step's time, s (rows are in ``u``; ``q_{k+1} = q + u dt``).
        lb, ub: the velocity box (7,), rad/s: what one step can reach.
        goal: the goal (7,), rad: margins shrink within ``relax_radius`` of it (None: never).
        relax_radius: rad.
        margin, floor: the field margin away from the goal and at it (field units).
        relax_fraction: a row whose ``b`` one step cannot reach asks for this fraction of the reachable
            increase (None: never relaxed).
        field: the field at the step's ``q`` (``read_field``), for the field's providers.
    """

    dt: float
    lb: np.ndarray
    ub: np.ndarray
    goal: np.ndarray | None = None
    relax_radius: float = 0.2
    margin: float = 0.0
    floor: float = 0.0
    relax_fraction: float | None = 0.9
    field: FieldSample | None = None

    def scale(self, q: np.ndarray) -> float:
        """``min(1, ||q - goal|| / relax_radius)``: 1 away from the goal, 0 at it."""
        if self.goal is None:
            return 1.0
        return min(1.0, float(np.linalg.norm(q - self.goal)) / self.relax_radius)

    def margin_at(self, q: np.ndarray) -> float:
        """The field value required at ``q``: ``s margin + (1 - s) floor``, ``s = scale(q)``."""
        s = self.scale(q)
        return s * self.margin + (1.0 - s) * self.floor

    def within_reach(self, need: float, grad: np.ndarray) -> tuple[float, int]:
        """``need`` (of the row ``dt grad . u >= need``) lowered to ``relax_fraction`` of what the box can reach,
        and 1 if so."""
        if self.relax_fraction is None:
            return need, 0
        reach = self.dt * float(np.sum(np.maximum(grad * self.lb, grad * self.ub)))
        if need > self.relax_fraction * reach:
            return self.relax_fraction * reach, 1
        return need, 0


class RowProvider(Protocol):
    def rows(self, q: np.ndarray, ctx: StepContext) -> Rows:
        """The rows ``A u >= b`` of the step from (7,) ``q``."""


@dataclass
class FieldSample:
    """The field at one configuration: per-group values (G,) and gradients (G, 7) (G = 1: the scene value)."""

    values: np.ndarray
    grads: np.ndarray

    @property
    def group(self) -> int:
        """The group holding the scene minimum."""
        return int(np.argmin(self.values)) if len(self.values) > 1 else 0

    @property
    def c(self) -> float:
        return float(self.values[self.group])

    @property
    def grad(self) -> np.ndarray:
        return self.grads[self.group]


def read_field(evaluator, q: np.ndarray, per_link: bool) -> FieldSample | None:
    """The field at (7,) ``q``, one call (per link: ``FieldEvaluator.links``); None after a field error."""
    if per_link:
        res = evaluator.links(q[None])
        return None if res is None else FieldSample(res[0][0], res[1][0])
    v, g = evaluator(q[None])
    if evaluator.error is not None:
        return None
    return FieldSample(v[:1], g[:1])


class FieldRow:
    """The linearised field row ``C(q) + dt grad C(q) . u >= m(q)`` (``ctx.field``'s minimising group)."""

    def value(self, q: np.ndarray, ctx: StepContext) -> tuple[FieldRowValue, int]:
        """The row as the step solvers take it (an NLP keeps it nonlinear), and 1 if it was relaxed."""
        f = ctx.field
        c, grad = f.c, f.grad
        need, relaxed = ctx.within_reach(ctx.margin_at(q) - c, grad)
        return FieldRowValue(c, need, grad), relaxed

    def rows(self, q: np.ndarray, ctx: StepContext) -> Rows:
        fr, _ = self.value(q, ctx)
        return ctx.dt * fr.grad[None], np.array([fr.need])


@dataclass
class LinkRows:
    """Rows ``dt grad c_j . u >= m(q) - c_j`` of the link groups within ``activation`` of the margin, except the
    group holding the scene minimum (the field row); at most ``N_LINK_ROWS``, closest first."""

    activation: float = 0.3

    def rows(self, q: np.ndarray, ctx: StepContext) -> Rows:
        vals, grads = ctx.field.values, ctx.field.grads
        m_k = ctx.margin_at(q)
        pairs = []
        for j in np.argsort(vals)[1 : N_LINK_ROWS + 1]:
            if vals[j] > m_k + self.activation:
                break
            need, _ = ctx.within_reach(m_k - vals[j], grads[j])
            pairs.append((ctx.dt * grads[j], need))
        return rows_from(pairs)


@dataclass
class LookaheadRow:
    """The field re-linearised at the tentative ``qn``: the row ``C(qn) + dt grad C(qn) . (u' - u) >= m(qn)`` when
    ``C(qn)`` falls short of the margin (the minimum switched to another obstacle or link), else none."""

    evaluator: object

    def rows_at(self, qn: np.ndarray, u: np.ndarray, ctx: StepContext) -> Rows:
        ev, dt = self.evaluator, ctx.dt
        vn, gn = ev(qn[None])
        if ev.error is not None:
            return no_rows()
        m_n = ctx.margin_at(qn)
        if vn[0] >= m_n - 1e-6:
            return no_rows()
        return (dt * gn[0])[None], np.array([m_n - vn[0] + float(dt * gn[0] @ u)])

