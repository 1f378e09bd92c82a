"""Parallel execution of independent tasks (planning problems, button trials) with results as they finish.

- Executors: ``process`` (a local ``ProcessPoolExecutor``, spawn start method), ``ray`` (``ray.remote`` tasks on a
  local or existing Ray cluster) and ``SerialExecutor`` (this process). ``execute`` keeps at most
  ``max_in_flight`` tasks outstanding and hands each task's rows to a callback as soon as that task ends, so
  finished work can be written at once (``cdflow_drake.result_log``).
- Robustness: a task that raises gives failure rows (``on_error``), never an end of the run. A worker process
  that dies (segfault, OOM kill) breaks a process pool; the pool is rebuilt and the tasks that were in flight are
  retried once, each alone, so that a task in flight during two crashes (the culprit) is recorded as failed and
  the tasks it took down with it are not blamed. Workers exit by themselves when the main process dies (a
  watchdog thread polls the parent pid), so a SIGKILL of the run leaves no orphans.

``benchmarks.mbm`` and ``benchmarks.button`` run on it (``benchmarks.runner``).
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

EXECUTORS = ("process", "ray")
"""The executors ``make_executor`` builds."""


# ----------------------------------------------------------------------------------------------- workers
TASK_ERRORS = (Exception, SystemExit)
"""What a task may raise that becomes its error rows: any exception, and ``SystemExit``, which pydrake raises for a
failed Drake assertion (``DRAKE_DEMAND``), e.g. a trajectory evaluated at NaN; it must end the task, not the run."""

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


class ExecutorUnavailable(ValueError):
    """An executor whose package is not installed here (the message says how to install it)."""


def import_ray():
    """The ``ray`` module; without it an ``ExecutorUnavailable`` saying how to install the ``ray`` extra."""
    try:
        import ray
    except ImportError as exc:
        raise ExecutorUnavailable(f"{RAY_MISSING} ({exc})") from None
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
        except TASK_ERRORS as exc:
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
                except TASK_ERRORS as exc:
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
    """A task for testing executors: ``"crash"`` kills its worker, ``"raise"`` raises, ``"drake-assert"`` fails a
    Drake assertion (a B-spline evaluated at NaN: pydrake raises ``SystemExit``), ``"slow"`` sleeps 2 s, and
    anything else is echoed."""
    if task == "slow":
        time.sleep(2.0)
    if task == "crash":
        os._exit(3)
    if task == "raise":
        raise RuntimeError("probe task raised")
    if task == "drake-assert":
        from pydrake.math import BsplineBasis
        from pydrake.trajectories import BsplineTrajectory

        BsplineTrajectory(BsplineBasis(2, [float("nan")] * 4), [[[0.0]], [[1.0]]]).value(0.0)
    return [{"task": task, "pid": os.getpid()}]
