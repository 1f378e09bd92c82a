"""Executable output: a joint path as a Drake trajectory within the Panda's velocity and acceleration limits.

``time_parameterize(path, vel_limits, acc_limits, oracle)`` turns a (K, 7) piecewise-linear joint path (a planner's
executed path, the one the judge's dense check judged) into a time-parameterised Drake trajectory ``q(t)``,
``t`` in ``[0, T]``, that starts and ends at rest:

1. **Corners.** The path is reduced to its corners (repeated points and collinear vertices dropped: the same
   polyline; a shortcut path cut into control steps has a few).
2. **Blends** (only with a ``DrakeOracle``). Each corner ``V`` becomes a blend: the quintic Bezier curve from ``A``
   to ``B``, the points on the two segments at ``a`` rad (joint-space norm) from ``V``, ``a = min(blend,
   BLEND_SHARE of each adjacent segment)`` (below ``MIN_BLEND_RAD``: a stop), with its control points evenly spaced
   on the two legs (``_blended``). Between blends the curve runs on the polyline's segments; it is C2 (unit speed and zero
   ``r''`` at every junction: TOPP-RA's grid needs a continuous ``r''``), a straight "corner" is a line at unit
   speed, and it lies in the triangle ``A V B``, within ``3 a / 16 |u_out - u_in|`` (<= ``3 a / 8``) of the
   corner. Every blend is checked by Drake (``oracle.in_collision`` at ``max_step`` rad per joint, the judge's
   step), and so are the straight parts unless the caller says the polyline passed the judge's check
   (``polyline_free``: those parts are pieces of its segments). A colliding blend is shrunk four-fold, at most
   ``BLEND_TRIES`` times, then its corner is a stop. Without an oracle every corner is a stop, and the trajectory
   runs exactly the given polyline.
3. **Timing.** The path is split at its stops into pieces that start and end at rest. A single straight segment
   gets the closed-form time-optimal rest-to-rest profile (trapezoidal or triangular path speed, the binding joint
   at its velocity and then its acceleration limit); a blended piece gets Drake's TOPP-RA
   (``pydrake.multibody.optimization.Toppra``: joint velocity and acceleration limits, interpolation
   discretisation, grid points every ``grid_step`` of arc length and at the blends' ends), composed with the path
   (``PathParameterizedTrajectory``). TOPP-RA needs a plant: the Panda of ``robot.build_panda`` (7 positions).
4. **Check** (not assumed). Each piece's velocity and acceleration are sampled from the trajectory's own
   derivatives (``MakeDerivative``) every ``check_dt`` s and on both sides of every break of its time scaling; a
   TOPP-RA piece that exceeds a limit (its constraints hold at the grid points only) is slowed down uniformly by
   the exceedance (``PiecewisePolynomial.ScaleTime``: velocity / k, acceleration / k^2) and sampled again. The
   pieces are joined in a ``CompositeTrajectory``, and the whole is sampled once more: ``within_dynamic_limits``
   and the peaks are that final check's.

Stopping at every corner of a polyline is exact but slow (a reactive path has hundreds of corners where it was not
shortcut); blends keep the speed through a corner at the cost of a Drake check of the curve that replaces it.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from .limits import ACCELERATION_LIMITS, VELOCITY_LIMITS

__all__ = [
    "BLEND_RAD",
    "TimedPath",
    "corners",
    "rest_to_rest_time",
    "time_parameterize",
]

BLEND_RAD = 0.25
"""Default largest corner blend ``a``, rad (joint-space norm from the corner to where the blend meets a segment)."""

BLEND_SHARE = 0.4
"""A blend takes at most this share of each adjacent segment, so that the line left between two blends is at least
a fifth of its segment: a line of almost no length would be a Bezier piece whose control points differ by rounding
errors (its ``r''`` then meaningless, TOPP-RA's profile with it)."""

MIN_BLEND_RAD = 1e-3
"""A corner whose blend would be shorter than this (a segment next to it shorter than twice this) is a stop: a
blend's curvature grows as ``1 / a`` and TOPP-RA's reachability sets degenerate for tiny ones."""

BLEND_TRIES = 3
"""A colliding blend is shrunk four-fold at most this many times before its corner becomes a stop."""

GRID_STEP_RAD = 0.05
"""TOPP-RA grid spacing along the path's arc length, rad (the blends' ends are grid points too)."""

BLEND_GRID_INTERVALS = 10
"""TOPP-RA grid intervals in every blend at least."""

MAX_GRID_POINTS = 600
"""The grid spacing grows for long paths so that a TOPP-RA piece has at most about this many grid points."""

CHECK_DT_S = 2e-3
"""Sampling period of the limit check, s (the breaks of each time scaling are sampled on both sides as well)."""

CHECK_SUBDIVISIONS = 16
"""Samples of the limit check in every interval between two breaks of a time scaling (TOPP-RA's grid)."""

STRETCH_MARGIN = 1e-4
"""A piece that exceeds a limit by the factor k is slowed down by ``k (1 + STRETCH_MARGIN)``: the samples of the
slower piece fall elsewhere, and a peak between the old ones must not tip it over again."""

STRETCH_TRIES = 5
"""Slow-downs of one piece at most (one is the rule)."""

LIMIT_TOL = 1e-6
"""Relative tolerance of the limit check (``|qdot| <= (1 + LIMIT_TOL) vel_limits``, the same for acceleration)."""

COLLINEAR_TOL = 1e-9
"""A vertex whose incoming and outgoing unit directions differ by less than this (norm) is not a corner."""

REPEAT_TOL_RAD = 1e-8
"""A waypoint within this (joint-space norm) of the previous kept one is a repeat and dropped: the polyline moves by
less than this, far below the judge's 0.005 rad step (a reactive step halved to nothing leaves such points; their
closed-form profiles would last microseconds and lose precision)."""


@dataclass
class TimedPath:
    """A path time-parameterised within joint velocity and acceleration limits.

    Attributes:
        trajectory: the Drake trajectory ``q(t)`` (7 x 1 values, rad), from 0 to ``duration_s``, at rest at both ends.
        duration_s: its duration, s.
        peak_velocity, peak_acceleration: the largest ``|qdot_j| / vel_j`` and ``|qddot_j| / acc_j`` over the
            check's samples (<= 1 within the limits).
        within_dynamic_limits: both peaks are at most ``1 + LIMIT_TOL``.
        collision_free: Drake's verdict on the trajectory's path: the blends (and the straight parts, unless the
            polyline was declared free) checked with the oracle; the polyline's own verdict where nothing was
            changed or checked; None when unknown.
        n_corners: corners of the polyline; ``n_stops``: those the trajectory stops at (no blend).
        max_deviation_rad: the largest distance of the trajectory's path from a corner of the polyline (the
            blends' ``7 a / 64 |u_out - u_in|``; 0 with stops only).
        n_grid_points: TOPP-RA grid points over all pieces.
        time_s: wall time of ``time_parameterize``, s; ``check_time_s``: of its Drake checks.
        method: ``stops`` (every corner a stop: the polyline itself) or ``blends``.
    """

    trajectory: object
    duration_s: float
    peak_velocity: float
    peak_acceleration: float
    within_dynamic_limits: bool
    collision_free: bool | None
    n_corners: int
    n_stops: int
    max_deviation_rad: float
    n_grid_points: int
    time_s: float
    check_time_s: float
    method: str

    def summary(self) -> dict:
        """The numbers (no trajectory), JSON-friendly."""
        return {
            "duration_s": self.duration_s,
            "peak_velocity": self.peak_velocity,
            "peak_acceleration": self.peak_acceleration,
            "within_dynamic_limits": self.within_dynamic_limits,
            "timing_collision_free": self.collision_free,
            "timing_method": self.method,
            "timing_corners": self.n_corners,
            "timing_stops": self.n_stops,
            "timing_deviation_rad": self.max_deviation_rad,
            "timing_time_s": self.time_s,
        }

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """((M,) times from 0 to ``duration_s`` every ``dt`` s and the end, (M, 7) configurations, rad)."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        t = np.append(np.arange(0.0, self.duration_s, dt), self.duration_s)
        return t, np.asarray(self.trajectory.vector_values(t)).T


# ----------------------------------------------------------------------------------------------- inputs
def _check_limits(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(7, float(a))
    if a.shape != (7,):
        raise ValueError(f"{name} must be a scalar or have shape (7,), got shape {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name} must be finite and > 0 for every joint, got {a}")
    return a


def _check_path(path) -> np.ndarray:
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 7 or len(p) == 0:
        raise ValueError(f"path must have shape (K, 7) with K >= 1 (rad), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = np.argwhere(~np.isfinite(p))[0]
        raise ValueError(f"path has a non-finite value (NaN or inf) at waypoint {bad[0]}, joint {bad[1]}")
    return p


def corners(path: np.ndarray) -> np.ndarray:
    """The (V, 7) vertices of the (K, 7) polyline ``path`` that are its ends or corners: repeated points and
    collinear vertices (unit directions within ``COLLINEAR_TOL``) dropped; the same polyline."""
    p = _check_path(path)
    keep = [0]
    for i in range(1, len(p)):  # drop repeats of the last kept point
        if np.linalg.norm(p[i] - p[keep[-1]]) > REPEAT_TOL_RAD:
            keep.append(i)
    if len(p) > 1 and keep[-1] != len(p) - 1:
        keep[-1] = len(p) - 1  # keep the path's own end (within REPEAT_TOL_RAD of the dropped one), or the start
        if len(keep) == 1:
            keep = [0]
    p = p[keep]
    if len(p) <= 2:
        return p
    d = np.diff(p, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    keep = np.concatenate([[True], np.linalg.norm(u[1:] - u[:-1], axis=1) > COLLINEAR_TOL, [True]])
    return p[keep]


# ----------------------------------------------------------------------------------------------- closed form
def rest_to_rest_time(d: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> tuple[float, float, float]:
    """The time-optimal rest-to-rest motion along the straight segment ``d`` (7,) rad under per-joint ``vel``
    (rad/s) and ``acc`` (rad/s^2) bounds: path speed ``s'`` in [0, 1] per second bounded by ``vm = min_j vel_j /
    |d_j|``, path acceleration by ``am = min_j acc_j / |d_j|``. Returns (duration s, acceleration phase s, peak
    path speed 1/s): trapezoidal when ``vm^2 / am < 1``, else triangular."""
    d = np.abs(np.asarray(d, dtype=np.float64))
    nz = d > 0
    if not nz.any():
        return 0.0, 0.0, 0.0
    vm = float(np.min(vel[nz] / d[nz]))
    am = float(np.min(acc[nz] / d[nz]))
    if vm * vm / am >= 1.0:  # triangular: the peak speed is never reached
        ta = float(np.sqrt(1.0 / am))
        return 2.0 * ta, ta, am * ta
    ta = vm / am
    return 1.0 / vm + ta, ta, vm


def _segment_trajectory(p0: np.ndarray, p1: np.ndarray, vel: np.ndarray, acc: np.ndarray):
    """The closed-form rest-to-rest trajectory from ``p0`` to ``p1`` (a ``PiecewisePolynomial``, exact: cubic
    Hermite pieces reproduce the quadratic and linear phases)."""
    from pydrake.trajectories import PiecewisePolynomial

    d = p1 - p0
    T, ta, vp = rest_to_rest_time(d, vel, acc)
    sa = 0.5 * vp * ta  # path fraction covered while accelerating
    if T - 2 * ta > 1e-12:  # trapezoid
        breaks = [0.0, ta, T - ta, T]
        s, sd = [0.0, sa, 1.0 - sa, 1.0], [0.0, vp, vp, 0.0]
    else:
        breaks = [0.0, ta, T]
        s, sd = [0.0, 0.5, 1.0], [0.0, vp, 0.0]
    q = p0[:, None] + np.outer(d, s)
    qd = np.outer(d, sd)
    return PiecewisePolynomial.CubicHermite(breaks, q, qd)


# ----------------------------------------------------------------------------------------------- blends
@dataclass
class _Blended:
    """A C2 path ``r(s)`` (``s``: its parameter, rad) of quintic Bezier pieces: lines and corner blends."""

    breaks: np.ndarray  # (P + 1,) s at the pieces' ends
    controls: np.ndarray  # (5 P + 1, 7) Bezier control points, piece k's are rows 5k .. 5k + 5
    is_blend: np.ndarray  # (P,) which pieces are blends

    def curve(self):
        """The path as a Drake ``BsplineTrajectory`` (order 6, every break a knot of multiplicity 5)."""
        from pydrake.math import BsplineBasis
        from pydrake.trajectories import BsplineTrajectory

        b = self.breaks
        knots = np.concatenate([[b[0]] * 6, np.repeat(b[1:-1], 5), [b[-1]] * 6])
        return BsplineTrajectory(BsplineBasis(6, knots.tolist()), [c[:, None] for c in self.controls])


def _blended(V: np.ndarray, a: np.ndarray) -> _Blended:
    """Lines and blends through the (n, 7) vertices ``V``, every interior corner blended at ``a`` (n - 2,) (all > 0).

    A line from ``p`` to ``q`` is the quintic with evenly spaced control points over a parameter length ``|q - p|``
    (unit speed, ``r'' = 0``). The blend of corner ``V`` between ``A = V - a u_in`` and ``B = V + a u_out`` is the
    quintic over ``2 a`` with control points ``A, V - 3a/5 u_in, V - a/5 u_in, V + a/5 u_out, V + 3a/5 u_out, B``
    (evenly spaced, ``2a / 5`` apart along the legs): at its ends ``r'`` is the unit direction and ``r'' = 0``, so
    the path is C2 (TOPP-RA's grid needs a continuous ``r''``: a jump is felt on one side of a grid point only),
    and a straight corner is a line at unit speed. It lies in the triangle ``A V B``, its midpoint at ``3 a / 16
    |u_out - u_in|`` from ``V``, and ``|r'| <= 1`` on it (its derivative's control points are ``u_in, u_in,
    (u_in + u_out) / 2, u_out, u_out``)."""
    d = np.diff(V, axis=0)
    ell = np.linalg.norm(d, axis=1)
    u = d / ell[:, None]
    ctrl, lengths, blend = [V[:1]], [], []
    w = np.arange(1, 6)[:, None] / 5.0

    def line(p, q):
        if np.linalg.norm(q - p) > 1e-12:
            ctrl.append(p + w * (q - p))
            lengths.append(float(np.linalg.norm(q - p)))
            blend.append(False)

    p = V[0]
    for i in range(1, len(V) - 1):
        A, B = V[i] - a[i - 1] * u[i - 1], V[i] + a[i - 1] * u[i]
        line(p, A)
        ctrl.append(_blend_controls(V[i], u[i - 1], u[i], float(a[i - 1]))[1:])
        lengths.append(2.0 * float(a[i - 1]))
        blend.append(True)
        p = B
    line(p, V[-1])
    return _Blended(np.concatenate([[0.0], np.cumsum(lengths)]), np.vstack(ctrl), np.asarray(blend, dtype=bool))


# ----------------------------------------------------------------------------------------------- TOPP-RA
_PLANT = None


def _plant():
    """A Panda plant (7 positions) for TOPP-RA, built once."""
    global _PLANT
    if _PLANT is None:
        from .robot import build_panda

        _PLANT = build_panda()
    return _PLANT.plant


def _grid(bl: _Blended, grid_step: float, blend_points: int) -> np.ndarray:
    """Grid points: every break, at most ``grid_step`` apart inside each piece, and at least ``blend_points``
    intervals in every blend (a blend's curvature grows as ``1 / a``: a grid coarser than the blend would miss it).
    For long paths the step grows and the blends' count shrinks (to 3 at least) so that there are about
    ``MAX_GRID_POINTS`` in all (TOPP-RA costs about 1 ms per grid point here)."""
    b = bl.breaks
    lengths = np.diff(b)
    n_blend = int(bl.is_blend.sum())
    bp = max(3, min(blend_points, (MAX_GRID_POINTS // 2) // max(1, n_blend)))
    h = max(grid_step, float(lengths[~bl.is_blend].sum()) / max(1, MAX_GRID_POINTS - bp * n_blend))
    out = [b[:1]]
    for s0, s1, blend in zip(b[:-1], b[1:], bl.is_blend, strict=True):
        n = max(bp if blend else 1, int(np.ceil((s1 - s0) / h - 1e-12)))
        out.append(np.linspace(s0, s1, n + 1)[1:])
    return np.concatenate(out)


def toppra_time_scaling(curve, vel: np.ndarray, acc: np.ndarray, grid: np.ndarray):
    """Drake's TOPP-RA on ``curve`` (a 7-row trajectory over its path parameter) with joint velocity and
    acceleration limits at the ``grid`` points (first and last: the curve's ends): the time scaling ``s(t)`` (a
    ``PiecewisePolynomial``, at rest at both ends), or None where TOPP-RA finds none."""
    from pydrake.multibody.optimization import Toppra

    tp = Toppra(curve, _plant(), np.asarray(grid, dtype=np.float64))
    tp.AddJointVelocityLimit(-vel, vel)
    tp.AddJointAccelerationLimit(-acc, acc)
    return tp.SolvePathParameterization()


def _sample_times(traj, check_dt: float, breaks) -> np.ndarray:
    """Times to check ``traj`` at: every ``check_dt`` s, ``CHECK_SUBDIVISIONS`` evenly inside every interval between
    ``breaks`` (a time scaling's: TOPP-RA's path acceleration is constant on each, so this follows its grid) and
    just inside both sides of each break."""
    t0, t1 = traj.start_time(), traj.end_time()
    ts = [np.arange(t0, t1, check_dt), [t1]]
    if breaks is not None and len(breaks) > 1:
        b = np.asarray(breaks, dtype=np.float64)
        w = np.arange(CHECK_SUBDIVISIONS) / CHECK_SUBDIVISIONS
        eps = 1e-9 * max(1.0, t1)
        ts += [(b[:-1, None] + w * np.diff(b)[:, None]).ravel(), b - eps, b + eps]
    return np.clip(np.unique(np.concatenate(ts)), t0, t1)


def _derivatives(traj, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(7, M) ``qdot`` and ``qddot`` of ``traj`` at times ``t``. A ``PathParameterizedTrajectory`` ``r(s(t))`` by the
    chain rule on its own pieces (``r' s'``, ``r'' s'^2 + r' s''``: Drake's derivatives of ``r`` and ``s``, much
    faster than its generic ``MakeDerivative`` of the composition); anything else by its ``MakeDerivative``."""
    from pydrake.trajectories import PathParameterizedTrajectory

    if isinstance(traj, PathParameterizedTrajectory):
        r, s = traj.path(), traj.time_scaling()
        sv = np.asarray(s.vector_values(t))[0]
        sd = np.asarray(s.MakeDerivative(1).vector_values(t))[0]
        sdd = np.asarray(s.MakeDerivative(2).vector_values(t))[0]
        sv = np.clip(sv, r.start_time(), r.end_time())
        r1 = np.asarray(r.MakeDerivative(1).vector_values(sv))
        r2 = np.asarray(r.MakeDerivative(2).vector_values(sv))
        return r1 * sd, r2 * sd**2 + r1 * sdd
    return np.asarray(traj.MakeDerivative(1).vector_values(t)), np.asarray(traj.MakeDerivative(2).vector_values(t))


def _peaks(traj, vel: np.ndarray, acc: np.ndarray, check_dt: float, breaks=None) -> tuple[float, float]:
    """The largest ``|qdot_j| / vel_j`` and ``|qddot_j| / acc_j`` of ``traj`` at ``_sample_times``."""
    if traj.end_time() <= traj.start_time():
        return 0.0, 0.0
    qd, qdd = _derivatives(traj, _sample_times(traj, check_dt, breaks))
    return float(np.max(np.abs(qd) / vel[:, None])), float(np.max(np.abs(qdd) / acc[:, None]))


def _timed_piece(V: np.ndarray, a: np.ndarray, vel, acc, grid_step: float, check_dt: float):
    """One piece between stops: (trajectories from t = 0, one after the other; grid points used). ``V`` (n, 7)
    with blends ``a`` (n - 2,) at its interior corners; a single segment (n = 2) gets the closed form, and so does
    every segment of a piece TOPP-RA finds no time scaling for (its corners become stops: ``a`` is zeroed)."""
    if len(V) == 2:
        return [_segment_trajectory(V[0], V[1], vel, acc)], 0
    from pydrake.trajectories import PathParameterizedTrajectory

    bl = _blended(V, a)
    curve = bl.curve()
    grid = _grid(bl, grid_step, BLEND_GRID_INTERVALS)
    s = toppra_time_scaling(curve, vel, acc, grid)
    if s is None:
        a[:] = 0.0
        return [_segment_trajectory(p, q, vel, acc) for p, q in itertools.pairwise(V)], len(grid)
    traj = PathParameterizedTrajectory(curve, s)
    for _ in range(STRETCH_TRIES):  # the constraints hold at the grid points: slow down by what the samples exceed
        pv, pa = _peaks(traj, vel, acc, check_dt, s.get_segment_times())
        k = max(pv, np.sqrt(pa))
        if k <= 1.0:
            break
        s = s.Clone()
        s.ScaleTime(k * (1.0 + STRETCH_MARGIN))
        traj = PathParameterizedTrajectory(curve, s)
    return [traj], len(grid)


def _shift(traj, t0: float):
    """``traj`` starting at ``t0`` instead of 0."""
    from pydrake.trajectories import PathParameterizedTrajectory

    if isinstance(traj, PathParameterizedTrajectory):
        s = traj.time_scaling().Clone()
        s.shiftRight(t0)
        return PathParameterizedTrajectory(traj.path(), s)
    out = traj.Clone()
    out.shiftRight(t0)
    return out


def _break_times(traj) -> np.ndarray:
    from pydrake.trajectories import PathParameterizedTrajectory

    if isinstance(traj, PathParameterizedTrajectory):
        return np.asarray(traj.time_scaling().get_segment_times())
    return np.asarray(traj.get_segment_times())


# ----------------------------------------------------------------------------------------------- the function
def time_parameterize(
    path,
    vel_limits=VELOCITY_LIMITS,
    acc_limits=ACCELERATION_LIMITS,
    oracle=None,
    *,
    blend: float = BLEND_RAD,
    polyline_free: bool | None = None,
    max_step: float | None = None,
    grid_step: float = GRID_STEP_RAD,
    check_dt: float = CHECK_DT_S,
) -> TimedPath:
    """The (K, 7) joint path (rad) as a trajectory at rest at both ends within ``vel_limits`` (rad/s) and
    ``acc_limits`` (rad/s^2), scalars or (7,) (default: the Panda datasheet's, ``limits.VELOCITY_LIMITS`` and
    ``limits.ACCELERATION_LIMITS``); the method is the module docstring's.

    Args:
        oracle: a ``DrakeOracle`` to check corner blends with (None: every corner is a stop, the polyline itself).
        blend: the largest blend, rad (0: stops only).
        polyline_free: the judge's verdict on the polyline (``PlanResult.collision_free``): True lets the straight
            parts go unchecked (they lie on its segments); it is also the verdict where nothing else is checked.
        max_step: joint step between Drake's samples of a blend, rad (None: the judge's ``DENSE_STEP_RAD``).
        grid_step: TOPP-RA grid spacing along the arc length, rad.
        check_dt: sampling period of the limit check, s.

    Raises:
        ValueError: a path that is not (K, 7) with K >= 1 or has NaN/inf; limits that are not positive and finite
            or not scalars / (7,); a negative blend; non-positive steps.
    """
    t_start = time.perf_counter()
    P = _check_path(path)
    vel = _check_limits("vel_limits", vel_limits)
    acc = _check_limits("acc_limits", acc_limits)
    if not (np.isfinite(blend) and blend >= 0):
        raise ValueError(f"blend must be >= 0 rad (0: stop at every corner), got {blend}")
    if not (grid_step > 0 and check_dt > 0):
        raise ValueError(f"grid_step and check_dt must be > 0, got {grid_step} and {check_dt}")
    if max_step is None:
        from .oracle import DENSE_STEP_RAD

        max_step = DENSE_STEP_RAD
    if not max_step > 0:
        raise ValueError(f"max_step must be > 0 rad, got {max_step}")
    V = corners(P)
    n_corners = max(0, len(V) - 2)
    # Corner blends: a[i] at corner i + 1 (0: a stop).
    a = np.zeros(n_corners)
    check_time = 0.0
    collision_free = polyline_free
    if n_corners and oracle is not None and blend > 0:
        ell = np.linalg.norm(np.diff(V, axis=0), axis=1)
        a = np.minimum(blend, BLEND_SHARE * np.minimum(ell[:-1], ell[1:]))
        a[a < MIN_BLEND_RAD] = 0.0
        t_chk = time.perf_counter()
        a, collision_free = _checked_blends(V, a, oracle, max_step, polyline_free)
        check_time = time.perf_counter() - t_chk
    elif oracle is not None and not polyline_free and len(V) > 1:
        from .oracle import densify

        t_chk = time.perf_counter()
        collision_free = not bool(np.any(oracle.in_collision(densify(V, max_step)[0])))
        check_time = time.perf_counter() - t_chk
    # Pieces between stops (and the path's ends).
    stops = np.concatenate([[0], 1 + np.flatnonzero(a <= 0), [len(V) - 1]]) if len(V) > 1 else np.zeros(1, int)
    pieces, n_grid, t0 = [], 0, 0.0
    for i, j in itertools.pairwise(stops):
        trajs, g = _timed_piece(V[i : j + 1], a[i : j - 1], vel, acc, grid_step, check_dt)  # a view: may zero it
        for traj in trajs:
            traj = _shift(traj, t0)
            t0 = traj.end_time()
            pieces.append(traj)
        n_grid += g
    if not pieces:  # a single configuration: at rest there
        from pydrake.trajectories import PiecewisePolynomial

        pieces = [PiecewisePolynomial.ZeroOrderHold([0.0, 1e-9], np.stack([V[0], V[0]], axis=1))]
    if len(pieces) == 1:
        traj = pieces[0]
    else:
        from pydrake.trajectories import CompositeTrajectory

        traj = CompositeTrajectory(pieces)
    # The final check, on the pieces of the trajectory that is returned (each from its own time scaling), and the
    # joins: every piece starts where the previous one ends, at rest.
    pv = pa = 0.0
    if len(V) > 1:
        for p in pieces:
            pv_i, pa_i = _peaks(p, vel, acc, check_dt, _break_times(p))
            pv, pa = max(pv, pv_i), max(pa, pa_i)
        ends = [
            (np.asarray(p.value(p.start_time())).ravel(), np.asarray(p.value(p.end_time())).ravel()) for p in pieces
        ]
        gap = max([float(np.abs(b[0] - a[1]).max()) for a, b in itertools.pairwise(ends)] + [0.0])
        gap = max(gap, float(np.abs(ends[0][0] - V[0]).max()), float(np.abs(ends[-1][1] - V[-1]).max()))
        if gap > 1e-9:
            raise RuntimeError(f"time parameterisation: the pieces do not join ({gap:.3g} rad apart)")
    duration = float(traj.end_time() - traj.start_time()) if len(V) > 1 else 0.0
    return TimedPath(
        trajectory=traj,
        duration_s=duration,
        peak_velocity=pv,
        peak_acceleration=pa,
        within_dynamic_limits=bool(pv <= 1.0 + LIMIT_TOL and pa <= 1.0 + LIMIT_TOL),
        collision_free=collision_free,
        n_corners=n_corners,
        n_stops=int(np.sum(a <= 0)),
        max_deviation_rad=_corner_cut(V, a),
        n_grid_points=n_grid,
        time_s=time.perf_counter() - t_start,
        check_time_s=check_time,
        method="blends" if np.any(a > 0) else "stops",
    )


def _corner_cut(V: np.ndarray, a: np.ndarray) -> float:
    """The largest distance of a blend's midpoint from its corner, ``3 a / 16 |u_out - u_in|``, rad (0: none)."""
    if not len(a) or not np.any(a > 0):
        return 0.0
    d = np.diff(V, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    return float(np.max(3.0 / 16.0 * a * np.linalg.norm(u[1:] - u[:-1], axis=1)))


def _checked_blends(V: np.ndarray, a: np.ndarray, oracle, max_step: float, polyline_free: bool | None):
    """The blends ``a`` (n - 2,) with every colliding one shrunk (``BLEND_TRIES`` times four-fold, then 0: a stop),
    and the verdict on the whole path: (a, collision_free)."""
    a = a.copy()
    d = np.diff(V, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    free = True
    if not polyline_free:  # the straight parts are pieces of the polyline's segments: check those
        from .oracle import densify

        free = not bool(np.any(oracle.in_collision(densify(V, max_step)[0])))
    todo = np.flatnonzero(a > 0)
    for attempt in range(BLEND_TRIES + 1):
        if not len(todo):
            break
        bad = []
        for i in todo:
            samples = _blend_samples(V[i + 1], u[i], u[i + 1], a[i], max_step)
            if np.any(oracle.in_collision(samples)):
                bad.append(i)
        bad = np.asarray(bad, dtype=int)
        if attempt == BLEND_TRIES:
            a[bad] = 0.0
        else:
            a[bad] *= 0.25
            a[a < MIN_BLEND_RAD] = 0.0
        todo = bad[a[bad] > 0]
    return a, True if polyline_free else free


def _blend_controls(Vc: np.ndarray, u_in: np.ndarray, u_out: np.ndarray, a: float) -> np.ndarray:
    """(6, 7) control points of the quintic blend of corner ``Vc`` (``_blended``)."""
    w = np.array([-1.0, -0.6, -0.2])[:, None]
    return np.vstack([Vc + w * a * u_in, Vc - w[::-1] * a * u_out])


def _blend_samples(Vc: np.ndarray, u_in: np.ndarray, u_out: np.ndarray, a: float, max_step: float) -> np.ndarray:
    """(M, 7) points of the corner blend at ``Vc`` (``_blended``) at most ``max_step`` rad per joint apart (``|r'| <=
    1`` over its parameter length ``2 a``), ends included."""
    P = _blend_controls(Vc, u_in, u_out, a)
    n = max(2, int(np.ceil(2.0 * a / max_step - 1e-12)))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    binom = np.array([1.0, 5.0, 10.0, 10.0, 5.0, 1.0])
    k = np.arange(6)
    return (binom * t**k * (1 - t) ** (5 - k)) @ P  # Bernstein weights (n + 1, 6) times the control points
