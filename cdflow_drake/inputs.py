"""Input checks of configurations and points, shared by the ground truth (``oracle``) and the fields.

The lowest layer: numpy only, so that the oracle does not depend on the fields it judges.
"""

from __future__ import annotations

import numpy as np


def check_q(q: np.ndarray) -> np.ndarray:
    """``q`` as a (B, 7) float64 array; a clear error for a wrong shape or a NaN/inf."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"q must have shape (7,) or (B, 7) (Panda arm joints, rad), got {np.shape(q)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("q contains NaN or inf; pass finite joint positions (rad)")
    return arr


def check_points(points: np.ndarray) -> np.ndarray:
    """``points`` as a (M, 3) float64 array, finite."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3) (world frame, metres), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("points contain NaN or inf")
    return arr
