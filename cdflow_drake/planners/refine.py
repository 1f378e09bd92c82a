"""Pieces of the trajectory optimiser's robust mode: a seed path, and exact rows where the dense check fails.

- :func:`resample_path`: a (K, 7) path as ``n`` knots evenly spaced by joint-space arc length.
- :func:`shortcut_path`: greedy shortcutting of a collision-free path, every new segment dense-checked by Drake.
- :func:`resample_steps`: a polyline cut into steps of at most a given joint motion; :func:`shortcut_steps`:
  shortcuts resampled so, each checked as the judge samples it.
- :func:`segment_free`, :func:`samples_free`: Drake's collision check at the judge's samples of a segment, coarse
  to fine (:func:`coarse_to_fine`), all of them or every k-th and the end (:func:`coarse_samples`).
- :func:`knots_on_polyline`: N knots on a polyline with every vertex a knot, so the knot path is the polyline.
- :class:`ExactClearance`: Drake's exact minimum distance (robot vs scene and robot vs itself, the pairs the
  dense check judges by), as a field in metres with its joint-space gradient.
- :func:`colliding_samples`: where a knot path collides under the dense check, as interpolation weights on
  the knots, at the ends and the middle of each colliding stretch: the places a lazy exact constraint is added (constraint generation,
  as TrajOpt adds contacts only where they occur).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np

from ..fields.base import FieldResult, Scene, SceneField, check_q
from ..oracle import densify
from .result import GUARD_STEP_RAD


def resample_path(path: np.ndarray, n: int) -> np.ndarray:
    """(n, 7) knots along the polyline ``path`` (K, 7), rad, evenly spaced by arc length; ends kept."""
    path = check_q(path)
    if n < 2:
        raise ValueError(f"need n >= 2 knots, got {n}")
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        return np.repeat(path[:1], n, axis=0)
    keep = np.concatenate([[True], seg > 0])  # np.interp needs increasing abscissae
    target = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(target, s[keep], path[keep, j]) for j in range(7)], axis=1)
    out[0], out[-1] = path[0], path[-1]
    return out


def coarse_to_fine(n: int, stride: int = 32) -> list[np.ndarray]:
    """Indices 1..n-1 in batches, coarse to fine: every ``stride``-th (and the last), then the midpoints between
    them, halving the spacing down to 1 (as OMPL's discrete motion validator orders its checks). A colliding
    stretch wider than the spacing is found in the first batches; every index appears once."""
    return list(_coarse_to_fine(int(n), int(stride)))


@functools.lru_cache(maxsize=1024)
def _coarse_to_fine(n: int, stride: int) -> tuple[np.ndarray, ...]:
    """``coarse_to_fine``, kept per (n, stride) (the planners ask for the same few hundred orders); read-only."""
    out = _coarse_to_fine_batches(n, stride)
    for b in out:
        b.flags.writeable = False
    return tuple(out)


def _coarse_to_fine_batches(n: int, stride: int) -> list[np.ndarray]:
    if n <= 1:
        return []
    idx = np.arange(1, n)
    out, seen = [], np.zeros(n, dtype=bool)
    seen[0] = True
    s = 1 << max(0, int(stride).bit_length() - 1)  # a power of two
    first = np.union1d(idx[idx % s == 0], [n - 1])
    out.append(first)
    seen[first] = True
    while s > 1:
        s //= 2
        batch = idx[(idx % s == 0) & ~seen[idx]]
        if len(batch):
            out.append(batch)
            seen[batch] = True
    return out


def segment_free(
    oracle, q0: np.ndarray, q1: np.ndarray, max_step: float = GUARD_STEP_RAD, chunk: int = 32, every: int = 1
) -> bool:
    """The segment ``q0 -> q1`` (rad) is collision-free at the dense check's resolution (``q0`` assumed free).

    The samples are checked coarse to fine (``coarse_to_fine`` with stride ``chunk``), stopping at the first
    batch that collides: the same answer as checking them in order, found sooner on a colliding segment.
    With ``every`` = k > 1, only every k-th sample and the end (``coarse_samples``)."""
    return samples_free(oracle, densify(np.stack([q0, q1]), max_step)[0], every, chunk)


def samples_free(oracle, dense: np.ndarray, every: int = 1, chunk: int = 32) -> bool:
    """The (N, 7) samples ``dense`` (the first assumed free; with ``every`` = k > 1 only every k-th and the last,
    ``coarse_samples``) are collision-free: checked coarse to fine (``coarse_to_fine``, stride ``chunk`` in the
    full sampling), stopping at the first batch that collides."""
    if every > 1:
        dense = dense[coarse_samples(len(dense), every)]
    batches = coarse_to_fine(len(dense), max(1, chunk // every))
    return not any(np.any(oracle.in_collision(dense[batch])) for batch in batches)


def coarse_samples(n: int, every: int) -> np.ndarray:
    """Indices 0, k, 2k, ... and n - 1 of a segment's ``n`` dense samples (k = ``every`` >= 1; 0 is the start)."""
    if every < 1:
        raise ValueError(f"every must be >= 1 sample, got {every}")
    idx = np.arange(n)
    return idx[(idx % every == 0) | (idx == n - 1)]


def shortcut_path(
    path: np.ndarray, oracle, max_step: float = GUARD_STEP_RAD, return_indices: bool = False,
    step: np.ndarray | float | None = None, every: int = 1,
):
    """Greedy shortcuts of a collision-free (K, 7) path: from each kept vertex, the farthest later vertex
    found by doubling then bisecting whose straight segment passes the dense check.

    Every returned segment was checked (consecutive input vertices are assumed free, as the robust reactive
    planner's steps are): at ``max_step`` rad along the straight segment, or, with ``step`` (rad per joint, scalar
    or (7,)), at the samples the judge will take of it once cut into steps of at most ``step``
    (``resample_steps``, then ``max_step`` within each step), so that the cut path needs no second check.
    With ``every`` = k > 1 the search checks its candidates at every k-th of those samples (``coarse_samples``)
    and then the shortcut it picks at all of them; if that fails, the search is made again with every sample.
    An ``oracle`` with ``checks_segments = True`` (``planners.field_guard.FieldGuard``) checks each candidate
    segment itself (``oracle.segment_free``).
    Returns (V, 7), V <= K, the same ends (and, with ``return_indices``, the kept vertices' (V,) indices into
    ``path``).
    """
    path = check_q(path)
    own = bool(getattr(oracle, "checks_segments", False))

    def free(a: np.ndarray, b: np.ndarray, k: int) -> bool:
        if own:  # a segment checker of its own (the field's FieldGuard): the straight segment a -> b
            return oracle.segment_free(a, b)
        if step is None:
            return segment_free(oracle, a, b, max_step, every=k)
        return samples_free(oracle, densify(resample_steps(np.stack([a, b]), step), max_step)[0], k)

    def farthest(i: int, k: int) -> int:
        good, jump = i + 1, 1
        while good + jump <= last and free(path[i], path[good + jump], k):
            good += jump
            jump *= 2
        lo, hi = good, min(good + jump, last + 1)  # lo is free; every index >= hi untested or not free
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if free(path[i], path[mid], k):
                lo = mid
            else:
                hi = mid
        return lo

    kept = [0]
    out = [path[0]]
    i, last = 0, len(path) - 1
    while i < last:
        lo = farthest(i, every)
        if every > 1 and lo > i + 1 and not free(path[i], path[lo], 1):
            lo = farthest(i, 1)
        out.append(path[lo])
        kept.append(lo)
        i = lo
    return (np.asarray(out), np.asarray(kept)) if return_indices else np.asarray(out)


def shortcut_steps(
    path: np.ndarray, oracle, step: np.ndarray | float, max_step: float, return_original: bool = False,
    every: int = 1,
):
    """``shortcut_path`` of the (K, 7) path, each shortcut cut into steps of at most ``step`` rad per joint
    (``resample_steps``) and checked as the judge's dense check samples those steps (``max_step`` within each;
    the search with ``every``, see ``shortcut_path``); between kept vertices that are neighbours, the original
    step. Returns (K', 7), the same ends (and, with ``return_original``, a (K' - 1,) bool mask of the segments
    that are original steps, not shortcuts)."""
    path = check_q(path)
    _, kept = shortcut_path(path, oracle, max_step, return_indices=True, step=step, every=every)
    out, original = [path[:1]], []
    for i, j in itertools.pairwise(kept):
        seg = resample_steps(path[[i, j]], step) if j > i + 1 else path[i : j + 1]
        out.append(seg[1:])
        original.append(np.full(len(seg) - 1, j == i + 1))
    path_out = np.vstack(out)
    if not return_original:
        return path_out
    return path_out, (np.concatenate(original) if original else np.zeros(0, dtype=bool))


def resample_steps(poly: np.ndarray, step: np.ndarray | float) -> np.ndarray:
    """The polyline ``poly`` (V, 7) with each segment cut into the fewest equal steps whose every joint moves at
    most ``step`` (rad; scalar or (7,)): (K, 7), every vertex kept."""
    poly = check_q(poly)
    step = np.broadcast_to(np.asarray(step, dtype=np.float64), (7,))
    if np.any(step <= 0):
        raise ValueError(f"the step bound must be > 0 rad per joint, got {step}")
    if len(poly) < 2:
        return poly.copy()
    d = np.diff(poly, axis=0)
    n = np.maximum(1, np.ceil(np.max(np.abs(d) / step, axis=1) - 1e-9).astype(int))  # steps per segment
    seg = np.repeat(np.arange(len(d)), n)
    t = (np.concatenate([np.arange(1, k + 1) for k in n]) / np.repeat(n, n))[:, None]
    return np.vstack([poly[:1], poly[seg] + t * d[seg]])


def knots_on_polyline(poly: np.ndarray, n: int) -> np.ndarray:
    """(n, 7) knots on the polyline ``poly`` (V, 7) with every vertex a knot (``n >= V``): the extra knots go
    to the longest segments (largest remainder of ``n - 1`` segments shared by length), evenly inside each."""
    poly = check_q(poly)
    V = len(poly)
    if n < V:
        raise ValueError(f"{n} knots cannot hold a polyline of {V} vertices")
    if V == 1:
        return np.repeat(poly, n, axis=0)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    share = (n - 1) * seg / max(seg.sum(), 1e-300)
    parts = np.maximum(1, np.floor(share).astype(int))
    while parts.sum() > n - 1:  # the floor of 1 per segment can overshoot: take from the most generous
        parts[np.argmax(np.where(parts > 1, parts - share, -np.inf))] -= 1
    while parts.sum() < n - 1:
        parts[np.argmax(share - parts)] += 1
    knots = [poly[0]]
    for a, b, k in zip(poly[:-1], poly[1:], parts, strict=True):
        t = np.arange(1, k + 1)[:, None] / k
        knots.extend(a + t * (b - a))
    return np.asarray(knots)


class ExactClearance(SceneField):
    """Drake's exact clearance from a ``DrakeOracle``: min signed distance over robot-scene and robot-self
    pairs (m), capped at ``max_distance``, with its gradient (m/rad)."""

    name = "exact"
    units = "m"

    def __init__(self, oracle, max_distance: float = 0.1) -> None:
        super().__init__(Scene())
        if not hasattr(oracle, "min_distance"):
            raise ValueError(
                f"exact rows need a DrakeOracle (min_distance); got {type(oracle).__name__}: "
                "pass oracle=DrakeOracle.for_problem(problem)"
            )
        self.oracle = oracle
        self.max_distance = float(max_distance)

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        r = self.oracle.min_distance(q, max_distance=self.max_distance, include_self=True)
        return FieldResult(r.distance, r.grad)


@dataclass
class CollidingSamples:
    """Colliding stretches of a knot path under the dense check.

    Attributes:
        weights: (S, N) interpolation weights on the N knots of the first, middle and last dense
            configurations of each colliding stretch (a stretch that spans several segments is split at the
            knots); ``weights @ knots`` gives the (S, 7) configurations, in path order.
        tau: (S,) their positions along the path, in [0, 1] of the knot index range.
        n_colliding: colliding dense configurations in all.
    """

    weights: np.ndarray
    tau: np.ndarray
    n_colliding: int


def colliding_samples(path: np.ndarray, oracle, max_step: float = GUARD_STEP_RAD) -> CollidingSamples:
    """Every colliding stretch of the (N, 7) knot ``path`` at the dense check's resolution (``max_step`` rad
    per joint), checked with ``oracle.in_collision`` (the whole path, not only up to the first collision)."""
    path = check_q(path)
    N = len(path)
    dense, owner = densify(path, max_step)
    hit = np.asarray(oracle.in_collision(dense), dtype=bool)
    if not hit.any():
        return CollidingSamples(np.zeros((0, N)), np.zeros(0), 0)
    # Runs of colliding samples within one segment: one row per colliding stretch of each segment.
    seg_of = np.minimum(owner, N - 2)
    same_prev = np.concatenate([[False], hit[:-1] & (seg_of[1:] == seg_of[:-1])])
    same_next = np.concatenate([hit[1:] & (seg_of[1:] == seg_of[:-1]), [False]])
    starts = np.flatnonzero(hit & ~same_prev)
    ends = np.flatnonzero(hit & ~same_next) + 1  # [start, end) of each run
    # Each stretch's first, middle and last samples (one or two when it is that short).
    mids = np.unique(np.concatenate([starts, (starts + ends - 1) // 2, ends - 1]))
    seg = seg_of[mids]
    d = path[seg + 1] - path[seg]
    t = np.einsum("ij,ij->i", dense[mids] - path[seg], d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    t = np.clip(t, 0.0, 1.0)
    W = np.zeros((len(mids), N))
    W[np.arange(len(mids)), seg] = 1.0 - t
    W[np.arange(len(mids)), seg + 1] += t
    return CollidingSamples(W, (seg + t) / (N - 1), int(hit.sum()))
