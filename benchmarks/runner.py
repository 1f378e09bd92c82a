"""The benchmark runner shared by ``benchmarks.mbm`` and ``benchmarks.button``.

- Results: every row goes to a ``cdflow_drake.result_log.ResultLog`` (append-only JSON lines, one per key,
  fsync'ed, resumable); ``check_resume`` is the commands' ``--resume``/``--overwrite`` rule.
- Executors: ``process`` (a local ``ProcessPoolExecutor``, spawn start method) and ``ray`` (``ray.remote``
  tasks on a local or existing Ray cluster). ``execute`` keeps at most ``max_in_flight`` tasks outstanding and
  hands each task's rows to a callback as soon as that task ends, so finished work is written at once.
- Robustness: a task that raises gives failure rows (``on_error``), never an end of the run. A worker process
  that dies (segfault, OOM kill) breaks a process pool; the pool is rebuilt and the tasks that were in flight are
  retried once, each alone, so that a task in flight during two crashes (the culprit) is recorded as failed and
  the tasks it took down with it are not blamed. Workers exit by themselves when the main process dies (a
  watchdog thread polls the parent pid), so a SIGKILL of the run leaves no orphans.
- Provenance: ``update_run_json`` writes ``run.json`` (``cdflow_drake.provenance.run_metadata`` on top, earlier
  invocations under ``history``) and ``finish_run_json`` rewrites it at the end. ``run_and_log``'s workers send the project modules they loaded (their source
  hashes, ``cdflow_drake.source_hashes``) with their results, and these are added to the run's ``modules``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import UsageError
from cdflow_drake import source_hashes
from cdflow_drake.result_log import ResultLog, clean_json, json_line, write_json_atomic

EXECUTORS = ("process", "ray")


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


# ----------------------------------------------------------------------------------------------- workers
_SETUP_DONE = False


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent_pid:
            os._exit(1)  # the main process died (e.g. SIGKILL): do not outlive it


def worker_setup(threads: int = 1, parent_pid: int | None = None) -> None:
    """Per-process set-up of a worker: thread counts, Ctrl-C left to the main process, parent watchdog."""
    global _SETUP_DONE
    if _SETUP_DONE:
        return
    _SETUP_DONE = True
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    if parent_pid is not None:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _set_torch_threads(threads: int) -> None:
    with contextlib.suppress(Exception):
        import torch

        torch.set_num_threads(threads)


def _ray_call(fn: Callable, task: Any, threads: int) -> Any:
    worker_setup(threads)
    _set_torch_threads(threads)
    return fn(task)


class WorkerDied(RuntimeError):
    """A worker process died while running a task (not an exception raised by the task)."""


class ProcessExecutor:
    """A local process pool (spawn), rebuilt after a worker crash."""

    name = "process"

    def __init__(self, workers: int, threads: int = 1) -> None:
        self.workers = max(1, int(workers))
        self.threads = threads
        self.generation = 0
        self._pool = None
        self._start()

    def _start(self) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=mp.get_context("spawn"),
            initializer=worker_setup,
            initargs=(self.threads, os.getpid()),
        )
        self.generation += 1

    @property
    def max_in_flight(self) -> int:
        return self.workers

    def submit(self, fn: Callable, task: Any):
        from concurrent.futures.process import BrokenProcessPool

        try:
            return (self.generation, self._pool.submit(fn, task))
        except BrokenProcessPool:
            self.restart(self.generation)
            return (self.generation, self._pool.submit(fn, task))

    def wait(self, handles: list, timeout: float | None = None) -> list:
        from concurrent.futures import FIRST_COMPLETED, wait

        by_future = {h[1]: h for h in handles}
        done, _ = wait(list(by_future), timeout=timeout, return_when=FIRST_COMPLETED)
        return [by_future[f] for f in done]

    def result(self, handle) -> Any:
        from concurrent.futures.process import BrokenProcessPool

        gen, fut = handle
        try:
            return fut.result()
        except BrokenProcessPool as exc:
            self.restart(gen)
            raise WorkerDied(f"a worker process died ({exc})") from None

    def restart(self, generation: int) -> None:
        """Rebuild the pool if it is still the one of ``generation`` (once per breakage)."""
        if generation != self.generation:
            return
        with contextlib.suppress(Exception):
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._start()

    def shutdown(self, kill: bool = False) -> None:
        if self._pool is None:
            return
        procs = list(getattr(self._pool, "_processes", {}).values()) if kill else []
        self._pool.shutdown(wait=not kill, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.kill()
        self._pool = None


RAY_MISSING = "the ray executor needs ray: pip install -e '.[ray]'"
"""The error when ``--executor ray`` is asked for without ray installed."""


def import_ray():
    """The ``ray`` module; without it a ``UsageError`` (exit code 2) saying how to install the ``ray`` extra."""
    try:
        import ray
    except ImportError as exc:
        raise UsageError(f"{RAY_MISSING} ({exc})") from None
    return ray


class RayExecutor:
    """``ray.remote`` tasks (one CPU each) on the Ray instance already initialised, or a new one.

    Args:
        workers: tasks kept in flight (None: the cluster's CPU count); a new local instance gets this many CPUs.
        address: a cluster address (``auto``, ``ray://host:10001``); None: the initialised instance, else a new
            local one.
        threads: intra-op threads per task.
    """

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None, threads: int = 1) -> None:
        self.ray = ray = import_ray()
        self.threads = threads
        self._owns = False
        if not ray.is_initialized():
            kw = {"include_dashboard": False, "log_to_driver": True, "configure_logging": False}
            env = {"env_vars": {"OMP_NUM_THREADS": str(threads)}}
            if address is None:
                ray.init(num_cpus=workers, runtime_env=env, **kw)
            else:
                ray.init(address=address, runtime_env=env, **kw)
            self._owns = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self._max = int(workers) if workers else cpus
        self._remote = ray.remote(num_cpus=1, max_retries=1)(_ray_call)

    @property
    def max_in_flight(self) -> int:
        return max(1, self._max)

    def submit(self, fn: Callable, task: Any):
        return self._remote.remote(fn, task, self.threads)

    def wait(self, handles: list, timeout: float | None = None) -> list:
        done, _ = self.ray.wait(list(handles), num_returns=1, timeout=timeout)
        return done

    def result(self, handle) -> Any:
        from ray.exceptions import RayTaskError, WorkerCrashedError

        try:
            return self.ray.get(handle)
        except WorkerCrashedError as exc:
            raise WorkerDied(f"a Ray worker died ({exc})") from None
        except RayTaskError as exc:  # the task's own exception, re-raised as itself when possible
            cause = exc.as_instanceof_cause() if hasattr(exc, "as_instanceof_cause") else exc
            raise cause from None

    def shutdown(self, kill: bool = False) -> None:
        if self._owns:
            self.ray.shutdown()
            self._owns = False


def make_executor(name: str, workers: int | None, address: str | None = None, threads: int = 1):
    """``process`` or ``ray`` (see the classes)."""
    if name == "process":
        return ProcessExecutor(workers or os.cpu_count() or 1, threads)
    if name == "ray":
        return RayExecutor(workers, address, threads)
    raise ValueError(f"unknown executor {name!r}; valid executors: {', '.join(EXECUTORS)}")


class SerialExecutor:
    """Runs each task in this process (``--workers 0``; debugging)."""

    name = "serial"
    max_in_flight = 1

    def submit(self, fn: Callable, task: Any):
        try:
            return ("ok", fn(task))
        except Exception as exc:
            return ("err", exc)

    def wait(self, handles: list, timeout: float | None = None) -> list:
        return list(handles[:1])

    def result(self, handle) -> Any:
        kind, value = handle
        if kind == "err":
            raise value
        return value

    def shutdown(self, kill: bool = False) -> None:
        pass


# ----------------------------------------------------------------------------------------------- execute
def execute(
    tasks: Sequence[Any],
    fn: Callable[[Any], list[dict]],
    executor,
    on_rows: Callable[[Any, list[dict]], None],
    on_error: Callable[[Any, str], list[dict]],
    max_crashes: int = 2,
) -> None:
    """Run ``fn(task)`` for every task on ``executor``; ``on_rows(task, rows)`` as each one finishes.

    An exception in a task gives ``on_error(task, reason)``'s rows instead; a worker crash retries the tasks that
    were in flight, each one alone, up to ``max_crashes`` crashes per task (then ``on_error``): the culprit
    crashes again by itself, the tasks it took down with it run normally. Ctrl-C stops the workers and re-raises
    ``KeyboardInterrupt`` (what is written stays written).
    """
    pending = deque(enumerate(tasks))
    inflight: dict = {}
    crashes: dict[int, int] = {}  # a task listed here was in flight during a crash: it is rerun alone
    hkey = _handle_key

    def crashed(i: int, task: Any, retry: list, detail: str = "") -> None:
        """Count a crash for task ``i``: retry it, or (at ``max_crashes``) record it as failed."""
        crashes[i] = crashes.get(i, 0) + 1
        if crashes[i] < max_crashes:
            retry.append((i, task))
        else:
            on_rows(task, on_error(task, f"error: worker died {crashes[i]} times while running this task{detail}"))

    try:
        while pending or inflight:
            while pending and len(inflight) < executor.max_in_flight:
                if any(v[1] in crashes for v in inflight.values()) or (inflight and pending[0][0] in crashes):
                    break  # a task retried after a crash runs alone
                i, task = pending.popleft()
                h = executor.submit(fn, task)
                inflight[hkey(h)] = (h, i, task)
            done = executor.wait([v[0] for v in inflight.values()], timeout=5.0)
            retry: list = []
            for h in done:
                entry = inflight.pop(hkey(h), None)
                if entry is None:
                    continue
                _, i, task = entry
                try:
                    rows = executor.result(h)
                except WorkerDied as exc:
                    crashed(i, task, retry, f" ({exc})")
                    continue
                except Exception as exc:
                    rows = on_error(task, f"error: {type(exc).__name__}: {exc}")
                on_rows(task, rows)
            if retry and getattr(executor, "name", "") == "process":
                # every task still in flight on a broken pool is lost too: retry those as well
                for k in list(inflight):
                    h, i, task = inflight[k]
                    if h[0] != executor.generation:
                        inflight.pop(k)
                        crashed(i, task, retry)
            pending.extendleft(reversed(retry))
    except KeyboardInterrupt:
        executor.shutdown(kill=True)
        raise


def _handle_key(h) -> Any:
    if isinstance(h, tuple) and len(h) == 2 and not isinstance(h[0], str):
        return id(h[1])
    if isinstance(h, tuple):
        return id(h)
    return h  # Ray ObjectRefs are hashable


def progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar (or a no-op stand-in when ``enabled`` is False)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", disable=not enabled, dynamic_ncols=True, smoothing=0.05)


def probe_task(task: Any) -> list[dict]:
    """A task for testing executors: ``"crash"`` kills its worker, ``"raise"`` raises, ``"slow"`` sleeps 2 s, and
    anything else is echoed."""
    if task == "slow":
        time.sleep(2.0)
    if task == "crash":
        os._exit(3)
    if task == "raise":
        raise RuntimeError("probe task raised")
    return [{"task": task, "pid": os.getpid()}]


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
