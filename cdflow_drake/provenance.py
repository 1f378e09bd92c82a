"""What produced a result: ``run_metadata`` (the top of every ``run.json``, and of ``evaluate --mbm``'s JSON).

Versions, git commit, machine, command line and start time of an invocation; the path and SHA-256 of the weights
each learned field loads (``weights_metadata``); and the source hashes of the project modules loaded
(``modules``: ``source_hashes``; the runner adds the modules its workers load as their results come in).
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
