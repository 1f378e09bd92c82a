"""The field's own backtracking: a step that would take the field below its margin is shortened (the field alone).

A linearised step keeps ``C(q) + dt grad C(q) . u >= m``, but the field is a minimum over scene points and link
groups: where the minimising point or group switches, or the field curves, the executed step can end well below
the margin (on MBM with the ``field`` preset, steps that dropped ``C`` from 0.054 to 0.028 rad in one step were
where the fingers entered shelves and cans). ``FieldBacktrack`` checks the field at the tentative configuration
and, where it falls short, tries ``FRACTIONS`` of the step in one batched field call, keeping the longest that
holds; if none does, the robot stays (the stuck test and the escapes take over). Drake's geometry is not used:
``planners.safety`` is the exact-geometry counterpart.

What a step must keep at its end ``q'``: ``min(m(q'), C(q))`` (the margin, shrinking near the goal; a step from
inside the margin must not lower the field further).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .rows import StepContext

FRACTIONS = (0.5, 0.25, 0.125)
"""Shorter steps tried, longest first, when the full one falls short (one batched field call)."""

TOL = 1e-6
"""Field units: a step that falls short by less than this holds."""


@dataclass
class FieldBacktrack:
    """Shorten steps whose end falls short of the field margin.

    Args:
        evaluator: the planner's ``FieldEvaluator`` ((B, 7) -> values (B,), grads (B, 7)).
        clip: joint-limit clipping of a configuration.
    Counters: ``n_shortened`` (a fraction held), ``n_stayed`` (none did: a zero step).
    """

    evaluator: object
    clip: Callable[[np.ndarray], np.ndarray]
    n_shortened: int = 0
    n_stayed: int = 0

    def reset(self) -> None:
        self.n_shortened = self.n_stayed = 0

    def required(self, qn: np.ndarray, ctx: StepContext) -> float:
        """The field value a step from ``ctx``'s configuration must keep at its end ``qn``."""
        return min(ctx.margin_at(qn), ctx.field.c) - TOL

    def apply(self, q: np.ndarray, u: np.ndarray, ctx: StepContext) -> np.ndarray:
        """The step velocity (7,) rad/s to execute from ``q``: ``u`` itself, a fraction of it, or zero."""
        if not np.any(u):
            return u
        ev, dt = self.evaluator, ctx.dt
        q1 = self.clip(q + dt * u)
        v, _ = ev(q1[None])  # the lookahead's call at the same configuration is a cache hit
        if ev.error is not None or not np.isfinite(v[0]) or v[0] >= self.required(q1, ctx):
            return u
        cand = self.clip(q + (dt * np.asarray(FRACTIONS))[:, None] * u)  # (len(FRACTIONS), 7)
        vs, _ = ev(cand)
        if ev.error is not None:
            return u
        for f, qn, vn in zip(FRACTIONS, cand, vs, strict=True):
            if np.isfinite(vn) and vn >= self.required(qn, ctx):
                self.n_shortened += 1
                return f * u
        self.n_stayed += 1
        return np.zeros_like(u)
