"""One value-and-gradient entry point shared by the Drake and CasADi wrappers.

``FieldEvaluator`` turns a field into ``(B, 7) float64 -> ((B,), (B, 7))`` with a one-entry cache (solvers
ask for the value and then the Jacobian at the same point; the second call is free), cumulative timing,
call counts and an optional deadline. It accepts:

- any :class:`~cdflow_drake.fields.base.SceneField` (``evaluate`` is called; its input checks stay on);
- a :class:`TorchField`, or any torch callable ``(q: Tensor (B, 7)) -> Tensor (B,)`` (e.g. an
  ``nn.Module``): the fast path, autograd gradient, no ``FieldResult`` round trip.

Batch independence is assumed for the torch path: value ``b`` depends on ``q[b]`` only, so one backward pass
of ``values.sum()`` gives every row's gradient.
"""

from __future__ import annotations

import time

import numpy as np

from ..fields.base import SceneField
from ..fields.torch_field import TorchField, default_torch_threads

__all__ = ["FieldDeadlineError", "FieldEvaluator", "TorchField", "as_evaluator", "default_torch_threads"]


class FieldDeadlineError(TimeoutError):
    """Raised by a ``FieldEvaluator`` called after its deadline (ends a solver run as a timeout)."""


def _is_torch_callable(obj) -> bool:
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        return False
    return isinstance(obj, torch.nn.Module) or (callable(obj) and not isinstance(obj, SceneField))


class FieldEvaluator:
    """``(B, 7) -> (values (B,), grads (B, 7))`` for a field, with a one-entry cache and statistics.

    Args:
        field: a ``SceneField``, a ``TorchField``, or a torch callable (wrapped in a ``TorchField``).
        cache: reuse the last result when called again with the same configurations.

    Attributes:
        time_s: cumulative wall time inside the field (cache hits cost nothing).
        n_calls: field calls made (cache hits excluded); ``n_configs``: configurations evaluated;
        n_hits: cache hits. ``deadline``: ``time.perf_counter()`` value after which a call does not
        evaluate the field (None: no deadline); ``timed_out`` records that it happened. ``error``: the
        exception a field call raised (or ``FieldDeadlineError``, or ``FloatingPointError`` when the field
        returned NaN).
        ``soft_fail``: False (default): a field exception or the deadline raises. True (set by the planners
        during a run): they return NaN values and gradients instead, and every later call returns NaN at
        once, so a solver stops quickly (without the long traceback CasADi prints for each failing
        callback) and the planner reports ``error`` / ``timed_out``.
    """

    def __init__(self, field, cache: bool = True) -> None:
        if isinstance(field, FieldEvaluator):
            field = field.field
        if not isinstance(field, SceneField):
            if not _is_torch_callable(field):
                raise TypeError(
                    f"expected a SceneField, a TorchField or a torch callable (q (B, 7) -> (B,)), got {type(field).__name__}"
                )
            field = TorchField(field)
        self.field = field
        self.cache = cache
        self._fast = field.value_and_grad_fast if isinstance(field, TorchField) else None
        self._last_q: np.ndarray | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._last_links_q: np.ndarray | None = None
        self._last_links: tuple[np.ndarray, np.ndarray] | None = None
        self.deadline: float | None = None
        self.soft_fail = False
        self.timed_out = False
        self.error: BaseException | None = None
        self.reset_stats()

    @property
    def units(self) -> str:
        return getattr(self.field, "units", "rad")

    @property
    def name(self) -> str:
        return getattr(self.field, "name", type(self.field).__name__)

    def rebind(self, field) -> None:
        """Evaluate another field from now on (solver objects built on this evaluator keep working)."""
        other = FieldEvaluator(field, cache=self.cache)
        self.field = other.field
        self._fast = other._fast
        self.clear_cache()

    def reset_stats(self) -> None:
        self.time_s = 0.0
        self.n_calls = 0
        self.n_configs = 0
        self.n_hits = 0
        self.error = None
        self.timed_out = False

    def clear_cache(self) -> None:
        self._last_q = None
        self._last = None
        self._last_links_q = None
        self._last_links = None

    def _hit(self, q: np.ndarray, last: np.ndarray | None) -> bool:
        """Whether ``q`` is the cached call's input (counted in ``n_hits``)."""
        hit = self.cache and last is not None and q.shape == last.shape and np.array_equal(q, last)
        self.n_hits += int(hit)
        return hit

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values (B,) and gradients (B, 7) of ``q`` (B, 7) float64. The returned arrays must not be modified."""
        if self._hit(q, self._last_q):
            return self._last
        if self.soft_fail and self.error is not None:
            return _nan_result(len(q))
        if self.deadline is not None and time.perf_counter() > self.deadline:
            self.timed_out = True
            return self._fail(FieldDeadlineError("time limit reached"), len(q))
        t0 = time.perf_counter()
        try:
            if self._fast is not None:
                v, g = self._fast(q)
            else:
                r = self.field.evaluate(q)
                v, g = r.value, r.grad
        except Exception as exc:
            return self._fail(exc, len(q))
        finally:
            self.time_s += time.perf_counter() - t0
        self.n_calls += 1
        self.n_configs += len(q)
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        g = np.asarray(g, dtype=np.float64).reshape(len(q), 7)
        bad = np.isnan(v) | np.isnan(g).any(axis=1)
        if bad.any():  # a NaN would otherwise reach the solver as an unexplained failure
            i = int(np.argmax(bad))
            msg = (
                f"field {self.name!r} returned NaN for {int(bad.sum())} of {len(q)} configurations "
                f"(the first: q = {np.array2string(q[i], precision=3)} rad); check its weights and scene points"
            )
            return self._fail(FloatingPointError(msg), len(q))
        if self.cache:
            self._last_q = np.array(q, dtype=np.float64, copy=True)
            self._last = (v, g)
        return v, g

    @property
    def has_per_link(self) -> bool:
        """Whether the field gives per-link-group values (``links``)."""
        return bool(getattr(self.field, "has_per_link", False))

    def links(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-link-group values (B, G) and gradients (B, G, 7) of ``q`` (B, 7), with the deadline, timing and
        NaN checks of ``__call__``; None after a failure (``error`` says which; soft-fail mode). The last
        result is cached like ``__call__``'s (a solver's value and Jacobian callbacks at one point: one call)."""
        if self._hit(q, self._last_links_q):
            return self._last_links
        if self.soft_fail and self.error is not None:
            return None
        if self.deadline is not None and time.perf_counter() > self.deadline:
            self.timed_out = True
            self._fail(FieldDeadlineError("time limit reached"), len(q))
            return None
        t0 = time.perf_counter()
        try:
            r = self.field.evaluate(q, per_link=True)
        except Exception as exc:
            self._fail(exc, len(q))
            return None
        finally:
            self.time_s += time.perf_counter() - t0
        self.n_calls += 1
        self.n_configs += len(q)
        if np.isnan(r.links).any() or np.isnan(r.link_grads).any():
            msg = f"field {self.name!r} returned NaN per-link values; check its weights and scene points"
            self._fail(FloatingPointError(msg), len(q))
            return None
        out = np.asarray(r.links, dtype=np.float64), np.asarray(r.link_grads, dtype=np.float64)
        if self.cache:
            self._last_links_q = np.array(q, dtype=np.float64, copy=True)
            self._last_links = out
        return out

    def _fail(self, exc: BaseException, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Record ``exc``; NaN results for ``n`` configurations in soft-fail mode, else raise it."""
        self.error = exc
        if self.soft_fail:
            return _nan_result(n)
        raise exc


def _nan_result(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.full(n, np.nan), np.full((n, 7), np.nan)


def as_evaluator(field) -> FieldEvaluator:
    """``field`` as a ``FieldEvaluator`` (an evaluator is returned as is, so statistics are shared)."""
    return field if isinstance(field, FieldEvaluator) else FieldEvaluator(field)
