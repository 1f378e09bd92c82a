"""Checking a MotionBenchMaker folder before it is installed: the file layout of each set, then every file of every problem."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

from .errors import DataNotFoundError, InvalidDatasetError, MBMDataError
from .store import read_problem

PROBLEM_FILE = re.compile(r"^(scene|request|path)(\d{4})\.yaml$")
"""The files of problem NNNN of a set; other files (``config.yaml``) are copied but not read."""
_ROBOT = re.compile(r"^robot_model_name:[ \t]*[\"']?([^\s\"']+)", re.M)


def set_robot(set_dir: Path) -> str:
    """The ``robot_model_name`` of a set's first scene ("panda" if it names none or cannot be read)."""
    scenes = sorted(Path(set_dir).glob("scene[0-9][0-9][0-9][0-9].yaml"))
    try:
        m = _ROBOT.search(scenes[0].read_text(errors="replace")) if scenes else None
    except OSError:
        m = None
    return m.group(1) if m else "panda"


def problem_sets(problems: Path) -> list[Path]:
    """The set folders under ``problems`` that hold at least one problem file, sorted by name."""
    return sorted(d for d in Path(problems).iterdir() if d.is_dir() and any(PROBLEM_FILE.match(f.name) for f in d.iterdir()))


def check_layout(set_dir: Path) -> tuple[list[int], list[tuple[int, MBMDataError]]]:
    """Indices of the complete problems of a set (a scene and a request each) and an error per incomplete one."""
    files: dict[str, set[int]] = {"scene": set(), "request": set(), "path": set()}
    for f in Path(set_dir).iterdir():
        if m := PROBLEM_FILE.match(f.name):
            files[m.group(1)].add(int(m.group(2)))
    scenes, requests = files["scene"], files["request"]
    errors: list[tuple[int, MBMDataError]] = []
    for kind, have, lack in (("request", scenes, requests), ("scene", requests | files["path"], scenes)):
        for i in sorted(have - lack):
            errors.append((i, DataNotFoundError(f"{Path(set_dir) / f'{kind}{i:04d}.yaml'} is missing (every problem needs "
                                                "a sceneNNNN.yaml and a requestNNNN.yaml; pathNNNN.yaml is optional)")))
    if 0 in scenes | requests:
        errors.append((0, DataNotFoundError(f"{set_dir}: problem numbers start at 1 (scene0001.yaml), found scene0000/request0000")))
    return sorted(i for i in scenes & requests if i > 0), errors


def check_dataset(root: Path, progress: Callable[[str], None] | None = None) -> dict[str, int]:
    """Parse every scene, request and path file under ``root/problems``; return ``{set: problem count}``.

    Sets of another robot (MBM's ``*_fetch`` sets: their scenes name it) are skipped, with a ``progress`` note.
    Raises ``InvalidDatasetError`` naming each bad file (set, problem index, path, reason) after reading them all.
    """
    problems = Path(root) / "problems"
    sets = problem_sets(problems)
    if not sets:
        raise DataNotFoundError(f"{problems}: no problem sets found (expected problems/<set>/sceneNNNN.yaml files)")
    counts: dict[str, int] = {}
    errors: list[tuple[str, int, MBMDataError]] = []
    for set_dir in sets:
        robot = set_robot(set_dir)
        if robot != "panda":
            if progress:
                progress(f"skipped {set_dir.name}: a {robot!r} set (this package reads Franka Panda problems only)")
            continue
        indices, layout_errors = check_layout(set_dir)
        bad = [(set_dir.name, i, e) for i, e in layout_errors]
        for i in indices:
            try:
                read_problem(set_dir, set_dir.name, i)
            except MBMDataError as e:
                bad.append((set_dir.name, i, e))
        errors.extend(bad)
        counts[set_dir.name] = len(indices)
        if progress:
            progress(f"checked {set_dir.name}: {len(indices)} problems" + (f", {len(bad)} bad file(s)" if bad else ""))
    if errors:
        raise InvalidDatasetError(str(root), errors)
    if not counts:
        raise DataNotFoundError(f"{problems}: no Franka Panda problem sets (only sets of other robots)")
    return counts
