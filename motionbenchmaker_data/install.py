"""Install a MotionBenchMaker dataset (folder, archive or URL) into the data home and validate it."""

from __future__ import annotations

import shutil
import tarfile
import tempfile
import urllib.request
import zipfile
from pathlib import Path

from .errors import DataNotFoundError, MBMDataError
from .store import data_home


def find_problems_root(folder: Path) -> Path:
    """The folder under ``folder`` that holds ``problems/<set>/scene*.yaml`` (the folder itself or below)."""
    folder = Path(folder)
    for cand in [folder, *sorted(p.parent for p in folder.rglob("problems") if p.is_dir())]:
        probs = cand / "problems"
        if probs.is_dir() and any(probs.glob("*/scene*.yaml")):
            return cand
    if any(folder.glob("*/scene*.yaml")):  # given the problems/ folder itself
        return folder.parent if folder.name == "problems" else folder
    raise MBMDataError(f"{folder} does not contain problems/<set>/sceneNNNN.yaml files")


def validate_layout(root: Path) -> dict[str, int]:
    """Check every set has matching scene/request files; return {set: problem count}."""
    counts: dict[str, int] = {}
    problems = Path(root) / "problems"
    for set_dir in sorted(p for p in problems.iterdir() if p.is_dir()):
        scenes = {p.name[5:9] for p in set_dir.glob("scene[0-9][0-9][0-9][0-9].yaml")}
        requests = {p.name[7:11] for p in set_dir.glob("request[0-9][0-9][0-9][0-9].yaml")}
        if not scenes:
            continue
        if scenes != requests:
            diff = sorted(scenes ^ requests)[:5]
            raise MBMDataError(f"{set_dir}: scene and request files do not match (e.g. problem {diff})")
        counts[set_dir.name] = len(scenes)
    if not counts:
        raise MBMDataError(f"{problems}: no problem sets found")
    return counts


def _extract(archive: Path, into: Path) -> None:
    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as z:
            z.extractall(into)
    elif tarfile.is_tarfile(archive):
        with tarfile.open(archive) as t:
            t.extractall(into, filter="data")
    else:
        raise MBMDataError(f"{archive}: not a zip or tar archive")


def install(source: str | Path, dest: Path | None = None, force: bool = False) -> dict[str, int]:
    """Copy a dataset from a folder, a .zip/.tar(.gz) archive or an http(s) URL into ``dest``.

    Returns the per-set problem counts of what was installed.
    """
    dest = data_home() if dest is None else Path(dest)
    src = str(source)
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        if src.startswith(("http://", "https://")):
            archive = tmp_path / "download"
            urllib.request.urlretrieve(src, archive)
            _extract(archive, tmp_path / "x")
            folder = tmp_path / "x"
        else:
            path = Path(src).expanduser()
            if not path.exists():
                raise DataNotFoundError(f"--source {path} does not exist")
            if path.is_file():
                _extract(path, tmp_path / "x")
                folder = tmp_path / "x"
            else:
                folder = path
        root = find_problems_root(folder)
        counts = validate_layout(root)
        target = dest / "problems"
        if target.exists() and force:
            shutil.rmtree(target)
        target.mkdir(parents=True, exist_ok=True)
        for set_name in counts:
            shutil.copytree(root / "problems" / set_name, target / set_name, dirs_exist_ok=True)
            for f in (target / set_name).rglob("*"):
                if f.is_file():
                    f.chmod(0o644)
        for extra in ("LICENSE", "README.md"):
            if (root / extra).is_file():
                shutil.copy(root / extra, dest / extra)
                (dest / extra).chmod(0o644)
    return validate_layout(dest)
