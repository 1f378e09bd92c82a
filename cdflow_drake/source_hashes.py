"""The SHA-256 of the source of every project module a run loaded: what makes a result stale.

A run records ``{module name: sha256 of its source file}`` (``run.json``'s ``modules``) for the project modules
(``PROJECT_PACKAGES``, and the modules of the registered planners, so a planner of one's own counts too) loaded by
the code that produced its results: the main process's (``loaded_hashes`` when ``run_metadata`` is called) and
each worker process's (``new_hashes``: what a worker loaded since it last reported, sent with its results and
added to the run's record by ``add_to_run``). ``current_hash`` is the hash of a module's source as it is now (how
``benchmarks.report`` compares): a changed hash, or a module that is gone, means the code that made the results
has changed since.

Only Python sources are hashed; data files are not (the weights are recorded on their own by
``provenance.weights_metadata``).
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from pathlib import Path

PROJECT_PACKAGES: tuple[str, ...] = ("cdflow_drake", "benchmarks", "motionbenchmaker_data")
"""The top-level packages whose modules a run records."""

_FILE_HASHES: dict[str, str] = {}
_REPORTED: dict[str, set[str]] = {}
_RUN: dict[str, str] | None = None


def file_hash(path: str | Path) -> str:
    """SHA-256 (hex) of the file ``path``."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _registered_planner_modules() -> set[str]:
    from .planners.registry import get_planner, planner_names

    return {get_planner(n).module_name for n in planner_names()}


def _source_of(module) -> str | None:
    f = getattr(module, "__file__", None)
    return f if isinstance(f, str) and f.endswith(".py") else None


def loaded_hashes() -> dict[str, str]:
    """``{name: sha256}`` of the project modules loaded in this process (``__main__`` under its real name), each
    hashed once per process (the source it was loaded from, read when first hashed)."""
    planners = _registered_planner_modules()
    out: dict[str, str] = {}
    for key, module in list(sys.modules.items()):
        spec = getattr(module, "__spec__", None)
        name = getattr(spec, "name", None) or key
        if name.startswith("__") or not (name.partition(".")[0] in PROJECT_PACKAGES or name in planners):
            continue
        path = _source_of(module)
        if path is None:
            continue
        if path not in _FILE_HASHES:
            try:
                _FILE_HASHES[path] = file_hash(path)
            except OSError:
                continue
        out[name] = _FILE_HASHES[path]
    return dict(sorted(out.items()))


def new_hashes(token: str) -> dict[str, str]:
    """The project modules this process loaded that it has not yet reported for ``token`` (one run), marked as
    reported: what a worker sends with its next results."""
    seen = _REPORTED.setdefault(token, set())
    new = {k: v for k, v in loaded_hashes().items() if k not in seen}
    seen.update(new)
    return new


def start_run(hashes: dict[str, str]) -> dict[str, str]:
    """Make ``hashes`` the record of the run this process is now running (``add_to_run`` adds to it); returns it."""
    global _RUN
    _RUN = hashes
    return hashes


def add_to_run(hashes: dict[str, str]) -> None:
    """Add modules a worker loaded to the record of the run started last in this process (``start_run``; the
    first hash reported for a module counts)."""
    if _RUN is not None:
        for name, h in hashes.items():
            _RUN.setdefault(name, h)


def current_hash(name: str) -> str | None:
    """SHA-256 of module ``name``'s source as it is found now (the file the next import would load); None if
    the module is gone (or cannot be found)."""
    try:
        spec = importlib.util.find_spec(name)
    except Exception:  # not found, or a parent package that no longer imports: it cannot be loaded either
        return None
    origin = getattr(spec, "origin", None)
    if not origin or not str(origin).endswith(".py"):
        return None
    try:
        return file_hash(origin)
    except OSError:
        return None
