"""Panda arm joint limits, named.

``DATASHEET`` are Franka's datasheet limits (the URDF's). ``MBM`` are the limits MotionBenchMaker's problems
respect: its MoveIt model allowed joint 4 slightly past the datasheet's upper bound (3 visible goals reach
+0.0166 rad, the datasheet stops at -0.0698 rad). MBM's robowflex URDF is not available here, so ``MBM``
widens only joint 4's upper bound, to +0.0175 rad, the smallest round bound that holds every visible
start, goal and reference waypoint; all other joints equal the datasheet's.

``VELOCITY_LIMITS`` and ``ACCELERATION_LIMITS`` are the datasheet's joint velocity and acceleration limits, the ones
``cdflow_drake.timing`` time-parameterises a path within (``JERK_LIMITS``: for reference; TOPP-RA's profiles have
piecewise-constant path acceleration and do not bound jerk). Source: Franka Control Interface documentation,
"Robot and interface specifications", limits in joint space (frankaemika.github.io/docs/control_parameters.html).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointLimits:
    """Box limits of the 7 arm joints (rad)."""

    name: str
    lower: np.ndarray
    upper: np.ndarray

    def contains(self, q: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """(B,) bool: each row of ``q`` (B, 7) lies inside the limits (with ``tol``)."""
        q = np.atleast_2d(q)
        return np.all((q >= self.lower - tol) & (q <= self.upper + tol), axis=-1)

    def clip(self, q: np.ndarray) -> np.ndarray:
        """``q`` clipped into the limits."""
        return np.clip(q, self.lower, self.upper)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 7) uniform samples."""
        return rng.uniform(self.lower, self.upper, size=(n, 7))


DATASHEET = JointLimits(
    "datasheet",
    np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
)
MBM = JointLimits("mbm", DATASHEET.lower.copy(), DATASHEET.upper.copy())
MBM.upper[3] = 0.0175

VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
"""Joint velocity limits, rad/s (Franka datasheet)."""
ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
"""Joint acceleration limits, rad/s^2 (Franka datasheet)."""
JERK_LIMITS = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])
"""Joint jerk limits, rad/s^3 (Franka datasheet; not enforced by ``cdflow_drake.timing``)."""
for _a in (VELOCITY_LIMITS, ACCELERATION_LIMITS, JERK_LIMITS):
    _a.flags.writeable = False

LIMITS = {"datasheet": DATASHEET, "mbm": MBM}


def get_limits(name: str | JointLimits) -> JointLimits:
    """Limits by name (``datasheet`` or ``mbm``)."""
    if isinstance(name, JointLimits):
        return name
    try:
        return LIMITS[name]
    except KeyError:
        raise ValueError(f"unknown joint limits {name!r}; valid: {', '.join(LIMITS)}") from None
