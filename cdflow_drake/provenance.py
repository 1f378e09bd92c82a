"""What produced a result: ``run_metadata`` (the top of every ``run.json``, and of ``evaluate --mbm``'s JSON).

Versions, git commit, machine, command line and start time of an invocation; the path and SHA-256 of the weights
each learned field loads (``weights_metadata``); and the source hashes of the project modules loaded
(``modules``: ``source_hashes``; the runner adds the modules its workers load as their results come in).

Staleness: ``check_modules`` and ``check_weights`` compare what every invocation of a run recorded (``history``
included: ``invocations``) with the code and the weights files as they are now (what ``benchmarks.report`` marks
stale).
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import socket
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from . import source_hashes

VERSIONED: tuple[str, ...] = ("drake", "torch", "casadi", "numpy", "scipy", "osqp", "ray", "cdflow-drake")
"""The distributions whose versions ``run_metadata`` records."""


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git(*args: str) -> str | None:
    """``git ARGS`` in the checkout that holds this package: its stdout, None if git fails."""
    try:
        out = subprocess.run(
            ["git", *args], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def head_commit() -> str | None:
    """The checkout's HEAD commit (None outside a git checkout)."""
    return git("rev-parse", "HEAD") or None


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError):
        pass
    return None


def machine() -> dict:
    """Host name, platform, CPU model, cores (all, and this process's affinity) and memory."""
    return {
        "hostname": socket.gethostname(),
        "platform": platform.platform(),
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "affinity_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_gb": _memory_gb(),
    }


def run_metadata(argv: Sequence[str] | None = None) -> dict:
    """Versions, git commit, machine, command line, start time, weights and loaded project modules of this
    invocation. Its ``modules`` dict is this process's record of the run (``source_hashes.start_run``): the
    modules a worker reports later are added to it, so a ``run.json`` written from it at the end has them all."""
    argv = list(sys.argv if argv is None else argv)
    modules = source_hashes.start_run(source_hashes.loaded_hashes())
    status = git("status", "--porcelain", "--", "cdflow_drake", "benchmarks", "motionbenchmaker_data")
    return {
        "start_time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, "-m", *argv[:1], *argv[1:]]) if argv else "",
        "argv": argv,
        "cwd": os.getcwd(),
        "versions": {"python": platform.python_version(), **{k: _version(k) for k in VERSIONED}},
        "git": {"commit": head_commit(), "dirty": bool(status) if status is not None else None},
        "weights": weights_metadata(),
        "modules": modules,
        "machine": machine(),
    }


def weights_metadata() -> dict:
    """Path and SHA-256 of the weights each learned network (and each ``--weights LABEL=PATH`` field) loads now."""
    from .fields import labelled_weights
    from .fields.learned import WEIGHTS_ENV, weights_path

    out = {}
    for net in WEIGHTS_ENV:
        p = weights_path(net)
        out[net] = {"path": str(p), "sha256": source_hashes.file_hash(p)} if p.is_file() else None
    for label, (net, path) in labelled_weights().items():  # --weights LABEL=PATH: extra fields beside the shipped
        p = Path(path)
        out[label] = {"net": net, "path": path, "sha256": source_hashes.file_hash(p)} if p.is_file() else None
    return out


# ----------------------------------------------------------------------------------------------- staleness
def invocations(meta: dict) -> list[dict]:
    """Every invocation in a run's record (``run.json``), oldest first: its ``history``, then the record itself."""
    return [*[h for h in meta.get("history", []) if isinstance(h, dict)], meta]


def _shown(names: list[str], n: int = 8) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def check_modules(meta: dict, ignore: Sequence[str] = ()) -> tuple[list[tuple[str, str]], list[str]]:
    """Compare the module hashes every invocation of a run recorded (``modules``) with the sources as they are now
    (``source_hashes.current_hash``), the modules named in ``ignore`` excepted.

    Returns ``(stale, current)``: why the results may not hold for the current code, each ``(long, short)`` (a
    changed or gone module; an invocation without hashes cannot be checked, so it is stale too: rerun to check),
    and what was checked and holds.
    """
    invs = invocations(meta)
    recorded: dict[str, set[str]] = {}
    missing = 0
    for inv in invs:
        mods = inv.get("modules")
        if not isinstance(mods, dict):
            missing += 1
            continue
        for name, h in mods.items():
            if str(name) not in ignore:
                recorded.setdefault(str(name), set()).add(str(h))
    if missing == len(invs):
        return [
            (
                "module hashes not recorded (run.json has no `modules`): rerun to check staleness",
                "module hashes not recorded",
            )
        ], []
    stale: list[tuple[str, str]] = []
    if missing:
        stale.append(
            (
                f"module hashes not recorded for {missing} of its {len(invs)} invocations (run.json's "
                "history): rerun to check staleness",
                f"module hashes not recorded for {missing} invocation(s)",
            )
        )
    changed, gone = [], []
    for name in sorted(recorded):
        now = source_hashes.current_hash(name)
        if now is None:
            gone.append(name)
        elif recorded[name] != {now}:
            changed.append(name)
    if not (changed or gone):
        return stale, [f"the {len(recorded)} project modules it loaded are unchanged"]
    parts = [f"{len(changed)} module(s) it loaded changed since: {_shown(changed)}"] if changed else []
    parts += [f"{len(gone)} module(s) it loaded are gone: {_shown(gone)}"] if gone else []
    short = [f"{len(changed)} module(s) changed"] if changed else []
    short += [f"{len(gone)} module(s) gone"] if gone else []
    return [*stale, ("; ".join(parts), ", ".join(short))], []


def _recorded_weights(meta: dict, name: str) -> list[dict]:
    """What each invocation recorded of the weights ``name`` (``{"path", "sha256"}``; an older ``run.json``'s bare
    hash as ``{"sha256"}``); invocations that recorded none are left out."""
    out = []
    for inv in invocations(meta):
        w = inv.get("weights")
        v = w.get(name) if isinstance(w, dict) else None
        if isinstance(v, str):
            v = {"sha256": v}
        if isinstance(v, dict) and isinstance(v.get("sha256"), str):
            out.append(v)
    return out


def check_weights(
    meta: dict, names: Sequence[str], given: dict[str, str] | None = None
) -> tuple[list[tuple[str, str]], list[str]]:
    """Compare the recorded hash of each weights file ``names`` (networks and ``--weights`` labels) with that file
    now: the shipped ``cdflow_drake/weights/<name>.pt``, or for a name in ``given`` (``--weights NAME=PATH``, a path
    relative to the run's ``cwd``) the file it named, for which only a record of that file counts.

    Returns ``(stale, current)`` as ``check_modules`` does.
    """
    from .fields.learned import WEIGHTS_DIR

    given = given or {}
    stale, current = [], []
    for name in names:
        if name in given:
            path = Path(given[name])
            path = path if path.is_absolute() else Path(str(meta.get("cwd") or ".")) / path
        else:
            path = WEIGHTS_DIR / f"{name}.pt"
        recorded = _recorded_weights(meta, name)
        if name in given:
            recorded = [r for r in recorded if r.get("path") and Path(r["path"]).resolve() == path.resolve()]
        what = f"{name}: weights {path} (by --weights)" if name in given else f"shipped {name}.pt"
        if not recorded:
            stale.append((f"{what}: hash not recorded: rerun to check staleness", f"{name} weights not recorded"))
            continue
        now = source_hashes.file_hash(path) if path.is_file() else None
        old = [r["sha256"] for r in recorded if r["sha256"] != now]
        if old:
            stale.append(
                (f"{what} changed: run {old[0][:12]}, now {now[:12] if now else 'missing'}", f"{path.name} changed")
            )
        else:
            current.append(f"{what} hash {now[:12]} unchanged")
    return stale, current


# ----------------------------------------------------------------------------------------------- reading
def parse_time(s) -> _dt.datetime | None:
    """An ISO time stamp of ``run_metadata`` as a datetime (None if it is not one)."""
    try:
        return _dt.datetime.fromisoformat(str(s))
    except ValueError:
        return None


def wall_seconds(meta: dict) -> float | None:
    """Wall time of every invocation, s: ``wall_s`` where recorded, else end minus start time."""
    total, known = 0.0, False
    for inv in invocations(meta):
        a, b = parse_time(inv.get("start_time")), parse_time(inv.get("end_time"))
        if isinstance(inv.get("wall_s"), (int, float)):
            total += float(inv["wall_s"])
        elif a and b:
            total += (b - a).total_seconds()
        else:
            continue
        known = True
    return total if known else None


def duration_text(s: float | None) -> str:
    """Seconds as ``"42 s"``, ``"3.5 min"`` or ``"2.1 h"``."""
    if s is None:
        return "wall time not recorded"
    return f"{s:.0f} s" if s < 120 else (f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h")


def commits_text(meta: dict, dirty: bool = False) -> str:
    """The commit of each invocation, oldest first, without repeats, as ```abc1234``` (``dirty``: with
    `` (uncommitted changes)`` where there were some); "" when none is recorded."""
    out: dict[str, bool] = {}
    for inv in invocations(meta):
        g = inv.get("git") or {}
        if g.get("commit") and str(g["commit"]) not in out:
            out[str(g["commit"])] = bool(g.get("dirty"))
    return ", ".join(f"`{c[:7]}`" + (" (uncommitted changes)" if d and dirty else "") for c, d in out.items())


def machine_text(meta: dict) -> str:
    """The recorded machine in words: CPU, cores, memory, host."""
    m = meta.get("machine") or {}
    if not m:
        return "machine not recorded"
    parts = [str(m.get("cpu_model") or "cpu?")]
    if m.get("affinity_cores") or m.get("cores"):
        parts.append(f"{m.get('affinity_cores') or m.get('cores')} cores")
    if m.get("memory_gb"):
        parts.append(f"{m['memory_gb']:g} GB")
    return ", ".join(parts) + (f" ({m['hostname']})" if m.get("hostname") else "")


def dates_text(meta: dict) -> str:
    """From the first invocation's start to the last one's end, UTC."""
    invs = invocations(meta)
    a = next((t for t in (parse_time(i.get("start_time")) for i in invs) if t), None)
    b = next((t for t in (parse_time(i.get("end_time")) for i in reversed(invs)) if t), None)
    if a is None:
        return "date not recorded"
    text = a.strftime("%Y-%m-%d %H:%M")
    if b is not None and b.strftime("%Y-%m-%d %H:%M") != text:
        text += "–" + (b.strftime("%H:%M") if b.date() == a.date() else b.strftime("%Y-%m-%d %H:%M"))
    return text + " UTC"
