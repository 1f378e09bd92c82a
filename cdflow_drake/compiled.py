"""Optional numba compilation of the sub-millisecond query kernels.

``HAVE_NUMBA`` is False when numba is not installed or ``CDFLOW_DRAKE_NO_NUMBA=1`` is set (then the numpy /
scipy paths run: same answers, slower). ``njit`` compiles with numba's on-disk cache, so a new process loads
the machine code instead of compiling again.
"""

from __future__ import annotations

import os

try:
    if os.environ.get("CDFLOW_DRAKE_NO_NUMBA", "") not in ("", "0"):
        raise ImportError("disabled by CDFLOW_DRAKE_NO_NUMBA")
    import numba as _numba

    HAVE_NUMBA = True
except ImportError:
    _numba = None
    HAVE_NUMBA = False


def njit(fn):
    """``numba.njit(cache=True)`` of ``fn``, or ``fn`` itself without numba (callers check ``HAVE_NUMBA``)."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)
