"""Where the dataset lives, and loading problems from it."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import CorruptedFileError, DataNotFoundError, MalformedFileError
from .parse import DOC, parse_path, parse_request, parse_scene
from .problem import Problem

INSTALL_HINT = "python -m motionbenchmaker_data install --source DIR|ARCHIVE|URL"
_SCENE_RE = re.compile(r"^scene(\d{4})\.yaml$")
MANIFEST = "INSTALL.json"
"""Written by ``install`` into the data home: the source it installed from, when, and the per-set counts."""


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


def _spans(indices: list[int]) -> str:
    """``[1, 2, 3, 7]`` -> ``"1-3, 7"``."""
    runs: list[list[int]] = []
    for i in sorted(indices):
        if runs and runs[-1][1] == i - 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}-{b}" if b > a else str(a) for a, b in runs) or "none"


def recorded_source(root: Path) -> str | None:
    """The ``--source`` the installation at ``root`` was made from (None if it has no readable manifest)."""
    try:
        source = json.loads((Path(root) / MANIFEST).read_text()).get("source")
    except (OSError, ValueError, AttributeError):
        return None
    return source if isinstance(source, str) and source else None


def reinstall_hint(root: Path) -> str:
    """How to repair the installation at ``root``: the install command, with the source recorded at install time."""
    root = Path(root)
    source = recorded_source(root) or "DIR|ARCHIVE|URL"
    dest = "" if root.resolve() == data_home().resolve() else f" --dest {root}"
    return f"The installed data is damaged: re-run `python -m motionbenchmaker_data install --source {source}{dest}`"


def read_problem(set_dir: Path, set_name: str, index: int) -> Problem:
    """Parse problem ``index`` from its files in ``set_dir`` (no cache); every bad file raises ``MalformedFileError``."""
    d = Path(set_dir)
    scene, request, path = (d / f"{kind}{index:04d}.yaml" for kind in ("scene", "request", "path"))
    for f in (scene, request):
        if not f.is_file():
            raise DataNotFoundError(f"{f} is missing: problem {set_name}/{index:04d} is not installed")

    def parsed(parser, f: Path):
        try:
            return parser(f)
        except MalformedFileError:
            raise
        except Exception as e:  # a parser bug must still name the file, not show a stack trace
            raise MalformedFileError(f, DOC, f"could not be parsed ({type(e).__name__}: {e})") from None

    start, goal, fingers = parsed(parse_request, request)
    return Problem(
        set_name=set_name,
        index=index,
        obstacles=parsed(parse_scene, scene),
        start=start,
        goal=goal,
        start_fingers=fingers,
        path=parsed(parse_path, path) if path.is_file() else None,
    )


@lru_cache(maxsize=256)
def _load_cached(set_dir: str, set_name: str, index: int) -> Problem:
    try:
        return read_problem(Path(set_dir), set_name, index)
    except MalformedFileError as e:
        raise CorruptedFileError(e.path, e.field, e.reason, reinstall_hint(Path(set_dir).parent.parent)) from None


def _check_index(set_name: str, index, root: Path | None) -> int:
    if isinstance(index, bool) or not isinstance(index, (int, np.integer, str)) or not str(index).strip().isdigit():
        raise DataNotFoundError(
            f"problem index must be a whole number >= 1 (MBM's sceneNNNN.yaml), got {index!r}; "
            f"installed problems of {set_name}: {_spans(list_indices(set_name, root))}"
        )
    i = int(str(index).strip())
    if i < 1:
        raise DataNotFoundError(
            f"problem index {i}: indices start at 1 (scene0001.yaml); installed problems of {set_name}: "
            f"{_spans(list_indices(set_name, root))}"
        )
    return i


def load_problem(set_name: str, index: int, root: Path | None = None) -> Problem:
    """Load problem ``index`` (1-based) of ``set_name``; arrays are shared with a cache, do not mutate.

    Raises ``DataNotFoundError`` for an unknown set or index, ``CorruptedFileError`` for a broken installed file.
    """
    d = _set_dir(set_name, root)
    i = _check_index(set_name, index, root)
    try:
        return _load_cached(str(d.resolve()), set_name, i)
    except CorruptedFileError:
        raise
    except DataNotFoundError as e:
        raise DataNotFoundError(f"{e}; installed problems of {set_name}: {_spans(list_indices(set_name, root))}") from None


def iter_problems(set_name: str, root: Path | None = None, indices: list[int] | None = None) -> Iterator[Problem]:
    """Yield the problems of a set (all, or the given 1-based indices) in index order."""
    for i in list_indices(set_name, root) if indices is None else indices:
        yield load_problem(set_name, i, root)
