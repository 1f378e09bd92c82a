"""The benchmark runner shared by ``benchmarks.mbm`` and ``benchmarks.button``.

- Results: every row goes to a ``cdflow_drake.result_log.ResultLog`` (append-only JSON lines, one per key,
  fsync'ed, resumable); ``check_resume`` is the commands' ``--resume``/``--overwrite`` rule.
- Execution: ``cdflow_drake.executors`` (process, ray and serial executors; ``execute`` hands each task's rows
  over as it finishes; a crashed worker's tasks are retried alone); a missing ray is a ``UsageError`` here.
- Provenance: ``update_run_json`` writes ``run.json`` (``cdflow_drake.provenance.run_metadata`` on top, earlier
  invocations under ``history``) and ``finish_run_json`` rewrites it at the end. ``run_and_log``'s workers send the project modules they loaded (their source
  hashes, ``cdflow_drake.source_hashes``) with their results, and these are added to the run's ``modules``.
"""

from __future__ import annotations

import datetime as _dt
import json
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import UsageError
from cdflow_drake import executors, source_hashes
from cdflow_drake.executors import EXECUTORS, SerialExecutor, execute, progress_bar
from cdflow_drake.result_log import ResultLog, clean_json, json_line, write_json_atomic


def import_ray():
    """The ``ray`` module; without it a ``UsageError`` (exit code 2) saying how to install the ``ray`` extra."""
    try:
        return executors.import_ray()
    except executors.ExecutorUnavailable as exc:
        raise UsageError(str(exc)) from None


def make_executor(name: str, workers: int | None, address: str | None = None, threads: int = 1):
    """``executors.make_executor``, with a missing package as a ``UsageError``."""
    try:
        return executors.make_executor(name, workers, address, threads)
    except executors.ExecutorUnavailable as exc:
        raise UsageError(str(exc)) from None


# ----------------------------------------------------------------------------------------------- run.json
HISTORY_KEYS = ("start_time", "end_time", "command", "git", "machine", "versions", "weights", "modules", "summary")
"""What ``run.json`` keeps of each earlier invocation (``history``): the report checks every invocation's weights
and modules, as the lines each one wrote were made by its code."""


def read_run_json(out: Path) -> dict:
    """The ``run.json`` in ``out`` ({} when there is none or it cannot be read as a JSON object)."""
    try:
        doc = json.loads((Path(out) / "run.json").read_text())
    except (ValueError, OSError):
        return {}
    return doc if isinstance(doc, dict) else {}


def update_run_json(out: Path, meta: dict, config: dict) -> dict:
    """Write ``run.json``: this invocation's metadata on top, the config, and the earlier invocations."""
    old = read_run_json(out)
    history = [*old.get("history", []), {k: old.get(k) for k in HISTORY_KEYS}] if old else []
    doc = {**meta, "config": config, "history": history}
    write_json_atomic(Path(out) / "run.json", doc)
    return doc


def finish_run_json(out: Path, meta: dict, config: dict, t_run: float, status: str, summary: dict) -> None:
    """Rewrite ``run.json`` at the end of an invocation: ``meta`` with its end time, wall time (since ``t_run``, a
    ``time.perf_counter()``), ``status`` and ``summary``, the config, and the earlier invocations as they are."""
    meta["end_time"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    meta["wall_s"] = round(time.perf_counter() - t_run, 3)
    meta["status"] = status
    meta["summary"] = summary
    history = read_run_json(out).get("history", [])
    write_json_atomic(Path(out) / "run.json", {**meta, "config": config, "history": history})


def load_config(out: Path) -> dict:
    """The ``config`` of ``out/run.json`` ({} when there is none or it cannot be read)."""
    return read_run_json(out).get("config", {}) or {}


def check_config(out: Path, config: dict, strict_keys: Iterable[str], defaults: dict | None = None) -> list[str]:
    """Differences between ``config`` and the one in ``out/run.json`` for ``strict_keys`` (resume safety).

    ``defaults``: the values of options added after a run was made, for a ``run.json`` that lacks them.
    """
    path = Path(out) / "run.json"
    old = load_config(out)
    if old:
        old = {**(defaults or {}), **old}
    diffs = []
    for k in strict_keys:
        if k in old and clean_json(old[k]) != clean_json(config.get(k)):
            diffs.append(f"{k}: {old[k]!r} in {path}, now {config.get(k)!r}")
    return diffs


def check_resume(
    results: Path,
    args,
    config: dict,
    strict_keys: Sequence[str],
    defaults: dict | None = None,
    also: Sequence[Path] = (),
) -> None:
    """``--resume`` / ``--overwrite`` for a run's results file: an existing one without ``--resume`` (or
    ``--report``) is deleted, with ``also``, under ``--overwrite`` and refused otherwise; with ``--resume``, settings
    (``strict_keys`` of ``config``, ``check_config``) that differ from the run's are refused (``UsageError``)."""
    if results.exists() and not (args.resume or args.report):
        if not args.overwrite:
            raise UsageError(f"{results} exists: pass --resume to continue that run or --overwrite to start over")
        for path in (results, *also):
            path.unlink(missing_ok=True)
    if args.resume and results.exists():
        diffs = check_config(args.out, config, strict_keys, defaults)
        if diffs:
            raise UsageError(f"--resume with settings that differ from the run in {args.out}: " + "; ".join(diffs))


def check_executor(name: str) -> None:
    """An executor name that is not one of ``EXECUTORS``: a ``UsageError`` listing them."""
    if name not in EXECUTORS:
        raise UsageError(f"unknown executor {name!r}; valid executors: {', '.join(EXECUTORS)}")


EXTRA_KEY = "_extra"
"""A row may carry its run's diagnostics under this key: ``run_and_log`` moves them to the extras file."""


def error_extras(exc: BaseException | None) -> dict:
    """The extras of a line that an exception ended, caught at the benchmark boundary: ``status`` ``error``,
    the traceback's last line (``error``) and its innermost frame (``error_at``: ``file:line in function``)."""
    import traceback

    out: dict = {"status": "error"}
    if exc is not None:
        out["error"] = traceback.format_exception_only(type(exc), exc)[-1].strip()
        frames = traceback.extract_tb(exc.__traceback__)
        if frames:
            f = frames[-1]
            out["error_at"] = f"{f.filename}:{f.lineno} in {f.name}"
    return out


MODULES_KEY = "_modules"
"""A worker's row may carry the project modules it loaded under this key (name -> sha256): ``run_and_log`` adds
them to the run's record (``run.json``'s ``modules``)."""


def reporting_modules(fn: Callable[[Any], list[dict]], token: str, task: Any) -> list[dict]:
    """``fn(task)`` with, on its first row, the project modules this process loaded that it has not reported
    for the run ``token`` yet (``MODULES_KEY``): how a worker process tells the main one which code made its rows."""
    rows = fn(task)
    if rows:
        new = source_hashes.new_hashes(token)
        if new:
            rows[0][MODULES_KEY] = new
    return rows


def add_modules(out: Path, modules: dict[str, str]) -> None:
    """Add ``modules`` (name -> sha256) to the ``modules`` of the ``run.json`` in ``out`` (if there is one) as
    they come in, so that a run killed before its end still records the code its lines came from."""
    doc = read_run_json(out)
    if isinstance(doc.get("modules"), dict):
        doc["modules"] = {**modules, **doc["modules"]}
        write_json_atomic(Path(out) / "run.json", doc)


def run_and_log(
    units: list,
    worker_module: str,
    log: ResultLog,
    n_lines: int,
    args,
    failure_rows,
    label: str,
    noun: str = "lines",
    extras: Path | None = None,
) -> str:
    """Run ``units`` with ``worker_module.run_unit`` on the executor ``args`` asks for, writing each row to ``log``.

    A row's ``EXTRA_KEY`` entry (diagnostics beyond the result keys) is removed from it and appended to the
    ``extras`` file (JSON lines: the key fields plus the diagnostics; a rerun's line comes later, and the last
    line of a key is the current one), or dropped when ``extras`` is None. The project modules each worker loaded
    (``reporting_modules``; ``--workers 0``: this process) are added to the run's record of its modules (the
    ``modules`` of the ``run_metadata`` made last in this process).
    A progress bar counts rows and successes; SIGTERM or Ctrl-C stop cleanly (what was written stays, ``--resume``
    finishes). Returns ``complete`` or ``interrupted``.
    """
    import functools
    import importlib
    import signal
    import uuid

    if not units:
        return "complete"
    if args.workers == 0 and args.executor == "process":
        executor = SerialExecutor()
    else:
        executor = make_executor(args.executor, args.workers or None, args.ray_address, args.threads)
    bar = progress_bar(n_lines, label, enabled=not args.no_progress)
    counts = {"ok": 0, "n": 0}

    extras_fh = None if extras is None else open(extras, "a", encoding="utf-8")

    def on_rows(unit, rows):
        modules = {}
        for r in rows:
            modules.update(r.pop(MODULES_KEY, None) or {})
            extra = r.pop(EXTRA_KEY, None)
            if log.write(r) and extras_fh is not None and extra is not None:
                extras_fh.write(json_line({**{k: r[k] for k in log.key_fields}, **extra}))
                extras_fh.flush()
        if modules:
            source_hashes.add_to_run(modules)
            add_modules(log.path.parent, modules)
        counts["n"] += len(rows)
        counts["ok"] += sum(bool(r["success"]) for r in rows)
        bar.update(len(rows))
        bar.set_postfix_str(f"success {counts['ok']}/{counts['n']}", refresh=False)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    status = "complete"
    old = signal.signal(signal.SIGTERM, on_term)
    log.open()
    try:
        # the importable function (not __main__'s): Ray pickles __main__ functions by value
        worker = importlib.import_module(worker_module).run_unit
        execute(units, functools.partial(reporting_modules, worker, uuid.uuid4().hex), executor, on_rows, failure_rows)
    except KeyboardInterrupt:
        status = "interrupted"
        print(f"\ninterrupted: {counts['n']} {noun} written; rerun with --resume to finish", file=sys.stderr)
    finally:
        signal.signal(signal.SIGTERM, old)
        log.close()
        if extras_fh is not None:
            extras_fh.close()
        bar.close()
        executor.shutdown(kill=status != "complete")
    return status
