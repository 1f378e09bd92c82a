"""A greedy bidirectional connect: a strategy that wraps a drive (``Escapes.drive``, or any ``Drive``).

When the drive from the start is stuck, drive from the goal to the start (the reverse problem), then alternately
from one path's end to the other path's node nearest to it, at most ``rounds`` drives, until one ends within
``goal_tol`` of its node (as RRT-Connect, with two paths instead of trees). The path is then the start's run up
to the meeting node followed by the goal's run reversed; with a segment checker (the Drake safety filter or the
field's ``FieldGuard``) the joining segment must also pass its check, unless the meeting node is a fixed end (the
start or the goal), which a drive reaches within ``goal_tol`` as the forward drive reaches the goal. ``ReactivePlanner.plan`` composes it from ``ReactiveOptions`` (``connect``,
``seed``) around the escapes; on its own::

    escapes = Escapes(n=5, radius=0.5, steps=25, growth=1.0)
    state = RunState(path=[start], rng=np.random.default_rng(0), goal=goal)
    failure = Connect(rounds=4, seed=0).drive(partial(escapes.drive, planner), state, goal)
    path = np.asarray(state.path)                          # (K, 7) rad, start to goal when failure is None
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .leg import RunState
from .status import Failure, PlanStatus

Drive = Callable[[RunState, np.ndarray], Failure | None]
"""A drive: ``drive(state, aim)`` steps ``state`` from ``state.path[-1]`` towards ``aim`` (7,) rad; None when it
ends within ``goal_tol`` of the aim, else the ``Failure``."""

JOIN_COLLIDES = "the two ends met but the joining segment collides"
"""The failure reason when the drives meet on a segment that the run's segment checker rejects."""


@dataclass(frozen=True)
class Connect:
    """At most ``rounds`` drives alternating between the two ends, wrapping a ``Drive``.

    Attributes:
        rounds: the drives after the stuck forward one (0: the forward drive alone).
        seed: the run's seed: the drives from the goal draw from ``np.random.default_rng(seed + 1)`` (the start's
            from its own state's stream, ``seed`` in ``ReactivePlanner``).
    """

    rounds: int
    seed: int = 0
    plain: int = 0

    def __post_init__(self) -> None:
        if self.rounds < 0:
            raise ValueError(f"Connect: rounds must be >= 0 (0: off), got {self.rounds}")
        if self.plain < 0:
            raise ValueError(f"Connect: plain must be >= 0 (drives made with plain_drive), got {self.plain}")

    def drive(
        self, drive: Drive, fwd: RunState, goal: np.ndarray, plain_drive: Drive | None = None
    ) -> Failure | None:
        """Drive ``fwd`` to ``goal`` (7,) rad; when stuck, connect with drives from the goal (module docstring).

        ``plain_drive`` (e.g. ``Escapes(0).drive``) makes the first ``plain`` drives (the forward one is drive 0,
        round r is drive r) instead of ``drive``, so that the connect starts at the first stuck and the escapes
        come in the later rounds. On success ``fwd.path`` is the joined path (start to goal) and None is
        returned; else the last drive's failure. ``fwd.n_connect_rounds`` counts the rounds started; the goal's
        counters are added to ``fwd``'s. All drives share ``fwd.k`` (the step counter), ``fwd.safety`` and ``fwd.guard``."""

        def drive_no(i: int) -> Drive:
            return plain_drive if plain_drive is not None and i < self.plain else drive

        failure = drive_no(0)(fwd, goal)
        if failure is None or failure.status is not PlanStatus.STUCK or self.rounds == 0:
            return failure
        guard = fwd.guard
        bwd = RunState(
            path=[goal.copy()], rng=np.random.default_rng(self.seed + 1), goal=fwd.goal, floor=fwd.floor,
            safety=fwd.safety, guard=guard, k=fwd.k,
        )
        for rounds in range(1, self.rounds + 1):
            fwd.n_connect_rounds = rounds
            mover, other = (bwd, fwd) if rounds % 2 else (fwd, bwd)
            # Round 1 drives from the goal to the start (the reverse problem); later rounds to the other path's
            # node nearest to the mover's end (the paths may join anywhere).
            nodes = np.asarray(other.path)
            j = 0 if rounds == 1 else int(np.argmin(np.linalg.norm(nodes - mover.path[-1], axis=1)))
            mover.k = max(fwd.k, bwd.k)
            why = drive_no(rounds)(mover, nodes[j].copy())
            fwd.k = bwd.k = mover.k
            if why is None:
                # Node 0 is a fixed end (the start, or the goal): a drive that ends within goal_tol of it has
                # reached it, as the forward drive reaches the goal; any other meeting needs its segment checked.
                if guard is None or j == 0 or guard.segment_free(mover.path[-1], nodes[j]):
                    other.path = other.path[: j + 1]
                    fwd.path += bwd.path[::-1]
                    failure = None
                    break
                why = Failure(PlanStatus.GOAL_NOT_REACHED, JOIN_COLLIDES)
            failure = why
            if why.status is not PlanStatus.STUCK:
                break
        fwd.merge_counts(bwd)
        return failure
