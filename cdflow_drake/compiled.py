"""Optional numba compilation of the sub-millisecond query kernels (the ``fast`` extra: ``pip install -e '.[fast]'``).

``HAVE_NUMBA`` is False when numba is not installed, cannot be imported (a broken install), or
``CDFLOW_DRAKE_NO_NUMBA=1`` is set; ``NUMBA_MISSING`` then says which. Without numba the numpy / scipy paths
run: same answers, slower, and no error or warning. ``njit`` compiles with numba's on-disk cache, so a new
process loads the machine code instead of compiling again.
"""

from __future__ import annotations

import os

INSTALL_HINT = "pip install -e '.[fast]'"
"""How to get numba (the ``fast`` extra)."""

NUMBA_MISSING: str | None = None
"""Why numba is not used (None when it is)."""

try:
    if os.environ.get("CDFLOW_DRAKE_NO_NUMBA", "") not in ("", "0"):
        raise ImportError("disabled by CDFLOW_DRAKE_NO_NUMBA")
    import numba as _numba

    HAVE_NUMBA = True
except Exception as exc:  # not installed (ImportError) or broken (e.g. a numpy it does not support)
    _numba = None
    HAVE_NUMBA = False
    NUMBA_MISSING = f"{type(exc).__name__}: {exc}"


def njit(fn=None, **options):
    """``numba.njit(cache=True, nogil=True, **options)`` of ``fn``, or ``fn`` itself without numba (callers check
    ``HAVE_NUMBA``). Used bare (``@njit``) or with numba options (``@njit(fastmath={"contract"})``)."""
    if fn is None:
        return lambda f: njit(f, **options)
    if _numba is None:
        return fn
    return _numba.njit(cache=True, nogil=True, **options)(fn)
