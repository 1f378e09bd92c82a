"""Install a MotionBenchMaker dataset (folder, archive or URL) into the data home, all files checked first.

Nothing is half-installed: the source is copied into a staging folder inside the data home, every file of the
copy is checked, and the copy is swapped in with one rename; if anything fails before that, the previous
installation is untouched.
"""

from __future__ import annotations

import ctypes
import datetime as _dt
import json
import os
import shutil
import stat
import sys
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
from collections.abc import Callable
from pathlib import Path

from .errors import DataNotFoundError, InvalidDatasetError, MBMDataError
from .store import MANIFEST, data_home, list_indices, recorded_source
from .validate import check_dataset, problem_sets

EXTRAS = ("LICENSE", "README.md")
"""Top-level files of the dataset copied along with ``problems/``."""
_LAYOUT = "problems/<set>/sceneNNNN.yaml + requestNNNN.yaml (+ pathNNNN.yaml)"


def find_problems_root(folder: Path) -> Path:
    """The folder under ``folder`` that holds ``problems/<set>/scene*.yaml`` (the folder itself or below)."""
    folder = Path(folder)
    for cand in [folder, *sorted(p.parent for p in folder.rglob("problems") if p.is_dir())]:
        probs = cand / "problems"
        if probs.is_dir() and any(probs.glob("*/scene*.yaml")):
            return cand
    if any(folder.glob("*/scene*.yaml")):  # given the problems/ folder itself
        if folder.name == "problems":
            return folder.parent
        raise DataNotFoundError(f"{folder} holds set folders but is not named 'problems': pass the folder above "
                                f"problems/ (the dataset layout is {_LAYOUT})")
    raise DataNotFoundError(f"{folder} holds no MotionBenchMaker problems: expected {_LAYOUT} in it or below; "
                            "pass the folder of the dataset, or its .zip/.tar.gz archive or URL")


def _extract(archive: Path, into: Path) -> None:
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                z.extractall(into)
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive) as t:
                t.extractall(into, filter="data")
        else:
            raise MBMDataError(f"{archive}: not a zip or tar archive (give a folder, a .zip, a .tar(.gz) or an http(s) URL)")
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as e:
        raise MBMDataError(f"{archive}: the archive is damaged or truncated ({type(e).__name__}: {e}); download it again") from None


def _writable_copy(src: str, dst: str) -> None:
    shutil.copyfile(src, dst)
    os.chmod(dst, 0o644)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _remove_tree(path: Path) -> None:
    """``rm -rf path``, read-only folders included."""

    def retry(func, p, _exc):
        os.chmod(os.path.dirname(p), stat.S_IRWXU)
        func(p)

    if path.exists():
        kw = {"onexc": retry} if sys.version_info >= (3, 12) else {"onerror": retry}
        shutil.rmtree(path, **kw)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def swap_in(new: Path, target: Path) -> None:
    """Put folder ``new`` at ``target``; an existing ``target`` ends up at ``new``'s path (for the caller to remove)."""
    if not target.exists():
        os.rename(new, target)
    elif not _exchange(new, target):  # two renames: a crash between them leaves the old tree at new.old
        old = new.with_name(new.name + ".old")
        os.rename(target, old)
        os.rename(new, target)
        os.rename(old, new)


def _source_folder(src: str, tmp: Path) -> tuple[Path, str | None]:
    """The folder to install from (an archive or URL extracted into ``tmp``) and, for those, the archive's name."""
    if src.startswith(("http://", "https://")):
        archive = tmp / "download"
        try:
            urllib.request.urlretrieve(src, archive)
        except (urllib.error.URLError, OSError, ValueError) as e:
            raise MBMDataError(f"--source {src}: download failed ({e}); check the URL or download it yourself and pass the file") from None
        _extract(archive, tmp / "x")
        return tmp / "x", src
    path = Path(src).expanduser()
    if not path.exists():
        raise DataNotFoundError(f"--source {path} does not exist (give a folder, a .zip/.tar.gz archive or an http(s) URL)")
    if path.is_file():
        _extract(path, tmp / "x")
        return tmp / "x", str(path.resolve())
    return path, None


def install(
    source: str | Path, dest: Path | None = None, force: bool = False, progress: Callable[[str], None] | None = None
) -> dict[str, int]:
    """Check, then install a dataset from a folder, a .zip/.tar(.gz) archive or an http(s) URL into ``dest``.

    The source's ``problems/`` is copied into a staging folder inside ``dest`` and every scene, request and path
    file of the copy is parsed; one bad file and nothing is installed (``InvalidDatasetError`` lists every bad
    file, named by its path in the source). A set of the source replaces the installed set of that name; other
    installed sets are kept, unless ``force`` (then the installation holds exactly the source's sets).

    Returns the per-set problem counts of the installation.
    """
    dest = data_home() if dest is None else Path(dest).expanduser()
    src = str(source)
    with tempfile.TemporaryDirectory(prefix="mbm-source-") as tmp:
        folder, archive = _source_folder(src, Path(tmp))
        root = find_problems_root(folder)
        if archive is None:
            label, shown = str(Path(src).expanduser().resolve()), str(root) + os.sep
        else:
            inner = root.relative_to(folder).as_posix()
            label, shown = archive, f"{archive}!" + ("" if inner == "." else inner + "/")
        try:
            return _stage_check_swap(root, dest, force, label, shown, progress)
        except OSError as e:
            raise MBMDataError(
                f"cannot install into {dest}: {e.strerror or e} ({e.filename or dest}); the previous installation, if "
                "any, is unchanged. Free disk space or fix the permissions, or pick another place with --dest or "
                "MBM_DATA_DIR"
            ) from None


def _stage_check_swap(
    root: Path, dest: Path, force: bool, source: str, shown: str, progress: Callable[[str], None] | None
) -> dict[str, int]:
    """Copy ``root/problems`` into a staging folder in ``dest``, check the copy, swap it in; ``shown``: how error
    messages name the staging folder (the source folder, or ``ARCHIVE!``)."""
    created = not dest.exists()
    dest.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".install-", dir=dest))
    try:
        staged = staging / "problems"
        shutil.copytree(root / "problems", staged, copy_function=_writable_copy)
        for d in (staged, *staged.rglob("*")):
            if d.is_dir():
                os.chmod(d, 0o755)
        try:
            counts = check_dataset(staging, progress)
        except InvalidDatasetError as e:
            raise InvalidDatasetError(source, e.problems, shown_as=(str(staging) + os.sep, shown)) from None
        except MBMDataError as e:
            raise MBMDataError(str(e).replace(str(staging) + os.sep, shown)) from None
        for d in problem_sets(staged):
            if d.name not in counts:  # another robot's set
                _remove_tree(d)
        target = dest / "problems"
        if target.is_dir() and not force:
            for old in target.iterdir():
                if old.is_dir() and not (staged / old.name).exists():
                    shutil.copytree(old, staged / old.name, copy_function=_link_or_copy)
        for name in EXTRAS:
            if (root / name).is_file():
                _writable_copy(str(root / name), str(staging / name))
        all_counts = {d.name: len(list_indices(d.name, staging)) for d in problem_sets(staged)}
        if Path(source) == dest.resolve():  # reinstalled from the data home itself: keep the original source
            source = recorded_source(dest) or source
        manifest = {
            "source": source,
            "installed_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "sets": all_counts,
        }
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        swap_in(staged, target)
        for name in (*EXTRAS, MANIFEST):
            if (staging / name).is_file():
                os.replace(staging / name, dest / name)
        return all_counts
    except BaseException:
        if created:
            _remove_tree(staging)
            shutil.rmtree(dest, ignore_errors=True)
        raise
    finally:
        _remove_tree(staging)
