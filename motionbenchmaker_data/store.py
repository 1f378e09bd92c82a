"""Where the dataset lives, and loading problems from it."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

from .errors import DataNotFoundError
from .parse import parse_path, parse_request, parse_scene
from .problem import Problem

INSTALL_HINT = "python -m motionbenchmaker_data install --source DIR|ARCHIVE|URL"
_SCENE_RE = re.compile(r"^scene(\d{4})\.yaml$")


def data_home() -> Path:
    """The dataset root: ``$MBM_DATA_DIR``, else ``$XDG_DATA_HOME/motionbenchmaker`` (``~/.local/share``)."""
    env = os.environ.get("MBM_DATA_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(xdg) / "motionbenchmaker"


def problems_dir(root: Path | None = None) -> Path:
    """``<root>/problems``, checked to exist."""
    root = data_home() if root is None else Path(root)
    d = root / "problems"
    if not d.is_dir():
        raise DataNotFoundError(
            f"MotionBenchMaker data not found at {d}. Install it with `{INSTALL_HINT}` "
            "(or point MBM_DATA_DIR at a folder that holds problems/<set>/...)."
        )
    return d


def list_sets(root: Path | None = None) -> list[str]:
    """Names of the installed problem sets, sorted."""
    d = problems_dir(root)
    return sorted(p.name for p in d.iterdir() if p.is_dir() and any(p.glob("scene*.yaml")))


def _set_dir(set_name: str, root: Path | None) -> Path:
    d = problems_dir(root) / set_name
    if not d.is_dir():
        raise DataNotFoundError(f"unknown set {set_name!r}; installed sets: {', '.join(list_sets(root))}")
    return d


def list_indices(set_name: str, root: Path | None = None) -> list[int]:
    """1-based indices of the problems of a set, sorted."""
    d = _set_dir(set_name, root)
    return sorted(int(m.group(1)) for p in d.iterdir() if (m := _SCENE_RE.match(p.name)))


@lru_cache(maxsize=256)
def _load_cached(set_dir: str, set_name: str, index: int) -> Problem:
    d = Path(set_dir)
    scene, request, path = (d / f"{kind}{index:04d}.yaml" for kind in ("scene", "request", "path"))
    for f in (scene, request):
        if not f.is_file():
            raise DataNotFoundError(f"{f} is missing: problem {set_name}/{index:04d} is not installed")
    start, goal, fingers = parse_request(request)
    return Problem(
        set_name=set_name,
        index=index,
        obstacles=parse_scene(scene),
        start=start,
        goal=goal,
        start_fingers=fingers,
        path=parse_path(path) if path.is_file() else None,
    )


def load_problem(set_name: str, index: int, root: Path | None = None) -> Problem:
    """Load problem ``index`` (1-based) of ``set_name``; arrays are shared with a cache, do not mutate."""
    d = _set_dir(set_name, root)
    return _load_cached(str(d.resolve()), set_name, int(index))


def iter_problems(set_name: str, root: Path | None = None, indices: list[int] | None = None) -> Iterator[Problem]:
    """Yield the problems of a set (all, or the given 1-based indices) in index order."""
    for i in list_indices(set_name, root) if indices is None else indices:
        yield load_problem(set_name, i, root)
