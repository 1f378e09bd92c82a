"""How a planning run ended: ``PlanStatus``, decided where the run ends, with the detail string beside it.

Light on purpose (no numpy, CasADi or Drake): the benchmark tables read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class PlanStatus(StrEnum):
    """The kind of a run's outcome (``PlanResult.status``; ``failure_reason`` holds the detail).

    ``succeeded``: goal reached and the dense check free. ``collides``: the dense check found a collision.
    ``goal_not_reached``: the run ended away from the goal (step cap, goal outside the limits, the connect's
    ends met on a colliding segment). ``stuck``: no progress towards the goal (a local minimum).
    ``solver_failed``: the solver reported a failure or raised, or no path was found. ``timeout``: the time
    limit. ``field_error``: the field could not be built or evaluated. ``unverified``: no dense check ran (no
    oracle, or the check itself failed). ``error``: anything else that went wrong (a bug, caught only at the
    benchmark boundary).
    """

    SUCCEEDED = "succeeded"
    COLLIDES = "collides"
    GOAL_NOT_REACHED = "goal_not_reached"
    STUCK = "stuck"
    SOLVER_FAILED = "solver_failed"
    TIMEOUT = "timeout"
    FIELD_ERROR = "field_error"
    UNVERIFIED = "unverified"
    ERROR = "error"


@dataclass(frozen=True)
class Failure:
    """Why a run (or one drive of it) stopped short: its ``status`` and the ``reason`` (``failure_reason``)."""

    status: PlanStatus
    reason: str


_PREFIXES: tuple[tuple[str, PlanStatus], ...] = (
    ("error:", PlanStatus.ERROR),
    ("timeout", PlanStatus.TIMEOUT),
    ("stuck", PlanStatus.STUCK),
    ("field ", PlanStatus.FIELD_ERROR),
    ("goal not reached", PlanStatus.GOAL_NOT_REACHED),
    ("goal outside", PlanStatus.GOAL_NOT_REACHED),
    ("step cap", PlanStatus.GOAL_NOT_REACHED),
    ("the two ends met", PlanStatus.GOAL_NOT_REACHED),
    ("path collides", PlanStatus.COLLIDES),
    ("path not verified", PlanStatus.UNVERIFIED),
    ("path check failed", PlanStatus.UNVERIFIED),
)


def status_from_reason(reason: str | None, success: bool) -> PlanStatus:
    """The status that a result line's ``failure_reason`` text implies, for a line with no ``status`` recorded
    (``benchmarks.mbm`` keeps the status in ``extras.jsonl``; a line without an extras entry has none)."""
    if success:
        return PlanStatus.SUCCEEDED
    text = str(reason or "")
    for prefix, status in _PREFIXES:
        if text.startswith(prefix):
            return status
    if not text or text == "failed (no reason given)":
        return PlanStatus.ERROR
    return PlanStatus.SOLVER_FAILED  # "<solver> failed in step k", "... raised ...", "no path found", ...


def row_status(row: dict) -> PlanStatus:
    """A result row's status: its ``status`` entry, else derived by ``status_from_reason``."""
    s = row.get("status")
    if s is not None:
        return PlanStatus(s)
    return status_from_reason(row.get("failure_reason"), bool(row.get("success")))
