"""The field's own segment check: what the ``field-robust`` preset accepts a step, join or shortcut by.

``FieldGuard`` is the field-alone counterpart of the Drake ``SafetyFilter``'s segment checks. A straight segment is
accepted when the field stays at or above the guard's requirement ``r(q)`` along all of it, certified by the
field's Lipschitz bound ``L`` (field units per rad): a sample ``a`` with value ``v_a >= R`` proves ``C >= R`` on
the ball of radius ``(v_a - R) / L`` around it, so an interval ``[a, b]`` of the segment is covered when
``(v_a - R) + (v_b - R) >= L ||b - a||`` (``R`` the larger requirement of its ends). Intervals that are not covered
are halved, every round one batched field call over all of them, until each is covered, one of its samples
reads below the requirement, or it is shorter than ``min_interval`` (not certified). Where the field is well
above the requirement a segment costs its two ends; near contact the samples crowd together.

The requirement follows the step rows' margin ``s margin + (1 - s) floor`` (``StepContext.margin_at``; ``s =
min(1, ||q - goal|| / relax_radius)``, ``floor = min(0, C(goal))``) with a fraction of the margin: ``r(q) = s
fraction margin + (1 - s) floor``. It shrinks near the goal as the rows do, to the field's own value at the goal,
so the goal itself is certified; the fraction (< 1) leaves the rows, which aim each step's end at the margin,
room for the field's curvature. ``r`` is largest at a segment's ends (the distance to the goal is
convex), so ``R`` bounds it on the interval. ``L = 1`` for an exact CDF (a distance in C-space); a learned field
is only approximately 1-Lipschitz, so the certificate is as good as the field. No Drake geometry is used: a
learned field's errors are the judge's to find.

The guard has the ``SafetyFilter``'s ``segment_free`` / ``path_free`` / ``free_prefix`` / ``backtrack``, so the
planner's joins, the connect's joining segment, the shortcut search and the step check use either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LIPSCHITZ = {"m": 1.5, "rad": 1.0}
"""The default Lipschitz bound by field units (field units per rad of joint motion): 1 for configuration-space
fields (a distance in C-space), 1.5 m/rad for task-space ones (about the Panda's largest collision-point speed
per rad of combined joint motion)."""

DIP_FRACTION = 0.1
"""A step from below its requirement may lower the field by at most this fraction of the margin."""

MIN_INTERVAL_RAD = 1e-3
"""An interval shorter than this that is still not covered is not certified."""

TOL = 1e-9
"""Field units: a sample short of its requirement by less than this holds."""


@dataclass
class FieldGuard:
    """Segment checks by the field alone, certified by its Lipschitz bound.

    Attributes:
        evaluator: the planner's ``FieldEvaluator`` ((B, 7) -> values (B,), grads (B, 7)).
        margin: the step margin away from the goal (field units).
        fraction: the requirement keeps this fraction of the step margin, in (0, 1].
        lipschitz: the field's Lipschitz bound, field units per rad (``LIPSCHITZ``).
        relax_radius: the margin shrinks linearly to ``floor`` within this distance of ``goal``, rad.
        goal: (7,) rad, or None (the margin never shrinks).
        floor: the margin at the goal (field units, <= 0).
        max_halvings: ``backtrack`` halves a step at most this many times, then the robot stays.
        min_interval: rad (``MIN_INTERVAL_RAD``).
    Counters: ``n_checks`` (checks made), ``n_refused`` (segments or steps not accepted whole), ``n_halvings``,
    ``n_uncertified`` (steps from a configuration below its requirement), ``n_samples`` (field values taken).
    """

    checks_segments = True
    """``planners.refine.shortcut_path`` asks ``segment_free`` for each candidate (not ``in_collision`` samples)."""

    evaluator: object
    margin: float
    fraction: float = 0.5
    lipschitz: float = 1.0
    relax_radius: float = 0.2
    goal: np.ndarray | None = None
    floor: float = 0.0
    max_halvings: int = 6
    min_interval: float = MIN_INTERVAL_RAD

    def __post_init__(self) -> None:
        if not 0 < self.fraction <= 1:
            raise ValueError(f"FieldGuard: fraction must be in (0, 1], got {self.fraction}")
        if not (self.lipschitz > 0 and self.relax_radius > 0 and self.min_interval > 0) or self.max_halvings < 0:
            raise ValueError(
                "FieldGuard: need lipschitz > 0, relax_radius > 0, min_interval > 0 and max_halvings >= 0; got "
                f"lipschitz={self.lipschitz}, relax_radius={self.relax_radius}, min_interval={self.min_interval}, "
                f"max_halvings={self.max_halvings}"
            )
        self.reset()

    def reset(self) -> None:
        self.n_checks = 0
        self.n_refused = 0
        self.n_halvings = 0
        self.n_uncertified = 0
        self.n_samples = 0

    def required(self, q: np.ndarray) -> np.ndarray:
        """The field value required at (B, 7) ``q``: ``s fraction margin + (1 - s) floor`` (B,)."""
        q = np.atleast_2d(q)
        if self.goal is None:
            return np.full(len(q), self.fraction * self.margin)
        s = np.minimum(1.0, np.linalg.norm(q - self.goal, axis=1) / self.relax_radius)
        return s * self.fraction * self.margin + (1.0 - s) * self.floor

    def values(self, q: np.ndarray) -> np.ndarray:
        """The field at (B, 7) ``q`` (B,); -inf where it failed (a failure is never certified)."""
        q = np.ascontiguousarray(np.atleast_2d(q), dtype=np.float64)
        v, _ = self.evaluator(q)
        self.n_samples += len(q)
        v = np.asarray(v, dtype=np.float64)
        return np.where(np.isnan(v), -np.inf, v)

    def certified(
        self, a: np.ndarray, b: np.ndarray, va: np.ndarray | None = None, cap: np.ndarray | None = None
    ) -> np.ndarray:
        """For each segment ``a[i] -> b[i]`` ((S, 7) rad each), the certified fraction ``t*`` (S,) in [0, 1]: the
        field is at or above its requirement on ``[0, t*)`` of it (1: the whole segment, its end included).
        ``va``: the field at ``a`` if known (S,); ``cap``: (S,) upper bounds of each segment's requirement."""
        a, b = np.atleast_2d(a), np.atleast_2d(b)
        S = len(a)
        length = np.linalg.norm(b - a, axis=1)
        if va is None:
            vals = self.values(np.vstack([a, b]))
            va, vb = vals[:S], vals[S:]
        else:
            va, vb = np.asarray(va, dtype=np.float64).reshape(S), self.values(b)
        ra, rb = self.required(a), self.required(b)
        caps = np.full(S, np.inf) if cap is None else np.asarray(cap, dtype=np.float64).reshape(S)
        ra, rb = np.minimum(ra, caps), np.minimum(rb, caps)
        t_star = np.ones(S)
        # Open intervals: segment, t0, t1, the values and requirements at both ends.
        seg = np.arange(S)
        t0, t1 = np.zeros(S), np.ones(S)
        while len(seg):
            low_a, low_b = va < ra - TOL, vb < rb - TOL
            R = np.maximum(ra, rb)
            ell = (t1 - t0) * length[seg]
            covered = ~low_a & ~low_b & ((va - R) + (vb - R) >= self.lipschitz * ell - TOL)
            # Certification ends at t0 where the sample there reads below, or the interval is too short to split;
            # an interval whose far end reads below is split until the crossing is found.
            fail = low_a | (~covered & (ell < self.min_interval))
            np.minimum.at(t_star, seg[fail], t0[fail])
            split = ~covered & ~fail
            # Intervals beyond a segment's first failure cannot change its t*.
            split &= t0 < t_star[seg]
            if not split.any():
                break
            seg, t0, t1 = seg[split], t0[split], t1[split]
            va, vb, ra, rb = va[split], vb[split], ra[split], rb[split]
            tm = 0.5 * (t0 + t1)
            qm = a[seg] + tm[:, None] * (b[seg] - a[seg])
            vm, rm = self.values(qm), np.minimum(self.required(qm), caps[seg])
            seg = np.concatenate([seg, seg])
            t0, t1 = np.concatenate([t0, tm]), np.concatenate([tm, t1])
            va, vb = np.concatenate([va, vm]), np.concatenate([vm, vb])
            ra, rb = np.concatenate([ra, rm]), np.concatenate([rm, rb])
        return t_star

    def segment_free(self, q0: np.ndarray, q1: np.ndarray) -> bool:
        """The whole segment ``q0 -> q1`` (rad) is certified."""
        return self.path_free(np.stack([q0, q1]))

    def path_free(self, path: np.ndarray, which: np.ndarray | None = None) -> bool:
        """Every segment of the (K, 7) ``path`` (where the (K - 1,) mask ``which`` is True; None: all) is certified
        (all of them in the same batched rounds)."""
        path = np.asarray(path, dtype=np.float64)
        idx = np.arange(len(path) - 1) if which is None else np.flatnonzero(which)
        if not len(idx):
            return True
        self.n_checks += 1
        ok = bool(np.all(self.certified(path[idx], path[idx + 1]) >= 1.0))
        self.n_refused += int(not ok)
        return ok

    def free_prefix(self, path: np.ndarray) -> np.ndarray:
        """The (K, 7) ``path`` up to the start of its first segment that is not certified (the whole path if none)."""
        path = np.asarray(path, dtype=np.float64)
        if len(path) < 2:
            return path
        bad = np.flatnonzero(self.certified(path[:-1], path[1:]) < 1.0)
        return path if not len(bad) else path[: int(bad[0]) + 1]

    def backtrack(self, q: np.ndarray, u: np.ndarray, dt: float, clip, c0: float) -> np.ndarray:
        """The longest of ``u, u/2, u/4, ...`` (rad/s, at most ``max_halvings`` halvings) whose segment from ``q``
        is certified at ``min(r, c0 - dip margin)`` (``c0``: the field at ``q``): a step from a certified
        configuration stays certified, and one from below its requirement (its rows lifting the field) may lower
        the field by at most ``DIP_FRACTION`` of the margin; 0 if none. The candidates are prefixes of the full
        step, so one certification of it (``certified``) answers them all."""
        if not np.any(u):
            return u
        self.n_checks += 1
        cap = np.array([c0 - DIP_FRACTION * self.margin])
        self.n_uncertified += int(c0 < self.required(q)[0] - TOL)
        end = clip(q + dt * u)
        t = float(self.certified(q[None], end[None], np.array([c0]), cap)[0])
        if t >= 1.0:
            return u
        self.n_refused += 1
        for i in range(1, self.max_halvings + 1):
            f = 0.5**i
            qi = clip(q + dt * f * u)
            if np.allclose(qi, q + f * (end - q), rtol=0.0, atol=1e-12):  # on the full step's segment
                ok = f < t
            else:  # the joint limits bent the halved step off it: certify it on its own
                ok = bool(self.certified(q[None], qi[None], np.array([c0]), cap)[0] >= 1.0)
            if ok:
                self.n_halvings += i
                return u * f
        self.n_halvings += self.max_halvings
        return np.zeros_like(u)
